//! Recalibration advice: from the monitor's verdict, what to do (nothing, a
//! goniometer session, the motion-capture lab) and why, in plain language
//! for the phone app and the clinic.

use crate::store::UnixMs;
use trunkcal_engine::drift::{DriftStatus, DriftVerdict, SensorDrift};

/// The recalibration the evidence calls for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum RecalibrationAction {
    None,
    /// A goniometer session at home or in the clinic is enough.
    Goniometer,
    /// Several sensors moved, or the monitor cannot tell which: the lab.
    MocapLab,
}

/// What the monitor advises, and why.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Advice {
    pub(crate) recommended: bool,
    pub(crate) action: RecalibrationAction,
    pub(crate) reason: String,
    /// A version re-weighted without the drifted sensors can serve meanwhile.
    pub(crate) interim_reweight_possible: bool,
}

/// `t` (unix seconds) as its UTC day, `YYYY-MM-DD`.
fn day(t: f64) -> String {
    humantime::format_rfc3339_seconds(
        std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(t.max(0.0)),
    )
    .to_string()
    .chars()
    .take(10)
    .collect()
}

pub(crate) fn advise(verdict: &DriftVerdict) -> Advice {
    let n = verdict.sensors.len();
    let drifted: Vec<&SensorDrift> = verdict
        .sensors
        .iter()
        .filter(|s| s.status == DriftStatus::Drifted)
        .collect();
    let ambiguous = verdict
        .sensors
        .iter()
        .any(|s| s.status == DriftStatus::Ambiguous);
    if !verdict.recommend_recalibration {
        return Advice {
            recommended: false,
            action: RecalibrationAction::None,
            reason: if verdict.reason.is_empty() {
                "every sensor agrees with the others in still periods".into()
            } else {
                verdict.reason.clone()
            },
            interim_reweight_possible: false,
        };
    }
    let mut parts: Vec<String> = drifted
        .iter()
        .map(|s| {
            let since = s
                .since_s
                .map(|t| format!(" since {}", day(t)))
                .unwrap_or_default();
            let moved = s
                .rotation_change
                .as_ref()
                .map(|r| format!(", an estimated {:.1}° rotation", r.angle_deg))
                .unwrap_or_default();
            format!(
                "sensor {} disagrees with the others by {:.1}° ({:.1}° over its baseline){moved}{since}",
                s.name,
                s.latest_deg.unwrap_or(f64::NAN),
                s.excess_deg.unwrap_or(f64::NAN)
            )
        })
        .collect();
    if ambiguous {
        parts.push("the sensors disagree but the monitor cannot tell which one moved".to_string());
    }
    if parts.is_empty() {
        parts.push(verdict.reason.clone());
    }
    let remaining = n - drifted.len();
    // A goniometer session fixes one or a few moved modules; when most moved
    // or the monitor cannot tell which, only the lab's reference will do.
    let lab = ambiguous || drifted.len() * 2 > n || remaining < 2;
    Advice {
        recommended: true,
        action: if lab {
            RecalibrationAction::MocapLab
        } else {
            RecalibrationAction::Goniometer
        },
        reason: format!(
            "recalibrate: {}. {}",
            parts.join("; "),
            if lab {
                "Book a motion-capture calibration in the lab."
            } else {
                "A goniometer calibration at home or in the clinic is enough."
            }
        ),
        interim_reweight_possible: !ambiguous && !drifted.is_empty() && remaining >= 2,
    }
}

/// Shortest interval between checks while nothing changes, and right
/// after a change (a module that moved once may move again), days.
const QUIET_MIN_DAYS: f64 = 14.0;
const AFTER_CHANGE_MIN_DAYS: f64 = 7.0;
/// Longest interval between checks, days: even a quiet recipient is seen
/// twice a year.
const MAX_DAYS: f64 = 180.0;
const DAY_MS: f64 = 86_400_000.0;

/// When the recipient's calibration is next due for a check, and why.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct CheckPlan {
    pub(crate) due: UnixMs,
    pub(crate) reason: String,
}

/// The next check of a calibration made at `calibrated_at`: due at once
/// when a module is flagged (at the confirming recording); otherwise twice
/// the span the monitor has watched without a change (from the calibration
/// to `latest_evidence`), at least 14 days (7 when this calibration
/// answered a change: `after_change`) and at most 180. So the interval
/// doubles as quiet evidence accrues and starts short after a change.
pub(crate) fn next_check(
    calibrated_at: UnixMs,
    latest_evidence: Option<UnixMs>,
    verdict: &DriftVerdict,
    after_change: bool,
) -> CheckPlan {
    let flagged: Vec<&SensorDrift> = verdict
        .sensors
        .iter()
        .filter(|s| matches!(s.status, DriftStatus::Drifted | DriftStatus::Ambiguous))
        .collect();
    if !flagged.is_empty() {
        let at = flagged
            .iter()
            .filter_map(|s| s.flagged_s)
            .fold(f64::INFINITY, f64::min);
        let names: Vec<&str> = flagged.iter().map(|s| s.name.as_str()).collect();
        return CheckPlan {
            due: if at.is_finite() {
                UnixMs((at * 1000.0).round() as i64)
            } else {
                latest_evidence.unwrap_or(calibrated_at)
            },
            reason: format!("due now: {} moved since the calibration", names.join(", ")),
        };
    }
    let quiet_days = latest_evidence
        .map(|t| ((t.0 - calibrated_at.0) as f64 / DAY_MS).max(0.0))
        .unwrap_or(0.0);
    let min = if after_change {
        AFTER_CHANGE_MIN_DAYS
    } else {
        QUIET_MIN_DAYS
    };
    let days = (2.0 * quiet_days).clamp(min, MAX_DAYS);
    let due = UnixMs(
        calibrated_at
            .0
            .saturating_add((days * DAY_MS).round() as i64),
    );
    let why = if quiet_days <= 0.0 {
        "no wear evidence since the calibration yet".to_string()
    } else {
        format!("no change in {quiet_days:.0} days of wear evidence")
    };
    CheckPlan {
        due,
        reason: format!(
            "{why}; checks every {days:.0} days{}",
            if after_change {
                " (shorter: this calibration answered a moved module)"
            } else {
                ""
            }
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensor(name: &str, status: DriftStatus) -> SensorDrift {
        SensorDrift {
            name: name.into(),
            status,
            threshold_deg: 2.0,
            baseline_deg: Some(1.0),
            latest_deg: Some(6.0),
            excess_deg: Some(5.0),
            // 2026-01-02T00:00:00Z
            since_s: Some(1_767_312_000.0),
            trend_deg_per_day: None,
            rotation_change: None,
            sessions: 9,
            change_deg: Some(5.0),
            flagged_s: Some(1_767_484_800.0),
            last_agreed_s: Some(1_767_139_200.0),
        }
    }

    fn verdict(statuses: &[DriftStatus]) -> DriftVerdict {
        DriftVerdict {
            sensors: statuses
                .iter()
                .enumerate()
                .map(|(i, &s)| sensor(&format!("s{}", i + 1), s))
                .collect(),
            recommend_recalibration: statuses
                .iter()
                .any(|s| matches!(s, DriftStatus::Drifted | DriftStatus::Ambiguous)),
            reason: String::new(),
        }
    }

    use DriftStatus::{Ambiguous, Drifted, Stable};

    #[test]
    fn one_moved_sensor_of_six_is_a_goniometer_session_with_an_interim_reweight() {
        let a = advise(&verdict(&[Stable, Drifted, Stable, Stable, Stable, Stable]));
        assert!(a.recommended);
        assert_eq!(a.action, RecalibrationAction::Goniometer);
        assert!(a.interim_reweight_possible);
        assert_eq!(
            a.reason,
            "recalibrate: sensor s2 disagrees with the others by 6.0° (5.0° over its baseline) \
             since 2026-01-02. A goniometer calibration at home or in the clinic is enough."
        );
    }

    #[test]
    fn most_sensors_moved_or_an_unclear_culprit_is_the_lab() {
        let most = advise(&verdict(&[
            Drifted, Drifted, Drifted, Drifted, Drifted, Stable,
        ]));
        assert_eq!(most.action, RecalibrationAction::MocapLab);
        assert!(
            !most.interim_reweight_possible,
            "one sensor cannot fuse alone"
        );
        let unclear = advise(&verdict(&[Ambiguous, Stable, Stable, Stable]));
        assert_eq!(unclear.action, RecalibrationAction::MocapLab);
        assert!(!unclear.interim_reweight_possible);
        assert!(
            unclear.reason.contains("cannot tell which one moved"),
            "{unclear:?}"
        );
    }

    #[test]
    fn checks_space_out_while_quiet_start_short_after_a_change_and_are_due_when_flagged() {
        let day = |d: f64| UnixMs((d * DAY_MS) as i64);
        let quiet = verdict(&[Stable, Stable, Stable]);
        let due = |latest: Option<f64>, after| {
            (next_check(day(100.0), latest.map(day), &quiet, after).due.0 - day(100.0).0) as f64
                / DAY_MS
        };
        assert_eq!(due(None, false), 14.0);
        assert_eq!(due(Some(103.0), false), 14.0);
        assert_eq!(due(Some(130.0), false), 60.0);
        assert_eq!(due(Some(200.0), false), 180.0);
        assert_eq!(due(None, true), 7.0);
        assert_eq!(due(Some(105.0), true), 10.0);
        let p = next_check(day(100.0), Some(day(130.0)), &quiet, false);
        assert!(p.reason.contains("no change in 30 days"), "{p:?}");
        // Flagged: due at the confirming recording.
        let moved = verdict(&[Stable, Drifted, Stable]);
        let p = next_check(day(0.0), Some(day(10.0)), &moved, false);
        assert_eq!(p.due, UnixMs(1_767_484_800_000));
        assert!(p.reason.starts_with("due now: s2"), "{p:?}");
    }

    #[test]
    fn agreement_needs_nothing() {
        let a = advise(&verdict(&[Stable, Stable, Stable]));
        assert_eq!(
            a,
            Advice {
                recommended: false,
                action: RecalibrationAction::None,
                reason: "every sensor agrees with the others in still periods".into(),
                interim_reweight_possible: false,
            }
        );
    }
}
