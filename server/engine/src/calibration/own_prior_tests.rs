//! A follow-up goniometer calibration leaning on the recipient's own earlier
//! motion-capture calibration (issue 11, docs/accuracy.md section 6): the
//! earlier corrections are kept where the holds agree, a moved module leans
//! on nothing, and without it nothing changes.

use super::*;
use crate::fusion::{FusionKind, GainAxis, ModelSearch};
use crate::session::TrialSet;
use crate::simulate::{SimConfig, SimulatedRecipient, remount, simulate};

/// Holds at the true poses (no operator error), so that they agree with
/// the tissue the motion-capture session showed.
fn recipient(seed: u64) -> SimulatedRecipient {
    let mut cfg = SimConfig {
        seed,
        sensors: 4,
        ..SimConfig::default()
    };
    cfg.realism.goniometer_error_deg = 0.0;
    simulate(&cfg).unwrap()
}

fn mocap(r: &SimulatedRecipient) -> Calibration {
    calibrate(
        &r.mocap,
        &CalibrationOptions {
            trials: Some(TrialSet::parse("0-4").unwrap()),
            ..CalibrationOptions::default()
        },
    )
    .unwrap()
}

fn gonio(session: &crate::session::Session, own_prior: Option<OwnPrior>) -> Calibration {
    calibrate(
        session,
        &CalibrationOptions {
            method: Method::Goniometer,
            own_prior,
            ..CalibrationOptions::default()
        },
    )
    .unwrap()
}

/// Sensor `k`'s correction `(c_k, G_k, X_k, L_k)` inside a gain model of
/// eq. (8) weights `w` (`β_k = w_k G_k`, …), and `c` for the whole model.
fn theta(g: &GainAxis, w: &[f64], k: usize) -> [f64; 3] {
    [
        g.sensor[k] / w[k],
        g.cross[k] / w[k],
        g.sensor_rate_s[k] / w[k],
    ]
}

#[test]
fn the_earlier_corrections_are_kept_where_the_holds_agree() {
    let r = recipient(3);
    let earlier = mocap(&r);
    let own = OwnPrior::from_calibration(&earlier, r.goniometer.sensors()).unwrap();
    let cal = gonio(&r.goniometer, Some(own));
    let used = cal.own_prior.as_ref().unwrap();
    assert_eq!(used.sensors.len(), 4);
    for s in &used.sensors {
        // Sway and tissue alone move a goniometer fit's rotation ~1°.
        assert!(s.leaned, "{s:?}");
        assert!(s.rotation_change_deg.unwrap() < 2.0, "{s:?}");
    }
    let f = &cal.fusions;
    assert_eq!(f.model_search, ModelSearch::EmpiricalPrior);
    assert_eq!(f.default, FusionKind::Gain);
    let gain = f.gain.as_ref().unwrap();
    let before = crate::fusion::corrections(&earlier.fusions).unwrap();
    let mut checked = 0;
    for (g, w, b) in [
        (&gain.pitch, &f.weighted.pitch, &before.pitch),
        (&gain.roll, &f.weighted.roll, &before.roll),
    ] {
        // The prior is each sensor's earlier correction.
        let p = g.prior.as_ref().unwrap();
        for (site, theta) in p.sensor.iter().zip(b) {
            assert_eq!(*site, crate::fusion::SitePrior::from_one(*theta));
        }
        // A sensor of eq. (8) weight 0 is not in the model at all.
        for k in (0..4).filter(|&k| w[k] > 0.05) {
            checked += 1;
            let t = theta(g, w, k);
            // The holds show the gain and cross-talk (they agree with the
            // earlier fit within two spreads, 0.04) and nothing of the lag
            // (within one spread, 0.005 s, of the earlier one).
            assert!(
                (t[0] - b[k][1]).abs() < 0.04,
                "sensor {k}: {t:?} vs {:?}",
                b[k]
            );
            assert!(
                (t[1] - b[k][2]).abs() < 0.04,
                "sensor {k}: {t:?} vs {:?}",
                b[k]
            );
            assert!(
                (t[2] - b[k][3]).abs() < 0.005,
                "sensor {k}: {t:?} vs {:?}",
                b[k]
            );
        }
        assert!(g.sensor_rate_s.iter().any(|&c| c.abs() > 1e-3), "{g:?}");
    }
    assert!(checked >= 2, "{f:?}");
    // What it leaned on is stored, and the document round-trips.
    let back: Calibration = serde_json::from_str(&serde_json::to_string(&cal).unwrap()).unwrap();
    assert_eq!(back, cal);
}

#[test]
fn a_moved_module_leans_on_nothing() {
    let r = recipient(4);
    let earlier = mocap(&r);
    let moved = remount(&r.goniometer, 1, [1.0, 1.0, 0.5], 10.0).unwrap();
    let own = OwnPrior::from_calibration(&earlier, moved.sensors()).unwrap();
    let cal = gonio(&moved, Some(own));
    let used = cal.own_prior.as_ref().unwrap();
    for (k, s) in used.sensors.iter().enumerate() {
        let change = s.rotation_change_deg.unwrap();
        if k == 1 {
            assert!(!s.leaned && (change - 10.0).abs() < 1.5, "{s:?}");
        } else {
            assert!(s.leaned && change < 2.0, "{s:?}");
        }
    }
    let f = &cal.fusions;
    let gain = f.gain.as_ref().unwrap();
    let before = crate::fusion::corrections(&earlier.fusions).unwrap();
    for (g, w, b) in [
        (&gain.pitch, &f.weighted.pitch, &before.pitch),
        (&gain.roll, &f.weighted.roll, &before.roll),
    ] {
        // Sensor 1 enters exactly as in eq. (8): weight w_1, no cross-talk
        // and no lag of its own.
        assert!((g.sensor[1] - w[1]).abs() < 1e-6, "{g:?} vs {w:?}");
        assert!(g.cross[1].abs() < 1e-6, "{g:?}");
        assert!(g.sensor_rate_s[1].abs() < 1e-6, "{g:?}");
        // Its prior is eq. (8)'s rigid correction; the others still lean
        // on their earlier ones.
        let p = g.prior.as_ref().unwrap();
        assert_eq!(p.sensor[1], crate::fusion::SitePrior::pinned_rigid());
        for k in [0, 2, 3] {
            assert_eq!(p.sensor[k], crate::fusion::SitePrior::from_one(b[k]));
        }
    }
}

#[test]
fn without_it_a_goniometer_calibration_is_unchanged() {
    let r = recipient(5);
    let plain = gonio(&r.goniometer, None);
    assert_eq!(plain.own_prior, None);
    assert_eq!(plain.fusions.model_search, ModelSearch::WeightedDefault);
    let json = serde_json::to_string(&plain).unwrap();
    assert!(!json.contains("own_prior"), "{json}");
    // With it, the rotations and the paper's eq. (8) and (9) models are
    // bit for bit those without it: only the gain model leans.
    let own = OwnPrior::from_calibration(&mocap(&r), r.goniometer.sensors()).unwrap();
    let leaning = gonio(&r.goniometer, Some(own));
    assert_eq!(leaning.sensors, plain.sensors);
    assert_eq!(leaning.fusions.weighted, plain.fusions.weighted);
    assert_eq!(leaning.fusions.townsend, plain.fusions.townsend);
    assert_eq!(
        leaning.fusions.cv_rmse_deg[&FusionKind::Weighted],
        plain.fusions.cv_rmse_deg[&FusionKind::Weighted]
    );
}

#[test]
fn unusable_earlier_calibrations_are_clear_errors() {
    let r = recipient(6);
    let earlier = mocap(&r);
    let e = OwnPrior::from_calibration(&earlier, &["zz".to_string()]).unwrap_err();
    assert!(matches!(e, OwnPriorError::NoSensorInCommon { .. }), "{e}");
    assert!(
        e.to_string().contains("none of this session's sensors"),
        "{e}"
    );
    let g = gonio(&r.goniometer, None);
    let e = OwnPrior::from_calibration(&g, r.goniometer.sensors()).unwrap_err();
    assert_eq!(e, OwnPriorError::NotMocap("goniometer"));
    let without = earlier.without_sensors(&["s2".to_string()]).unwrap();
    let e = OwnPrior::from_calibration(&without, r.goniometer.sensors()).unwrap_err();
    assert_eq!(e, OwnPriorError::Excluded(vec!["s2".into()]));

    let own = OwnPrior::from_calibration(&earlier, r.goniometer.sensors()).unwrap();
    let opts = |method, own_prior| CalibrationOptions {
        method,
        own_prior,
        ..CalibrationOptions::default()
    };
    let e = calibrate(&r.mocap, &opts(Method::Mocap, Some(own.clone()))).unwrap_err();
    assert_eq!(
        e.to_string(),
        "own_prior: only a goniometer calibration leans on an earlier one"
    );
    let short = OwnPrior::from_calibration(&earlier, &r.goniometer.sensors()[..3]).unwrap();
    let e = calibrate(&r.goniometer, &opts(Method::Goniometer, Some(short))).unwrap_err();
    assert_eq!(
        e.to_string(),
        "own_prior: it was read for 3 sensors, the session has 4"
    );
}

/// The consistency rows (docs/accuracy.md §13) refine a follow-up fit as
/// they do a fit toward other recipients' prior: stored with the fusions,
/// the own prior kept as the gain model's prior, other coefficients.
#[test]
fn a_follow_up_fit_takes_the_consistency_rows_too() {
    use crate::fusion::{ConsistencyMean, ConsistencyRows, ConsistencyWeight};
    let r = recipient(3);
    let earlier = mocap(&r);
    let own = OwnPrior::from_calibration(&earlier, r.goniometer.sensors()).unwrap();
    let plain = gonio(&r.goniometer, Some(own.clone()));
    let cal = calibrate(
        &r.goniometer,
        &CalibrationOptions {
            method: Method::Goniometer,
            own_prior: Some(own),
            consistency: Some(ConsistencyOptions {
                about: ConsistencyMean::Uniform,
                weight_rule: ConsistencyWeight::NoiseRatio,
                ..ConsistencyOptions::new(ConsistencyRows::Transitions)
            }),
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    let c = cal.fusions.consistency.as_ref().expect("stored");
    assert_eq!(c.groups, 4);
    let (g, g0) = (
        cal.fusions.gain.as_ref().unwrap(),
        plain.fusions.gain.as_ref().unwrap(),
    );
    assert_eq!(g.pitch.prior, g0.pitch.prior);
    assert_eq!(cal.own_prior, plain.own_prior);
    assert_ne!(g.pitch, g0.pitch);
    assert!(
        g.pitch
            .sensor
            .iter()
            .chain(&g.roll.sensor)
            .all(|v| v.is_finite()),
        "{g:?}"
    );
}
