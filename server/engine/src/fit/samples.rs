//! One sensor's training data, column by column.

use nalgebra::Vector3;

use crate::fastmath::sin_cos_slices;
use crate::inclination::Inclination;

/// The training data of one sensor: normalised readings and reference angles,
/// column by column (the passes over them are vectorised loops).
#[derive(Clone, Debug, Default)]
pub struct RotationSamples {
    /// The unit reading `â = a / |a|`.
    pub(super) dx: Vec<f64>,
    pub(super) dy: Vec<f64>,
    pub(super) dz: Vec<f64>,
    /// The reference pitch and roll, radians.
    pub(super) pitch: Vec<f64>,
    pub(super) roll: Vec<f64>,
    /// The reference up-vector `u = (−sin p, −sin r cos p, cos r cos p)` (the
    /// inverse of eqs. 6–7, as `inclination::up_vector`): the Wahba start's
    /// target, computed once here rather than in every fit.
    pub(super) ux: Vec<f64>,
    pub(super) uy: Vec<f64>,
    pub(super) uz: Vec<f64>,
}

impl RotationSamples {
    /// Keeps the pairs whose reading is finite and non-zero; pitch and roll
    /// of a vector do not depend on its length, so readings are normalised.
    pub fn new(readings: impl IntoIterator<Item = (Vector3<f64>, Inclination)>) -> Self {
        let mut s = Self::default();
        for (a, target) in readings {
            let n = a.norm();
            if n.is_finite() && n > 1e-9 {
                let d = a / n;
                s.dx.push(d.x);
                s.dy.push(d.y);
                s.dz.push(d.z);
                s.pitch.push(target.pitch.0);
                s.roll.push(target.roll.0);
            }
        }
        let len = s.len();
        let (mut sin_p, mut cos_p) = (vec![0.0; len], vec![0.0; len]);
        let (mut sin_r, mut cos_r) = (vec![0.0; len], vec![0.0; len]);
        sin_cos_slices(&s.pitch, &mut sin_p, &mut cos_p);
        sin_cos_slices(&s.roll, &mut sin_r, &mut cos_r);
        s.ux = sin_p.iter().map(|sp| -sp).collect();
        s.uy = sin_r.iter().zip(&cos_p).map(|(sr, cp)| -sr * cp).collect();
        s.uz = cos_r.iter().zip(&cos_p).map(|(cr, cp)| cr * cp).collect();
        s
    }

    pub fn len(&self) -> usize {
        self.dx.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dx.is_empty()
    }

    /// Every `stride`-th row, as a sample of its own.
    pub(super) fn every(&self, stride: usize) -> RotationSamples {
        let pick = |v: &Vec<f64>| v.chunks(stride).map(|c| c[0]).collect();
        RotationSamples {
            dx: pick(&self.dx),
            dy: pick(&self.dy),
            dz: pick(&self.dz),
            pitch: pick(&self.pitch),
            roll: pick(&self.roll),
            ux: pick(&self.ux),
            uy: pick(&self.uy),
            uz: pick(&self.uz),
        }
    }
}
