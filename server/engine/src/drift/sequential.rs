//! The sequential test on a module's per-recording rotation change: a
//! one-sided CUSUM (Page 1954) with a capped increment.
//!
//! `S_i = max(0, S_{i−1} + min(z_i, cap) − κ)`, alarm when `S_i ≥ h`, where
//! `z_i` is the recording's estimated rotation since the baseline. A
//! sustained change of `κ + δ` alarms after `h/δ` recordings, so a slow
//! migration is caught once its accumulated excess is significant rather
//! than once two recordings in a row pass a threshold; the cap (`κ + h/2`)
//! keeps one odd recording from alarming alone, so a jump of at least
//! `cap` alarms at exactly its second recording.
//!
//! All three are set from one number, the module's threshold `T`: a
//! sustained change of `T` alarms at its second recording. `κ = 0.4·T`,
//! `h = 1.2·T`, `cap = T`.

use serde::{Deserialize, Serialize};

/// The test's parameters, degrees.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Cusum {
    pub(super) allowance: f64,
    pub(super) decision: f64,
    pub(super) cap: f64,
}

impl Cusum {
    pub(super) fn for_threshold(t: f64) -> Cusum {
        Cusum {
            allowance: 0.4 * t,
            decision: 1.2 * t,
            cap: t,
        }
    }
}

/// Where the test alarmed, as indices into the series.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Alarm {
    /// The recording at which the sum reached the decision level.
    pub(super) at: usize,
    /// The first recording of the excursion that led to it (the sum rose
    /// from zero here): the estimated onset of the change.
    pub(super) onset: usize,
}

/// The test over a series; `None` entries (recordings without enough
/// windows) leave the sum unchanged. Returns the first alarm (a module does
/// not move back by itself, so the flag is sticky) and the final sum.
pub(super) fn run(c: &Cusum, z: &[Option<f64>]) -> (Option<Alarm>, f64) {
    // Tolerance so that exactly `h` counts despite rounding.
    const EPS: f64 = 1e-9;
    let mut s = 0.0;
    let mut onset = None;
    let mut alarm = None;
    for (i, zi) in z.iter().enumerate() {
        let Some(zi) = zi else { continue };
        let next = (s + zi.min(c.cap) - c.allowance).max(0.0);
        if next <= 0.0 {
            onset = None;
        } else if s <= 0.0 {
            onset = Some(i);
        }
        s = next;
        if alarm.is_none() && s + EPS >= c.decision {
            alarm = Some(Alarm {
                at: i,
                onset: onset.unwrap_or(i),
            });
        }
    }
    (alarm, s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn some(v: &[f64]) -> Vec<Option<f64>> {
        v.iter().copied().map(Some).collect()
    }

    #[test]
    fn a_jump_alarms_at_its_second_recording_with_its_onset() {
        let c = Cusum::for_threshold(3.0);
        let (a, _) = run(&c, &some(&[0.5, 0.8, 0.3, 12.0, 12.0, 12.0]));
        assert_eq!(a, Some(Alarm { at: 4, onset: 3 }));
        // A gap (no evidence) neither resets nor advances the sum.
        let (a, _) = run(&c, &[Some(0.2), Some(12.0), None, Some(12.0)]);
        assert_eq!(a, Some(Alarm { at: 3, onset: 1 }));
    }

    #[test]
    fn a_ramp_alarms_once_its_excess_adds_up_and_dates_its_start() {
        let c = Cusum::for_threshold(3.0);
        // 0.4°/recording: κ = 1.2°, passed at recording 3.
        let z: Vec<f64> = (0..12).map(|i| 0.4 * i as f64).collect();
        let (a, _) = run(&c, &some(&z));
        let a = a.unwrap();
        assert_eq!(a.onset, 4);
        assert!(a.at <= 7 && z[a.at] < 3.0, "{a:?}");
    }

    proptest! {
        /// One odd recording never alarms, however large, and neither does
        /// anything that stays at or below the allowance.
        #[test]
        fn no_alarm_from_one_outlier_or_from_noise_below_the_allowance(
            t in 1.0f64..6.0,
            noise in proptest::collection::vec(0.0f64..1.0, 1..80),
            at in 0usize..80, big in 0.0f64..100.0,
        ) {
            let c = Cusum::for_threshold(t);
            let mut z: Vec<f64> = noise.iter().map(|u| u * c.allowance).collect();
            prop_assert!(run(&c, &some(&z)).0.is_none());
            let i = at % z.len();
            z[i] = big;
            prop_assert!(run(&c, &some(&z)).0.is_none());
        }

        /// A sustained change of at least `T` alarms at its second recording.
        #[test]
        fn a_sustained_threshold_change_alarms_at_the_second_recording(
            t in 1.0f64..6.0, before in 0usize..20, size in 1.0f64..5.0,
        ) {
            let c = Cusum::for_threshold(t);
            let mut z = vec![0.0; before];
            z.extend(std::iter::repeat_n(size * t, 5));
            let (a, _) = run(&c, &some(&z));
            prop_assert_eq!(a, Some(Alarm { at: before + 1, onset: before }));
        }
    }
}
