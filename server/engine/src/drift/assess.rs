//! Step 5: drift across recordings — a sensor that rotated since its
//! post-calibration baseline, confirmed by a sequential test, and what to
//! advise.
//!
//! Per recording and sensor: the sensor against the median of the others
//! ([`super::reference`], leaving out sensors already flagged), the
//! rotation change since the baseline ([`super::change`]), and a CUSUM on
//! it ([`super::sequential`]). Leaving a flagged sensor out changes the
//! others' references, so the assessment is repeated, leaving out one more
//! (the clearest newly flagged) each time, until no new sensor is flagged.

use serde::{Deserialize, Serialize};

use super::change::{self, Baseline};
use super::error::DriftError;
use super::leave_one_out::{DisagreementStats, SensorDisagreement};
use super::reference::{Reference, WindowDiff};
use super::robust::{median, theil_sen_slope};
use super::rotation_change::{RotationChange, estimate_rotation_change};
use super::sequential::{self, Cusum};
use super::still::StillWindow;
use crate::calibration::Calibration;

/// Seconds per day, for trends.
const DAY_S: f64 = 86_400.0;

/// One recording's still windows (in the calibration's sensor order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// Recording start, unix seconds.
    pub time_s: f64,
    pub windows: Vec<StillWindow>,
}

/// One recording's per-sensor disagreement with the monitor's reference.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionDisagreement {
    /// Recording start, unix seconds.
    pub time_s: f64,
    /// Per sensor, in the calibration's sensor order.
    pub sensors: Vec<SensorDisagreement>,
}

/// When to call a sensor drifted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DriftConfig {
    /// The rotation since the baseline that, sustained, is flagged at its
    /// second recording, degrees; `None`: per sensor, from its own
    /// still-window spread in the baseline recordings
    /// (`default_threshold_deg`).
    pub threshold_deg: Option<f64>,
    /// A recording with fewer of the sensor's windows does not count
    /// (neither for the baseline nor for the test).
    pub min_windows: usize,
    /// Recordings after the calibration that form the baseline.
    pub baseline_sessions: usize,
}

impl Default for DriftConfig {
    fn default() -> Self {
        DriftConfig {
            threshold_deg: None,
            min_windows: 5,
            baseline_sessions: 3,
        }
    }
}

/// Floor of the default threshold, degrees: about what a goniometer can
/// resolve, and (at κ = 0.4·T) an allowance of 1° for day-to-day changes of
/// tissue state that no baseline can foresee.
pub const MIN_THRESHOLD_DEG: f64 = 2.5;

/// The default threshold is this many times the sensor's baseline spread
/// (RMS of its per-recording rotation estimates in the baseline
/// recordings), when that is above the floor.
const SPREAD_FACTOR: f64 = 5.0;

/// `max(MIN_THRESHOLD_DEG, SPREAD_FACTOR · spread)`.
fn default_threshold_deg(spread_deg: f64) -> f64 {
    if spread_deg.is_finite() {
        MIN_THRESHOLD_DEG.max(SPREAD_FACTOR * spread_deg)
    } else {
        MIN_THRESHOLD_DEG
    }
}

/// A sensor's verdict.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriftStatus {
    /// Not enough qualifying recordings for a baseline.
    Insufficient,
    Stable,
    /// Disagrees with a consistent majority of the others.
    Drifted,
    /// Disagrees, but the others do not form a consistent majority (always
    /// so with two sensors): it may be this one or the others that moved.
    Ambiguous,
}

/// One sensor's drift assessment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorDrift {
    pub name: String,
    pub status: DriftStatus,
    pub threshold_deg: f64,
    /// Median disagreement over the baseline recordings.
    pub baseline_deg: Option<f64>,
    /// Median disagreement of the latest qualifying recording.
    pub latest_deg: Option<f64>,
    /// `latest − baseline`.
    pub excess_deg: Option<f64>,
    /// The estimated onset of a flagged change (unix s): the first
    /// recording of the excursion that confirmed it.
    pub since_s: Option<f64>,
    /// Theil–Sen slope of the median disagreement over the qualifying
    /// recordings, degrees per day.
    pub trend_deg_per_day: Option<f64>,
    /// For a flagged sensor: the rotation change from the recent windows.
    pub rotation_change: Option<RotationChange>,
    /// Qualifying recordings.
    pub sessions: usize,
    /// The latest recording's estimated rotation since the baseline, °.
    #[serde(default)]
    pub change_deg: Option<f64>,
    /// The recording at which the test confirmed the change (unix s).
    #[serde(default)]
    pub flagged_s: Option<f64>,
    /// The last qualifying recording before the onset, when the sensor
    /// still agreed (unix s): the change happened after it.
    #[serde(default)]
    pub last_agreed_s: Option<f64>,
}

/// The recipient's drift verdict.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftVerdict {
    pub sensors: Vec<SensorDrift>,
    pub recommend_recalibration: bool,
    pub reason: String,
}

/// The verdict and the per-recording disagreement behind it.
#[derive(Clone, Debug, PartialEq)]
pub struct DriftAssessment {
    pub verdict: DriftVerdict,
    pub recordings: Vec<SessionDisagreement>,
}

/// Recordings a trend uses at most (the latest), to bound the O(n²) slope.
const TREND_MAX_SESSIONS: usize = 120;

/// Recordings (from the onset on) whose windows estimate a flagged
/// sensor's rotation change.
const ROTATION_RECORDINGS: usize = 7;

/// Per window, each sensor's rotated direction (computed once).
type Directions = Vec<Vec<Vec<Option<nalgebra::Vector3<f64>>>>>;

/// One sensor's pass over the recordings with some sensors left out of
/// its reference.
struct SensorPass {
    drift: SensorDrift,
    flagged: bool,
    per_recording: Vec<SensorDisagreement>,
    onset: Option<usize>,
    /// The largest rotation estimate from the onset on, in thresholds:
    /// which flagged sensor is the clearest.
    evidence: f64,
}

fn summary(name: &str, diffs: &[WindowDiff]) -> SensorDisagreement {
    let pick = |f: &dyn Fn(&WindowDiff) -> f64| diffs.iter().map(f).collect::<Vec<f64>>();
    let stats = median(&mut pick(&|d| d.angle_deg)).map(|med| DisagreementStats {
        median_deg: med,
        mad_deg: median(&mut pick(&|d| (d.angle_deg - med).abs())).unwrap_or(0.0),
        median_pitch_diff_deg: median(&mut pick(&|d| d.diff[0].to_degrees())).unwrap_or(0.0),
        median_roll_diff_deg: median(&mut pick(&|d| d.diff[1].to_degrees())).unwrap_or(0.0),
    });
    SensorDisagreement {
        name: name.to_string(),
        windows: diffs.len(),
        stats,
        change_deg: None,
    }
}

fn sensor_pass(
    name: &str,
    k: usize,
    reference: &Reference,
    recordings: &[Recording],
    dirs: &Directions,
    left_out: &[bool],
    cfg: &DriftConfig,
) -> SensorPass {
    let diffs: Vec<Vec<WindowDiff>> = dirs
        .iter()
        .map(|rec| {
            rec.iter()
                .filter_map(|d| reference.compare(d, k, left_out))
                .collect()
        })
        .collect();
    let mut per_recording: Vec<SensorDisagreement> =
        diffs.iter().map(|d| summary(name, d)).collect();
    let qualifying: Vec<usize> = (0..diffs.len())
        .filter(|&i| diffs[i].len() >= cfg.min_windows)
        .collect();
    let medians: Vec<(f64, f64)> = qualifying
        .iter()
        .filter_map(|&i| {
            let m = per_recording[i].stats?.median_deg;
            m.is_finite().then_some((recordings[i].time_s, m))
        })
        .collect();
    let tail = &medians[medians.len().saturating_sub(TREND_MAX_SESSIONS)..];
    let days: Vec<(f64, f64)> = tail.iter().map(|(t, m)| (t / DAY_S, *m)).collect();
    let mut drift = SensorDrift {
        name: name.to_string(),
        status: DriftStatus::Insufficient,
        threshold_deg: cfg.threshold_deg.unwrap_or(MIN_THRESHOLD_DEG),
        baseline_deg: None,
        latest_deg: medians.last().map(|p| p.1),
        excess_deg: None,
        since_s: None,
        trend_deg_per_day: theil_sen_slope(&days),
        rotation_change: None,
        sessions: qualifying.len(),
        change_deg: None,
        flagged_s: None,
        last_agreed_s: None,
    };
    let b = cfg.baseline_sessions;
    let base_idx = &qualifying[..b.min(qualifying.len())];
    let pooled: Vec<WindowDiff> = base_idx.iter().flat_map(|&i| diffs[i].clone()).collect();
    let baseline = (qualifying.len() >= b)
        .then(|| Baseline::fit(&pooled))
        .flatten();
    let Some(baseline) = baseline else {
        return SensorPass {
            drift,
            flagged: false,
            per_recording,
            onset: None,
            evidence: 0.0,
        };
    };
    let z: Vec<Option<f64>> = (0..diffs.len())
        .map(|i| {
            (diffs[i].len() >= cfg.min_windows)
                .then(|| change::estimate(&baseline, &diffs[i]).map(|c| c.angle_deg()))
                .flatten()
        })
        .collect();
    // The spread of a stable sensor's estimates, from the baseline
    // recordings themselves (corrected for having been fitted on them).
    let base_z: Vec<f64> = base_idx.iter().filter_map(|&i| z[i]).collect();
    let spread = if base_z.len() >= 2 {
        let ms = base_z.iter().map(|v| v * v).sum::<f64>() / base_z.len() as f64;
        (ms * base_z.len() as f64 / (base_z.len() - 1) as f64).sqrt()
    } else {
        f64::NAN
    };
    drift.threshold_deg = cfg
        .threshold_deg
        .unwrap_or_else(|| default_threshold_deg(spread));
    let mut base_medians: Vec<f64> = medians.iter().take(b).map(|p| p.1).collect();
    let baseline_deg = median(&mut base_medians).unwrap_or(0.0);
    drift.baseline_deg = Some(baseline_deg);
    drift.excess_deg = drift.latest_deg.map(|l| l - baseline_deg);
    drift.change_deg = qualifying.last().and_then(|&i| z[i]);
    for (d, c) in per_recording.iter_mut().zip(&z) {
        d.change_deg = *c;
    }
    drift.status = DriftStatus::Stable;
    let (alarm, _) = sequential::run(&Cusum::for_threshold(drift.threshold_deg), &z);
    if let Some(a) = alarm {
        drift.since_s = Some(recordings[a.onset].time_s);
        drift.flagged_s = Some(recordings[a.at].time_s);
        drift.last_agreed_s = qualifying
            .iter()
            .rev()
            .find(|&&i| i < a.onset)
            .map(|&i| recordings[i].time_s);
    }
    let evidence = alarm.map_or(0.0, |a| {
        z[a.onset..]
            .iter()
            .flatten()
            .fold(0.0, |m: f64, v| m.max(v / drift.threshold_deg))
    });
    SensorPass {
        drift,
        flagged: alarm.is_some(),
        per_recording,
        onset: alarm.map(|a| a.onset),
        evidence,
    }
}

/// Assesses drift since the calibration.
///
/// `recordings`: time-ordered still windows of the wear recorded with this
/// calibration. A sensor is flagged when the sequential test on its
/// per-recording rotation change alarms (the flag is sticky: modules do not
/// move back by themselves). With ≥ 3 sensors it is called drifted only if
/// the unflagged sensors are a strict majority; otherwise, and always with
/// 2 sensors, every flagged sensor is ambiguous. Sensors excluded from the
/// fusion are assessed too, but form nobody's reference.
pub fn assess_drift(
    cal: &Calibration,
    recordings: &[Recording],
    cfg: &DriftConfig,
) -> Result<DriftAssessment, DriftError> {
    let n = cal.sensors.len();
    let mut prev = f64::NEG_INFINITY;
    for (i, r) in recordings.iter().enumerate() {
        if !(r.time_s.is_finite() && r.time_s >= prev) {
            return Err(DriftError::SessionOrder(i));
        }
        prev = r.time_s;
        for w in &r.windows {
            if w.sensors.len() != n {
                return Err(DriftError::SessionSensorMismatch {
                    session: i,
                    expected: n,
                    got: w.sensors.len(),
                });
            }
        }
    }
    if cfg.baseline_sessions < 2 {
        return Err(DriftError::BadConfig(
            "baseline_sessions must be at least 2".into(),
        ));
    }
    if let Some(t) = cfg.threshold_deg {
        if !(t.is_finite() && t > 0.0) {
            return Err(DriftError::BadConfig(
                "threshold_deg must be positive".into(),
            ));
        }
    }
    let reference = Reference::new(cal);
    let dirs: Directions = recordings
        .iter()
        .map(|r| r.windows.iter().map(|w| reference.directions(w)).collect())
        .collect();
    let names = cal.sensor_names();
    let mut left_out = vec![false; n];
    let mut passes: Vec<SensorPass>;
    // Each round leaves the clearest newly flagged sensor out of the
    // others' references, then assesses again. One at a time: a moved
    // module pulls the others' median towards it, so right after a jump a
    // stable sensor can be flagged too; leaving that one out as well would
    // make the moved module part of the references that remain.
    loop {
        passes = (0..n)
            .map(|k| sensor_pass(&names[k], k, &reference, recordings, &dirs, &left_out, cfg))
            .collect();
        let clearest = (0..n)
            .filter(|&k| passes[k].flagged && !left_out[k])
            .max_by(|&a, &b| passes[a].evidence.total_cmp(&passes[b].evidence));
        match clearest {
            Some(k) => left_out[k] = true,
            None => break,
        }
    }
    let flagged: Vec<bool> = passes.iter().map(|p| p.flagged).collect();
    let n_flagged = flagged.iter().filter(|&&f| f).count();
    let consistent_majority = n >= 3 && 2 * (n - n_flagged) > n;
    let mut sessions: Vec<SessionDisagreement> = recordings
        .iter()
        .map(|r| SessionDisagreement {
            time_s: r.time_s,
            sensors: Vec::with_capacity(n),
        })
        .collect();
    let mut out = Vec::with_capacity(n);
    for mut p in passes {
        for (s, d) in sessions.iter_mut().zip(p.per_recording) {
            s.sensors.push(d);
        }
        if p.flagged {
            p.drift.status = if consistent_majority {
                DriftStatus::Drifted
            } else {
                DriftStatus::Ambiguous
            };
            let from = p.onset.unwrap_or(0);
            let recent: Vec<StillWindow> = recordings[from..]
                .iter()
                .rev()
                .take(ROTATION_RECORDINGS)
                .flat_map(|r| r.windows.iter().cloned())
                .collect();
            if !recent.is_empty() {
                p.drift.rotation_change =
                    estimate_rotation_change(cal, &recent, &p.drift.name).ok();
            }
        }
        out.push(p.drift);
    }
    let reason = reason(&out, &flagged, cfg);
    let recommend = out
        .iter()
        .any(|d| matches!(d.status, DriftStatus::Drifted | DriftStatus::Ambiguous));
    Ok(DriftAssessment {
        verdict: DriftVerdict {
            recommend_recalibration: recommend,
            sensors: out,
            reason,
        },
        recordings: sessions,
    })
}

fn reason(out: &[SensorDrift], flagged: &[bool], cfg: &DriftConfig) -> String {
    let n = out.len();
    let names = |st: DriftStatus| {
        out.iter()
            .filter(|d| d.status == st)
            .map(|d| d.name.as_str())
            .collect::<Vec<_>>()
    };
    let (drifted, ambiguous) = (names(DriftStatus::Drifted), names(DriftStatus::Ambiguous));
    let insufficient = names(DriftStatus::Insufficient);
    let mut reason = if !drifted.is_empty() {
        format!(
            "{} rotated against the other sensors since the calibration's baseline, confirmed over several recordings: the module{} probably moved",
            drifted.join(", "),
            if drifted.len() == 1 { "" } else { "s" },
        )
    } else if !ambiguous.is_empty() {
        let odd: Vec<&str> = out
            .iter()
            .zip(flagged)
            .filter(|(_, f)| !**f)
            .map(|(d, _)| d.name.as_str())
            .collect();
        if n == 2 {
            "the two sensors disagree with each other: with two sensors it cannot be told which one moved".to_string()
        } else if odd.len() == 1 {
            format!(
                "all sensors but {} disagree with the others: no consistent majority; {} may be the one that moved",
                odd[0], odd[0]
            )
        } else {
            format!(
                "{} disagree with the others, but they are not a minority: cannot tell which moved",
                ambiguous.join(", ")
            )
        }
    } else if insufficient.len() == n {
        format!(
            "not enough recordings with at least {} still windows for a baseline",
            cfg.min_windows
        )
    } else {
        "every sensor agrees with the others within its threshold".to_string()
    };
    if (!drifted.is_empty() || !ambiguous.is_empty()) && !insufficient.is_empty() {
        reason.push_str(&format!(
            "; no baseline yet for {}",
            insufficient.join(", ")
        ));
    }
    reason
}
