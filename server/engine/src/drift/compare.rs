//! Step 4: two mountings, or two calibrations of one recipient, compared.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::calibration::Calibration;
use crate::fusion::{PerAxis, townsend_weights};
use crate::rotation::rotation_angle;
use crate::units::Degrees;

/// The geodesic angle of `aᵀ b`, degrees in [0, 180]: the size of the
/// rotation between two mountings. atan2 of the skew-part norm and the
/// trace form ([`rotation_angle`]), so it stays accurate near 0° and 180°
/// where `acos` of the trace loses half the digits.
pub(super) fn rotation_angle_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> Degrees {
    rotation_angle(&(a.transpose() * b)).to_degrees()
}

/// A weight before and after.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WeightChange {
    pub a: f64,
    pub b: f64,
    /// `b − a`.
    pub delta: f64,
}

/// One sensor present in both calibrations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorComparison {
    pub name: String,
    /// Geodesic angle between the two mountings, degrees.
    pub rotation_change_deg: f64,
    /// Eq. (8) normalised weights.
    pub weighted: PerAxis<WeightChange>,
    /// Eq. (9) effective weights.
    pub townsend: PerAxis<WeightChange>,
    /// Left out of A's / B's fusion by a re-weighting (its rotation is
    /// still in the document, its weights are zero).
    pub excluded: [bool; 2],
}

/// Two calibrations of one recipient, side by side (scores on data are
/// [`crate::calibration::evaluate`]'s job).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationComparison {
    pub sensors: Vec<SensorComparison>,
    pub only_in_a: Vec<String>,
    pub only_in_b: Vec<String>,
}

/// Normalised eq. (8) weights and eq. (9) effective weights per axis, with
/// excluded sensors at zero.
fn effective_weights(cal: &Calibration) -> (PerAxis<Vec<f64>>, PerAxis<Vec<f64>>) {
    let f = &cal.fusions;
    let active = f.active();
    let norm = |w: &[f64]| {
        let s: f64 = w.iter().sum();
        w.iter()
            .enumerate()
            .map(|(k, x)| {
                if active.contains(k) && s > 0.0 {
                    x / s
                } else {
                    0.0
                }
            })
            .collect::<Vec<f64>>()
    };
    let town = |sigma: &[f64]| {
        let eff = townsend_weights(sigma).unwrap_or_else(|| vec![f64::NAN; sigma.len()]);
        norm(&eff)
    };
    (
        PerAxis {
            pitch: norm(&f.weighted.pitch),
            roll: norm(&f.weighted.roll),
        },
        PerAxis {
            pitch: town(&f.townsend.pitch),
            roll: town(&f.townsend.roll),
        },
    )
}

/// Per sensor (matched by name): the rotation change and every weight change.
pub fn compare_calibrations(a: &Calibration, b: &Calibration) -> CalibrationComparison {
    let (wa, ta) = effective_weights(a);
    let (wb, tb) = effective_weights(b);
    let get = |v: &[f64], k: usize| v.get(k).copied().unwrap_or(f64::NAN);
    let change = |x: f64, y: f64| WeightChange {
        a: x,
        b: y,
        delta: y - x,
    };
    let mut sensors = Vec::new();
    let mut only_in_a = Vec::new();
    for (i, sa) in a.sensors.iter().enumerate() {
        let Some(j) = b.sensors.iter().position(|s| s.name == sa.name) else {
            only_in_a.push(sa.name.clone());
            continue;
        };
        let pair = |va: &PerAxis<Vec<f64>>, vb: &PerAxis<Vec<f64>>| PerAxis {
            pitch: change(get(&va.pitch, i), get(&vb.pitch, j)),
            roll: change(get(&va.roll, i), get(&vb.roll, j)),
        };
        sensors.push(SensorComparison {
            name: sa.name.clone(),
            rotation_change_deg: rotation_angle_between(&sa.rotation(), &b.sensors[j].rotation()).0,
            weighted: pair(&wa, &wb),
            townsend: pair(&ta, &tb),
            excluded: [
                a.fusions.excluded.contains(i),
                b.fusions.excluded.contains(j),
            ],
        });
    }
    let only_in_b = b
        .sensors
        .iter()
        .filter(|s| !a.sensors.iter().any(|x| x.name == s.name))
        .map(|s| s.name.clone())
        .collect();
    CalibrationComparison {
        sensors,
        only_in_a,
        only_in_b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::{CalibrationOptions, calibrate};
    use crate::drift::test_support::rot;
    use crate::fusion::{FusionKind, StreamState};
    use crate::simulate::{SimConfig, simulate};
    use nalgebra::Vector3;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
}
