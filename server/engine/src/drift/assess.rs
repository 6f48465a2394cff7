//! Step 5: drift across sessions — a sensor whose disagreement rose above
//! its own post-calibration baseline, and what to advise.

use serde::{Deserialize, Serialize};

use super::error::DriftError;
use super::leave_one_out::SensorDisagreement;
use super::robust::{median, theil_sen_slope};
use super::rotation_change::{RotationChange, estimate_rotation_change};
use super::still::StillWindow;
use crate::calibration::Calibration;

/// Seconds per day, for trends.
const DAY_S: f64 = 86_400.0;

/// One session's leave-one-out summary, as stored per recipient.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionDisagreement {
    /// Session start, unix seconds.
    pub time_s: f64,
    /// Per sensor, in the calibration's sensor order
    /// (`leave_one_out_disagreement`).
    pub sensors: Vec<SensorDisagreement>,
}

/// When to call a sensor drifted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DriftConfig {
    /// Rise over the baseline that counts, degrees; `None`: per sensor, the
    /// larger of 3° and its RMS training residual (`default_threshold_deg`).
    pub threshold_deg: Option<f64>,
    /// Sessions in a row above baseline + threshold before flagging.
    pub consecutive: usize,
    /// A session with fewer of the sensor's windows does not count (neither
    /// for the baseline nor for a run).
    pub min_windows: usize,
    /// Sessions after the calibration whose median disagreement forms the
    /// baseline.
    pub baseline_sessions: usize,
}

impl Default for DriftConfig {
    fn default() -> Self {
        DriftConfig {
            threshold_deg: None,
            consecutive: 2,
            min_windows: 5,
            baseline_sessions: 3,
        }
    }
}

/// Floor of the default threshold, degrees: below this, day-to-day changes
/// of posture mix and tissue state move the median disagreement by itself.
const MIN_THRESHOLD_DEG: f64 = 3.0;

/// The default threshold for sensor `k`: `max(3°, e_k)` where `e_k` is the
/// sensor's own RMS training residual after its rotation,
/// `√((e_pitch² + e_roll²) / 2)`. Rationale: the residual is what a rigid
/// rotation cannot explain (soft tissue, noise), i.e. the scale of the
/// sensor's posture-dependent disagreement; the baseline already absorbs its
/// typical level, so a rise by a whole residual is beyond what the day's
/// posture mix does (in simulation the session medians vary by about half
/// of it), and 3° is about what a goniometer can resolve. Twice the
/// residual (6–12° with abdominal tissue) delayed a 12° jump past detection.
fn default_threshold_deg(cal: &Calibration, k: usize) -> f64 {
    let e = cal
        .sensors
        .get(k)
        .map(|s| {
            let r = s.training_rms_deg;
            ((r.pitch * r.pitch + r.roll * r.roll) / 2.0).sqrt()
        })
        .filter(|e| e.is_finite())
        .unwrap_or(0.0);
    MIN_THRESHOLD_DEG.max(e)
}

/// A sensor's verdict.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriftStatus {
    /// Not enough qualifying sessions for a baseline.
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
    pub baseline_deg: Option<f64>,
    /// Median disagreement of the latest qualifying session.
    pub latest_deg: Option<f64>,
    /// `latest − baseline`.
    pub excess_deg: Option<f64>,
    /// Time (unix s) of the first session of the first run of `consecutive`
    /// sessions above baseline + threshold.
    pub since_s: Option<f64>,
    /// Theil–Sen slope of the median disagreement over the qualifying
    /// sessions, degrees per day.
    pub trend_deg_per_day: Option<f64>,
    /// For a flagged sensor: the rotation change from the recent windows.
    pub rotation_change: Option<RotationChange>,
    /// Qualifying sessions.
    pub sessions: usize,
}

/// The recipient's drift verdict.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftVerdict {
    pub sensors: Vec<SensorDrift>,
    pub recommend_recalibration: bool,
    pub reason: String,
}

/// Sessions a trend uses at most (the latest), to bound the O(n²) slope.
const TREND_MAX_SESSIONS: usize = 120;

/// Assesses drift since the calibration.
///
/// `sessions`: time-ordered per-session summaries made with this
/// calibration. `recent`: still windows of the latest sessions (e.g. since
/// the earliest `since`), used only to estimate the rotation change of
/// flagged sensors. A sensor is flagged when its median disagreement
/// exceeds baseline + threshold in `consecutive` qualifying sessions in a
/// row (the flag is sticky: modules do not move back by themselves). With
/// ≥ 3 sensors it is called drifted only if the unflagged sensors are a
/// strict majority; otherwise, and always with 2 sensors, every flagged
/// sensor is ambiguous. Sensors excluded from the fusion are assessed too.
pub fn assess_drift(
    cal: &Calibration,
    sessions: &[SessionDisagreement],
    recent: &[StillWindow],
    cfg: &DriftConfig,
) -> Result<DriftVerdict, DriftError> {
    let n = cal.sensors.len();
    let mut prev = f64::NEG_INFINITY;
    for (i, s) in sessions.iter().enumerate() {
        if !(s.time_s.is_finite() && s.time_s >= prev) {
            return Err(DriftError::SessionOrder(i));
        }
        prev = s.time_s;
        if s.sensors.len() != n {
            return Err(DriftError::SessionSensorMismatch {
                session: i,
                expected: n,
                got: s.sensors.len(),
            });
        }
    }
    if cfg.consecutive == 0 || cfg.baseline_sessions == 0 {
        return Err(DriftError::BadConfig(
            "consecutive and baseline_sessions must be at least 1".into(),
        ));
    }
    if let Some(t) = cfg.threshold_deg {
        if !(t.is_finite() && t > 0.0) {
            return Err(DriftError::BadConfig(
                "threshold_deg must be positive".into(),
            ));
        }
    }
    let mut out: Vec<SensorDrift> = Vec::with_capacity(n);
    let mut flagged = vec![false; n];
    for (k, sc) in cal.sensors.iter().enumerate() {
        let threshold = cfg
            .threshold_deg
            .unwrap_or_else(|| default_threshold_deg(cal, k));
        // (time, median) of the sessions that count.
        let series: Vec<(f64, f64)> = sessions
            .iter()
            .filter_map(|s| {
                let d = &s.sensors[k];
                (d.windows >= cfg.min_windows)
                    .then_some(d.stats)
                    .flatten()
                    .map(|st| (s.time_s, st.median_deg))
            })
            .filter(|(_, m)| m.is_finite())
            .collect();
        let mut drift = SensorDrift {
            name: sc.name.clone(),
            status: DriftStatus::Insufficient,
            threshold_deg: threshold,
            baseline_deg: None,
            latest_deg: series.last().map(|p| p.1),
            excess_deg: None,
            since_s: None,
            trend_deg_per_day: None,
            rotation_change: None,
            sessions: series.len(),
        };
        let tail = &series[series.len().saturating_sub(TREND_MAX_SESSIONS)..];
        let days: Vec<(f64, f64)> = tail.iter().map(|(t, m)| (t / DAY_S, *m)).collect();
        drift.trend_deg_per_day = theil_sen_slope(&days);
        if series.len() >= cfg.baseline_sessions {
            let mut base: Vec<f64> = series[..cfg.baseline_sessions]
                .iter()
                .map(|p| p.1)
                .collect();
            let baseline = median(&mut base).unwrap_or(0.0);
            drift.baseline_deg = Some(baseline);
            drift.excess_deg = drift.latest_deg.map(|l| l - baseline);
            drift.status = DriftStatus::Stable;
            let mut run = 0usize;
            for (i, &(_, m)) in series.iter().enumerate() {
                run = if m > baseline + threshold { run + 1 } else { 0 };
                if run >= cfg.consecutive {
                    drift.since_s = Some(series[i + 1 - run].0);
                    flagged[k] = true;
                    break;
                }
            }
        }
        out.push(drift);
    }
    let n_flagged = flagged.iter().filter(|&&f| f).count();
    let consistent_majority = n >= 3 && 2 * (n - n_flagged) > n;
    for (k, d) in out.iter_mut().enumerate() {
        if !flagged[k] {
            continue;
        }
        d.status = if consistent_majority {
            DriftStatus::Drifted
        } else {
            DriftStatus::Ambiguous
        };
        if !recent.is_empty() {
            d.rotation_change = estimate_rotation_change(cal, recent, &d.name).ok();
        }
    }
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
            "{} disagree{} with the other sensors beyond baseline + threshold in {} sessions in a row: the module{} probably moved",
            drifted.join(", "),
            if drifted.len() == 1 { "s" } else { "" },
            cfg.consecutive,
            if drifted.len() == 1 { "" } else { "s" },
        )
    } else if !ambiguous.is_empty() {
        let odd: Vec<&str> = out
            .iter()
            .zip(&flagged)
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
            "not enough sessions with at least {} still windows for a baseline",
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
    Ok(DriftVerdict {
        recommend_recalibration: !drifted.is_empty() || !ambiguous.is_empty(),
        sensors: out,
        reason,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::{CalibrationOptions, calibrate};
    use crate::drift::leave_one_out::DisagreementStats;
    use crate::simulate::{SimConfig, simulate};

    fn summary(name: &str, median: f64) -> SensorDisagreement {
        SensorDisagreement {
            name: name.into(),
            windows: 10,
            stats: Some(DisagreementStats {
                median_deg: median,
                mad_deg: 0.1,
                median_pitch_diff_deg: 0.0,
                median_roll_diff_deg: 0.0,
            }),
        }
    }

    #[test]
    fn two_sensors_are_ambiguous_and_a_minority_is_blamed() {
        let sim = simulate(&SimConfig {
            seed: 4,
            sensors: 3,
            ..SimConfig::default()
        })
        .unwrap();
        let cal3 = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        let cfg = DriftConfig {
            threshold_deg: Some(3.0),
            ..DriftConfig::default()
        };
        let day = |d: f64, m: [f64; 3]| SessionDisagreement {
            time_s: d * 86_400.0,
            sensors: vec![
                summary("s1", m[0]),
                summary("s2", m[1]),
                summary("s3", m[2]),
            ],
        };
        let mut sessions: Vec<SessionDisagreement> =
            (0..5).map(|d| day(d as f64, [1.0, 1.0, 1.0])).collect();
        sessions.push(day(5.0, [1.0, 1.0, 9.0]));
        sessions.push(day(6.0, [1.0, 1.0, 2.0])); // not a run yet
        sessions.push(day(7.0, [1.2, 1.0, 9.0]));
        sessions.push(day(8.0, [1.0, 1.1, 9.5]));
        let v = assess_drift(&cal3, &sessions, &[], &cfg).unwrap();
        assert_eq!(v.sensors[2].status, DriftStatus::Drifted, "{v:?}");
        assert_eq!(v.sensors[2].since_s, Some(7.0 * 86_400.0));
        assert_eq!(v.sensors[0].status, DriftStatus::Stable);
        assert!(v.recommend_recalibration);
        // Two of three disagree: no majority.
        for s in &mut sessions[7..] {
            s.sensors[1] = summary("s2", 8.0);
        }
        let v = assess_drift(&cal3, &sessions, &[], &cfg).unwrap();
        assert_eq!(v.sensors[2].status, DriftStatus::Ambiguous);
        assert!(v.reason.contains("all sensors but s1"), "{}", v.reason);

        let sim = simulate(&SimConfig {
            seed: 4,
            sensors: 2,
            ..SimConfig::default()
        })
        .unwrap();
        let cal2 = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        let two: Vec<SessionDisagreement> = (0..6)
            .map(|d| SessionDisagreement {
                time_s: d as f64,
                sensors: vec![
                    summary("s1", if d > 3 { 9.0 } else { 1.0 }),
                    summary("s2", if d > 3 { 9.0 } else { 1.0 }),
                ],
            })
            .collect();
        let v = assess_drift(&cal2, &two, &[], &cfg).unwrap();
        assert!(v.sensors.iter().all(|s| s.status == DriftStatus::Ambiguous));
        assert!(v.reason.contains("cannot be told"), "{}", v.reason);
    }
}
