//! The whole drift loop: still windows → leave-one-out → assessment →
//! re-weighting, on simulated recipients.

use nalgebra::{Matrix3, Vector3};

use super::test_support::{ideal, ideal_with_moved, rot};
use super::*;
use crate::calibration::{Calibration, CalibrationOptions, calibrate, evaluate};
use crate::fit::SensorBias;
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

/// The whole loop over the default long-term scenario (daily wear):
/// calibrate on day 0, still windows → reference → rotation change → test.
/// Bounds (the goals of issue 14): the 12° jump on day 45 is confirmed
/// within two recordings and dated to day 45–46; the 0.3°/day migration
/// (3° on day 30) within 7 days of passing 3° and not before it started;
/// the four stable sensors never. The re-weighted calibration beats the
/// stale one against the truth on day 80.
#[test]
fn long_term_drift_is_detected_and_reweighting_helps() {
    let sim = LongTermSim::new(LongTermConfig::default()).unwrap();
    let (cal, v, recent) = monitor_every_day(&sim);
    let day = |t: Option<f64>| t.map(|t| t / 86_400.0).unwrap();
    for (k, s) in v.sensors.iter().enumerate() {
        match k {
            4 => {
                assert_eq!(s.status, DriftStatus::Drifted, "{v:?}");
                assert!((45.0..=46.0).contains(&day(s.since_s)), "{s:?}");
                assert!(day(s.flagged_s) <= 47.0, "{s:?}");
                assert!(day(s.last_agreed_s) < 45.0, "{s:?}");
                let rc = s.rotation_change.as_ref().unwrap();
                assert!((rc.angle_deg - 12.0).abs() < 3.0, "{rc:?}");
            }
            2 => {
                assert_eq!(s.status, DriftStatus::Drifted, "{v:?}");
                let flagged = day(s.flagged_s);
                assert!((20.0..=37.0).contains(&flagged), "{s:?}");
                assert!(day(s.since_s) >= 20.0, "{s:?}");
                assert!(s.trend_deg_per_day.unwrap() > 0.05);
            }
            _ => assert_eq!(s.status, DriftStatus::Stable, "{}: {s:?}", s.name),
        }
    }
    reweighting_helps(&sim, &cal, &v, &recent);
}

/// A sensor rotated from the fourth of eight identical recordings: flagged
/// at its second recording, dated to the fourth, the third the last that
/// agreed; with half the sensors moved there is no majority to trust.
#[test]
fn the_onset_is_dated_and_a_moved_half_is_ambiguous() {
    let (cal, w) = super::test_support::ideal();
    let rotations: Vec<Matrix3<f64>> = cal.sensors.iter().map(|s| s.rotation()).collect();
    let recording = |i: usize, moved: &[(usize, Matrix3<f64>)]| Recording {
        time_s: i as f64 * 86_400.0,
        windows: w
            .iter()
            .map(|win| {
                let mut win = win.clone();
                for &(k, delta) in moved {
                    if let Some(s) = win.sensors[k].as_mut() {
                        // Mounting ΔR·R: the reading R^T ΔR^T R a.
                        let r = rotations[k];
                        let a = r.transpose() * delta.transpose() * r * Vector3::from(s.mean_g);
                        s.mean_g = [a.x, a.y, a.z];
                    }
                }
                win
            })
            .collect(),
    };
    let one = [(1, rot(Vector3::new(1.0, 0.3, 0.2), 10.0))];
    let recs: Vec<Recording> = (0..8)
        .map(|i| recording(i, if i >= 4 { &one } else { &[] }))
        .collect();
    let a = assess_drift(cal, &recs, &DriftConfig::default()).unwrap();
    // Each recording carries the rotation the test watched: none before
    // the moved module, about 10° from the move on.
    for (i, r) in a.recordings.iter().enumerate() {
        let c = r.sensors[1].change_deg.expect("a baseline exists");
        let want = if i >= 4 { 10.0 } else { 0.0 };
        assert!((c - want).abs() < 0.5, "recording {i}: {c}");
    }
    let v = a.verdict;
    let s = &v.sensors[1];
    assert_eq!(s.status, DriftStatus::Drifted, "{v:?}");
    assert_eq!(
        (s.last_agreed_s, s.since_s, s.flagged_s),
        (
            Some(3.0 * 86_400.0),
            Some(4.0 * 86_400.0),
            Some(5.0 * 86_400.0)
        )
    );
    assert!((s.change_deg.unwrap() - 10.0).abs() < 0.5, "{s:?}");
    for (k, o) in v.sensors.iter().enumerate() {
        if k != 1 {
            assert_eq!(o.status, DriftStatus::Stable, "{o:?}");
        }
    }
    let half = [
        (0, rot(Vector3::x(), 12.0)),
        (2, rot(Vector3::y(), -12.0)),
        (4, rot(Vector3::new(1.0, -1.0, 0.0), 12.0)),
    ];
    let recs: Vec<Recording> = (0..8)
        .map(|i| recording(i, if i >= 4 { &half } else { &[] }))
        .collect();
    let v = assess_drift(cal, &recs, &DriftConfig::default())
        .unwrap()
        .verdict;
    for k in [0, 2, 4] {
        assert_eq!(v.sensors[k].status, DriftStatus::Ambiguous, "{v:?}");
    }
    assert!(v.recommend_recalibration);
    assert!(
        v.reason.contains("not a minority") || v.reason.contains("all sensors but"),
        "{}",
        v.reason
    );
}

/// The slow migration alone: caught within 7 days of its rotation passing
/// 3° (day 30), not before it started, and nothing else flagged.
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
            let d = s.flagged_s.unwrap() / 86_400.0;
            assert!((20.0..=37.0).contains(&d), "slow drift flagged on day {d}");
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
    let recordings: Vec<Recording> = (1..=sim.config.days)
        .map(|day| Recording {
            time_s: day as f64 * 86_400.0,
            windows: still_windows(&sim.wear_session(day).unwrap(), &StillConfig::default())
                .unwrap(),
        })
        .collect();
    let v = assess_drift(&cal, &recordings, &DriftConfig::default())
        .unwrap()
        .verdict;
    let recent = recordings[recordings.len() - 5..]
        .iter()
        .flat_map(|r| r.windows.iter().cloned())
        .collect();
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

/// A calibration's accelerometer offsets (docs/accuracy.md, section 10) are
/// subtracted from the still windows' means before they are rotated, as
/// the `Fuser` does: a module reading 0.05 g off disagrees with the others
/// by degrees unless its calibration carries that offset, and then it
/// agrees as if there were none.
#[test]
fn a_calibrated_offset_is_removed_from_still_windows() {
    let (cal, windows) = ideal();
    let offset = [0.05, -0.04, 0.03];
    let shifted: Vec<StillWindow> = windows
        .iter()
        .cloned()
        .map(|mut w| {
            if let Some(s) = w.sensors[2].as_mut() {
                for (m, b) in s.mean_g.iter_mut().zip(offset) {
                    *m += b;
                }
            }
            w
        })
        .collect();
    let median = |cal: &Calibration| {
        let d = leave_one_out_disagreement(cal, &shifted).unwrap();
        d[2].stats.unwrap().median_deg
    };
    let unaware = median(cal);
    assert!(unaware > 1.0, "{unaware}");
    let mut aware = cal.clone();
    aware.sensors[2].bias_g = SensorBias::from_g(offset);
    let corrected = median(&aware);
    assert!(corrected < 0.05, "{corrected}");
}
