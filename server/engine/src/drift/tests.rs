use nalgebra::{Rotation3, Unit, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::calibration::{CalibrationOptions, calibrate, evaluate};
use crate::rotation::SensorToTrunk;
use crate::session::{RawFrame, TrialSet};
use crate::simulate::longterm::{LongTermConfig, LongTermSim};
use crate::simulate::{SimConfig, Stream, goniometer_protocol, simulate, stream_rng};

fn frames(sensors: usize, rows: impl IntoIterator<Item = (f64, Vec<Vector3<f64>>)>) -> Session {
    let frames = rows
        .into_iter()
        .map(|(t, readings)| RawFrame {
            t,
            trial: 0,
            label: None,
            ref_pitch: None,
            ref_roll: None,
            readings,
        })
        .collect();
    Session::new((1..=sensors).map(|k| format!("s{k}")).collect(), frames).unwrap()
}

#[test]
fn detector_summaries_match_a_direct_computation() {
    // 10 s still at 100 Hz, noise 0.005 g; sensor 2 absent throughout,
    // sensor 3 missing in a few frames.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let g = [
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(0.6, 0.0, 0.8),
        Vector3::new(0.0, -1.0, 0.0),
    ];
    let nan = Vector3::repeat(f64::NAN);
    let rows: Vec<(f64, Vec<Vector3<f64>>)> = (0..1000)
        .map(|i| {
            let mut r: Vec<Vector3<f64>> = g
                .iter()
                .map(|v| v + Vector3::from_fn(|_, _| rng.random_range(-0.01..0.01)))
                .collect();
            r.insert(1, nan);
            if i % 17 == 3 {
                r[3] = nan;
            }
            (i as f64 * 0.01, r)
        })
        .collect();
    let s = frames(4, rows.clone());
    let w = still_windows(&s, &StillConfig::default()).unwrap();
    // Windows span 2 s (201 frames) and do not overlap: 4 full ones in 10 s.
    assert_eq!(w.len(), 4, "{w:?}");
    for (a, b) in w.iter().zip(w.iter().skip(1)) {
        assert!(b.start_t > a.end_t);
    }
    for win in &w {
        assert!((win.end_t - win.start_t - 2.0).abs() < 0.011);
        assert!(win.sensors[1].is_none());
        for k in [0usize, 2, 3] {
            let present: Vec<Vector3<f64>> = rows
                .iter()
                .filter(|(t, _)| *t >= win.start_t && *t <= win.end_t)
                .map(|(_, r)| r[k])
                .filter(|v| v.x.is_finite())
                .collect();
            let n = present.len() as f64;
            let mean = present.iter().sum::<Vector3<f64>>() / n;
            let var = present
                .iter()
                .map(|v| (v - mean).component_mul(&(v - mean)))
                .sum::<Vector3<f64>>()
                / n;
            let st = win.sensors[k].unwrap();
            assert_eq!(st.frames, present.len());
            assert!((Vector3::from(st.mean_g) - mean).norm() < 1e-12);
            assert!((st.spread_g - (var.sum() / 3.0).sqrt()).abs() < 1e-12);
        }
    }
    // JSON round trip (what the store keeps).
    let back: Vec<StillWindow> = serde_json::from_str(&serde_json::to_string(&w).unwrap()).unwrap();
    assert_eq!(back, w);
}

#[test]
fn detector_rejects_motion_and_finds_holds() {
    // A sensor turning at 20°/s is never still.
    let rows = (0..1000).map(|i| {
        let a = (20.0 * i as f64 * 0.01_f64).to_radians();
        (i as f64 * 0.01, vec![Vector3::new(a.sin(), 0.0, a.cos())])
    });
    assert!(
        still_windows(&frames(1, rows), &StillConfig::default())
            .unwrap()
            .is_empty()
    );
    // A goniometer session (realistic): windows lie inside the holds.
    let sim = simulate(&SimConfig {
        seed: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let w = still_windows(&sim.goniometer, &StillConfig::default()).unwrap();
    assert!(w.len() >= 8, "{} windows", w.len());
    for win in &w {
        let inside = sim
            .truth
            .goniometer_holds
            .iter()
            .any(|h| win.start_t >= h.start_s - 0.3 && win.end_t <= h.end_s + 0.3);
        assert!(
            inside,
            "window {}–{} s overlaps a transition",
            win.start_t, win.end_t
        );
    }
}

fn rot(axis: Vector3<f64>, deg: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians()).matrix()
}

proptest! {
    #[test]
    fn geodesic_angle_recovers_the_rotation(
        ax in prop::array::uniform3(-1.0f64..1.0), bx in prop::array::uniform3(-1.0f64..1.0),
        base_deg in 0.0f64..180.0, deg in 0.0f64..180.0,
    ) {
        let (ax, bx) = (Vector3::from(ax), Vector3::from(bx));
        prop_assume!(ax.norm() > 0.1 && bx.norm() > 0.1);
        let a = rot(bx, base_deg);
        for d in [deg, 1e-6, 1e-3, 180.0 - 1e-3, 180.0 - 1e-6, 180.0] {
            let b = a * rot(ax, d);
            let got = rotation_angle_between(&a, &b).0;
            prop_assert!((got - d).abs() < 2e-6, "{} vs {}", got, d);
        }
    }
}

/// Ideal recipient, calibrated on its mocap session; a goniometer-protocol
/// recording with sensor `moved` rotated by `delta` (trunk frame).
fn ideal_with_moved(moved: usize, delta: Matrix3<f64>) -> (Calibration, Vec<StillWindow>) {
    let cfg = SimConfig::ideal(9);
    let sim = simulate(&cfg).unwrap();
    let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
    let mut body = sim.body.clone();
    let s = &mut body.sensors[moved];
    s.trunk_from_sensor = SensorToTrunk::from_matrix(&(delta * s.trunk_from_sensor.matrix()));
    let path = goniometer_protocol(&cfg, &mut stream_rng(9, Stream::GoniometerProtocol));
    let session = body
        .record(&path, &mut stream_rng(9, Stream::GoniometerRecording))
        .unwrap();
    (
        cal,
        still_windows(&session, &StillConfig::default()).unwrap(),
    )
}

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

#[test]
fn rotation_change_is_recovered_from_several_postures() {
    let delta = rot(Vector3::new(0.3, 1.0, 0.5), 8.0);
    let (cal, w) = ideal_with_moved(2, delta);
    let est = estimate_rotation_change(&cal, &w, "s3").unwrap();
    assert!(!est.tilt_only);
    assert!((est.angle_deg - 8.0).abs() < 0.3, "{est:?}");
    let got = Matrix3::from_fn(|i, j| est.delta[i][j]);
    assert!(rotation_angle_between(&got, &delta).0 < 0.3);
    // One posture only: the tilt part, flagged.
    let upright: Vec<StillWindow> = w.into_iter().take(2).collect();
    let est = estimate_rotation_change(&cal, &upright, "s3").unwrap();
    assert!(est.tilt_only, "{est:?}");
    assert!(est.angle_deg <= 8.0 + 0.3);
}

#[test]
fn without_sensors_refits_weights_and_ignores_the_reading() {
    let sim = simulate(&SimConfig {
        seed: 4,
        ..SimConfig::default()
    })
    .unwrap();
    let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
    let re = cal.without_sensors(&["s2".to_string()]).unwrap();
    for w in [&re.fusions.weighted.pitch, &re.fusions.weighted.roll] {
        assert_eq!(w[1], 0.0);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    }
    assert_eq!(
        re.reweighted.as_ref().unwrap().excluded,
        vec!["s2".to_string()]
    );
    assert!(re.warnings.last().unwrap().contains("re-weighted"));
    // Old documents (no field) still parse; the new one round-trips.
    let back: Calibration = serde_json::from_str(&serde_json::to_string(&re).unwrap()).unwrap();
    assert_eq!(back, re);
    assert!(
        serde_json::to_string(&cal)
            .unwrap()
            .find("reweighted")
            .is_none()
    );
    // The excluded sensor's reading does not change the output.
    let fuser = re.fuser().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for i in (0..sim.goniometer.len()).step_by(97) {
        let mut r = sim.goniometer.frame_readings(i).to_vec();
        let a = fuser.fuse(0.0, &r, &mut StreamState::default());
        r[1] = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize();
        let b = fuser.fuse(0.0, &r, &mut StreamState::default());
        for kind in FusionKind::ALL {
            assert_eq!(a.estimate(kind), b.estimate(kind));
        }
        assert!(!a.used.contains(1));
    }
    let cmp = compare_calibrations(&cal, &re);
    assert_eq!(cmp.sensors.len(), 6);
    assert!(cmp.sensors.iter().all(|s| s.rotation_change_deg < 1e-9));
    assert!((cmp.sensors[1].weighted.pitch.b).abs() < 1e-12);
    for (k, s) in cmp.sensors.iter().enumerate() {
        assert_eq!(s.excluded, [false, k == 1], "{}", s.name);
    }
    assert!(matches!(
        cal.without_sensors(&["nope".into()]),
        Err(crate::calibration::ReweightError::UnknownSensor(_))
    ));
    let all: Vec<String> = cal.sensor_names();
    assert!(cal.without_sensors(&all).is_err());
}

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
