//! The monitor's reference (issue 14): each sensor against the
//! coordinate-wise median of the *other* sensors' rotated up-directions in a
//! still window, leaving out sensors already flagged.
//!
//! Why not the calibration's weighted fusion (eq. 8, [`super::leave_one_out`]):
//! a weighted mean passes every moved module's error into every other
//! module's reference by its weight (a 12° jump with weight 1/5 shifts the
//! others' reference by ~2.4°), so stable modules seemed to drift as others
//! moved. A median of five directions with two moved ones stays within the
//! three stable ones.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::leave_one_out::angle_between;
use super::still::StillWindow;
use crate::calibration::{Calibration, SensorCalibration};
use crate::inclination::{pitch_of, roll_of};
use crate::units::wrap_degrees;

/// One sensor against the others' median direction in one window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct WindowDiff {
    /// Angle between the sensor's up-direction and the reference, degrees.
    pub(super) angle_deg: f64,
    /// Sensor minus reference, (pitch, roll), radians (eqs. 6–7).
    pub(super) diff: [f64; 2],
    /// The reference's (pitch, roll), radians.
    pub(super) at: [f64; 2],
    /// d(pitch, roll of the sensor)/d(small trunk-frame rotation ω), per
    /// axis of ω: how a rotation change of the module shows in `diff`.
    pub(super) jacobian: [[f64; 3]; 2],
}

/// The calibration's rotations and which sensors may form a reference.
pub(super) struct Reference {
    rotations: Vec<Matrix3<f64>>,
    /// Each sensor's accelerometer offset, subtracted before its rotation
    /// as in fusion (zero where the calibration has none: exact, `a − 0 = a`).
    biases: Vec<Vector3<f64>>,
    /// Sensors the calibration fuses (an excluded one is known bad).
    active: Vec<bool>,
}

impl Reference {
    pub(super) fn new(cal: &Calibration) -> Self {
        let mask = cal.fusions.active();
        Reference {
            rotations: cal
                .sensors
                .iter()
                .map(SensorCalibration::rotation)
                .collect(),
            biases: cal.offsets(),
            active: (0..cal.sensors.len()).map(|k| mask.contains(k)).collect(),
        }
    }

    pub(super) fn sensors(&self) -> usize {
        self.rotations.len()
    }

    /// Each sensor's rotated, normalised window mean (trunk frame).
    pub(super) fn directions(&self, w: &StillWindow) -> Vec<Option<Vector3<f64>>> {
        (0..self.sensors())
            .map(|k| {
                let v = self.rotations[k] * (w.mean(k)? - self.biases[k]);
                v.try_normalize(1e-9)
            })
            .collect()
    }

    /// Sensor `k` against the median of the usable others that are active
    /// and not `left_out`; `None` without any.
    pub(super) fn compare(
        &self,
        dirs: &[Option<Vector3<f64>>],
        k: usize,
        left_out: &[bool],
    ) -> Option<WindowDiff> {
        let own = dirs.get(k).copied().flatten()?;
        let others: Vec<Vector3<f64>> = dirs
            .iter()
            .enumerate()
            .filter(|&(j, _)| {
                j != k && self.active[j] && !left_out.get(j).copied().unwrap_or(false)
            })
            .filter_map(|(_, d)| *d)
            .collect();
        let reference = median_direction(&others)?;
        let (p, r) = (pitch_of(&own), roll_of(&own));
        let (rp, rr) = (pitch_of(&reference), roll_of(&reference));
        Some(WindowDiff {
            angle_deg: angle_between(&own, &reference).to_degrees().0,
            diff: [
                wrap_degrees((p - rp).to_degrees()).to_radians(),
                wrap_degrees((r - rr).to_degrees()).to_radians(),
            ],
            at: [rp, rr],
            jacobian: jacobian(&own),
        })
    }
}

/// The coordinate-wise median of unit vectors, normalised.
pub(super) fn median_direction(v: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    if v.is_empty() {
        return None;
    }
    let mut m = Vector3::zeros();
    for i in 0..3 {
        let mut c: Vec<f64> = v.iter().map(|x| x[i]).collect();
        m[i] = super::robust::median(&mut c)?;
    }
    m.try_normalize(1e-9)
}

/// Numerical d(pitch, roll)/dω of direction `v` rotated by a small
/// trunk-frame rotation ω (central differences; eqs. 6–7 are smooth away
/// from ±90° pitch, far outside seated leans).
fn jacobian(v: &Vector3<f64>) -> [[f64; 3]; 2] {
    const H: f64 = 1e-5;
    let mut j = [[0.0; 3]; 2];
    for axis in 0..3 {
        let mut w = Vector3::zeros();
        w[axis] = H;
        let plus = Rotation3::new(w) * v;
        let minus = Rotation3::new(-w) * v;
        j[0][axis] = (pitch_of(&plus) - pitch_of(&minus)) / (2.0 * H);
        j[1][axis] = (roll_of(&plus) - roll_of(&minus)) / (2.0 * H);
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drift::test_support::{ideal, ideal_with_moved, rot};
    use proptest::prelude::*;

    proptest! {
        /// With two of six sensors moved anywhere (up to 40°), every other
        /// sensor still agrees with its reference: the median ignores a
        /// minority, where a weighted mean would not.
        #[test]
        fn a_moved_minority_does_not_move_the_others_reference(
            ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in 0.1f64..1.0, deg in 5.0f64..40.0,
        ) {
            let (cal, w) = ideal();
            let reference = Reference::new(cal);
            let none = vec![false; 6];
            for win in w {
                let mut dirs = reference.directions(win);
                // Two moved sensors (a mounting change ΔR turns the rotated
                // readings by ΔRᵀ).
                let d1 = rot(Vector3::new(ax, ay, az), deg).transpose();
                dirs[1] = dirs[1].map(|d| d1 * d);
                dirs[4] = dirs[4].map(|d| rot(Vector3::new(ay, az, ax), -deg) * d);
                for k in [0, 2, 3, 5] {
                    let d = reference.compare(&dirs, k, &none).unwrap();
                    prop_assert!(d.angle_deg < 0.05, "sensor {k}: {d:?}");
                }
            }
        }
    }

    #[test]
    fn the_jacobian_predicts_a_small_rotation() {
        let v = Vector3::new(-0.3, 0.2, 0.93).normalize();
        let j = jacobian(&v);
        let w = Vector3::new(0.01, -0.02, 0.015);
        let moved = Rotation3::new(w) * v;
        for (row, f) in [(0, pitch_of as fn(&Vector3<f64>) -> f64), (1, roll_of)] {
            let predicted: f64 = (0..3).map(|i| j[row][i] * w[i]).sum();
            let got = f(&moved) - f(&v);
            assert!(
                (predicted - got).abs() < w.norm_squared(),
                "{predicted} vs {got}"
            );
        }
    }

    #[test]
    fn left_out_and_inactive_sensors_form_no_reference() {
        let (cal, w) = ideal_with_moved(1, rot(Vector3::x(), 10.0));
        let reference = Reference::new(&cal);
        let dirs = reference.directions(&w[0]);
        let mut left_out = vec![true; 6];
        assert!(reference.compare(&dirs, 0, &left_out).is_none());
        left_out[1] = false;
        // Only the moved sensor is left as the reference of sensor 0.
        let d = reference.compare(&dirs, 0, &left_out).unwrap();
        assert!((d.angle_deg - 10.0).abs() < 0.3, "{d:?}");
    }
}
