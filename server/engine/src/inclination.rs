//! Pitch and roll of a trunk-frame vector: the paper's eqs. (6)–(7), written
//! with `atan2` for the right-handed trunk frame as `docs/session-csv.md` fixes them.

use nalgebra::Vector3;

use super::fastmath;
#[cfg(test)]
use super::units::Degrees;
use super::units::{Radians, TrunkAngles, TrunkVector};

/// Pitch and roll in radians: the working form inside the solvers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Inclination {
    pub pitch: Radians,
    pub roll: Radians,
}

impl Inclination {
    #[cfg(test)]
    pub(crate) fn to_trunk_angles(self) -> TrunkAngles {
        TrunkAngles {
            pitch: self.pitch.to_degrees(),
            roll: self.roll.to_degrees(),
        }
    }

    pub fn from_trunk_angles(a: TrunkAngles) -> Self {
        Self {
            pitch: a.pitch.to_radians(),
            roll: a.roll.to_radians(),
        }
    }
}

/// Eq. (7): `pitch = atan2(−a_x, √(a_y² + a_z²))`, positive in flexion.
/// ([`fastmath::atan2`]: within 2 ulp of `f64::atan2`, same special values.)
#[inline]
pub(crate) fn pitch_of(a: &Vector3<f64>) -> f64 {
    fastmath::atan2(-a.x, (a.y * a.y + a.z * a.z).sqrt())
}

/// Eq. (6): `roll = atan2(−a_y, a_z)`, positive in left lateral bending.
#[inline]
pub(crate) fn roll_of(a: &Vector3<f64>) -> f64 {
    fastmath::atan2(-a.y, a.z)
}

/// Eqs. (6)–(7) together.
#[cfg(test)]
pub(crate) fn inclination(a: &TrunkVector) -> Inclination {
    Inclination {
        pitch: Radians(pitch_of(&a.0)),
        roll: Radians(roll_of(&a.0)),
    }
}

/// The inverse of eqs. (6)–(7): the unit "up" vector (specific force at rest)
/// that a trunk at these angles feels, in the trunk frame:
/// `u = (−sin p, −sin r cos p, cos r cos p)`.
pub(crate) fn up_vector(angles: Inclination) -> TrunkVector {
    let (sp, cp) = angles.pitch.0.sin_cos();
    let (sr, cr) = angles.roll.0.sin_cos();
    TrunkVector(Vector3::new(-sp, -sr * cp, cr * cp))
}

/// Convenience for degrees.
#[cfg(test)]
pub(crate) fn up_vector_deg(pitch: Degrees, roll: Degrees) -> TrunkVector {
    up_vector(Inclination {
        pitch: pitch.to_radians(),
        roll: roll.to_radians(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::Matrix2x3;
    use proptest::prelude::*;

    /// The Jacobian of (pitch, roll) with respect to the vector `a`, rows pitch
    /// and roll. Undefined where `a_y = a_z = 0` (pitch ±90°), where roll is
    /// meaningless anyway; there it returns zeros.
    fn inclination_jacobian(a: &Vector3<f64>) -> Matrix2x3<f64> {
        let h2 = a.y * a.y + a.z * a.z;
        let n2 = h2 + a.x * a.x;
        if h2 < 1e-24 || n2 < 1e-24 {
            return Matrix2x3::zeros();
        }
        let h = h2.sqrt();
        let k = a.x / (h * n2);
        Matrix2x3::new(-h / n2, k * a.y, k * a.z, 0.0, -a.z / h2, a.y / h2)
    }

    #[test]
    fn contract_signs() {
        // Flexion tips the trunk forward: gravity's reaction gains a −x part.
        let flexed = up_vector_deg(Degrees(30.0), Degrees(0.0));
        assert!(flexed.0.x < 0.0);
        assert_relative_eq!(
            inclination(&flexed).pitch.to_degrees().0,
            30.0,
            epsilon = 1e-12
        );
        // Left bending: the reaction gains a −y part (y points left).
        let left = up_vector_deg(Degrees(0.0), Degrees(20.0));
        assert!(left.0.y < 0.0);
        assert_relative_eq!(
            inclination(&left).roll.to_degrees().0,
            20.0,
            epsilon = 1e-12
        );
        // Upright.
        let up = inclination(&TrunkVector::new(0.0, 0.0, 1.0));
        assert_eq!((up.pitch.0, up.roll.0), (0.0, 0.0));
    }

    proptest! {
        #[test]
        fn up_vector_inverts_inclination(p in -89.0f64..89.0, r in -179.0f64..179.0) {
            let u = up_vector_deg(Degrees(p), Degrees(r));
            prop_assert!((u.0.norm() - 1.0).abs() < 1e-12);
            let back = inclination(&u).to_trunk_angles();
            prop_assert!((back.pitch.0 - p).abs() < 1e-9);
            prop_assert!((back.roll.0 - r).abs() < 1e-9);
        }

        #[test]
        fn jacobian_matches_finite_differences(
            x in -2.0f64..2.0, y in -2.0f64..2.0, z in 0.1f64..2.0
        ) {
            let a = Vector3::new(x, y, z);
            let j = inclination_jacobian(&a);
            let h = 1e-6;
            for c in 0..3 {
                let mut ap = a; ap[c] += h;
                let mut am = a; am[c] -= h;
                let dp = (pitch_of(&ap) - pitch_of(&am)) / (2.0 * h);
                let dr = (roll_of(&ap) - roll_of(&am)) / (2.0 * h);
                prop_assert!((dp - j[(0, c)]).abs() < 1e-6);
                prop_assert!((dr - j[(1, c)]).abs() < 1e-6);
            }
        }
    }
}
