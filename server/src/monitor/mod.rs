//! The drift monitor: turns everyday wear into still-window summaries as it
//! arrives (uploaded `wear` sessions, Fuse streams), and reads those
//! summaries back for the drift verdict, the recalibration advice
//! ([`advice`]) and the review of a new version ([`mod@review`]). The
//! mathematics is in [`trunkcal_engine::drift`]; this module moves
//! summaries between the engine and the store and decides what to advise.

mod advice;
mod affected;
mod review;

pub(crate) use advice::{RecalibrationAction, advise, next_check};
pub(crate) use affected::{Affected, affected_recordings, affected_since};
pub(crate) use review::{MOVED_SENSOR_DEG, ReviewVerdict, headline_rmse, moved_sensors, review};

use std::collections::BTreeMap;

use nalgebra::Vector3;

use crate::store::{
    CalibrationRecord, NewWearSummary, Store, StoreError, UnixMs, WearSource, WearSummaryRecord,
    WearWindows,
};
use trunkcal_engine::calibration::Calibration;
use trunkcal_engine::drift::{
    DriftConfig, DriftError, DriftStatus, DriftVerdict, Recording, StillConfig, StillDetector,
    StillWindow, assess_drift, still_windows,
};
use trunkcal_engine::session::Session;

/// At most this many wear recordings are read for one analysis (about a
/// year of daily wear); older evidence than that does not change a verdict.
pub(crate) const MAX_RECORDINGS: u32 = 400;

#[derive(Debug, thiserror::Error)]
pub(crate) enum MonitorError {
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
pub(crate) fn summarize_session(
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
pub(crate) struct StreamMonitor {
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
    pub(crate) fn new(sensors: Vec<String>, max_windows: usize) -> Self {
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
    pub(crate) fn push(&mut self, t: f64, readings: &[Option<Vector3<f64>>]) {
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
    pub(crate) fn finish(
        mut self,
        recipient_id: &str,
        session_id: Option<String>,
    ) -> Option<NewWearSummary> {
        if let Some(w) = self.detector.finish() {
            if self.windows.len() < self.max_windows {
                self.windows.push(w);
            }
        }
        self.snapshot(recipient_id, session_id)
    }

    /// Still windows closed so far.
    pub(crate) fn window_count(&self) -> usize {
        self.windows.len()
    }

    /// Stream time of the latest frame (seconds since the first), or `None`
    /// before any frame.
    pub(crate) fn stream_seconds(&self) -> Option<f64> {
        self.first_t.map(|first| self.last_t - first)
    }

    /// The summary of the windows closed so far, for a checkpoint while the
    /// stream goes on (the window still open is not in it); `None` if no
    /// frame arrived.
    pub(crate) fn snapshot(
        &self,
        recipient_id: &str,
        session_id: Option<String>,
    ) -> Option<NewWearSummary> {
        let first = self.first_t?;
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

/// The evidence since a version was made: every recording's still windows
/// (in the calibration's sensor order) and, per recording, where it came
/// from (to tell a clinic which Fuse wear fell after a module moved).
#[derive(Debug)]
pub(crate) struct Evidence {
    pub(crate) recordings: Vec<Recording>,
    pub(crate) sources: Vec<RecordingSource>,
    pub(crate) windows: usize,
}

/// What a recording was: an uploaded session, or a Fuse stream (recorded
/// as a session or not).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RecordingSource {
    pub(crate) source: WearSource,
    pub(crate) session_id: Option<String>,
    pub(crate) started_at: UnixMs,
}

pub(crate) async fn evidence_since(
    store: &Store,
    recipient_id: &str,
    cal: &Calibration,
    since: UnixMs,
) -> Result<Evidence, MonitorError> {
    let summaries = store
        .list_wear_summaries(recipient_id, Some(since), None, MAX_RECORDINGS)
        .await?;
    let mut recordings = Vec::new();
    let mut sources = Vec::new();
    let mut windows = 0;
    for rec in &summaries {
        let Some(w) = decode_windows(cal, rec)? else {
            continue;
        };
        windows += w.len();
        recordings.push(Recording {
            time_s: rec.windows.started_at.0 as f64 / 1000.0,
            windows: w,
        });
        sources.push(RecordingSource {
            source: rec.source,
            session_id: rec.session_id.clone(),
            started_at: rec.windows.started_at,
        });
    }
    Ok(Evidence {
        recordings,
        sources,
        windows,
    })
}

/// The monitor's verdict on a stored version.
#[derive(Debug)]
pub(crate) struct Report {
    pub(crate) verdict: DriftVerdict,
    pub(crate) recordings: usize,
    pub(crate) still_windows: usize,
    /// Per sensor, every recording's evidence.
    pub(crate) points: BTreeMap<String, Vec<DriftPoint>>,
    /// Every recording behind the verdict, oldest first.
    pub(crate) sources: Vec<RecordingSource>,
}

/// One recording's evidence for one sensor.
#[derive(Clone, Copy, Debug)]
pub(crate) struct DriftPoint {
    pub(crate) at: UnixMs,
    pub(crate) median_deg: f64,
    pub(crate) windows: usize,
    /// The rotation since the baseline the sequential test watched.
    pub(crate) change_deg: Option<f64>,
}

impl Report {
    /// The sensors the verdict flags as moved, in sensor order.
    pub(crate) fn drifted(&self) -> Vec<String> {
        self.verdict
            .sensors
            .iter()
            .filter(|s| s.status == DriftStatus::Drifted)
            .map(|s| s.name.clone())
            .collect()
    }
}

pub(crate) fn document(record: &CalibrationRecord) -> Result<Calibration, MonitorError> {
    serde_json::from_str(&record.document_json)
        .map_err(|e| corrupt(format!("calibration version {}: {e}", record.version)))
}

pub(crate) async fn drift_report(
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
    let assessment = assess_drift(&cal, &ev.recordings, &cfg)?;
    let mut points: BTreeMap<String, Vec<DriftPoint>> = BTreeMap::new();
    for d in &assessment.recordings {
        let at = UnixMs((d.time_s * 1000.0).round() as i64);
        for s in &d.sensors {
            if let Some(st) = &s.stats {
                points.entry(s.name.clone()).or_default().push(DriftPoint {
                    at,
                    median_deg: st.median_deg,
                    windows: s.windows,
                    change_deg: s.change_deg,
                });
            }
        }
    }
    Ok(Report {
        verdict: assessment.verdict,
        recordings: ev.recordings.len(),
        still_windows: ev.windows,
        points,
        sources: ev.sources,
    })
}
