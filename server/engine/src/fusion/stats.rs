//! The feature vector of a training row, `z = [1, P_1..P_n, R_1..R_n, ρ_P,
//! ρ_R]` — and, in calibrations that may use per-sensor rates, each sensor's
//! own smoothed rates appended, `[.., ρP_1..ρP_n, ρR_1..ρR_n]` — and the
//! sufficient statistics of many rows ([`GramStats`]), from which every model
//! is fitted without touching the rows again. Appending keeps every earlier
//! feature at its index, so a document without per-sensor rates (dim
//! `2n + 3`) is read exactly as before.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::types::{Axis, FusionError, MAX_SENSORS, PerAxis};
use crate::units::TrunkAngles;

/// Index arithmetic of the feature vector `[1, P.., R.., ρ_P, ρ_R
/// (, ρP.., ρR..)]`.
#[derive(Clone, Copy, Debug)]
pub(super) struct Layout {
    pub(super) n: usize,
    /// Whether each sensor's own rates are features.
    pub(super) sensor_rates: bool,
}

impl Layout {
    /// The layout of statistics of dimension `dim` for `n` sensors (`None`:
    /// neither layout).
    pub(super) fn of(n: usize, dim: usize) -> Option<Layout> {
        [false, true]
            .into_iter()
            .map(|sensor_rates| Layout { n, sensor_rates })
            .find(|l| l.dim() == dim)
    }
    pub(super) fn dim(self) -> usize {
        if self.sensor_rates {
            4 * self.n + 3
        } else {
            2 * self.n + 3
        }
    }
    /// Sensor k's own smoothed rate about `axis` (per-sensor layouts only).
    pub(super) fn sensor_rate(self, axis: Axis, k: usize) -> usize {
        debug_assert!(self.sensor_rates);
        3 + 2 * self.n + axis as usize * self.n + k
    }
    pub(super) fn angle(self, axis: Axis, k: usize) -> usize {
        1 + axis as usize * self.n + k
    }
    pub(super) fn rate(self, axis: Axis) -> usize {
        1 + 2 * self.n + axis as usize
    }
}

/// `XᵀX`, `Xᵀy` (per axis), `yᵀy` and the row count of some training rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GramStats {
    pub rows: usize,
    pub dim: usize,
    /// Row-major `dim × dim`.
    pub xtx: Vec<f64>,
    pub xty: PerAxis<Vec<f64>>,
    pub yty: PerAxis<f64>,
}

impl GramStats {
    fn zeros(dim: usize) -> Self {
        GramStats {
            rows: 0,
            dim,
            xtx: vec![0.0; dim * dim],
            xty: PerAxis {
                pitch: vec![0.0; dim],
                roll: vec![0.0; dim],
            },
            yty: PerAxis::default(),
        }
    }

    fn push(&mut self, z: &[f64], y: PerAxis<f64>) {
        let d = self.dim;
        self.rows += 1;
        for i in 0..d {
            let zi = z[i];
            if zi == 0.0 {
                continue;
            }
            let row = &mut self.xtx[i * d..(i + 1) * d];
            for (cell, &zj) in row.iter_mut().zip(z) {
                *cell += zi * zj;
            }
            self.xty.pitch[i] += zi * y.pitch;
            self.xty.roll[i] += zi * y.roll;
        }
        self.yty.pitch += y.pitch * y.pitch;
        self.yty.roll += y.roll * y.roll;
    }

    pub(super) fn combine(&self, other: &GramStats, sign: f64) -> GramStats {
        let mut out = self.clone();
        out.rows = if sign > 0.0 {
            self.rows + other.rows
        } else {
            self.rows - other.rows
        };
        for (a, b) in out.xtx.iter_mut().zip(&other.xtx) {
            *a += sign * b;
        }
        for axis in Axis::BOTH {
            let (dst, src) = match axis {
                Axis::Pitch => (&mut out.xty.pitch, &other.xty.pitch),
                Axis::Roll => (&mut out.xty.roll, &other.xty.roll),
            };
            for (a, b) in dst.iter_mut().zip(src) {
                *a += sign * b;
            }
        }
        out.yty.pitch += sign * other.yty.pitch;
        out.yty.roll += sign * other.yty.roll;
        out
    }

    pub(super) fn sub_matrix(&self, idx: &[usize]) -> DMatrix<f64> {
        DMatrix::from_fn(idx.len(), idx.len(), |i, j| {
            self.xtx[idx[i] * self.dim + idx[j]]
        })
    }

    pub(super) fn sub_vector(&self, axis: Axis, idx: &[usize]) -> DVector<f64> {
        let v = self.xty.get(axis);
        DVector::from_iterator(idx.len(), idx.iter().map(|&i| v[i]))
    }

    /// `Σ (y − Xβ)²` over these rows, for coefficients `beta` on features `idx`.
    pub(super) fn sse(&self, axis: Axis, idx: &[usize], beta: &DVector<f64>) -> f64 {
        let g = self.sub_matrix(idx);
        let c = self.sub_vector(axis, idx);
        (self.yty.get(axis) - 2.0 * beta.dot(&c) + beta.dot(&(g * beta))).max(0.0)
    }
}

/// Builds the feature vector of one row.
fn features(
    layout: Layout,
    angles: &[[f64; 2]; MAX_SENSORS],
    rate: [f64; 2],
    sensor_rates: &[[f64; 2]; MAX_SENSORS],
    out: &mut Vec<f64>,
) {
    out.clear();
    out.resize(layout.dim(), 0.0);
    out[0] = 1.0;
    for k in 0..layout.n {
        out[layout.angle(Axis::Pitch, k)] = angles[k][0];
        out[layout.angle(Axis::Roll, k)] = angles[k][1];
    }
    out[layout.rate(Axis::Pitch)] = rate[0];
    out[layout.rate(Axis::Roll)] = rate[1];
    if layout.sensor_rates {
        for (k, r) in sensor_rates.iter().enumerate().take(layout.n) {
            out[layout.sensor_rate(Axis::Pitch, k)] = r[0];
            out[layout.sensor_rate(Axis::Roll, k)] = r[1];
        }
    }
}

/// The fusion training rows, kept only as statistics per CV group.
#[derive(Clone, Debug)]
pub(crate) struct FusionTrainingSet {
    pub(super) layout: Layout,
    pub(super) groups: BTreeMap<u32, GramStats>,
    scratch: Vec<f64>,
}

impl FusionTrainingSet {
    /// `sensor_rates`: whether each sensor's own rates are features (they
    /// enlarge the stored statistics, so only searches that use them do).
    pub(crate) fn new(sensors: usize, sensor_rates: bool) -> Result<Self, FusionError> {
        if sensors == 0 || sensors > MAX_SENSORS {
            return Err(FusionError::TooManySensors(sensors));
        }
        Ok(FusionTrainingSet {
            layout: Layout {
                n: sensors,
                sensor_rates,
            },
            groups: BTreeMap::new(),
            scratch: Vec::new(),
        })
    }

    /// Adds one row: every sensor's (pitch, roll) in degrees, the stream's
    /// mean rate and each sensor's own rates, and the reference; `group` is
    /// its CV fold.
    pub(crate) fn push(
        &mut self,
        group: u32,
        angles: &[[f64; 2]; MAX_SENSORS],
        rate: [f64; 2],
        sensor_rates: &[[f64; 2]; MAX_SENSORS],
        reference: TrunkAngles,
    ) {
        features(self.layout, angles, rate, sensor_rates, &mut self.scratch);
        let dim = self.layout.dim();
        self.groups
            .entry(group)
            .or_insert_with(|| GramStats::zeros(dim))
            .push(
                &self.scratch,
                PerAxis {
                    pitch: reference.pitch.0,
                    roll: reference.roll.0,
                },
            );
    }

    pub(crate) fn rows(&self) -> usize {
        self.groups.values().map(|g| g.rows).sum()
    }

    pub(crate) fn total(&self) -> GramStats {
        let mut t = GramStats::zeros(self.layout.dim());
        for g in self.groups.values() {
            t = t.combine(g, 1.0);
        }
        t
    }
}
