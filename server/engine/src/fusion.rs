//! Fusing the calibrated sensors into one trunk pitch and roll (paper §2.3,
//! eqs. 8–9), and a gain-corrected model that goes beyond the paper.
//!
//! Every model is linear in per-row features, so each is fitted from the
//! sufficient statistics `XᵀX`, `Xᵀy`, `yᵀy` of the training rows
//! ([`GramStats`]) — per cross-validation fold, per sensor subset — without
//! touching the rows again. The feature vector of a row is
//! `z = [1, P_1..P_n, R_1..R_n, ρ_P, ρ_R]`: intercept, each sensor's pitch and
//! roll (degrees, after its rotation), and the smoothed angular rates
//! (degrees/second) of the sensors ([`StreamState`]).
//!
//! Models (pitch and roll fitted separately):
//! - **weighted** (eq. 8): `ā = Σ w_k a_k / Σ w_k`, `w ∈ [0,1]`. Dividing by the
//!   sum makes only the normalised weights matter, so this is least squares
//!   over the simplex: a convex QP, solved to its exact optimum by an
//!   active-set method ([`simplex_least_squares`]).
//! - **townsend** (eq. 9): the effective weight of sensor k is
//!   `Π_{i≠k} σ_i² / Σ_i Π_{j≠i} σ_j²`, which equals `(1/σ_k²) / Σ_i 1/σ_i²`
//!   when no σ is zero: inverse-variance weights. With σ ∈ [−1, 1] these reach
//!   every point of the open simplex (and its vertices), so the Townsend
//!   least-squares optimum *is* the weighted optimum (approached in the
//!   limit where a weight is zero) — which is why the paper's Table 3 columns
//!   coincide. We fit it exactly by mapping the optimal weights to σ.
//! - **gain**: `ā = c + Σ β_k a_k [+ Σ γ_k b_k] [+ δ ρ_a]` with weights free in
//!   sum (a per-sensor gain: soft tissue tilts less or more than the trunk, an
//!   error no rotation and no weights summing to one can undo — paper §3.1 and
//!   §4), an offset, optional cross-terms from the other axis (tissue couples
//!   pitch and roll) and an optional rate term (tissue lags the trunk:
//!   `a_k(t) ≈ g·θ(t − τ) ≈ g(θ − τθ̇)`). It is ridge-regularised *toward the
//!   weighted solution* (`c = 0, β = w*, γ = 0, δ = 0`): an infinite penalty
//!   gives back exactly the paper's model, so the family nests it. The terms
//!   and the penalty are chosen by leave-one-group-out cross-validation
//!   (groups = trials, or holds for a one-trial goniometer session), so a
//!   five-posture calibration cannot buy a low training error with overfit
//!   gains: when nothing generalises, the penalty goes to infinity.

use std::collections::{BTreeMap, HashMap};
use std::ops::Deref;
use std::sync::{Arc, Mutex};

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::fastmath::{BATCH, atan2_batch};
use super::units::{TrunkAngles, wrap_degrees};

/// Most sensors a calibration may have (the sensor mask is a `u16`).
pub const MAX_SENSORS: usize = 16;
/// Up to this many sensors, the optimal fusion for every subset is
/// precomputed when a [`Fuser`] is built (1023 subsets); above it, subsets are
/// solved on first use and cached.
pub const SUBSET_TABLE_MAX_SENSORS: usize = 10;

/// Time constant of the rate smoother, seconds.
pub const RATE_TAU_S: f64 = 0.1;
/// A sensor unseen for longer than this loses its rate history.
pub const MAX_GAP_S: f64 = 0.25;
/// Frames closer in time than this count as simultaneous for the rate (as
/// equal times do): no accelerometer samples at a megahertz, and over a
/// subnormal step 1/dt overflows and the rate, then the fused angle, would
/// be infinite (found by `api::decode_fuzz`).
pub const MIN_RATE_STEP_S: f64 = 1e-6;

/// Which fusion model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FusionKind {
    Weighted,
    Townsend,
    Gain,
}

impl FusionKind {
    pub const ALL: [FusionKind; 3] = [FusionKind::Weighted, FusionKind::Townsend, FusionKind::Gain];

    pub fn name(self) -> &'static str {
        match self {
            FusionKind::Weighted => "weighted",
            FusionKind::Townsend => "townsend",
            FusionKind::Gain => "gain",
        }
    }

    pub fn parse(s: &str) -> Option<FusionKind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Pitch (0) or roll (1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    Pitch = 0,
    Roll = 1,
}

impl Axis {
    pub const BOTH: [Axis; 2] = [Axis::Pitch, Axis::Roll];
    fn other(self) -> Axis {
        match self {
            Axis::Pitch => Axis::Roll,
            Axis::Roll => Axis::Pitch,
        }
    }
}

/// A value per axis.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PerAxis<T> {
    pub pitch: T,
    pub roll: T,
}

impl<T> PerAxis<T> {
    pub fn get(&self, axis: Axis) -> &T {
        match axis {
            Axis::Pitch => &self.pitch,
            Axis::Roll => &self.roll,
        }
    }
    fn from_fn(mut f: impl FnMut(Axis) -> T) -> Self {
        PerAxis {
            pitch: f(Axis::Pitch),
            roll: f(Axis::Roll),
        }
    }
    fn try_from_fn<E>(mut f: impl FnMut(Axis) -> Result<T, E>) -> Result<Self, E> {
        Ok(PerAxis {
            pitch: f(Axis::Pitch)?,
            roll: f(Axis::Roll)?,
        })
    }
}

/// Which sensors a frame used: bit k = sensor k.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SensorMask(pub u16);

impl SensorMask {
    pub fn all(n: usize) -> Self {
        SensorMask(((1u32 << n) - 1) as u16)
    }
    pub fn contains(self, k: usize) -> bool {
        self.0 & (1 << k) != 0
    }
    pub fn count(self) -> usize {
        self.0.count_ones() as usize
    }
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    pub fn indices(self) -> impl Iterator<Item = usize> {
        MaskIndices(self.0)
    }
}

/// The set bits of a mask, lowest first.
struct MaskIndices(u16);

impl Iterator for MaskIndices {
    type Item = usize;

    #[inline]
    fn next(&mut self) -> Option<usize> {
        if self.0 == 0 {
            return None;
        }
        let k = self.0.trailing_zeros() as usize;
        self.0 &= self.0 - 1;
        Some(k)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    #[error("{0} sensors: at most {MAX_SENSORS} are supported")]
    TooManySensors(usize),
    #[error("no training row has every sensor present with a known reference")]
    NoRows,
    #[error("the weight problem did not converge (degenerate training data)")]
    QpDidNotConverge,
    #[error("the calibration's fusion parameters are inconsistent: {0}")]
    Inconsistent(String),
}

// ---------------------------------------------------------------------------
// Features and sufficient statistics

/// Index arithmetic of the feature vector `[1, P.., R.., ρ_P, ρ_R]`.
#[derive(Clone, Copy, Debug)]
struct Layout {
    n: usize,
}

impl Layout {
    fn dim(self) -> usize {
        2 * self.n + 3
    }
    fn angle(self, axis: Axis, k: usize) -> usize {
        1 + axis as usize * self.n + k
    }
    fn rate(self, axis: Axis) -> usize {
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

    fn combine(&self, other: &GramStats, sign: f64) -> GramStats {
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

    fn sub_matrix(&self, idx: &[usize]) -> DMatrix<f64> {
        DMatrix::from_fn(idx.len(), idx.len(), |i, j| {
            self.xtx[idx[i] * self.dim + idx[j]]
        })
    }

    fn sub_vector(&self, axis: Axis, idx: &[usize]) -> DVector<f64> {
        let v = self.xty.get(axis);
        DVector::from_iterator(idx.len(), idx.iter().map(|&i| v[i]))
    }

    /// `Σ (y − Xβ)²` over these rows, for coefficients `beta` on features `idx`.
    fn sse(&self, axis: Axis, idx: &[usize], beta: &DVector<f64>) -> f64 {
        let g = self.sub_matrix(idx);
        let c = self.sub_vector(axis, idx);
        (self.yty.get(axis) - 2.0 * beta.dot(&c) + beta.dot(&(g * beta))).max(0.0)
    }
}

/// Per-stream history for the rate features: each sensor's last angles and
/// smoothed rates. A sensor seen for the first time, or after a gap longer
/// than [`MAX_GAP_S`], starts with no history and contributes no rate; a
/// frame where no sensor has history has rate 0, so the gain model falls back
/// to its static terms.
#[derive(Clone, Debug)]
pub struct StreamState {
    last_t: [f64; MAX_SENSORS],
    prev: [[f64; 2]; MAX_SENSORS],
    rate: [[f64; 2]; MAX_SENSORS],
    has_history: [bool; MAX_SENSORS],
    seen: [bool; MAX_SENSORS],
}

impl Default for StreamState {
    fn default() -> Self {
        StreamState {
            last_t: [f64::NEG_INFINITY; MAX_SENSORS],
            prev: [[0.0; 2]; MAX_SENSORS],
            rate: [[0.0; 2]; MAX_SENSORS],
            has_history: [false; MAX_SENSORS],
            seen: [false; MAX_SENSORS],
        }
    }
}

impl StreamState {
    /// Feeds one frame's sensor angles (degrees; only sensors in `mask` are
    /// read) and returns the mean smoothed rate (pitch, roll) in degrees/s.
    pub fn update(
        &mut self,
        t: f64,
        mask: SensorMask,
        angles: &[[f64; 2]; MAX_SENSORS],
    ) -> [f64; 2] {
        let mut sum = [0.0; 2];
        let mut count = 0usize;
        // The smoother's step for the last `dt` seen: the sensors of a frame
        // nearly always share it, so it costs two divisions per frame.
        let mut step = (f64::NAN, 0.0, 0.0);
        for k in mask.indices() {
            let a = angles[k];
            let dt = t - self.last_t[k];
            if self.seen[k] && (MIN_RATE_STEP_S..=MAX_GAP_S).contains(&dt) {
                if dt != step.0 {
                    step = (dt, dt / (RATE_TAU_S + dt), 1.0 / dt);
                }
                let (_, alpha, inv_dt) = step;
                for (c, &ac) in a.iter().enumerate() {
                    let inst = wrap_degrees(ac - self.prev[k][c]) * inv_dt;
                    self.rate[k][c] += alpha * (inst - self.rate[k][c]);
                }
                self.has_history[k] = true;
            } else if !(self.seen[k] && (0.0..MIN_RATE_STEP_S).contains(&dt)) {
                // First sight, a gap, or time going backwards: start over.
                self.rate[k] = [0.0; 2];
                self.has_history[k] = false;
            }
            self.seen[k] = true;
            self.prev[k] = a;
            self.last_t[k] = t;
            if self.has_history[k] {
                sum[0] += self.rate[k][0];
                sum[1] += self.rate[k][1];
                count += 1;
            }
        }
        if count == 0 {
            [0.0; 2]
        } else {
            [sum[0] / count as f64, sum[1] / count as f64]
        }
    }
}

/// Builds the feature vector of one row.
fn features(layout: Layout, angles: &[[f64; 2]; MAX_SENSORS], rate: [f64; 2], out: &mut Vec<f64>) {
    out.clear();
    out.resize(layout.dim(), 0.0);
    out[0] = 1.0;
    for k in 0..layout.n {
        out[layout.angle(Axis::Pitch, k)] = angles[k][0];
        out[layout.angle(Axis::Roll, k)] = angles[k][1];
    }
    out[layout.rate(Axis::Pitch)] = rate[0];
    out[layout.rate(Axis::Roll)] = rate[1];
}

/// The fusion training rows, kept only as statistics per CV group.
#[derive(Clone, Debug)]
pub struct FusionTrainingSet {
    layout: Layout,
    groups: BTreeMap<u32, GramStats>,
    scratch: Vec<f64>,
}

impl FusionTrainingSet {
    pub fn new(sensors: usize) -> Result<Self, FusionError> {
        if sensors == 0 || sensors > MAX_SENSORS {
            return Err(FusionError::TooManySensors(sensors));
        }
        Ok(FusionTrainingSet {
            layout: Layout { n: sensors },
            groups: BTreeMap::new(),
            scratch: Vec::new(),
        })
    }

    /// Adds one row: every sensor's (pitch, roll) in degrees, the stream's
    /// rate features, and the reference; `group` is its CV fold.
    pub fn push(
        &mut self,
        group: u32,
        angles: &[[f64; 2]; MAX_SENSORS],
        rate: [f64; 2],
        reference: TrunkAngles,
    ) {
        features(self.layout, angles, rate, &mut self.scratch);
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

    pub fn rows(&self) -> usize {
        self.groups.values().map(|g| g.rows).sum()
    }

    pub fn group_count(&self) -> usize {
        self.groups.len()
    }

    fn total(&self) -> GramStats {
        let mut t = GramStats::zeros(self.layout.dim());
        for g in self.groups.values() {
            t = t.combine(g, 1.0);
        }
        t
    }
}

// ---------------------------------------------------------------------------
// Weighted average: least squares over the simplex

/// The exact minimiser of `wᵀGw − 2cᵀw` subject to `w ≥ 0`, `Σw = 1`: a
/// primal active-set method (Nocedal & Wright, Algorithm 16.3), finite and
/// exact at a KKT point. A ridge of 1e-12·tr(G)/n keeps the subproblems
/// nonsingular when sensors are identical (any split of their weight is then
/// optimal anyway).
pub fn simplex_least_squares(
    g: &DMatrix<f64>,
    c: &DVector<f64>,
) -> Result<DVector<f64>, FusionError> {
    let n = c.len();
    assert!(n > 0 && g.nrows() == n && g.ncols() == n);
    let scale = (g.trace() / n as f64).abs().max(1e-300);
    let h = g + DMatrix::identity(n, n) * (1e-12 * scale);
    // Start at the best single sensor (a vertex: feasible).
    let start = (0..n)
        .min_by(|&i, &j| (h[(i, i)] - 2.0 * c[i]).total_cmp(&(h[(j, j)] - 2.0 * c[j])))
        .expect("n > 0");
    let mut w = DVector::zeros(n);
    w[start] = 1.0;
    let mut free = vec![false; n];
    free[start] = true;
    let tol = 1e-12 * (scale + c.amax());
    for _ in 0..(20 * n + 100) {
        let idx: Vec<usize> = (0..n).filter(|&i| free[i]).collect();
        let m = idx.len();
        // KKT system of the equality-constrained subproblem on the free set.
        let mut kkt = DMatrix::zeros(m + 1, m + 1);
        let mut rhs = DVector::zeros(m + 1);
        for (a, &i) in idx.iter().enumerate() {
            for (b, &j) in idx.iter().enumerate() {
                kkt[(a, b)] = h[(i, j)];
            }
            kkt[(a, m)] = 1.0;
            kkt[(m, a)] = 1.0;
            rhs[a] = c[i];
        }
        rhs[m] = 1.0;
        let x = kkt.lu().solve(&rhs).ok_or(FusionError::QpDidNotConverge)?;
        let step: Vec<f64> = idx.iter().enumerate().map(|(a, &i)| x[a] - w[i]).collect();
        if step.iter().all(|s| s.abs() <= 1e-15) {
            // At the subproblem's optimum: check the multipliers of w_j = 0.
            let grad = &h * &w - c;
            let nu = idx.iter().map(|&i| grad[i]).sum::<f64>() / m as f64;
            let worst = (0..n)
                .filter(|&j| !free[j])
                .map(|j| (j, grad[j] - nu))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            match worst {
                Some((j, mu)) if mu < -tol => free[j] = true,
                _ => return Ok(w),
            }
        } else {
            let mut alpha = 1.0;
            let mut blocking = None;
            for (a, &i) in idx.iter().enumerate() {
                if step[a] < 0.0 {
                    let ratio = -w[i] / step[a];
                    if ratio < alpha {
                        alpha = ratio;
                        blocking = Some(i);
                    }
                }
            }
            for (a, &i) in idx.iter().enumerate() {
                w[i] += alpha * step[a];
            }
            if let Some(i) = blocking {
                w[i] = 0.0;
                free[i] = false;
            }
            // Clean rounding so the iterate stays exactly feasible.
            for v in w.iter_mut() {
                if *v < 0.0 {
                    *v = 0.0;
                }
            }
            let s = w.sum();
            w /= s;
        }
    }
    Err(FusionError::QpDidNotConverge)
}

/// Townsend's effective weights, eq. (9), computed literally from σ.
/// With two or more σ equal to zero every product vanishes and the weights
/// are undefined: the result is `None`.
pub fn townsend_weights(sigma: &[f64]) -> Option<Vec<f64>> {
    let n = sigma.len();
    let products: Vec<f64> = (0..n)
        .map(|k| {
            (0..n)
                .filter(|&i| i != k)
                .map(|i| sigma[i] * sigma[i])
                .product()
        })
        .collect();
    let total: f64 = products.iter().sum();
    if total.is_nan() || total <= 0.0 || !total.is_finite() {
        return None;
    }
    Some(products.into_iter().map(|p| p / total).collect())
}

/// The σ ∈ [−1, 1] whose eq. (9) weights equal `w` (normalised, ≥ 0).
/// Positive weights map to `σ_k² ∝ 1/w_k`; a zero weight cannot be reached
/// exactly, so its σ is 1 while the others shrink by 1e-12, leaving it an
/// effective weight below 1e-12.
pub fn townsend_sigma_for(w: &[f64]) -> Vec<f64> {
    let min_pos = w
        .iter()
        .copied()
        .filter(|&v| v > 0.0)
        .fold(f64::INFINITY, f64::min);
    let any_zero = w.iter().any(|&v| v <= 0.0);
    let s = if any_zero { 1e-12 * min_pos } else { min_pos };
    w.iter()
        .map(|&v| if v > 0.0 { (s / v).sqrt() } else { 1.0 })
        .collect()
}

// ---------------------------------------------------------------------------
// Gain-corrected model

/// Which terms the gain model uses besides intercept and own-axis sensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainTerms {
    /// Intercept + one common gain on the weighted average: two parameters,
    /// the model a five-hold goniometer session can support.
    Common,
    /// Intercept + free per-sensor weights.
    Offset,
    /// + the other axis' sensor angles.
    Cross,
    /// + cross-terms + the smoothed rate.
    CrossRate,
}

impl GainTerms {
    const ALL: [GainTerms; 4] = [
        GainTerms::Common,
        GainTerms::Offset,
        GainTerms::Cross,
        GainTerms::CrossRate,
    ];

    fn indices(self, layout: Layout, axis: Axis, mask: SensorMask) -> Vec<usize> {
        let mut idx = vec![0];
        idx.extend(
            mask.indices()
                .filter(|&k| k < layout.n)
                .map(|k| layout.angle(axis, k)),
        );
        if matches!(self, GainTerms::Cross | GainTerms::CrossRate) {
            idx.extend(
                mask.indices()
                    .filter(|&k| k < layout.n)
                    .map(|k| layout.angle(axis.other(), k)),
            );
        }
        if self == GainTerms::CrossRate {
            idx.push(layout.rate(axis));
        }
        idx
    }
}

/// The ridge penalties tried by cross-validation (dimensionless: relative to
/// each feature's mean square), plus "infinite" = the weighted model.
pub const GAIN_LAMBDAS: [f64; 11] = [1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0];

/// Floors on a feature's RMS when scaling its penalty, so that a feature the
/// training data never excites (rates in a goniometer hold, roll in a
/// pitch-only session) stays pinned to its prior instead of going free.
const ANGLE_FLOOR_DEG: f64 = 10.0;
const RATE_FLOOR_DEG_S: f64 = 20.0;

/// One axis of a fitted gain model, on the full sensor set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GainAxis {
    pub terms: GainTerms,
    /// The chosen penalty; `None` means infinite: the weighted model.
    pub lambda: Option<f64>,
    pub intercept_deg: f64,
    /// Per-sensor coefficient on the own-axis angle.
    pub sensor: Vec<f64>,
    /// Per-sensor coefficient on the other axis' angle (zeros without cross).
    pub cross: Vec<f64>,
    /// Coefficient on the smoothed rate, seconds (0 without the rate term).
    pub rate_s: f64,
}

/// The weighted model as coefficients on the `GainTerms::Offset` features
/// (intercept 0, then the weights).
fn weighted_coefs(w: &DVector<f64>) -> DVector<f64> {
    let mut beta = DVector::zeros(1 + w.len());
    for (a, v) in w.iter().enumerate() {
        beta[1 + a] = *v;
    }
    beta
}

/// Weights over the sensors in `mask` (in index order) fitted on `stats`.
fn fit_weights(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    mask: SensorMask,
) -> Result<DVector<f64>, FusionError> {
    let idx: Vec<usize> = mask.indices().map(|k| layout.angle(axis, k)).collect();
    simplex_least_squares(&stats.sub_matrix(&idx), &stats.sub_vector(axis, &idx))
}

/// Ridge fit toward the weighted prior of the model `terms` on the sensors
/// of `mask`; coefficients over `terms.indices(..)` (intercept first, then
/// own-axis sensors in mask order, ...).
fn fit_gain(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    terms: GainTerms,
    mask: SensorMask,
    lambda: f64,
    prior_weights: &DVector<f64>,
) -> Option<DVector<f64>> {
    let idx = terms.indices(layout, axis, mask);
    if terms != GainTerms::Common {
        return fit_ridge(stats, layout, axis, &idx, lambda, prior_weights);
    }
    // ā = c + g · Σ w_k a_k: the coefficients are P θ with θ = (c, g) and
    // P = [e_0, (0, w)]; the ridge pulls θ toward (0, 1).
    let m = idx.len();
    let mut p = DMatrix::zeros(m, 2);
    p[(0, 0)] = 1.0;
    for (a, w) in prior_weights.iter().enumerate() {
        p[(1 + a, 1)] = *w;
    }
    let g = p.transpose() * stats.sub_matrix(&idx) * &p;
    let c = p.transpose() * stats.sub_vector(axis, &idx);
    let rows = stats.rows.max(1) as f64;
    let floors = [rows, rows * ANGLE_FLOOR_DEG * ANGLE_FLOOR_DEG];
    let prior = [0.0, 1.0];
    let mut a = g.clone();
    let mut rhs = c;
    for i in 0..2 {
        let d = lambda * g[(i, i)].max(floors[i]);
        a[(i, i)] += d;
        rhs[i] += d * prior[i];
    }
    let theta = a.cholesky()?.solve(&rhs);
    Some(p * theta)
}

/// Ridge regression toward the weighted prior on features `idx` (intercept
/// first, then own-axis sensors in `mask` order, ...).
fn fit_ridge(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    idx: &[usize],
    lambda: f64,
    prior_weights: &DVector<f64>,
) -> Option<DVector<f64>> {
    let m = idx.len();
    let rows = stats.rows.max(1) as f64;
    let g = stats.sub_matrix(idx);
    let c = stats.sub_vector(axis, idx);
    let mut prior = DVector::zeros(m);
    for (a, v) in prior_weights.iter().enumerate() {
        prior[1 + a] = *v;
    }
    let mut a = g;
    let mut rhs = c;
    for (p, &i) in idx.iter().enumerate() {
        let floor = if i == 0 {
            1.0
        } else if i >= layout.rate(Axis::Pitch) {
            RATE_FLOOR_DEG_S * RATE_FLOOR_DEG_S
        } else {
            ANGLE_FLOOR_DEG * ANGLE_FLOOR_DEG
        };
        let d = lambda * (stats.xtx[i * stats.dim + i]).max(rows * floor);
        a[(p, p)] += d;
        rhs[p] += d * prior[p];
    }
    a.cholesky().map(|ch| ch.solve(&rhs))
}

/// Cross-validated RMSE per axis, degrees.
pub type CvError = PerAxis<f64>;

/// How the cross-validation folds were formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FoldBy {
    Trial,
    Hold,
}

/// All fitted fusions of a calibration, with their cross-validated errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionSet {
    pub sensors: usize,
    /// Eq. (8) weights on the full sensor set, normalised (Σ = 1).
    pub weighted: PerAxis<Vec<f64>>,
    /// Eq. (9) σ on the full sensor set.
    pub townsend: PerAxis<Vec<f64>>,
    /// The gain-corrected model; absent when there were too few groups to
    /// cross-validate it.
    pub gain: Option<PerAxis<GainAxis>>,
    /// Leave-one-group-out RMSE of each model (absent without CV).
    pub cv_rmse_deg: BTreeMap<FusionKind, CvError>,
    pub cv_folds: usize,
    pub fold_by: FoldBy,
    /// The model run-time fusion uses unless asked otherwise.
    pub default: FusionKind,
    /// Training statistics over all rows: lets any sensor subset be refitted.
    pub stats: GramStats,
    /// Sensors taken out of the fusion after training (a module that moved):
    /// their readings are ignored and every model is the optimal one on the
    /// remaining sensors, refitted on `stats`. Absent (0) in ordinary
    /// documents.
    #[serde(default, skip_serializing_if = "mask_is_empty")]
    pub excluded: SensorMask,
}

fn mask_is_empty(m: &SensorMask) -> bool {
    m.is_empty()
}

/// Fits every fusion model on the training set.
pub fn fit_fusions(set: &FusionTrainingSet, fold_by: FoldBy) -> Result<FusionSet, FusionError> {
    let layout = set.layout;
    let n = layout.n;
    if set.rows() == 0 {
        return Err(FusionError::NoRows);
    }
    let total = set.total();
    let full = SensorMask::all(n);
    let weighted = PerAxis::try_from_fn(|axis| fit_weights(&total, layout, axis, full))?;
    let townsend = PerAxis::from_fn(|axis| townsend_sigma_for(weighted.get(axis).as_slice()));

    let mut cv_rmse = BTreeMap::new();
    let mut gain = None;
    let folds = set.group_count();
    if folds >= 2 {
        // Per fold: training statistics and the weighted prior fitted on them.
        let fold_data: Vec<(GramStats, &GramStats, PerAxis<DVector<f64>>)> = set
            .groups
            .values()
            .map(|held| {
                let train = total.combine(held, -1.0);
                let w = PerAxis::try_from_fn(|axis| fit_weights(&train, layout, axis, full))?;
                Ok((train, held, w))
            })
            .collect::<Result<_, FusionError>>()?;
        let rows = total.rows as f64;
        let mut weighted_cv = PerAxis::default();
        let mut townsend_cv = PerAxis::default();
        let mut chosen: PerAxis<(GainTerms, Option<f64>, f64)> =
            PerAxis::default_with(GainTerms::Offset);
        for axis in Axis::BOTH {
            let base_idx = GainTerms::Offset.indices(layout, axis, full);
            let mut sse_w = Vec::with_capacity(folds);
            let mut sse_t = 0.0;
            for (_, held, w) in &fold_data {
                let wa = w.get(axis);
                sse_w.push(held.sse(axis, &base_idx, &weighted_coefs(wa)));
                let eff = townsend_weights(&townsend_sigma_for(wa.as_slice()))
                    .ok_or_else(|| FusionError::Inconsistent("townsend weights".into()))?;
                let eff = DVector::from_vec(eff);
                sse_t += held.sse(axis, &base_idx, &weighted_coefs(&eff));
            }
            let w_rmse = (sse_w.iter().sum::<f64>() / rows).sqrt();
            let t_rmse = (sse_t / rows).sqrt();
            match axis {
                Axis::Pitch => {
                    weighted_cv.pitch = w_rmse;
                    townsend_cv.pitch = t_rmse;
                }
                Axis::Roll => {
                    weighted_cv.roll = w_rmse;
                    townsend_cv.roll = t_rmse;
                }
            }
            // The gain family, from most to least regularised: an infinite
            // penalty (= the weighted model) first, then decreasing λ, and
            // for each λ the fewest terms first.
            let mut candidates: Vec<(GainTerms, Option<f64>, Vec<f64>)> =
                vec![(GainTerms::Offset, None, sse_w.clone())];
            for &lambda in GAIN_LAMBDAS.iter().rev() {
                for terms in GainTerms::ALL {
                    let idx = terms.indices(layout, axis, full);
                    let fold_sse: Option<Vec<f64>> = fold_data
                        .iter()
                        .map(|(train, held, w)| {
                            fit_gain(train, layout, axis, terms, full, lambda, w.get(axis))
                                .map(|beta| held.sse(axis, &idx, &beta))
                        })
                        .collect();
                    if let Some(fold_sse) = fold_sse {
                        candidates.push((terms, Some(lambda), fold_sse));
                    }
                }
            }
            let best = one_standard_error_choice(&candidates, &fold_data, rows);
            match axis {
                Axis::Pitch => chosen.pitch = best,
                Axis::Roll => chosen.roll = best,
            }
        }
        cv_rmse.insert(FusionKind::Weighted, weighted_cv);
        cv_rmse.insert(FusionKind::Townsend, townsend_cv);
        cv_rmse.insert(
            FusionKind::Gain,
            PerAxis {
                pitch: chosen.pitch.2,
                roll: chosen.roll.2,
            },
        );
        gain = Some(PerAxis::try_from_fn(|axis| {
            let (terms, lambda, _) = *chosen.get(axis);
            gain_axis_for(
                &total,
                layout,
                axis,
                full,
                terms,
                lambda,
                weighted.get(axis),
            )
            .ok_or_else(|| FusionError::Inconsistent("gain model is singular".into()))
        })?);
    }
    let score = |k: FusionKind| {
        cv_rmse
            .get(&k)
            .map(|e: &CvError| e.pitch * e.pitch + e.roll * e.roll)
    };
    // Prefer the paper's weighted average unless another model cross-validates
    // strictly better.
    let mut default = FusionKind::Weighted;
    if let Some(base) = score(FusionKind::Weighted) {
        let mut best = base;
        for k in [FusionKind::Gain] {
            if let Some(s) = score(k) {
                if s < best * (1.0 - 1e-9) {
                    best = s;
                    default = k;
                }
            }
        }
    }
    Ok(FusionSet {
        sensors: n,
        weighted: PerAxis {
            pitch: weighted.pitch.as_slice().to_vec(),
            roll: weighted.roll.as_slice().to_vec(),
        },
        townsend,
        gain,
        cv_rmse_deg: cv_rmse,
        cv_folds: if folds >= 2 { folds } else { 0 },
        fold_by,
        default,
        stats: total,
        excluded: SensorMask(0),
    })
}

/// Model choice by cross-validation, conservative on purpose:
/// 1. a candidate is eligible only if it beats the weighted model (always
///    `candidates[0]`) fold by fold: the mean of the paired per-fold MSE
///    differences must exceed their standard error — with five holds, one
///    lucky fold must not replace the paper's model;
/// 2. among the eligible, the one-standard-error rule (Hastie, Tibshirani &
///    Friedman, ESL §7.10): from most to least regularised, the first whose
///    pooled CV MSE is within one standard error of the best.
fn one_standard_error_choice(
    candidates: &[(GainTerms, Option<f64>, Vec<f64>)],
    folds: &[(GramStats, &GramStats, PerAxis<DVector<f64>>)],
    rows: f64,
) -> (GainTerms, Option<f64>, f64) {
    let fold_rows: Vec<f64> = folds
        .iter()
        .map(|(_, held, _)| held.rows.max(1) as f64)
        .collect();
    let k = fold_rows.len() as f64;
    let per_fold =
        |sse: &[f64]| -> Vec<f64> { sse.iter().zip(&fold_rows).map(|(s, r)| s / r).collect() };
    let mean_se = |v: &[f64]| {
        let mean = v.iter().sum::<f64>() / k;
        let var = v.iter().map(|m| (m - mean) * (m - mean)).sum::<f64>() / (k - 1.0).max(1.0);
        (mean, (var / k).sqrt())
    };
    let pooled = |sse: &[f64]| sse.iter().sum::<f64>() / rows;
    let base = per_fold(&candidates[0].2);
    let eligible: Vec<&(GainTerms, Option<f64>, Vec<f64>)> = candidates
        .iter()
        .enumerate()
        .filter(|(i, c)| {
            if *i == 0 {
                return true;
            }
            let diff: Vec<f64> = base
                .iter()
                .zip(per_fold(&c.2))
                .map(|(b, m)| b - m)
                .collect();
            let (mean, se) = mean_se(&diff);
            mean > se
        })
        .map(|(_, c)| c)
        .collect();
    let best = eligible
        .iter()
        .min_by(|a, b| pooled(&a.2).total_cmp(&pooled(&b.2)))
        .expect("the weighted model is always eligible");
    let threshold = pooled(&best.2) + mean_se(&per_fold(&best.2)).1;
    eligible
        .iter()
        .find(|c| pooled(&c.2) <= threshold)
        .map(|c| (c.0, c.1, pooled(&c.2).sqrt()))
        .expect("the best candidate satisfies its own threshold")
}

impl<T: Default> PerAxis<(GainTerms, Option<T>, f64)> {
    fn default_with(terms: GainTerms) -> Self {
        PerAxis {
            pitch: (terms, None, f64::INFINITY),
            roll: (terms, None, f64::INFINITY),
        }
    }
}

/// The gain model on sensor subset `mask`, as full-length coefficients.
fn gain_axis_for(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    mask: SensorMask,
    terms: GainTerms,
    lambda: Option<f64>,
    weights: &DVector<f64>,
) -> Option<GainAxis> {
    let n = layout.n;
    let mut out = GainAxis {
        terms,
        lambda,
        intercept_deg: 0.0,
        sensor: vec![0.0; n],
        cross: vec![0.0; n],
        rate_s: 0.0,
    };
    let present: Vec<usize> = mask.indices().filter(|&k| k < n).collect();
    let Some(lambda) = lambda else {
        for (a, &k) in present.iter().enumerate() {
            out.sensor[k] = weights[a];
        }
        return Some(out);
    };
    let beta = fit_gain(stats, layout, axis, terms, mask, lambda, weights)?;
    out.intercept_deg = beta[0];
    let m = present.len();
    for (a, &k) in present.iter().enumerate() {
        out.sensor[k] = beta[1 + a];
        if matches!(terms, GainTerms::Cross | GainTerms::CrossRate) {
            out.cross[k] = beta[1 + m + a];
        }
    }
    if terms == GainTerms::CrossRate {
        out.rate_s = beta[1 + 2 * m];
    }
    Some(out)
}

// ---------------------------------------------------------------------------
// Run-time fusion

/// Fusion parameters for one sensor subset, all three models, both axes.
#[derive(Clone, Debug)]
struct SubsetParams {
    weighted: [[f64; MAX_SENSORS]; 2],
    townsend: [[f64; MAX_SENSORS]; 2],
    gain: Option<[GainRow; 2]>,
}

#[derive(Clone, Copy, Debug)]
struct GainRow {
    intercept: f64,
    sensor: [f64; MAX_SENSORS],
    cross: [f64; MAX_SENSORS],
    rate: f64,
}

fn to_array(v: &[f64]) -> [f64; MAX_SENSORS] {
    let mut a = [0.0; MAX_SENSORS];
    a[..v.len()].copy_from_slice(v);
    a
}

fn gain_row(g: &GainAxis) -> GainRow {
    GainRow {
        intercept: g.intercept_deg,
        sensor: to_array(&g.sensor),
        cross: to_array(&g.cross),
        rate: g.rate_s,
    }
}

impl FusionSet {
    fn layout(&self) -> Layout {
        Layout { n: self.sensors }
    }

    /// The sensors the fusion may use: all but the excluded ones.
    pub fn active(&self) -> SensorMask {
        SensorMask(SensorMask::all(self.sensors).0 & !self.excluded.0)
    }

    /// The same fusion with `drop` excluded as well: every model refitted on
    /// the remaining sensors from the training statistics (the optimal subset
    /// solution, not renormalised weights). Cross-validated errors describe
    /// the full set and are removed; the default model is kept.
    pub fn without(&self, drop: SensorMask) -> Result<FusionSet, FusionError> {
        self.with_excluded(SensorMask(self.excluded.0 | drop.0))
    }

    /// The same fusion with exactly `excluded` left out (an excluded sensor
    /// can come back): every model refitted from the training statistics,
    /// which hold every sensor, as [`Self::without`] does.
    pub fn with_excluded(&self, excluded: SensorMask) -> Result<FusionSet, FusionError> {
        let n = self.sensors;
        let mut out = self.clone();
        out.excluded = SensorMask(excluded.0 & SensorMask::all(n).0);
        let active = out.active();
        if active.is_empty() {
            return Err(FusionError::Inconsistent(
                "every sensor would be excluded".into(),
            ));
        }
        let layout = self.layout();
        let present: Vec<usize> = active.indices().collect();
        let mut weighted = PerAxis::<Vec<f64>>::default();
        let mut gain = PerAxis::<Option<GainAxis>>::default();
        for axis in Axis::BOTH {
            let w = fit_weights(&self.stats, layout, axis, active)?;
            let mut full = vec![0.0; n];
            for (a, &k) in present.iter().enumerate() {
                full[k] = w[a];
            }
            if let Some(g) = &self.gain {
                let ga = g.get(axis);
                let fitted =
                    gain_axis_for(&self.stats, layout, axis, active, ga.terms, ga.lambda, &w)
                        .ok_or_else(|| {
                            FusionError::Inconsistent("gain subset is singular".into())
                        })?;
                match axis {
                    Axis::Pitch => gain.pitch = Some(fitted),
                    Axis::Roll => gain.roll = Some(fitted),
                }
            }
            match axis {
                Axis::Pitch => weighted.pitch = full,
                Axis::Roll => weighted.roll = full,
            }
        }
        out.townsend = PerAxis {
            pitch: townsend_sigma_for(&weighted.pitch),
            roll: townsend_sigma_for(&weighted.roll),
        };
        out.weighted = weighted;
        out.gain = match (gain.pitch, gain.roll) {
            (Some(pitch), Some(roll)) => Some(PerAxis { pitch, roll }),
            _ => None,
        };
        out.cv_rmse_deg.clear();
        Ok(out)
    }

    /// Optimal parameters of every model for the sensors in `mask` (less the
    /// excluded ones): refitted on the training statistics, not merely
    /// renormalised.
    fn subset_params(&self, mask: SensorMask) -> Result<SubsetParams, FusionError> {
        let layout = self.layout();
        let n = self.sensors;
        let mask = SensorMask(mask.0 & self.active().0);
        if mask.is_empty() {
            return Err(FusionError::Inconsistent(
                "no active sensor in the subset".into(),
            ));
        }
        if mask == SensorMask::all(n) {
            return self.full_params();
        }
        let present: Vec<usize> = mask.indices().filter(|&k| k < n).collect();
        let mut weighted = [[0.0; MAX_SENSORS]; 2];
        let mut townsend = [[0.0; MAX_SENSORS]; 2];
        let mut gain_rows = [None, None];
        for axis in Axis::BOTH {
            let w = fit_weights(&self.stats, layout, axis, mask)?;
            let eff = townsend_weights(&townsend_sigma_for(w.as_slice()))
                .ok_or_else(|| FusionError::Inconsistent("townsend weights".into()))?;
            for (a, &k) in present.iter().enumerate() {
                weighted[axis as usize][k] = w[a];
                townsend[axis as usize][k] = eff[a];
            }
            if let Some(g) = &self.gain {
                let ga = g.get(axis);
                let fitted =
                    gain_axis_for(&self.stats, layout, axis, mask, ga.terms, ga.lambda, &w)
                        .ok_or_else(|| {
                            FusionError::Inconsistent("gain subset is singular".into())
                        })?;
                gain_rows[axis as usize] = Some(gain_row(&fitted));
            }
        }
        Ok(SubsetParams {
            weighted,
            townsend,
            gain: match gain_rows {
                [Some(p), Some(r)] => Some([p, r]),
                _ => None,
            },
        })
    }

    /// The stored full-set parameters, used verbatim.
    fn full_params(&self) -> Result<SubsetParams, FusionError> {
        let n = self.sensors;
        let check = |v: &[f64], what: &str| {
            if v.len() == n && v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(FusionError::Inconsistent(format!(
                    "{what} must have {n} finite values"
                )))
            }
        };
        let mut weighted = [[0.0; MAX_SENSORS]; 2];
        let mut townsend = [[0.0; MAX_SENSORS]; 2];
        for axis in Axis::BOTH {
            let w = self.weighted.get(axis);
            check(w, "weighted weights")?;
            let sum: f64 = w.iter().sum();
            if sum.is_nan() || sum <= 0.0 || w.iter().any(|&x| x < 0.0) {
                return Err(FusionError::Inconsistent(
                    "weights must be ≥ 0 with a positive sum".into(),
                ));
            }
            weighted[axis as usize] = to_array(&w.iter().map(|x| x / sum).collect::<Vec<_>>());
            let s = self.townsend.get(axis);
            check(s, "townsend sigma")?;
            if s.iter().any(|x| x.abs() > 1.0) {
                return Err(FusionError::Inconsistent(
                    "townsend sigma must lie in [-1, 1]".into(),
                ));
            }
            let eff = townsend_weights(s).ok_or_else(|| {
                FusionError::Inconsistent("townsend sigma has two or more zeros".into())
            })?;
            townsend[axis as usize] = to_array(&eff);
        }
        let gain = match &self.gain {
            Some(g) => {
                for axis in Axis::BOTH {
                    let ga = g.get(axis);
                    check(&ga.sensor, "gain sensor coefficients")?;
                    check(&ga.cross, "gain cross coefficients")?;
                }
                Some([gain_row(&g.pitch), gain_row(&g.roll)])
            }
            None => None,
        };
        Ok(SubsetParams {
            weighted,
            townsend,
            gain,
        })
    }
}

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
/// are missing, non-finite or too far from 1 g; angles in degrees.
pub fn sensor_angles(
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
fn sensor_angles_into(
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

/// The fused estimate of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusedFrame {
    /// The sensors that contributed.
    pub used: SensorMask,
    /// Per model (indexed by [`FusionKind`]); `None` = no estimate (no usable
    /// sensor, or the model is not part of this calibration).
    estimates: [Option<TrunkAngles>; 3],
    /// Each usable sensor's own (pitch, roll) after its rotation, degrees.
    pub sensor_angles: [[f64; 2]; MAX_SENSORS],
}

impl FusedFrame {
    /// No sensor, no estimate.
    const NONE: FusedFrame = FusedFrame {
        used: SensorMask(0),
        estimates: [None; 3],
        sensor_angles: [[0.0; 2]; MAX_SENSORS],
    };

    pub fn estimate(&self, kind: FusionKind) -> Option<TrunkAngles> {
        self.estimates[kind.index()]
    }
}

/// A calibration compiled for run-time fusion: rotations, and the optimal
/// fusion of every sensor subset.
#[derive(Debug)]
pub struct Fuser {
    n: usize,
    rotations: Vec<Matrix3<f64>>,
    usable: UsableRange,
    default: FusionKind,
    /// Every subset's parameters by mask (up to [`SUBSET_TABLE_MAX_SENSORS`];
    /// index 0, no sensor, is `None`).
    table: Vec<Option<SubsetParams>>,
    lazy: Mutex<HashMap<u16, Arc<SubsetParams>>>,
    fusions: FusionSet,
}

/// One subset's parameters: borrowed from the table, or shared out of the
/// lazily filled cache.
enum ParamsRef<'a> {
    Table(&'a SubsetParams),
    Cached(Arc<SubsetParams>),
}

impl Deref for ParamsRef<'_> {
    type Target = SubsetParams;

    fn deref(&self) -> &SubsetParams {
        match self {
            ParamsRef::Table(p) => p,
            ParamsRef::Cached(p) => p,
        }
    }
}

impl Fuser {
    pub fn new(
        rotations: Vec<Matrix3<f64>>,
        fusions: FusionSet,
        usable: UsableRange,
    ) -> Result<Fuser, FusionError> {
        let n = rotations.len();
        if n == 0 || n > MAX_SENSORS {
            return Err(FusionError::TooManySensors(n));
        }
        if fusions.sensors != n {
            return Err(FusionError::Inconsistent(format!(
                "{} rotations but fusions for {} sensors",
                n, fusions.sensors
            )));
        }
        let mut table = Vec::new();
        let active = fusions.active();
        if n <= SUBSET_TABLE_MAX_SENSORS {
            table.push(None);
            for m in 1..(1u32 << n) {
                // A subset of excluded sensors only has no estimate.
                let params = if m as u16 & active.0 == 0 {
                    None
                } else {
                    Some(fusions.subset_params(SensorMask(m as u16))?)
                };
                table.push(params);
            }
        } else {
            table.push(None);
            // The active set is always ready; other subsets are solved on use.
            let mut lazy = HashMap::new();
            if active.is_empty() {
                return Err(FusionError::Inconsistent("every sensor is excluded".into()));
            }
            lazy.insert(active.0, Arc::new(fusions.subset_params(active)?));
            return Ok(Fuser {
                n,
                rotations,
                usable,
                default: fusions.default,
                table,
                lazy: Mutex::new(lazy),
                fusions,
            });
        }
        Ok(Fuser {
            n,
            rotations,
            usable,
            default: fusions.default,
            table,
            lazy: Mutex::new(HashMap::new()),
            fusions,
        })
    }

    pub fn sensor_count(&self) -> usize {
        self.n
    }

    pub fn default_kind(&self) -> FusionKind {
        self.default
    }

    pub fn has(&self, kind: FusionKind) -> bool {
        kind != FusionKind::Gain || self.fusions.gain.is_some()
    }

    fn params(&self, mask: SensorMask) -> Option<ParamsRef<'_>> {
        if let Some(Some(p)) = self.table.get(mask.0 as usize) {
            return Some(ParamsRef::Table(p));
        }
        let mut lazy = self.lazy.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = lazy.get(&mask.0) {
            return Some(ParamsRef::Cached(p.clone()));
        }
        let p = Arc::new(self.fusions.subset_params(mask).ok()?);
        lazy.insert(mask.0, p.clone());
        Some(ParamsRef::Cached(p))
    }

    /// Each usable sensor's rotated pitch and roll (see [`sensor_angles`]).
    pub fn sensor_angles(
        &self,
        readings: &[Vector3<f64>],
    ) -> (SensorMask, [[f64; 2]; MAX_SENSORS]) {
        sensor_angles(&self.rotations, self.usable, readings)
    }

    /// Fuses one frame. `state` carries the stream's history (rates); use a
    /// fresh [`StreamState`] per stream. A frame whose reading count differs
    /// from the calibration's sensor count gets no estimate.
    pub fn fuse(&self, t: f64, readings: &[Vector3<f64>], state: &mut StreamState) -> FusedFrame {
        // Built in place (the frame is a few hundred bytes) and filled in.
        let mut out = FusedFrame::NONE;
        if readings.len() != self.n {
            return out;
        }
        let mask = sensor_angles_into(
            &self.rotations,
            self.usable,
            readings,
            &mut out.sensor_angles,
        );
        // Excluded sensors are read (the stream sends every sensor) but never
        // used, not even for the rate.
        let mask = SensorMask(mask.0 & !self.fusions.excluded.0);
        let angles = &out.sensor_angles;
        let rate = state.update(t, mask, angles);
        if mask.is_empty() {
            return out;
        }
        let Some(p) = self.params(mask) else {
            return FusedFrame::NONE;
        };
        // Eqs. (8)–(9) and the gain model, pitch and roll side by side (the
        // two lanes of a register); each sum in sensor order.
        let angles = &angles[..self.n];
        let (mut weighted, mut townsend) = ([0.0f64; 2], [0.0f64; 2]);
        for (k, a) in angles.iter().enumerate() {
            for c in 0..2 {
                weighted[c] += p.weighted[c][k] * a[c];
                townsend[c] += p.townsend[c][k] * a[c];
            }
        }
        let mut gain = [0.0f64; 2];
        if let Some(g) = &p.gain {
            gain = [0, 1].map(|c| g[c].intercept + g[c].rate * rate[c]);
            for (k, a) in angles.iter().enumerate() {
                for c in 0..2 {
                    gain[c] += g[c].sensor[k] * a[c] + g[c].cross[k] * a[1 - c];
                }
            }
        }
        let est = [weighted, townsend, gain];
        let angle = |e: [f64; 2]| Some(TrunkAngles::new(e[0], e[1]));
        out.used = mask;
        out.estimates = [
            angle(est[0]),
            angle(est[1]),
            if p.gain.is_some() {
                angle(est[2])
            } else {
                None
            },
        ];
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn objective(g: &DMatrix<f64>, c: &DVector<f64>, w: &DVector<f64>) -> f64 {
        w.dot(&(g * w)) - 2.0 * c.dot(w)
    }

    /// Brute force: the best equality-constrained solution over every support.
    fn brute_force(g: &DMatrix<f64>, c: &DVector<f64>) -> f64 {
        let n = c.len();
        let mut best = f64::INFINITY;
        for m in 1u32..(1 << n) {
            let idx: Vec<usize> = (0..n).filter(|&i| m & (1 << i) != 0).collect();
            let k = idx.len();
            let mut kkt = DMatrix::zeros(k + 1, k + 1);
            let mut rhs = DVector::zeros(k + 1);
            for (a, &i) in idx.iter().enumerate() {
                for (b, &j) in idx.iter().enumerate() {
                    kkt[(a, b)] = g[(i, j)];
                }
                kkt[(a, k)] = 1.0;
                kkt[(k, a)] = 1.0;
                rhs[a] = c[i];
            }
            rhs[k] = 1.0;
            if let Some(x) = kkt.lu().solve(&rhs) {
                if (0..k).all(|a| x[a] >= -1e-12) {
                    let mut w = DVector::zeros(n);
                    for (a, &i) in idx.iter().enumerate() {
                        w[i] = x[a].max(0.0);
                    }
                    best = best.min(objective(g, c, &w));
                }
            }
        }
        best
    }

    fn random_problem(seed: u64, n: usize, rows: usize) -> (DMatrix<f64>, DVector<f64>) {
        // Correlated "sensor angles" of one trunk angle with gains and noise,
        // like the real problem.
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let gains: Vec<f64> = (0..n).map(|_| rng.random_range(0.6..1.2)).collect();
        let mut x = DMatrix::zeros(rows, n);
        let mut y = DVector::zeros(rows);
        for t in 0..rows {
            let truth = 40.0 * (t as f64 * 0.05).sin();
            y[t] = truth;
            for k in 0..n {
                x[(t, k)] = gains[k] * truth + rng.random_range(-3.0..3.0) + k as f64 * 0.3;
            }
        }
        (x.transpose() * &x, x.transpose() * y)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn simplex_solution_is_the_global_optimum(seed in 0u64..100_000, n in 1usize..7) {
            let (g, c) = random_problem(seed, n, 60);
            let w = simplex_least_squares(&g, &c).unwrap();
            // Feasible: in bounds, sums to one.
            prop_assert!(w.iter().all(|&v| (0.0..=1.0).contains(&v)));
            prop_assert!((w.sum() - 1.0).abs() < 1e-12);
            // Optimal: matches brute force over every support.
            let best = brute_force(&g, &c);
            let f = objective(&g, &c, &w);
            prop_assert!(f <= best + 1e-9 * best.abs().max(1.0), "{} vs {}", f, best);
            // KKT: equal gradients on the support, no lower gradient off it.
            let grad = &g * &w - &c;
            let support: Vec<usize> = (0..n).filter(|&i| w[i] > 0.0).collect();
            let nu = grad[support[0]];
            let scale = g.amax() + c.amax();
            for &i in &support {
                prop_assert!((grad[i] - nu).abs() < 1e-7 * scale);
            }
            for i in 0..n {
                prop_assert!(grad[i] - nu > -1e-7 * scale);
            }
        }

        #[test]
        fn townsend_sigma_reproduces_weights(raw in proptest::collection::vec(0.0f64..1.0, 1..8)) {
            let sum: f64 = raw.iter().sum();
            prop_assume!(sum > 1e-3);
            let w: Vec<f64> = raw.iter().map(|v| v / sum).collect();
            let sigma = townsend_sigma_for(&w);
            prop_assert!(sigma.iter().all(|s| s.abs() <= 1.0));
            let eff = townsend_weights(&sigma).unwrap();
            for (a, b) in eff.iter().zip(&w) {
                prop_assert!((a - b).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn townsend_equals_inverse_variance_weights() {
        let sigma = [0.5, -0.25, 1.0];
        let w = townsend_weights(&sigma).unwrap();
        let inv: Vec<f64> = sigma.iter().map(|s| 1.0 / (s * s)).collect();
        let total: f64 = inv.iter().sum();
        for (a, b) in w.iter().zip(&inv) {
            assert_relative_eq!(*a, b / total, epsilon = 1e-15);
        }
        // One σ = 0 puts all weight on that sensor; two make eq. (9) 0/0.
        assert_eq!(
            townsend_weights(&[0.0, 0.5, 0.7]).unwrap(),
            vec![1.0, 0.0, 0.0]
        );
        assert!(townsend_weights(&[0.0, 0.0, 0.7]).is_none());
    }

    /// A training set of `n` sensors measuring `truth` with gains, plus an
    /// identity rotation per sensor.
    fn synthetic(n: usize, gains: &[f64], groups: u32, seed: u64) -> FusionTrainingSet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut set = FusionTrainingSet::new(n).unwrap();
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
                set.push(g, &angles, [0.0, 0.0], TrunkAngles::new(p, r));
            }
        }
        set
    }

    #[test]
    fn gain_model_corrects_a_common_undershoot() {
        let gains = [0.8, 0.85, 0.9];
        let fusions = fit_fusions(&synthetic(3, &gains, 5, 1), FoldBy::Trial).unwrap();
        let cv = &fusions.cv_rmse_deg;
        let w = cv[&FusionKind::Weighted];
        let g = cv[&FusionKind::Gain];
        assert!(g.pitch < 0.5 * w.pitch, "gain {g:?} vs weighted {w:?}");
        assert_eq!(fusions.default, FusionKind::Gain);
        // Weights stay on the simplex.
        for axis in Axis::BOTH {
            let w = fusions.weighted.get(axis);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(w.iter().all(|&v| (0.0..=1.0).contains(&v)));
        }
    }

    #[test]
    fn rigid_sensors_keep_the_paper_model() {
        // Gains of one: nothing to correct, so the default stays weighted or
        // the gain model is essentially the identity.
        let fusions = fit_fusions(&synthetic(3, &[1.0, 1.0, 1.0], 5, 2), FoldBy::Trial).unwrap();
        let cv = &fusions.cv_rmse_deg;
        assert!(cv[&FusionKind::Gain].pitch <= cv[&FusionKind::Weighted].pitch);
    }

    fn identity_fuser(fusions: FusionSet) -> Fuser {
        let n = fusions.sensors;
        Fuser::new(
            vec![Matrix3::identity(); n],
            fusions,
            UsableRange::default(),
        )
        .unwrap()
    }

    fn reading(p: f64, r: f64) -> Vector3<f64> {
        crate::inclination::up_vector_deg(crate::units::Degrees(p), crate::units::Degrees(r)).0
    }

    #[test]
    fn identical_sensors_fuse_to_that_sensor() {
        let fusions = fit_fusions(&synthetic(4, &[1.0; 4], 3, 3), FoldBy::Trial).unwrap();
        let fuser = identity_fuser(fusions);
        let mut state = StreamState::default();
        for (i, &(p, r)) in [(10.0, -5.0), (30.0, 2.0), (-20.0, 15.0)]
            .iter()
            .enumerate()
        {
            let f = fuser.fuse(i as f64 * 0.01, &[reading(p, r); 4], &mut state);
            for kind in [FusionKind::Weighted, FusionKind::Townsend] {
                let e = f.estimate(kind).unwrap();
                assert_relative_eq!(e.pitch.0, p, epsilon = 1e-9);
                assert_relative_eq!(e.roll.0, r, epsilon = 1e-9);
            }
        }
    }

    #[test]
    fn dropout_uses_the_subset_optimum_and_no_sensor_means_no_estimate() {
        let fusions = fit_fusions(&synthetic(3, &[0.8, 0.9, 1.0], 4, 4), FoldBy::Trial).unwrap();
        let stats = fusions.stats.clone();
        let fuser = identity_fuser(fusions);
        let mut state = StreamState::default();
        let nan = Vector3::new(f64::NAN, f64::NAN, f64::NAN);
        let readings = vec![reading(20.0, 0.0), nan, reading(25.0, 1.0)];
        let f = fuser.fuse(0.0, &readings, &mut state);
        assert_eq!(f.used, SensorMask(0b101));
        // The weights used are the simplex optimum of sensors {0, 2}.
        let layout = Layout { n: 3 };
        let w = fit_weights(&stats, layout, Axis::Pitch, SensorMask(0b101)).unwrap();
        let expected = w[0] * f.sensor_angles[0][0] + w[1] * f.sensor_angles[2][0];
        assert_relative_eq!(
            f.estimate(FusionKind::Weighted).unwrap().pitch.0,
            expected,
            epsilon = 1e-12
        );
        assert!((w.sum() - 1.0).abs() < 1e-12);
        // Zero vector, far from 1 g, NaN: no usable sensor, no estimate.
        let bad = vec![Vector3::zeros(), Vector3::new(0.0, 0.0, 3.0), nan];
        let f = fuser.fuse(0.01, &bad, &mut state);
        assert!(f.used.is_empty());
        for kind in FusionKind::ALL {
            assert!(f.estimate(kind).is_none());
        }
        // The wrong number of readings: no estimate either.
        assert!(
            fuser
                .fuse(0.02, &readings[..2], &mut state)
                .estimate(FusionKind::Weighted)
                .is_none()
        );
    }

    #[test]
    fn renormalised_subset_weights_sum_to_one() {
        let fusions =
            fit_fusions(&synthetic(4, &[0.8, 0.9, 1.0, 1.1], 3, 5), FoldBy::Trial).unwrap();
        for m in 1u16..16 {
            let p = fusions.subset_params(SensorMask(m)).unwrap();
            for axis in 0..2 {
                let s: f64 = p.weighted[axis].iter().sum();
                assert!((s - 1.0).abs() < 1e-12);
                for k in 0..4 {
                    if m & (1 << k) == 0 {
                        assert_eq!(p.weighted[axis][k], 0.0);
                    }
                }
            }
        }
    }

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

    #[test]
    fn rate_state_falls_back_without_history() {
        let mut s = StreamState::default();
        let mut a = [[0.0; 2]; MAX_SENSORS];
        assert_eq!(s.update(0.0, SensorMask(1), &a), [0.0, 0.0]);
        a[0] = [1.0, 0.0];
        let r = s.update(0.01, SensorMask(1), &a);
        assert!(r[0] > 0.0);
        // A gap: history is dropped.
        assert_eq!(s.update(5.0, SensorMask(1), &a), [0.0, 0.0]);
    }

    /// `api::decode_fuzz` found this: a step of 6e-309 s made 1/dt infinite,
    /// and the gain model's fused angle -inf.
    #[test]
    fn rate_over_a_subnormal_time_step_stays_finite() {
        let mut s = StreamState::default();
        let mut a = [[0.0; 2]; MAX_SENSORS];
        s.update(-5e-324, SensorMask(1), &a);
        a[0] = [30.0, -20.0];
        let r = s.update(6.217495280438097e-309, SensorMask(1), &a);
        assert!(r.iter().all(|v| v.is_finite()), "{r:?}");
        // The history is kept: the next ordinary step has a rate.
        a[0] = [31.0, -20.0];
        let r = s.update(0.01, SensorMask(1), &a);
        assert!(r[0].is_finite() && r[0] > 0.0, "{r:?}");
    }
}
