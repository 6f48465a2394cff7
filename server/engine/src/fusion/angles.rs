//! Eqs. (5)–(7) for every sensor of a frame: rotate each reading onto the
//! trunk and convert it to pitch and roll, leaving out unusable readings.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::types::{MAX_SENSORS, SensorMask};
use crate::fastmath::{BATCH, atan2_batch};

/// What to do with a frame's readings before fusing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct UsableRange {
    /// A reading whose length lies outside `[min_g, max_g]` is left out: it
    /// is dominated by something other than gravity (or broken).
    pub min_g: f64,
    pub max_g: f64,
}

impl Default for UsableRange {
    fn default() -> Self {
        UsableRange {
            min_g: 0.5,
            max_g: 1.5,
        }
    }
}

/// Rotates and converts each sensor (eqs. 5–7), leaving out readings that
/// are missing, non-finite or too far from 1 g; angles in degrees (the
/// tests' form of [`sensor_angles_into`]).
#[cfg(test)]
pub(crate) fn sensor_angles(
    rotations: &[Matrix3<f64>],
    usable: UsableRange,
    readings: &[Vector3<f64>],
) -> (SensorMask, [[f64; 2]; MAX_SENSORS]) {
    let mut angles = [[0.0; 2]; MAX_SENSORS];
    let mask = sensor_angles_into(rotations, usable, readings, &mut angles);
    (mask, angles)
}

/// [`sensor_angles`] into `angles`, which must be all zeros on entry (the
/// entries of unusable sensors stay so).
///
/// Eq. (5) `a = R · a_raw` per sensor, then eq. (7)
/// `pitch = atan2(−a_x, √(a_y² + a_z²))` and eq. (6) `roll = atan2(−a_y, a_z)`
/// of up to eight sensors at a time in one [`atan2_batch`] (lanes `2k` and
/// `2k + 1`), which evaluates them together in vectorised stages; the angles
/// are those of `inclination::{pitch_of, roll_of}`.
pub(super) fn sensor_angles_into(
    rotations: &[Matrix3<f64>],
    usable: UsableRange,
    readings: &[Vector3<f64>],
    angles: &mut [[f64; 2]; MAX_SENSORS],
) -> SensorMask {
    const PER_BATCH: usize = BATCH / 2;
    let (lo, hi) = (usable.min_g * usable.min_g, usable.max_g * usable.max_g);
    let mut mask = 0u16;
    for (batch, ((rotations, readings), angles)) in rotations
        .chunks(PER_BATCH)
        .zip(readings.chunks(PER_BATCH))
        .zip(angles.chunks_mut(PER_BATCH))
        .enumerate()
    {
        // atan2(0, 1) = 0 in the lanes of unusable sensors.
        let (mut y, mut x) = ([0.0; BATCH], [1.0; BATCH]);
        let mut usable_here = 0u16;
        for (k, (r, a)) in rotations.iter().zip(readings).enumerate() {
            let norm2 = a.norm_squared();
            // NaN fails both comparisons.
            if norm2 >= lo && norm2 <= hi {
                usable_here |= 1 << k;
                let v = r * a;
                let lanes = 2 * k..2 * k + 2;
                y[lanes.clone()].copy_from_slice(&[-v.x, -v.y]);
                x[lanes].copy_from_slice(&[(v.y * v.y + v.z * v.z).sqrt(), v.z]);
            }
        }
        let mut rad = [0.0; BATCH];
        atan2_batch(&y, &x, &mut rad);
        for k in SensorMask(usable_here).indices() {
            angles[k] = [rad[2 * k].to_degrees(), rad[2 * k + 1].to_degrees()];
        }
        mask |= usable_here << (batch * PER_BATCH);
    }
    SensorMask(mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The batched eqs. (5)–(7) of run-time fusion against the standard
    /// library's `atan2` (within 1e-12°, far inside the 1e-9° the fused
    /// output may move) and bit for bit against `inclination`'s scalar
    /// functions, over random rotations, dropouts and the `a_y = a_z = 0`
    /// corner where roll falls back to `std`.
    #[test]
    fn sensor_angles_match_std_inclination() {
        use crate::inclination::{pitch_of, roll_of};
        use crate::rotation::EulerAngles;
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let tau = std::f64::consts::TAU;
        for n in [1, 6, 7, 12, MAX_SENSORS] {
            for _ in 0..2000 {
                let (rotations, readings): (Vec<Matrix3<f64>>, Vec<Vector3<f64>>) = (0..n)
                    .map(|_| {
                        let e = [0; 3].map(|_| rng.random_range(0.0..tau));
                        let r = EulerAngles::new(e[0], e[1], e[2]).matrix();
                        match rng.random_range(0..10) {
                            0 => (r, Vector3::new(f64::NAN, 0.0, 1.0)),
                            1 => (r, Vector3::new(0.0, 0.0, 2.0)),
                            // Along the trunk's x axis: a_y = a_z = 0 exactly.
                            2 => (Matrix3::identity(), Vector3::new(-1.0, -0.0, 0.0)),
                            _ => {
                                let a = [0; 3].map(|_| rng.random_range(-1.0..1.0));
                                (r, Vector3::from(a).normalize())
                            }
                        }
                    })
                    .unzip();
                let (mask, angles) = sensor_angles(&rotations, UsableRange::default(), &readings);
                for (k, (r, a)) in rotations.iter().zip(&readings).enumerate() {
                    let norm2 = a.norm_squared();
                    assert_eq!(mask.contains(k), (0.25..=2.25).contains(&norm2));
                    if !mask.contains(k) {
                        assert_eq!(angles[k], [0.0; 2]);
                        continue;
                    }
                    let v = r * a;
                    let fast = [pitch_of(&v).to_degrees(), roll_of(&v).to_degrees()];
                    assert_eq!(angles[k].map(f64::to_bits), fast.map(f64::to_bits));
                    let h = (v.y * v.y + v.z * v.z).sqrt();
                    let exact = [(-v.x).atan2(h).to_degrees(), (-v.y).atan2(v.z).to_degrees()];
                    for c in 0..2 {
                        assert!(
                            (angles[k][c] - exact[c]).abs() < 1e-12,
                            "{angles:?} {exact:?}"
                        );
                    }
                }
            }
        }
    }
}
