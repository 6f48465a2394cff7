//! Accelerometer offsets in whole calibrations (docs/accuracy.md §10):
//! recovered where the postures span enough directions, applied identically
//! at training and run time, absent from documents that have none, and not
//! fitted where the postures barely tilt; chosen jointly with the gain
//! model (§14), an offset is found where no intercept can take it and none
//! is kept where a constant angle error explains the data.

use nalgebra::{Rotation3, Vector3};

use super::test_support::assert_streamed_equals_offline;
use super::*;
use crate::fusion::FusionKind;
use crate::inclination::{Inclination, up_vector};
use crate::rotation::geodesic_angle;
use crate::session::{RawFrame, Session, TrialSet};
use crate::units::TrunkAngles;

fn trials(s: &str) -> Option<TrialSet> {
    Some(TrialSet::parse(s).unwrap())
}

const BIASES: [[f64; 3]; 2] = [[0.03, -0.02, 0.015], [-0.01, 0.025, -0.02]];

fn mountings() -> [Rotation3<f64>; 2] {
    [
        Rotation3::from_euler_angles(0.3, -1.2, 2.0),
        Rotation3::from_euler_angles(-2.5, 0.4, -0.7),
    ]
}

/// Two rigid, noise-free sensors with constant offsets [`BIASES`] on a trunk
/// that sways `pitch_deg · sin` and `roll_deg · sin` (other periods) about
/// `pitch_offset_deg`, four trials of 8 s at 50 Hz.
fn swaying(pitch_offset_deg: f64, pitch_deg: f64, roll_deg: f64) -> Session {
    swaying_as(pitch_offset_deg, pitch_deg, roll_deg, &|_, p, r| {
        (TrunkAngles::new(p, r), true)
    })
}

/// [`swaying`], sensor `k` tilting by `seen(k, pitch, roll)` (angles, and
/// whether its offset from [`BIASES`] is added) rather than with the trunk.
fn swaying_as(
    pitch_offset_deg: f64,
    pitch_deg: f64,
    roll_deg: f64,
    seen: &dyn Fn(usize, f64, f64) -> (TrunkAngles, bool),
) -> Session {
    let mut frames = Vec::new();
    for trial in 0..4u32 {
        for i in 0..400 {
            let t = trial as f64 * 10.0 + i as f64 * 0.02;
            let p = pitch_offset_deg + pitch_deg * (0.9 * t + trial as f64).sin();
            let r = roll_deg * (0.55 * t).sin();
            let readings = mountings()
                .iter()
                .zip(BIASES)
                .enumerate()
                .map(|(k, (m, b))| {
                    let (angles, biased) = seen(k, p, r);
                    let u = up_vector(Inclination::from_trunk_angles(angles)).0;
                    m.inverse() * u
                        + if biased {
                            Vector3::from(b)
                        } else {
                            Vector3::zeros()
                        }
                })
                .collect();
            frames.push(RawFrame {
                t,
                trial,
                label: None,
                ref_pitch: Some(p),
                ref_roll: Some(r),
                readings,
            });
        }
    }
    Session::new(vec!["s1".into(), "s2".into()], frames).unwrap()
}

fn opts(bias: BiasSearch) -> CalibrationOptions {
    CalibrationOptions {
        trials: trials("0-2"),
        bias,
        ..CalibrationOptions::default()
    }
}

fn test_rmse(cal: &Calibration, s: &Session) -> f64 {
    let e = evaluate(cal, s, trials("3").as_ref()).unwrap();
    let m = &e.fusion[&FusionKind::Weighted];
    m.pitch.rmse_deg + m.roll.rmse_deg
}

/// Postures that tilt both ways: cross-validation picks a finite ridge
/// weight, the offsets and rotations are recovered, the test error falls
/// from the bias's degrees to nothing; and a stream fused by a fuser
/// compiled from the JSON document, its state carried from batch to batch,
/// gives the offline fuser's estimates bit for bit.
#[test]
fn a_known_bias_is_recovered_and_streamed_equals_offline() {
    let s = swaying(0.0, 30.0, 25.0);
    let cal = calibrate(&s, &opts(BiasSearch::CrossValidated)).unwrap();
    let choice = cal.bias.as_ref().unwrap();
    assert_eq!(choice.cv.len(), 1 + BIAS_RIDGES.len());
    assert_eq!(choice.cv[0].lambda, None);
    let lambda = choice.lambda.expect("a bias is chosen");
    assert!(lambda <= 0.01, "{choice:?}");
    for ((sensor, truth), m) in cal.sensors.iter().zip(BIASES).zip(mountings()) {
        let b = sensor.bias_g.unwrap().vector();
        assert!(
            (b - Vector3::from(truth)).norm() < 1e-3,
            "{}: {b:?} vs {truth:?}",
            sensor.name
        );
        let r = Rotation3::from_matrix_unchecked(sensor.rotation());
        let err = geodesic_angle(&r, &m).to_degrees().0;
        assert!(err < 0.05, "{}: {err}°", sensor.name);
    }
    let off = calibrate(&s, &opts(BiasSearch::Off)).unwrap();
    let (with, without) = (test_rmse(&cal, &s), test_rmse(&off, &s));
    assert!(
        with < 0.05 && without > 0.3,
        "with {with}°, without {without}°"
    );

    assert_streamed_equals_offline(&cal, &s, 37);
}

/// Postures that barely tilt (pitch 0–12°, no roll): a bias cannot be told
/// from the rotation. Cross-validation fits none and says why, and the
/// calibration is today's exactly (λ = ∞); a fixed ridge weight is refused
/// with an error naming `bias`, as is a negative one. A document without
/// offsets has no trace of them in its JSON.
#[test]
fn too_little_tilt_fits_no_bias_and_no_bias_is_todays_calibration() {
    let s = swaying(6.0, 6.0, 0.0);
    let off = calibrate(&s, &opts(BiasSearch::Off)).unwrap();
    assert!(off.sensors.iter().all(|x| x.poorly_determined));
    let json = serde_json::to_string(&off).unwrap();
    assert!(!json.contains("bias"), "{json}");
    assert_eq!(off.bias, None);

    let cv = calibrate(&s, &opts(BiasSearch::CrossValidated)).unwrap();
    let choice = cv.bias.clone().unwrap();
    assert_eq!(choice.lambda, None);
    assert_refused_for_a_poor_rotation(&choice);
    // Compared as JSON: a constant reference has a NaN correlation.
    let cv = serde_json::to_string(&Calibration { bias: None, ..cv }).unwrap();
    assert_eq!(cv, json);

    let e = calibrate(&s, &opts(BiasSearch::Fixed { lambda: 0.1 })).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("bias: sensor s1: rotation poorly determined"),
        "{e}"
    );
    assert!(e.to_string().ends_with("calibrate without a bias"), "{e}");
    let tilting = swaying(0.0, 30.0, 25.0);
    let e = calibrate(&tilting, &opts(BiasSearch::Fixed { lambda: -1.0 })).unwrap_err();
    assert_eq!(
        e.to_string(),
        "bias: lambda must be a finite number ≥ 0, got -1"
    );
    // A fixed weight on postures that tilt: its offsets, no CV scores.
    let fixed = calibrate(&tilting, &opts(BiasSearch::Fixed { lambda: 1.0 })).unwrap();
    let c = fixed.bias.unwrap();
    assert_eq!((c.lambda, c.cv.len()), (Some(1.0), 0));
    let b = fixed.sensors[0].bias_g.unwrap().vector();
    // Shrunk toward no offset (the rotation takes part of it).
    let truth = Vector3::from(BIASES[0]).norm();
    assert!(b.norm() > 1e-4 && b.norm() < 0.5 * truth, "{b:?}");
}

/// The joint choice (docs/accuracy.md §14) on the offsets of
/// [`a_known_bias_is_recovered_and_streamed_equals_offline`]: a constant
/// offset in the sensor's frame is an angle error that changes with tilt,
/// which no intercept can take, so a finite λ is chosen by the whole fusion
/// fit's CV, the offsets are recovered and the test error vanishes.
#[test]
fn a_joint_choice_finds_a_known_bias() {
    let s = swaying(0.0, 30.0, 25.0);
    let cal = calibrate(&s, &opts(BiasSearch::Joint)).unwrap();
    let choice = cal.bias.as_ref().unwrap();
    assert_eq!(choice.search, BiasSearch::Joint);
    assert_eq!(choice.cv.len(), 1 + BIAS_RIDGES.len());
    let lambda = choice.lambda.expect("a bias is chosen");
    assert!(lambda <= 0.01, "{choice:?}");
    // The record is the default fusion's CV error, lower with the offsets.
    let cv = |l: Option<f64>| {
        choice
            .cv
            .iter()
            .find(|c| c.lambda == l)
            .and_then(|c| c.rmse_deg)
            .unwrap()
    };
    assert!(cv(Some(lambda)) < 0.1 * cv(None), "{choice:?}");
    for (sensor, truth) in cal.sensors.iter().zip(BIASES) {
        let b = sensor.bias_g.unwrap().vector();
        assert!(
            (b - Vector3::from(truth)).norm() < 1e-3,
            "{b:?} vs {truth:?}"
        );
    }
    let off = calibrate(&s, &opts(BiasSearch::Off)).unwrap();
    let (with, without) = (test_rmse(&cal, &s), test_rmse(&off, &s));
    assert!(
        with < 0.05 && without > 0.3,
        "with {with}°, without {without}°"
    );
}

/// No accelerometer offset, but tissue: each sensor tilts by 0.85–0.9 of the
/// trunk plus a constant angle of its own (2°, −1.5°), the error the gain
/// model's gains and intercept (and the rotation) are for. The joint choice
/// keeps no offset (λ = ∞, every finite λ scored), and the calibration is
/// then the no-bias one byte for byte apart from its `bias` record; with too
/// little tilt it fits none and says why, like `cv`.
/// No offset, because sensor s1's rotation is poorly determined (said so).
fn assert_refused_for_a_poor_rotation(choice: &BiasChoice) {
    let reason = choice.reason.as_deref().unwrap_or_default();
    assert!(
        reason.starts_with("sensor s1: rotation poorly determined"),
        "{choice:?}"
    );
}

/// `with` is the calibration of `session` without offsets, byte for byte,
/// apart from its `bias` record.
fn assert_is_the_no_bias_fit_but_its_record(session: &Session, with: Calibration) {
    let off = calibrate(session, &opts(BiasSearch::Off)).unwrap();
    assert_eq!(
        serde_json::to_string(&Calibration { bias: None, ..with }).unwrap(),
        serde_json::to_string(&off).unwrap()
    );
}

#[test]
fn a_constant_angle_offset_goes_to_the_intercept_not_to_a_bias() {
    let s = swaying_as(0.0, 30.0, 25.0, &|k, p, r| {
        let (g, c) = [(0.9, 2.0), (0.85, -1.5)][k];
        (TrunkAngles::new(g * p + c, g * r - c), false)
    });
    let joint = calibrate(&s, &opts(BiasSearch::Joint)).unwrap();
    let choice = joint.bias.clone().unwrap();
    assert_eq!(
        (choice.lambda, choice.reason.as_deref()),
        (None, None),
        "{choice:?}"
    );
    assert!(choice.cv.iter().all(|c| c.rmse_deg.is_some()), "{choice:?}");
    assert_is_the_no_bias_fit_but_its_record(&s, joint);

    let flat = swaying(6.0, 6.0, 0.0);
    let joint = calibrate(&flat, &opts(BiasSearch::Joint)).unwrap();
    let choice = joint.bias.clone().unwrap();
    assert_eq!((choice.lambda, choice.cv.len()), (None, 0));
    assert_refused_for_a_poor_rotation(&choice);
    assert_is_the_no_bias_fit_but_its_record(&flat, joint);
}
