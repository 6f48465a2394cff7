//! The paper's rotation matrices, eqs. (1)–(5).
//!
//! The paper writes the *passive* (frame) rotations: `Rx(φ)` has `+sin φ` above
//! the diagonal. `R(φ, θ, ψ) = Rx(φ) Ry(θ) Rz(ψ)` (eq. 4) takes a raw reading in
//! the sensor frame onto the trunk frame (eq. 5).

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::units::{Degrees, Radians};
#[cfg(test)]
use super::units::{SensorVector, TrunkVector};

/// Eq. (1).
pub(crate) fn rx(phi: Radians) -> Matrix3<f64> {
    let (s, c) = phi.0.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, s, 0.0, -s, c)
}

/// Eq. (2).
pub(crate) fn ry(theta: Radians) -> Matrix3<f64> {
    let (s, c) = theta.0.sin_cos();
    Matrix3::new(c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c)
}

/// Eq. (3).
pub(crate) fn rz(psi: Radians) -> Matrix3<f64> {
    let (s, c) = psi.0.sin_cos();
    Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0)
}

/// The three angles of eq. (4), in radians.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EulerAngles {
    pub phi: Radians,
    pub theta: Radians,
    pub psi: Radians,
}

impl EulerAngles {
    pub(crate) fn new(phi: f64, theta: f64, psi: f64) -> Self {
        Self {
            phi: Radians(phi),
            theta: Radians(theta),
            psi: Radians(psi),
        }
    }

    /// Eq. (4): `R = Rx(φ) Ry(θ) Rz(ψ)`.
    pub(crate) fn matrix(&self) -> Matrix3<f64> {
        rx(self.phi) * ry(self.theta) * rz(self.psi)
    }

    /// The partial derivatives of eq. (4) with respect to φ, θ and ψ.
    pub(crate) fn matrix_partials(&self) -> [Matrix3<f64>; 3] {
        let (sp, cp) = self.phi.0.sin_cos();
        let (st, ct) = self.theta.0.sin_cos();
        let (ss, cs) = self.psi.0.sin_cos();
        let drx = Matrix3::new(0.0, 0.0, 0.0, 0.0, -sp, cp, 0.0, -cp, -sp);
        let dry = Matrix3::new(-st, 0.0, -ct, 0.0, 0.0, 0.0, ct, 0.0, -st);
        let drz = Matrix3::new(-ss, cs, 0.0, -cs, -ss, 0.0, 0.0, 0.0, 0.0);
        let (x, y, z) = (rx(self.phi), ry(self.theta), rz(self.psi));
        [drx * y * z, x * dry * z, x * y * drz]
    }

    /// Recovers (φ, θ, ψ) from a rotation matrix of the form of eq. (4), each
    /// in [0, 2π) like the paper's bounds. With `R = Rx Ry Rz` (passive
    /// matrices): `R13 = −sin θ`, `R12/R11 = tan ψ`, `R23/R33 = tan φ`.
    pub(crate) fn from_matrix(r: &Matrix3<f64>) -> Self {
        let theta = (-r[(0, 2)]).atan2(r[(0, 0)].hypot(r[(0, 1)]));
        let (phi, psi) = if r[(0, 0)].hypot(r[(0, 1)]) > 1e-12 {
            (r[(1, 2)].atan2(r[(2, 2)]), r[(0, 1)].atan2(r[(0, 0)]))
        } else {
            // Gimbal lock (θ = ±90°): only φ ± ψ is defined; put it all in φ.
            let phi = if theta > 0.0 {
                r[(1, 0)].atan2(r[(1, 1)])
            } else {
                (-r[(1, 0)]).atan2(r[(1, 1)])
            };
            (phi, 0.0)
        };
        let unit = |a: f64| a.rem_euclid(std::f64::consts::TAU);
        Self::new(unit(phi), unit(theta), unit(psi))
    }

    pub(crate) fn to_degrees(self) -> [Degrees; 3] {
        [
            self.phi.to_degrees(),
            self.theta.to_degrees(),
            self.psi.to_degrees(),
        ]
    }
}

/// A calibrated mounting: the rotation that takes one sensor's raw readings
/// onto the trunk frame (eq. 5). The type keeps the direction explicit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorToTrunk(Rotation3<f64>);

impl SensorToTrunk {
    /// Projects any 3×3 matrix onto the nearest proper rotation (SVD), so a
    /// matrix read back from JSON cannot smuggle in a reflection or a scale.
    pub(crate) fn from_matrix(m: &Matrix3<f64>) -> Self {
        Self(nearest_rotation(m))
    }

    pub(crate) fn from_rotation(r: Rotation3<f64>) -> Self {
        Self(r)
    }

    pub(crate) fn matrix(&self) -> &Matrix3<f64> {
        self.0.matrix()
    }

    /// Eq. (5).
    #[cfg(test)]
    pub(crate) fn apply(&self, a: SensorVector) -> TrunkVector {
        TrunkVector(self.0 * a.0)
    }
}

/// The proper rotation nearest to `m` in the Frobenius norm (SVD projection,
/// with the sign fix that excludes reflections).
pub(crate) fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.expect("requested"), svd.v_t.expect("requested"));
    let d = (u.determinant() * v_t.determinant()).signum();
    Rotation3::from_matrix_unchecked(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t)
}

/// The geodesic distance between two rotations. (nalgebra's `angle_to`
/// takes an `acos` that returns NaN when rounding pushes its argument past 1.)
#[cfg(test)]
pub(crate) fn geodesic_angle(a: &Rotation3<f64>, b: &Rotation3<f64>) -> Radians {
    rotation_angle(&(a.inverse() * b).into_inner())
}

/// The geodesic angle of a rotation matrix, robust near 0 and π.
pub(crate) fn rotation_angle(r: &Matrix3<f64>) -> Radians {
    let skew = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    Radians((0.5 * skew.norm()).atan2(0.5 * (r.trace() - 1.0)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn angles() -> impl Strategy<Value = EulerAngles> {
        use std::f64::consts::TAU;
        (0.0..TAU, 0.0..TAU, 0.0..TAU).prop_map(|(a, b, c)| EulerAngles::new(a, b, c))
    }

    #[test]
    fn paper_matrices_are_passive_rotations() {
        // Rx(90°) maps the y axis onto −z: a frame rotation, not a vector one.
        let m = rx(Radians(std::f64::consts::FRAC_PI_2));
        let v = m * Vector3::y();
        assert_relative_eq!(v, -Vector3::z(), epsilon = 1e-15);
    }

    proptest! {
        #[test]
        fn euler_matrix_round_trips(e in angles()) {
            let m = e.matrix();
            prop_assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
            prop_assert!((m.determinant() - 1.0).abs() < 1e-12);
            let back = EulerAngles::from_matrix(&m);
            prop_assert!((back.matrix() - m).norm() < 1e-9);
        }

        #[test]
        fn partials_match_finite_differences(e in angles()) {
            let h = 1e-6;
            let parts = e.matrix_partials();
            for (k, p) in parts.iter().enumerate() {
                let mut plus = e;
                let mut minus = e;
                match k {
                    0 => { plus.phi.0 += h; minus.phi.0 -= h; }
                    1 => { plus.theta.0 += h; minus.theta.0 -= h; }
                    _ => { plus.psi.0 += h; minus.psi.0 -= h; }
                }
                let fd = (plus.matrix() - minus.matrix()) / (2.0 * h);
                prop_assert!((fd - p).norm() < 1e-8);
            }
        }

        #[test]
        fn geodesic_angle_matches_nalgebra(e in angles()) {
            let m = e.matrix();
            let r = Rotation3::from_matrix_unchecked(m);
            prop_assert!((rotation_angle(&m).0 - r.angle()).abs() < 1e-9);
        }
    }
}
