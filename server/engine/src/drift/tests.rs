//! The whole drift loop: still windows → leave-one-out → assessment →
//! re-weighting, on simulated recipients.

use nalgebra::{Matrix3, Vector3};

use super::test_support::{ideal_with_moved, rot};
use super::*;
use crate::calibration::{Calibration, CalibrationOptions, calibrate, evaluate};
use crate::session::TrialSet;
use crate::simulate::longterm::{LongTermConfig, LongTermSim};

#[test]
fn leave_one_out_is_zero_when_nothing_moved_and_the_angle_when_one_did() {
    let (cal, w) = ideal_with_moved(1, Matrix3::identity());
    assert!(w.len() >= 15, "{}", w.len());
    for d in leave_one_out_disagreement(&cal, &w).unwrap() {
        let st = d.stats.unwrap();
        assert!(st.median_deg < 0.05, "{}: {st:?}", d.name);
    }
    // 10° about trunk x: the up-direction moves 10° upright and in lateral
    // bends (3 of 5 holds), so the median is 10°.
    let (cal, w) = ideal_with_moved(1, rot(Vector3::x(), 10.0));
    let d = leave_one_out_disagreement(&cal, &w).unwrap();
    let st = d[1].stats.unwrap();
    assert!((st.median_deg - 10.0).abs() < 0.3, "{st:?}");
    // Signed: rotating about +x tilts the rotated reading towards −y... roll.
    assert!(st.median_roll_diff_deg.abs() > 5.0, "{st:?}");
    let score = consistency_score(&cal, &w).unwrap();
    assert!(score.median_deg.unwrap() > 0.0);
}

/// The whole loop over the default long-term scenario: calibrate on day 0,
/// still windows → leave-one-out → assess. Bounds: the 12° jump on day 45 is
/// flagged from a session within 3 days of it (and not before); the slow
/// migration within 15 days of its truth crossing the threshold; the four
/// stable sensors never. The re-weighted calibration beats the stale one
/// against the truth on day 80.
#[test]
fn long_term_drift_is_detected_and_reweighting_helps() {
    let sim = LongTermSim::new(LongTermConfig::default()).unwrap();
    let (cal, v, recent) = monitor_every_day(&sim);
    let day_of = |s: &SensorDrift| s.since_s.map(|t| t / 86_400.0);
    for (k, s) in v.sensors.iter().enumerate() {
        match k {
            4 => {
                assert_eq!(s.status, DriftStatus::Drifted, "{v:?}");
                let d = day_of(s).unwrap();
                assert!((45.0..=48.0).contains(&d), "jump flagged from day {d}");
                let rc = s.rotation_change.as_ref().unwrap();
                assert!((rc.angle_deg - 12.0).abs() < 3.0, "{rc:?}");
            }
            2 => {
                assert_eq!(s.status, DriftStatus::Drifted, "{v:?}");
                let d = day_of(s).unwrap();
                let crossing = 20.0 + s.threshold_deg / 0.3;
                assert!(
                    d >= 20.0 && d <= crossing + 15.0,
                    "slow drift flagged from day {d}, truth crossed on {crossing}"
                );
                assert!(s.trend_deg_per_day.unwrap() > 0.05);
            }
            _ => assert_eq!(s.status, DriftStatus::Stable, "{}: {s:?}", s.name),
        }
    }
    reweighting_helps(&sim, &cal, &v, &recent);
}

/// The slow migration alone (no jump elsewhere to disturb the others'
/// reference): still caught within 15 days of its truth crossing the
/// threshold, and nothing else flagged.
#[test]
fn a_slow_migration_alone_is_caught() {
    let lt = LongTermConfig::default();
    let slow = lt.migrations[0];
    let sim = LongTermSim::new(LongTermConfig {
        migrations: vec![slow],
        ..lt
    })
    .unwrap();
    let (_, v, _) = monitor_every_day(&sim);
    for (k, s) in v.sensors.iter().enumerate() {
        if k == slow.sensor {
            assert_eq!(s.status, DriftStatus::Drifted, "{v:?}");
            let d = s.since_s.unwrap() / 86_400.0;
            let crossing = 20.0 + s.threshold_deg / 0.3;
            eprintln!("slow migration alone: flagged from day {d}, truth crossed on {crossing}");
            assert!(
                d >= 20.0 && d <= crossing + 15.0,
                "slow drift flagged from day {d}, truth crossed on {crossing}"
            );
        } else {
            assert_eq!(s.status, DriftStatus::Stable, "{}: {s:?}", s.name);
        }
    }
}

/// Calibrates on day 0, summarises every day's wear and assesses the lot;
/// also returns the last five days' still windows.
fn monitor_every_day(sim: &LongTermSim) -> (Calibration, DriftVerdict, Vec<StillWindow>) {
    let cal = calibrate(
        &sim.initial_session().unwrap(),
        &CalibrationOptions::default(),
    )
    .unwrap();
    let mut sessions = Vec::new();
    let mut recent = std::collections::VecDeque::new();
    for day in 1..=sim.config.days {
        let w = still_windows(&sim.wear_session(day).unwrap(), &StillConfig::default()).unwrap();
        sessions.push(SessionDisagreement {
            time_s: day as f64 * 86_400.0,
            sensors: leave_one_out_disagreement(&cal, &w).unwrap(),
        });
        recent.push_back(w);
        if recent.len() > 5 {
            recent.pop_front();
        }
    }
    let recent: Vec<StillWindow> = recent.into_iter().flatten().collect();
    let v = assess_drift(&cal, &sessions, &recent, &DriftConfig::default()).unwrap();
    (cal, v, recent)
}

/// Re-weighted without the flagged modules: closer to the truth on day 80
/// and more consistent than the stale calibration.
fn reweighting_helps(
    sim: &LongTermSim,
    cal: &Calibration,
    v: &DriftVerdict,
    recent: &[StillWindow],
) {
    assert!(v.recommend_recalibration);
    // Re-weight without the moved modules and score both against the truth.
    let moved: Vec<String> = v
        .sensors
        .iter()
        .filter(|s| s.status == DriftStatus::Drifted)
        .map(|s| s.name.clone())
        .collect();
    let re = cal.without_sensors(&moved).unwrap();
    let late = sim.mocap_session(80).unwrap();
    let all = TrialSet::new(late.trials());
    let rmse = |c: &Calibration| {
        let e = evaluate(c, &late, Some(&all)).unwrap();
        let m = e.fusion[&e.default_fusion];
        (m.pitch.rmse_deg.powi(2) + m.roll.rmse_deg.powi(2)).sqrt()
    };
    let (stale, fixed) = (rmse(cal), rmse(&re));
    assert!(
        fixed < stale,
        "re-weighted {fixed:.2}° vs stale {stale:.2}°"
    );
    // The re-weighted calibration is also the more consistent one.
    let a = consistency_score(cal, recent).unwrap().median_deg.unwrap();
    let b = consistency_score(&re, recent).unwrap().median_deg.unwrap();
    assert!(b < a, "{b} vs {a}");
}
