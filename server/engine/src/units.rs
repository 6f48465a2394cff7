//! Units and frames as types, so that degrees never meet radians and a raw
//! sensor vector is never mistaken for one already rotated onto the trunk.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// An angle in degrees: the unit of files, documents and the API.
#[derive(Clone, Copy, Debug, Default, PartialEq, PartialOrd, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Degrees(pub f64);

/// An angle in radians: the unit of the mathematics.
#[derive(Clone, Copy, Debug, Default, PartialEq, PartialOrd, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Radians(pub f64);

impl Degrees {
    pub(crate) fn to_radians(self) -> Radians {
        Radians(self.0.to_radians())
    }
}

impl Radians {
    pub(crate) fn to_degrees(self) -> Degrees {
        Degrees(self.0.to_degrees())
    }
}

/// Wraps an angle difference in degrees to (−180, 180], so that 359° and −1°
/// are the same error.
///
/// Nearly every difference is already in range, where the general formula is
/// the identity (`round(d / 360)` is 0, or 1 at exactly 180 and then undone):
/// that case returns `d` (with −0 as +0) without the `round` call, which is not an
/// instruction on baseline x86-64 but a libm call.
#[inline]
pub(crate) fn wrap_degrees(d: f64) -> f64 {
    if d > -180.0 && d <= 180.0 {
        return d + 0.0; // −0 becomes +0, as in the formula
    }
    let w = d - 360.0 * (d / 360.0).round();
    if w <= -180.0 { w + 360.0 } else { w }
}

/// Wraps an angle difference in radians to (−π, π] (in range: `d` itself,
/// as for [`wrap_degrees`]).
#[inline]
pub(crate) fn wrap_radians(d: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if d > -PI && d <= PI {
        return d + 0.0;
    }
    let w = d - TAU * (d / TAU).round();
    if w <= -PI { w + TAU } else { w }
}

/// Trunk pitch and roll in degrees, with the contract's signs: pitch positive
/// in flexion, roll positive in left lateral bending.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrunkAngles {
    pub pitch: Degrees,
    pub roll: Degrees,
}

impl TrunkAngles {
    pub fn new(pitch_deg: f64, roll_deg: f64) -> Self {
        Self {
            pitch: Degrees(pitch_deg),
            roll: Degrees(roll_deg),
        }
    }
}

/// A raw accelerometer reading (specific force, g) in the sensor's own frame,
/// whose orientation relative to the body is unknown.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorVector(pub Vector3<f64>);

/// A vector expressed in the trunk frame T (x anterior, y left, z superior).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrunkVector(pub Vector3<f64>);

impl SensorVector {
    #[cfg(test)]
    pub(crate) fn new(x: f64, y: f64, z: f64) -> Self {
        Self(Vector3::new(x, y, z))
    }
}

impl TrunkVector {
    #[cfg(test)]
    pub(crate) fn new(x: f64, y: f64, z: f64) -> Self {
        Self(Vector3::new(x, y, z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn wraps_to_half_open_interval() {
        assert_eq!(wrap_degrees(180.0), 180.0);
        assert_eq!(wrap_degrees(-180.0), 180.0);
        assert_eq!(wrap_degrees(359.0), -1.0);
        assert_eq!(wrap_degrees(-361.0), -1.0);
    }

    /// The wraps without their in-range shortcut.
    fn wrap_degrees_formula(d: f64) -> f64 {
        let w = d - 360.0 * (d / 360.0).round();
        if w <= -180.0 { w + 360.0 } else { w }
    }

    fn wrap_radians_formula(d: f64) -> f64 {
        use std::f64::consts::{PI, TAU};
        let w = d - TAU * (d / TAU).round();
        if w <= -PI { w + TAU } else { w }
    }

    #[test]
    fn shortcut_is_the_formula_at_the_edges() {
        use std::f64::consts::PI;
        // The 64 doubles on either side of each end of the range.
        let near =
            |edge: f64| (0..64u64).flat_map(move |i| [edge.to_bits() + i, edge.to_bits() - i]);
        for bits in [180.0f64, -180.0, 360.0, -360.0].into_iter().flat_map(near) {
            let v = f64::from_bits(bits);
            assert_eq!(
                wrap_degrees(v).to_bits(),
                wrap_degrees_formula(v).to_bits(),
                "{v}"
            );
        }
        for bits in [PI, -PI, 2.0 * PI, -2.0 * PI].into_iter().flat_map(near) {
            let v = f64::from_bits(bits);
            assert_eq!(
                wrap_radians(v).to_bits(),
                wrap_radians_formula(v).to_bits(),
                "{v}"
            );
        }
        for v in [0.0, -0.0] {
            assert_eq!(wrap_degrees(v).to_bits(), wrap_degrees_formula(v).to_bits());
            assert_eq!(wrap_radians(v).to_bits(), wrap_radians_formula(v).to_bits());
        }
    }

    proptest! {
        #[test]
        fn wrapped_is_congruent_and_in_range(d in -1.0e4f64..1.0e4) {
            let w = wrap_degrees(d);
            prop_assert!(w > -180.0 && w <= 180.0);
            let k = (d - w) / 360.0;
            prop_assert!((k - k.round()).abs() < 1e-9);
        }

        #[test]
        fn shortcut_is_the_formula(d in -400.0f64..400.0) {
            prop_assert_eq!(wrap_degrees(d).to_bits(), wrap_degrees_formula(d).to_bits());
            let r = d.to_radians();
            prop_assert_eq!(wrap_radians(r).to_bits(), wrap_radians_formula(r).to_bits());
        }
    }
}
