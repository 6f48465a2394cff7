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
    pub fn to_radians(self) -> Radians {
        Radians(self.0.to_radians())
    }
    /// The same angle wrapped to (−180°, 180°].
    pub fn wrapped(self) -> Degrees {
        Degrees(wrap_degrees(self.0))
    }
}

impl Radians {
    pub fn to_degrees(self) -> Degrees {
        Degrees(self.0.to_degrees())
    }
}

/// Wraps an angle difference in degrees to (−180, 180], so that 359° and −1°
/// are the same error.
pub fn wrap_degrees(d: f64) -> f64 {
    let w = d - 360.0 * (d / 360.0).round();
    if w <= -180.0 { w + 360.0 } else { w }
}

/// Wraps an angle difference in radians to (−π, π].
pub fn wrap_radians(d: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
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
    pub fn new(x: f64, y: f64, z: f64) -> Self {
        Self(Vector3::new(x, y, z))
    }
}

impl TrunkVector {
    pub fn new(x: f64, y: f64, z: f64) -> Self {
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

    proptest! {
        #[test]
        fn wrapped_is_congruent_and_in_range(d in -1.0e4f64..1.0e4) {
            let w = wrap_degrees(d);
            prop_assert!(w > -180.0 && w <= 180.0);
            let k = (d - w) / 360.0;
            prop_assert!((k - k.round()).abs() < 1e-9);
        }
    }
}
