//! Training data for the rotation-fit tests.

use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::samples::RotationSamples;
use crate::inclination::{Inclination, up_vector};
use crate::units::Degrees;

/// Readings that a sensor mounted with `truth` (trunk ← sensor) reports
/// for a set of trunk postures, optionally with angle noise.
pub(super) fn samples_for(
    truth: &Rotation3<f64>,
    postures: &[(f64, f64)],
    noise_deg: f64,
    seed: u64,
) -> RotationSamples {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    RotationSamples::new(postures.iter().map(|&(p, r)| {
        let target = Inclination {
            pitch: Degrees(p).to_radians(),
            roll: Degrees(r).to_radians(),
        };
        let jitter = Inclination {
            pitch: Degrees(p + noise_deg * rng.random_range(-1.0..1.0)).to_radians(),
            roll: Degrees(r + noise_deg * rng.random_range(-1.0..1.0)).to_radians(),
        };
        let u = up_vector(jitter).0;
        (truth.inverse() * u * 0.98, target)
    }))
}

pub(super) fn protocol_postures() -> Vec<(f64, f64)> {
    let mut v = Vec::new();
    for k in 0..200 {
        let s = (k as f64 / 200.0 * std::f64::consts::TAU).sin();
        v.push((35.0 * s, 0.0));
        v.push((0.0, -40.0 * s));
        v.push((10.0 * s, 12.0 * s));
    }
    v
}

pub(super) fn random_rotation(seed: u64) -> Rotation3<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    Rotation3::new(axis.normalize() * rng.random_range(0.0..std::f64::consts::PI))
}
