//! The drift monitor: turns everyday wear into still-window summaries as it
//! arrives (uploaded `wear` sessions, Fuse streams), and reads those
//! summaries back for the drift verdict, recalibration advice and the review
//! of a new version. The mathematics is in [`trunkcal_engine::drift`]; this
//! module only moves summaries between the engine and the store.

use std::collections::BTreeMap;

use nalgebra::Vector3;

use crate::store::{
    CalibrationRecord, NewWearSummary, Store, StoreError, UnixMs, WearSource, WearSummaryRecord,
    WearWindows,
};
use trunkcal_engine::calibration::Calibration;
use trunkcal_engine::drift::{
    ConsistencyScore, DriftConfig, DriftError, DriftVerdict, SessionDisagreement, StillConfig,
    StillDetector, StillWindow, assess_drift, consistency_score, leave_one_out_disagreement,
    still_windows,
};
use trunkcal_engine::session::Session;

/// At most this many wear recordings are read for one analysis (about a
/// year of daily wear); older evidence than that does not change a verdict.
pub const MAX_RECORDINGS: u32 = 400;

#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    /// The engine refused the evidence (e.g. a calibration it cannot fuse).
    #[error(transparent)]
    Drift(#[from] DriftError),
}

fn corrupt(what: impl std::fmt::Display) -> MonitorError {
    MonitorError::Corrupt(what.to_string())
}

/// `recorded_at + t` for a frame time `t` in seconds.
fn at_offset(recorded_at: UnixMs, t: f64) -> UnixMs {
    UnixMs(recorded_at.0.saturating_add((t * 1000.0).round() as i64))
}

fn windows_of(
    sensors: &[String],
    started_at: UnixMs,
    ended_at: UnixMs,
    frame_count: u64,
    windows: &[StillWindow],
) -> Result<WearWindows, MonitorError> {
    Ok(WearWindows {
        sensors: sensors.to_vec(),
        started_at,
        ended_at,
        frame_count,
        window_count: windows.len() as u64,
        windows_json: serde_json::to_string(windows).map_err(corrupt)?,
    })
}

/// The still-window summary of an uploaded wear session recorded at
/// `recorded_at`.
pub fn summarize_session(
    session: &Session,
    recorded_at: UnixMs,
) -> Result<WearWindows, MonitorError> {
    let windows = still_windows(session, &StillConfig::default())?;
    let (first, last) = match session.len() {
        0 => (0.0, 0.0),
        n => (session.t(0), session.t(n - 1)),
    };
    windows_of(
        session.sensors(),
        recorded_at,
        at_offset(recorded_at, last - first),
        session.len() as u64,
        &windows,
    )
}

/// Summarises a Fuse stream as its frames arrive: memory stays one window.
#[derive(Debug)]
pub struct StreamMonitor {
    detector: StillDetector,
    windows: Vec<StillWindow>,
    sensors: Vec<String>,
    started_at: UnixMs,
    first_t: Option<f64>,
    last_t: f64,
    frames: u64,
    /// Windows kept per stream; a stream open for days keeps its first ones.
    max_windows: usize,
}

impl StreamMonitor {
    pub fn new(sensors: Vec<String>, max_windows: usize) -> Self {
        StreamMonitor {
            detector: StillDetector::new(sensors.len(), StillConfig::default())
                .expect("the default still-window config is valid"),
            windows: Vec::new(),
            sensors,
            started_at: UnixMs::now(),
            first_t: None,
            last_t: 0.0,
            frames: 0,
            max_windows,
        }
    }

    /// One validated frame (`None` = that sensor dropped out).
    pub fn push(&mut self, t: f64, readings: &[Option<Vector3<f64>>]) {
        self.first_t.get_or_insert(t);
        self.last_t = t;
        self.frames += 1;
        // A frame of the wrong width cannot come from the validated stream.
        if let Ok(Some(w)) = self.detector.push(t, readings) {
            if self.windows.len() < self.max_windows {
                self.windows.push(w);
            }
        }
    }

    /// The stream's summary, or `None` if no frame arrived.
    pub fn finish(
        mut self,
        recipient_id: &str,
        session_id: Option<String>,
    ) -> Option<NewWearSummary> {
        let first = self.first_t?;
        if let Some(w) = self.detector.finish() {
            if self.windows.len() < self.max_windows {
                self.windows.push(w);
            }
        }
        let windows = windows_of(
            &self.sensors,
            self.started_at,
            at_offset(self.started_at, self.last_t - first),
            self.frames,
            &self.windows,
        )
        .ok()?;
        Some(NewWearSummary {
            recipient_id: recipient_id.to_string(),
            source: WearSource::Fuse,
            session_id,
            windows,
        })
    }
}

/// A recording's windows, in the calibration's sensor order (a recording
/// made when the recipient had other sensors is skipped).
fn decode_windows(
    cal: &Calibration,
    rec: &WearSummaryRecord,
) -> Result<Option<Vec<StillWindow>>, MonitorError> {
    if rec.windows.sensors != cal.sensor_names() {
        return Ok(None);
    }
    let windows: Vec<StillWindow> = serde_json::from_str(&rec.windows.windows_json)
        .map_err(|e| corrupt(format!("wear summary {}: {e}", rec.id)))?;
    Ok(Some(windows))
}

/// The evidence since a version was made: every recording's per-sensor
/// disagreement, and the windows of the newest recordings.
#[derive(Debug)]
pub struct Evidence {
    pub recordings: Vec<SessionDisagreement>,
    /// Still windows of the newest [`RECENT_RECORDINGS`] recordings.
    pub recent: Vec<StillWindow>,
    pub windows: usize,
}

/// Recordings whose windows estimate a drifted sensor's rotation change.
pub const RECENT_RECORDINGS: usize = 7;

pub async fn evidence_since(
    store: &Store,
    recipient_id: &str,
    cal: &Calibration,
    since: UnixMs,
) -> Result<Evidence, MonitorError> {
    let summaries = store
        .list_wear_summaries(recipient_id, Some(since), None, MAX_RECORDINGS)
        .await?;
    let mut recordings = Vec::new();
    let mut per_recording = Vec::new();
    let mut windows = 0;
    for rec in &summaries {
        let Some(w) = decode_windows(cal, rec)? else {
            continue;
        };
        recordings.push(SessionDisagreement {
            time_s: rec.windows.started_at.0 as f64 / 1000.0,
            sensors: leave_one_out_disagreement(cal, &w)?,
        });
        windows += w.len();
        per_recording.push(w);
    }
    let recent = per_recording
        .into_iter()
        .rev()
        .take(RECENT_RECORDINGS)
        .flatten()
        .collect();
    Ok(Evidence {
        recordings,
        recent,
        windows,
    })
}

/// The monitor's verdict on a stored version.
#[derive(Debug)]
pub struct Report {
    pub verdict: DriftVerdict,
    pub recordings: usize,
    pub still_windows: usize,
    /// Per sensor: (time, median disagreement, windows) of every recording.
    pub points: BTreeMap<String, Vec<(UnixMs, f64, usize)>>,
}

pub fn document(record: &CalibrationRecord) -> Result<Calibration, MonitorError> {
    serde_json::from_str(&record.document_json)
        .map_err(|e| corrupt(format!("calibration version {}: {e}", record.version)))
}

pub async fn drift_report(
    store: &Store,
    record: &CalibrationRecord,
    threshold_deg: Option<f64>,
) -> Result<Report, MonitorError> {
    let cal = document(record)?;
    let ev = evidence_since(store, &record.recipient_id, &cal, record.created_at).await?;
    let cfg = DriftConfig {
        threshold_deg,
        ..DriftConfig::default()
    };
    let verdict = assess_drift(&cal, &ev.recordings, &ev.recent, &cfg)?;
    let mut points: BTreeMap<String, Vec<(UnixMs, f64, usize)>> = BTreeMap::new();
    for d in &ev.recordings {
        let at = UnixMs((d.time_s * 1000.0).round() as i64);
        for s in &d.sensors {
            if let Some(st) = &s.stats {
                points
                    .entry(s.name.clone())
                    .or_default()
                    .push((at, st.median_deg, s.windows));
            }
        }
    }
    Ok(Report {
        verdict,
        recordings: ev.recordings.len(),
        still_windows: ev.windows,
        points,
    })
}

/// Differences smaller than this (degrees) are noise for a review.
pub const REVIEW_MARGIN_DEG: f64 = 0.5;
/// A rotation that changed more than this between two versions moved.
pub const MOVED_SENSOR_DEG: f64 = 3.0;
/// A review's still-window evidence: the newest recordings.
pub const REVIEW_RECORDINGS: u32 = 14;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReviewVerdict {
    Better,
    Similar,
    Worse,
}

/// A candidate version against the active one on the same evidence.
#[derive(Debug)]
pub struct Review {
    pub verdict: ReviewVerdict,
    pub summary: String,
    /// Median leave-one-out disagreement, [candidate, active], degrees.
    pub consistency: [f64; 2],
    pub still_windows: usize,
    /// Both on the candidate's held-out reference data, when it has some.
    pub metrics: [Option<trunkcal_engine::calibration::Evaluation>; 2],
    pub moved_sensors: Vec<String>,
}

fn headline(e: &trunkcal_engine::calibration::Evaluation) -> Option<f64> {
    e.fusion
        .get(&e.default_fusion)
        .map(|m| (m.pitch.rmse_deg + m.roll.rmse_deg) / 2.0)
}

/// The sensors whose rotation changed by more than [`MOVED_SENSOR_DEG`]
/// between the two compared versions, in sensor order.
pub fn moved_sensors(comparison: &trunkcal_engine::drift::CalibrationComparison) -> Vec<String> {
    comparison
        .sensors
        .iter()
        .filter(|s| s.rotation_change_deg > MOVED_SENSOR_DEG)
        .map(|s| s.name.clone())
        .collect()
}

/// Newest is not best: scores `cand` and `active` on the recipient's recent
/// still windows (inter-sensor consistency) and on the candidate's test
/// session (never on its training session, which carries the operator's
/// error it was fitted to), and says which is better.
pub async fn review(
    store: &Store,
    recipient_id: &str,
    cand_record: &CalibrationRecord,
    cand: &Calibration,
    active_record: &CalibrationRecord,
    active: &Calibration,
) -> Result<Review, MonitorError> {
    let summaries = store
        .list_wear_summaries(recipient_id, None, None, REVIEW_RECORDINGS)
        .await?;
    let mut windows = Vec::new();
    for rec in &summaries {
        if let Some(w) = decode_windows(cand, rec)? {
            windows.extend(w);
        }
    }
    let sc: ConsistencyScore = consistency_score(cand, &windows)?;
    let sa = consistency_score(active, &windows)?;
    let consistency = [
        sc.median_deg.unwrap_or(f64::NAN),
        sa.median_deg.unwrap_or(f64::NAN),
    ];

    let spec: crate::jobs::JobSpec = serde_json::from_str(&cand_record.spec_json)
        .map_err(|e| corrupt(format!("calibration spec: {e}")))?;
    let mut metrics = [None, None];
    if let Some(test) = &spec.test_session {
        let trials = spec
            .test_trials
            .as_deref()
            .map(trunkcal_engine::session::TrialSet::parse)
            .transpose()
            .map_err(corrupt)?;
        match store.load_session(test).await {
            Ok(session) => {
                for (slot, c) in metrics.iter_mut().zip([cand, active]) {
                    *slot =
                        trunkcal_engine::calibration::evaluate(c, &session, trials.as_ref()).ok();
                }
            }
            Err(StoreError::NotFound { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }

    let comparison = trunkcal_engine::drift::compare_calibrations(active, cand);
    let moved_sensors = moved_sensors(&comparison);

    // Each kind of evidence votes better (-1), worse (+1) or nothing.
    let vote = |delta: f64| {
        if delta < -REVIEW_MARGIN_DEG {
            -1
        } else if delta > REVIEW_MARGIN_DEG {
            1
        } else {
            0
        }
    };
    let mut votes = Vec::new();
    let mut said = Vec::new();
    let (cv, av) = (cand_record.version, active_record.version);
    if !windows.is_empty() && consistency.iter().all(|c| c.is_finite()) {
        votes.push(vote(consistency[0] - consistency[1]));
        said.push(format!(
            "in {} recent still windows its sensors disagree by {:.1}° (median) against {:.1}° \
             for the active version {av}",
            windows.len(),
            consistency[0],
            consistency[1]
        ));
    } else {
        said.push("there are no recent still windows to compare on".to_string());
    }
    match (
        metrics[0].as_ref().and_then(headline),
        metrics[1].as_ref().and_then(headline),
    ) {
        (Some(c), Some(a)) => {
            votes.push(vote(c - a));
            said.push(format!(
                "on its held-out reference data its RMSE is {c:.1}° against {a:.1}°"
            ));
        }
        _ => said.push(
            "it has no held-out reference data (its own training session would flatter it)"
                .to_string(),
        ),
    }
    let worse = votes.contains(&1);
    let better = votes.contains(&-1);
    let verdict = match (better, worse) {
        (true, false) => ReviewVerdict::Better,
        (false, true) => ReviewVerdict::Worse,
        _ => ReviewVerdict::Similar,
    };
    let head = match (better, worse) {
        (true, false) => format!("version {cv} is better than the active version {av}"),
        (false, true) => {
            format!("version {cv} would make things worse than the active version {av}: keep {av}")
        }
        (true, true) => {
            format!("the evidence conflicts: treat version {cv} as no better than version {av}")
        }
        (false, false) => format!("version {cv} and the active version {av} perform alike"),
    };
    let n = comparison.sensors.len() + comparison.only_in_b.len();
    let advice = if !moved_sensors.is_empty() && moved_sensors.len() < n {
        format!(
            ". Only {} changed by more than {MOVED_SENSOR_DEG}°: prefer keeping the rest of \
             version {av} and re-fitting or re-weighting just those",
            moved_sensors.join(", ")
        )
    } else {
        String::new()
    };
    Ok(Review {
        verdict,
        summary: format!("{head}: {}{advice}.", said.join("; ")),
        consistency,
        still_windows: windows.len(),
        metrics,
        moved_sensors,
    })
}
