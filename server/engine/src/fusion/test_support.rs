//! Training data for the fusion tests.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::stats::FusionTrainingSet;
use super::types::MAX_SENSORS;
use crate::units::TrunkAngles;

/// A training set of `n` sensors measuring `truth` with gains, plus an
/// identity rotation per sensor.
pub(super) fn synthetic(n: usize, gains: &[f64], groups: u32, seed: u64) -> FusionTrainingSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut set = FusionTrainingSet::new(n, false).unwrap();
    for g in 0..groups {
        for t in 0..400 {
            let s = (t as f64 * 0.02 + g as f64).sin();
            let (p, r) = (35.0 * s, -30.0 * (t as f64 * 0.013).cos());
            let mut angles = [[0.0; 2]; MAX_SENSORS];
            for k in 0..n {
                angles[k] = [
                    gains[k] * p + rng.random_range(-0.5..0.5),
                    gains[k] * r + rng.random_range(-0.5..0.5),
                ];
            }
            set.push(
                g,
                &angles,
                [0.0, 0.0],
                &[[0.0; 2]; MAX_SENSORS],
                TrunkAngles::new(p, r),
            );
        }
    }
    set
}
