//! Recalibration advice: from the monitor's verdict, what to do (nothing, a
//! goniometer session, the motion-capture lab) and why, in plain language
//! for the phone app and the clinic.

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
