//! Tests of the simulator: determinism, the conventions (ideal sensors read
//! the true trunk angle exactly), protocol shape, marker geometry, and that
//! the realism effects are really there.

use approx::assert_relative_eq;
use nalgebra::{Matrix3, Vector3};

use super::*;
use crate::inclination::inclination;
use crate::units::{SensorVector, TrunkAngles};

/// Sensor `k`'s reading of frame `i` rotated by its true mounting, as
/// (pitch, roll) in degrees.
fn rotated(body: &SimulatedBody, s: &Session, i: usize, k: usize) -> (f64, f64) {
    let a = body.sensors[k].trunk_from_sensor.apply(s.reading(i, k));
    let inc = inclination(&a).to_trunk_angles();
    (inc.pitch.0, inc.roll.0)
}

fn small(seed: u64) -> SimConfig {
    SimConfig {
        seed,
        mocap_trials: 2,
        ..SimConfig::default()
    }
}

#[test]
fn same_seed_is_bit_identical_and_seeds_differ() {
    let a = simulate(&small(7)).unwrap();
    let b = simulate(&small(7)).unwrap();
    assert_eq!(a.mocap, b.mocap);
    assert_eq!(a.goniometer, b.goniometer);
    assert_eq!(a.mocap_markers, b.mocap_markers);
    assert_eq!(a.truth, b.truth);
    assert_eq!(
        serde_json::to_string(&a.truth).unwrap(),
        serde_json::to_string(&b.truth).unwrap()
    );
    let c = simulate(&small(8)).unwrap();
    assert_ne!(a.mocap.frame_readings(0), c.mocap.frame_readings(0));
    assert_ne!(a.truth.sensors[0].rotation, c.truth.sensors[0].rotation);
    assert_ne!(a.truth.heading_deg, c.truth.heading_deg);
}

#[test]
fn streams_are_independent() {
    let base = simulate(&small(3)).unwrap();
    let mut other = small(3);
    other.realism.noise_g = 0.05;
    other.realism.reference_noise_deg = 1.0;
    other.sample_rate_hz = 50.0;
    other.mocap_trials = 3;
    let changed = simulate(&other).unwrap();
    // The body does not depend on noise, rate or protocol length…
    assert_eq!(base.truth.sensors, changed.truth.sensors);
    assert_eq!(base.truth.heading_deg, changed.truth.heading_deg);
    assert_eq!(base.truth.subject_peaks, changed.truth.subject_peaks);
    // …nor does the mocap plan on the reference noise or the sample rate.
    assert_eq!(
        base.truth.mocap_trial_peaks[..2],
        changed.truth.mocap_trial_peaks[..2]
    );
    // Adding sensors keeps the first ones.
    let mut more = small(3);
    more.sensors = 9;
    let more = simulate(&more).unwrap();
    assert_eq!(base.truth.sensors[..], more.truth.sensors[..6]);
    assert_eq!(more.truth.sensors[8].site, Site::RightFrontAbdomen);
    assert_eq!(more.mocap.sensors()[8], "s9");
}

#[test]
fn ideal_sensors_read_the_true_trunk_angle() {
    let cfg = SimConfig::ideal(11);
    let body = SimulatedBody::generate(cfg.seed, cfg.sensors, &cfg.realism);
    for s in &body.sensors {
        let r = s.trunk_from_sensor.matrix();
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        assert_relative_eq!(r.determinant(), 1.0, epsilon = 1e-12);
        assert!(s.tissue.is_rigid());
    }
    let subject = PeakAngles::PAPER_MEAN;
    let paths = [
        mocap_protocol(&cfg, &subject, &mut stream_rng(1, Stream::MocapProtocol)),
        goniometer_protocol(&cfg, &mut stream_rng(1, Stream::GoniometerProtocol)),
    ];
    for path in &paths {
        let session = body
            .record(path, &mut stream_rng(1, Stream::MocapRecording))
            .unwrap();
        assert_eq!(session.len(), path.frames.len());
        for (i, f) in path.frames.iter().enumerate() {
            for k in 0..body.sensors.len() {
                let (p, r) = rotated(&body, &session, i, k);
                assert!((p - f.truth.pitch.0).abs() < 1e-9, "frame {i} sensor {k}");
                assert!((r - f.truth.roll.0).abs() < 1e-9, "frame {i} sensor {k}");
                assert!((session.reading(i, k).0.norm() - 1.0).abs() < 1e-12);
            }
        }
    }
    // The whole pipeline agrees: noise-free mocap references are the truth.
    let rec = simulate(&SimConfig::ideal(11)).unwrap();
    assert_eq!(rec.body.sensors, body.sensors);
    for i in (0..rec.mocap.len()).step_by(37) {
        let (p, r) = rotated(&rec.body, &rec.mocap, i, 0);
        assert!((p - rec.mocap.ref_pitch(i).unwrap()).abs() < 1e-9);
        assert!((r - rec.mocap.ref_roll(i).unwrap()).abs() < 1e-9);
    }
}

#[test]
fn default_sessions_follow_the_protocols() {
    let rec = simulate(&SimConfig::default()).unwrap();
    let m = &rec.mocap;
    assert_eq!(m.sensors(), ["s1", "s2", "s3", "s4", "s5", "s6"]);
    assert_eq!(m.trials(), (0..10).collect::<Vec<u32>>());
    let first_five = m.trials_column().iter().filter(|&&t| t < 5).count();
    assert!(
        (21_000..=23_000).contains(&first_five),
        "{first_five} frames in 5 trials"
    );
    for w in m.times().windows(2) {
        assert_relative_eq!(w[1] - w[0], 0.01, epsilon = 1e-9);
    }

    // Labels per trial, run-collapsed, follow the protocol order.
    for trial in 0..10 {
        let mut runs = Vec::new();
        let mut prev = None;
        for i in (0..m.len()).filter(|&i| m.trial(i) == trial) {
            if let Some(l) = m.label(i) {
                if prev != Some(l) {
                    runs.push(l);
                }
            }
            prev = m.label(i);
        }
        assert_eq!(runs, MOCAP_SEQUENCE, "trial {trial}");
    }

    // References on every row, with the contract's signs in the leans.
    let mut upright_norms = Vec::new();
    for i in 0..m.len() {
        let (p, r) = (m.ref_pitch(i).unwrap(), m.ref_roll(i).unwrap());
        match m.label(i) {
            Some(Posture::Flexion) => assert!(p > 5.0, "row {i}"),
            Some(Posture::Extension) => assert!(p < -5.0, "row {i}"),
            Some(Posture::Right) => assert!(r < -5.0, "row {i}"),
            Some(Posture::Left) => assert!(r > 5.0, "row {i}"),
            Some(Posture::Upright) => {
                assert!(p.abs() < 12.0 && r.abs() < 12.0, "row {i}");
                upright_norms.extend(m.frame_readings(i).iter().map(|a| a.norm()));
            }
            None => {}
        }
    }
    // At rest the specific force is ≈ 1 g (scale and bias errors of ~2%).
    let mean = upright_norms.iter().sum::<f64>() / upright_norms.len() as f64;
    assert!((mean - 1.0).abs() < 0.05, "mean |a| {mean}");
    assert!(upright_norms.iter().all(|n| (0.85..1.15).contains(n)));

    // Goniometer: holds carry the targets, transitions nothing.
    let g = &rec.goniometer;
    assert_eq!(g.trials(), [0]);
    assert!(
        (5000..6500).contains(&g.len()),
        "{} goniometer frames",
        g.len()
    );
    let mut seen = Vec::new();
    for i in 0..g.len() {
        match g.label(i) {
            Some(l) => {
                let target = goniometer_target(l, 30.0);
                assert_eq!(g.reference(i), Some(target));
                if seen.last() != Some(&l) {
                    seen.push(l);
                }
            }
            None => assert_eq!((g.ref_pitch(i), g.ref_roll(i)), (None, None)),
        }
    }
    assert_eq!(seen, GONIOMETER_SEQUENCE);
    for h in &rec.truth.goniometer_holds {
        let target = h.target.unwrap();
        assert!([0.0, 30.0, -30.0].contains(&target.pitch.0));
        // The person misses the target by the operator/person error.
        assert!((h.angles.pitch.0 - target.pitch.0).abs() < 15.0);
        assert_ne!(h.angles, target);
    }
}

#[test]
fn marker_reference_recovers_the_true_pitch() {
    let cfg = SimConfig {
        mocap_trials: 2,
        ..SimConfig::ideal(5)
    };
    let body = SimulatedBody::generate(cfg.seed, cfg.sensors, &cfg.realism);
    let path = mocap_protocol(
        &cfg,
        &PeakAngles::PAPER_MEAN,
        &mut stream_rng(5, Stream::MocapProtocol),
    );
    let markers = body.markers(&path, &mut stream_rng(5, Stream::Markers));
    // The contract: heading from LASI − RASI averaged over upright rows.
    let z = Vector3::z();
    let mut l = Vector3::zeros();
    for (f, mk) in path.frames.iter().zip(&markers) {
        if f.label == Some(Posture::Upright) {
            let d = mk.lasi.unwrap() - mk.rasi.unwrap();
            l += d - z * d.dot(&z);
        }
    }
    let l = l.normalize();
    let fwd = l.cross(&z);
    for (f, mk) in path.frames.iter().zip(&markers) {
        let v = mk.c7 - mk.sacr;
        assert_relative_eq!(v.norm(), 500.0, epsilon = 1e-9);
        let pitch = v.dot(&fwd).atan2(v.dot(&z)).to_degrees();
        let roll = v.dot(&l).atan2(v.dot(&z)).to_degrees();
        assert!((pitch - f.truth.pitch.0).abs() < 1e-6, "t = {}", f.t);
        // Roll from markers is atan2(sin r, cos p cos r): r to second order.
        let (p, r) = (f.truth.pitch.to_radians().0, f.truth.roll.to_radians().0);
        let expected = r.sin().atan2(p.cos() * r.cos()).to_degrees();
        assert!((roll - expected).abs() < 1e-6, "t = {}", f.t);
    }
}

#[test]
fn trunk_from_world_lifts_z_onto_the_up_vector() {
    let a = TrunkAngles::new(25.0, -40.0);
    let m = trunk_from_world(a, crate::units::Radians(1.3));
    let up = crate::inclination::up_vector_deg(a.pitch, a.roll);
    assert_relative_eq!(m * Vector3::z(), up.0, epsilon = 1e-14);
}

#[test]
fn realism_effects_are_present() {
    let rec = simulate(&small(21)).unwrap();
    let m = &rec.mocap;
    // Soft tissue: abdomen sensors undershoot flexion (paper §4, Figure 5),
    // even when rotated by their true mounting.
    let flex: Vec<usize> = (0..m.len())
        .filter(|&i| m.label(i) == Some(Posture::Flexion))
        .collect();
    for (k, s) in rec
        .body
        .sensors
        .iter()
        .enumerate()
        .filter(|(_, s)| !s.site.is_chest())
    {
        let under = flex
            .iter()
            .map(|&i| m.ref_pitch(i).unwrap() - rotated(&rec.body, m, i, k).0)
            .sum::<f64>()
            / flex.len() as f64;
        assert!(
            under > 1.0,
            "{} undershoots flexion by only {under:.2}°",
            s.name
        );
    }
    // Creep: the tissue keeps drifting during a hold, so the early and late
    // parts of a lean disagree more than noise alone would make them.
    let hold = rec
        .truth
        .mocap_holds
        .iter()
        .find(|h| h.posture == Posture::Flexion)
        .unwrap();
    let k = 2; // right front abdomen
    let rows = |a: f64, b: f64| -> f64 {
        let idx: Vec<usize> = (0..m.len())
            .filter(|&i| m.t(i) >= a && m.t(i) <= b)
            .collect();
        idx.iter()
            .map(|&i| m.ref_pitch(i).unwrap() - rotated(&rec.body, m, i, k).0)
            .sum::<f64>()
            / idx.len() as f64
    };
    let early = rows(hold.start_s, hold.start_s + 0.5);
    let late = rows(hold.end_s - 0.5, hold.end_s);
    assert!(
        early - late > 0.3,
        "creep early {early:.2}° late {late:.2}°"
    );

    // Body acceleration: transitions fluctuate far more than holds.
    let dev = |moving: bool| {
        (0..m.len())
            .filter(|&i| m.label(i).is_none() == moving)
            .flat_map(|i| m.frame_readings(i).iter().map(|a| (a.norm() - 1.0).abs()))
            .fold(0.0f64, f64::max)
    };
    let mut cfg = SimConfig::ideal(21);
    cfg.mocap_trials = 2;
    cfg.realism.body_acceleration = true;
    let accel_only = simulate(&cfg).unwrap();
    let m = &accel_only.mocap;
    let (still, moving) = (
        (0..m.len())
            .filter(|&i| m.label(i).is_some())
            .map(|i| (m.frame_readings(i)[0].norm() - 1.0).abs())
            .fold(0.0f64, f64::max),
        (0..m.len())
            .filter(|&i| m.label(i).is_none())
            .map(|i| (m.frame_readings(i)[0].norm() - 1.0).abs())
            .fold(0.0f64, f64::max),
    );
    // Holds are still apart from their edges (the differences straddle the
    // end of a minimum-jerk move, whose acceleration is near zero there).
    assert!(
        still < 0.01,
        "no sway in ideal, so holds are still: {still}"
    );
    assert!(moving > 0.05, "transitions accelerate: {moving}");
    assert!(
        dev(true) > dev(false),
        "default: moving {} still {}",
        dev(true),
        dev(false)
    );
}

#[test]
fn truth_serialises_and_matches_the_body() {
    let rec = simulate(&small(4)).unwrap();
    let json = serde_json::to_string_pretty(&rec.truth).unwrap();
    let back: Truth = serde_json::from_str(&json).unwrap();
    assert_eq!(back.config, rec.truth.config);
    assert_eq!(back.sensors.len(), 6);
    assert_eq!(back.mocap_trial_peaks.len(), 2);
    assert_eq!(back.goniometer_holds.len(), 5);
    assert_eq!(back.mocap_holds.len(), 18);
    assert!(json.contains("\"right_chest\""));
    for (t, s) in back.sensors.iter().zip(&rec.body.sensors) {
        let m = Matrix3::from_fn(|i, j| t.rotation[i][j]);
        assert_relative_eq!(m, *s.trunk_from_sensor.matrix(), epsilon = 1e-12);
        let e = crate::rotation::EulerAngles::new(
            t.euler_deg[0].to_radians(),
            t.euler_deg[1].to_radians(),
            t.euler_deg[2].to_radians(),
        );
        assert_relative_eq!(e.matrix(), m, epsilon = 1e-9);
        // A raw reading maps onto the trunk with this matrix.
        let raw = SensorVector::new(0.1, -0.2, 0.97);
        assert_relative_eq!(s.trunk_from_sensor.apply(raw).0, m * raw.0, epsilon = 1e-12);
    }
    let f = &back.mocap_trial_peaks[1];
    assert!(f.flexion > 0.0 && f.extension < 0.0 && f.right < 0.0 && f.left > 0.0);
}

#[test]
fn invalid_configs_are_rejected() {
    for cfg in [
        SimConfig {
            sensors: 0,
            ..SimConfig::default()
        },
        SimConfig {
            sample_rate_hz: f64::NAN,
            ..SimConfig::default()
        },
        SimConfig {
            mocap_trials: 0,
            ..SimConfig::default()
        },
    ] {
        assert!(matches!(simulate(&cfg), Err(SimError::InvalidConfig(_))));
    }
    let mut cfg = SimConfig::default();
    cfg.realism.noise_g = -1.0;
    assert!(cfg.validate().is_err());
}

/// A structural variant changes the sensors' readings, and nothing else:
/// the same bodies, protocols and references as the standard simulator.
#[test]
fn each_variant_changes_only_the_readings() {
    let base = simulate(&small(5)).unwrap();
    assert_eq!(base.truth.config.realism.variant, TissueVariant::Standard);
    for v in TissueVariant::EVERY.into_iter().skip(1) {
        let mut cfg = small(5);
        cfg.realism.variant = v;
        let sim = simulate(&cfg).unwrap();
        assert_eq!(sim.truth.sensors, base.truth.sensors, "{v:?}");
        assert_eq!(sim.truth.mocap_holds, base.truth.mocap_holds, "{v:?}");
        let mut max_diff: f64 = 0.0;
        for i in 0..sim.mocap.len() {
            assert_eq!(sim.mocap.reference(i), base.mocap.reference(i));
            for k in 0..6 {
                let (p, r) = rotated(&sim.body, &sim.mocap, i, k);
                let (bp, br) = rotated(&base.body, &base.mocap, i, k);
                max_diff = max_diff.max((p - bp).abs()).max((r - br).abs());
            }
        }
        assert!(
            max_diff > 0.5,
            "{v:?} changes the readings by only {max_diff}°"
        );
    }
}

/// Extra goniometer rounds repeat the five holds after the first round,
/// which stays exactly the one-round session; zero rounds are refused.
#[test]
fn goniometer_rounds_repeat_the_holds_after_an_unchanged_first_round() {
    let one = simulate(&SimConfig::default()).unwrap();
    let mut cfg = SimConfig::default();
    cfg.protocol.goniometer_rounds = 2;
    let two = simulate(&cfg).unwrap();
    assert_eq!(one.truth.goniometer_holds.len(), 5);
    assert_eq!(two.truth.goniometer_holds.len(), 10);
    assert_eq!(
        two.truth.goniometer_holds[..5],
        one.truth.goniometer_holds[..],
        "the first round is unchanged"
    );
    for (a, b) in two.truth.goniometer_holds[5..]
        .iter()
        .zip(&one.truth.goniometer_holds)
    {
        assert_eq!(a.posture, b.posture, "the same sequence again");
    }
    // Its default is not written, so a one-round truth file is as before.
    let json = serde_json::to_string(&one.truth.config).unwrap();
    assert!(!json.contains("goniometer_rounds"), "{json}");
    cfg.protocol.goniometer_rounds = 0;
    assert!(simulate(&cfg).is_err());
}
