//! Step 3: the rotation that best explains a sensor's disagreement (Wahba's
//! problem, as in the calibration fit).

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use super::error::DriftError;
use super::leave_one_out::{Loo, angle_between};
use super::still::StillWindow;
use crate::calibration::Calibration;
use crate::fit::{RotationSamples, WahbaDiagnostics, wahba_rotation};
use crate::inclination::{Inclination, up_vector};
use crate::rotation::rotation_angle;

/// The rotation change of one sensor estimated from still windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RotationChange {
    pub sensor: String,
    /// Geodesic size of `delta`, degrees.
    pub angle_deg: f64,
    /// `ΔR` in the trunk frame, row-major: the corrected mounting is
    /// `ΔR · R_old`.
    pub delta: [[f64; 3]; 3],
    /// `ΔR · R_old` (trunk ← sensor), row-major.
    pub corrected: [[f64; 3]; 3],
    pub windows: usize,
    /// The windows span (nearly) one posture: only the tilt is identifiable,
    /// and `delta` is the smallest rotation explaining it (no rotation about
    /// gravity).
    pub tilt_only: bool,
    /// Wahba diagnostics of the windows' directions.
    pub wahba: WahbaDiagnostics,
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// The rotation `ΔR` that best maps sensor `sensor`'s rotated window means
/// `R_old â` onto the leave-one-out fused up-directions `u` (Wahba's
/// problem by SVD, [`wahba_rotation`], on the raw means, then
/// `ΔR = R_new R_oldᵀ`). With one posture only (`conditioning` below
/// [`WahbaDiagnostics::WARN_BELOW`]) the rotation about gravity is free: the
/// minimal rotation from the mean rotated direction to the mean target is
/// returned with `tilt_only`.
pub(super) fn estimate_rotation_change(
    cal: &Calibration,
    windows: &[StillWindow],
    sensor: &str,
) -> Result<RotationChange, DriftError> {
    let loo = Loo::new(cal)?;
    let k = loo
        .names
        .iter()
        .position(|n| n == sensor)
        .ok_or_else(|| DriftError::UnknownSensor(sensor.to_string()))?;
    let mut pairs = Vec::new();
    for w in windows {
        loo.check(w)?;
        if let (Some(a), Some(l)) = (w.mean(k), loo.one(w, k)) {
            let target = Inclination::from_trunk_angles(crate::units::TrunkAngles::new(
                l.fused[0], l.fused[1],
            ));
            // The offset-corrected mean, as the rotation was fitted on.
            pairs.push((a - loo.biases[k], target));
        }
    }
    if pairs.is_empty() {
        return Err(DriftError::NoEvidence {
            sensor: sensor.to_string(),
            why: "no still window has this sensor and another usable one".into(),
        });
    }
    let old = loo.rotations[k];
    let samples = RotationSamples::new(pairs.iter().copied());
    let (new, wahba) = wahba_rotation(&samples);
    let tilt_only = wahba.is_poorly_determined();
    let delta = if tilt_only {
        let mean_dir: Vector3<f64> = pairs
            .iter()
            .map(|(a, _)| (old * a).normalize())
            .sum::<Vector3<f64>>();
        let mean_up: Vector3<f64> = pairs
            .iter()
            .map(|(_, t)| up_vector(*t).0)
            .sum::<Vector3<f64>>();
        minimal_rotation(&mean_dir, &mean_up)
    } else {
        new.matrix() * old.transpose()
    };
    Ok(RotationChange {
        sensor: sensor.to_string(),
        angle_deg: rotation_angle(&delta).to_degrees().0,
        delta: rows(&delta),
        corrected: rows(&(delta * old)),
        windows: pairs.len(),
        tilt_only,
        wahba,
    })
}

/// The smallest rotation taking direction `a` onto direction `b`.
fn minimal_rotation(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let (Some(a), Some(b)) = (Unit::try_new(*a, 1e-12), Unit::try_new(*b, 1e-12)) else {
        return Matrix3::identity();
    };
    let axis = a.cross(&b);
    let angle = angle_between(&a, &b).0;
    match Unit::try_new(axis, 1e-12) {
        Some(axis) => *Rotation3::from_axis_angle(&axis, angle).matrix(),
        // Parallel: nothing to do. Antiparallel: any perpendicular axis.
        None if angle < 1.0 => Matrix3::identity(),
        None => {
            let perp = a.cross(&Vector3::x()).try_normalize(1e-6);
            let perp = perp.unwrap_or_else(|| a.cross(&Vector3::y()).normalize());
            *Rotation3::from_axis_angle(&Unit::new_unchecked(perp), angle).matrix()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drift::compare::rotation_angle_between;
    use crate::drift::test_support::{ideal_with_moved, rot};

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
}
