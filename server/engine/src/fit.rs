//! Per-sensor rotation fit (paper §2.3): find R(φ, θ, ψ) such that the pitch
//! and roll of `R · a_raw` (eqs. 5–7) match the trunk reference in a
//! least-squares sense, each sensor separately.
//!
//! Two solvers minimise the same objective, the sum over training rows of the
//! squared pitch error and the squared roll error (wrapped to ±180°):
//! - [`Solver::Exact`]: the gravity directions turn the problem into Wahba's
//!   problem, solved globally in closed form by an SVD; Levenberg–Marquardt on
//!   the paper's angle residuals then polishes that start. Deterministic.
//! - [`Solver::Paper`]: what the paper did with MATLAB — bounded nonlinear
//!   least squares over (φ, θ, ψ) ∈ [0, 2π]³ (`lsqcurvefit`) from K seeded
//!   random starts (`MultiStart`), best kept.
//!
//! Both solvers accumulate the 3×3 normal equations in one streaming pass per
//! iteration instead of materialising the 2N×3 Jacobian (which is what the
//! general-purpose `levenberg-marquardt` crate does): with tens of thousands
//! of rows this is what makes the exact fit take milliseconds.

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::fastmath::{atan2_slices, sin_cos_slices};
use super::inclination::Inclination;
use super::rotation::{EulerAngles, nearest_rotation};
use super::units::wrap_radians;

/// Which rotation solver to run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum Solver {
    /// Closed-form Wahba start + Levenberg–Marquardt polish (the default).
    #[default]
    Exact,
    /// The paper's MultiStart bounded least squares.
    Paper { starts: usize, seed: u64 },
}

impl Solver {
    pub const DEFAULT_STARTS: usize = 50;

    pub fn name(&self) -> &'static str {
        match self {
            Solver::Exact => "exact",
            Solver::Paper { .. } => "paper",
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("no usable training rows (need a finite, non-zero reading with a known reference)")]
    NoSamples,
    #[error("the paper solver needs at least one start")]
    NoStarts,
    #[error("stopped on request")]
    Stopped,
}

/// How well the training data pin the rotation down.
///
/// `B = Σ u_t â_tᵀ / N` (reference up-vectors against normalised readings).
/// Its singular values are ≈ the spread of the gravity directions: with one
/// posture only, `s2 = s3 = 0` and rotation about gravity is free.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WahbaDiagnostics {
    pub singular_values: [f64; 3],
    /// `s2 / s1`: 0 when the rotation is not identifiable.
    pub conditioning: f64,
}

impl WahbaDiagnostics {
    /// Below this, the rotation about the mean gravity direction is poorly
    /// determined: ≈ an RMS tilt spread under 6° between training postures.
    pub const WARN_BELOW: f64 = 0.01;

    pub fn is_poorly_determined(&self) -> bool {
        self.conditioning < Self::WARN_BELOW
    }
}

/// The result of one sensor's fit.
#[derive(Clone, Debug, PartialEq)]
pub struct RotationFit {
    pub rotation: Rotation3<f64>,
    pub euler: EulerAngles,
    /// Sum of squared residuals, rad².
    pub cost: f64,
    pub samples: usize,
    /// RMS training error of pitch and of roll, degrees.
    pub pitch_rms_deg: f64,
    pub roll_rms_deg: f64,
    pub wahba: WahbaDiagnostics,
    /// LM iterations (summed over starts for the paper solver; for the exact
    /// solver, evaluated steps of its subsample and full-data stages).
    pub iterations: usize,
}

/// The training data of one sensor: normalised readings and reference angles,
/// column by column (the passes over them are vectorised loops).
#[derive(Clone, Debug, Default)]
pub struct RotationSamples {
    /// The unit reading `â = a / |a|`.
    dx: Vec<f64>,
    dy: Vec<f64>,
    dz: Vec<f64>,
    /// The reference pitch and roll, radians.
    pitch: Vec<f64>,
    roll: Vec<f64>,
    /// The reference up-vector `u = (−sin p, −sin r cos p, cos r cos p)` (the
    /// inverse of eqs. 6–7, as `inclination::up_vector`): the Wahba start's
    /// target, computed once here rather than in every fit.
    ux: Vec<f64>,
    uy: Vec<f64>,
    uz: Vec<f64>,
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
    fn every(&self, stride: usize) -> RotationSamples {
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

/// Rows per block of the passes over the samples: each block's per-row
/// intermediates live in arrays on the stack (about 16 KB, within L1).
const BLOCK: usize = 128;
/// Partial sums per accumulator in the passes: the two lanes of an SSE2
/// register, so the loops vectorise without reordering any single sum.
const LANES: usize = 2;

/// Two rows side by side: the lanes of an SSE2 register. Written as plain
/// pairs of scalar operations, which the compiler packs.
#[derive(Clone, Copy, Debug, Default)]
struct Pair([f64; LANES]);

impl Pair {
    const ZERO: Pair = Pair([0.0; LANES]);

    /// Rows `c` and `c + 1` of a block column.
    #[inline(always)]
    fn at(column: &[f64; BLOCK], c: usize) -> Pair {
        Pair([column[c], column[c + 1]])
    }

    /// The two partial sums added up.
    fn total(self) -> f64 {
        self.0[0] + self.0[1]
    }
}

impl std::ops::Add for Pair {
    type Output = Pair;
    #[inline(always)]
    fn add(self, o: Pair) -> Pair {
        Pair([self.0[0] + o.0[0], self.0[1] + o.0[1]])
    }
}

impl std::ops::Sub for Pair {
    type Output = Pair;
    #[inline(always)]
    fn sub(self, o: Pair) -> Pair {
        Pair([self.0[0] - o.0[0], self.0[1] - o.0[1]])
    }
}

impl std::ops::Mul for Pair {
    type Output = Pair;
    #[inline(always)]
    fn mul(self, o: Pair) -> Pair {
        Pair([self.0[0] * o.0[0], self.0[1] * o.0[1]])
    }
}

impl std::ops::Mul<Pair> for f64 {
    type Output = Pair;
    #[inline(always)]
    fn mul(self, o: Pair) -> Pair {
        Pair([self * o.0[0], self * o.0[1]])
    }
}

impl std::ops::AddAssign for Pair {
    #[inline(always)]
    fn add_assign(&mut self, o: Pair) {
        *self = *self + o;
    }
}

impl std::ops::SubAssign for Pair {
    #[inline(always)]
    fn sub_assign(&mut self, o: Pair) {
        *self = *self - o;
    }
}

/// Wahba's problem: the rotation `R` minimising `Σ |u_t − R â_t|²`, by SVD of
/// `B = Σ u_t â_tᵀ` (Markley's solution, with the sign fix for a proper
/// rotation).
pub fn wahba_rotation(samples: &RotationSamples) -> (Rotation3<f64>, WahbaDiagnostics) {
    // B = Σ u dᵀ, two rows at a time (a last odd row pairs with zeros).
    let s = samples;
    let pair = |v: &[f64], i: usize| Pair([v[i], v.get(i + 1).copied().unwrap_or(0.0)]);
    let mut sums = [Pair::ZERO; 9];
    for i in (0..s.len()).step_by(LANES) {
        let d = [pair(&s.dx, i), pair(&s.dy, i), pair(&s.dz, i)];
        let u = [pair(&s.ux, i), pair(&s.uy, i), pair(&s.uz, i)];
        for (row, ui) in u.iter().enumerate() {
            for (col, dj) in d.iter().enumerate() {
                sums[3 * row + col] += *ui * *dj;
            }
        }
    }
    let mut b = Matrix3::from_fn(|row, col| sums[3 * row + col].total());
    b /= samples.len().max(1) as f64;
    let svd = b.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut s = [
        svd.singular_values[0],
        svd.singular_values[1],
        svd.singular_values[2],
    ];
    // nalgebra does not promise an order: sort the values and columns together.
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| s[j].total_cmp(&s[i]));
    let u = Matrix3::from_columns(&[u.column(order[0]), u.column(order[1]), u.column(order[2])]);
    let v_t = Matrix3::from_rows(&[v_t.row(order[0]), v_t.row(order[1]), v_t.row(order[2])]);
    s = [s[order[0]], s[order[1]], s[order[2]]];
    let d = (u.determinant() * v_t.determinant()).signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    let conditioning = if s[0] > 0.0 { s[1] / s[0] } else { 0.0 };
    (
        Rotation3::from_matrix_unchecked(r),
        WahbaDiagnostics {
            singular_values: s,
            conditioning,
        },
    )
}

/// Normal equations of one Gauss–Newton step.
struct Normal {
    h: Matrix3<f64>,
    g: Vector3<f64>,
    cost: f64,
}

/// One axis's share of a pass: `JᵀJ`, `Jᵀe`, `Σ e∇²e` and `Σ e²` over the
/// pitch (or the roll) residuals.
#[derive(Clone, Copy, Debug, Default)]
struct AxisSums {
    h: Matrix3<f64>,
    g: Vector3<f64>,
    curvature: Matrix3<f64>,
    sse: f64,
}

impl AxisSums {
    /// The exact Hessian of `sse / 2`.
    fn hessian(&self) -> Matrix3<f64> {
        self.h + self.curvature
    }

    /// This axis's `sse` after the step `δ`, from its quadratic model
    /// `sse + 2gᵀδ + δᵀ(JᵀJ + Σe∇²e)δ`.
    fn sse_after(&self, delta: &Vector3<f64>) -> f64 {
        self.sse + 2.0 * self.g.dot(delta) + delta.dot(&(self.hessian() * delta))
    }
}

/// Everything one streaming pass over the rows accumulates.
struct Pass {
    /// `JᵀJ`, `Jᵀe` and the cost `Σ (e_pitch² + e_roll²)` (summed row by row).
    normal: Normal,
    pitch: AxisSums,
    roll: AxisSums,
}

impl Pass {
    /// `JᵀJ + Σ e∇²e`: the exact Hessian of `cost / 2` (zero curvature if the
    /// pass did not compute it).
    fn hessian(&self) -> Matrix3<f64> {
        self.pitch.hessian() + self.roll.hessian()
    }
}

/// Symmetric 3×3 from its upper triangle `[00, 01, 02, 11, 12, 22]`.
fn symmetric(m: [f64; 6]) -> Matrix3<f64> {
    Matrix3::new(m[0], m[1], m[2], m[1], m[3], m[4], m[2], m[4], m[5])
}

/// One block's per-row quantities for [`accumulate`], zero past its last
/// row (a zero row adds nothing to any sum).
struct BlockRows {
    /// The paper's residuals: pitch error and wrapped roll error.
    ep: [f64; BLOCK],
    er: [f64; BLOCK],
    /// `t = a_x/h`, `u = a_y/h`, `w = a_z/h` with `h = √(a_y² + a_z²)`, and
    /// the products `tu`, `tw`.
    t: [f64; BLOCK],
    u: [f64; BLOCK],
    w: [f64; BLOCK],
    tu: [f64; BLOCK],
    tw: [f64; BLOCK],
    /// 1, or 0 where the row has no gradient: pitch ±90° (`h ≈ 0`), where
    /// roll is undefined (as `inclination_jacobian`), and in the padding.
    live: [f64; BLOCK],
    /// Scratch: the `atan2` arguments and results, pitch lanes then roll.
    y: [f64; 2 * BLOCK],
    x: [f64; 2 * BLOCK],
    angle: [f64; 2 * BLOCK],
}

impl BlockRows {
    const ZERO: BlockRows = BlockRows {
        ep: [0.0; BLOCK],
        er: [0.0; BLOCK],
        t: [0.0; BLOCK],
        u: [0.0; BLOCK],
        w: [0.0; BLOCK],
        tu: [0.0; BLOCK],
        tw: [0.0; BLOCK],
        live: [0.0; BLOCK],
        y: [0.0; 2 * BLOCK],
        x: [1.0; 2 * BLOCK],
        angle: [0.0; 2 * BLOCK],
    };

    /// Rows `start..start + len` (`len ≤ BLOCK`) at rotation `m` (row-major).
    ///
    /// `a = R â`, then eq. (7) `pitch = atan2(−a_x, h)` and eq. (6)
    /// `roll = atan2(−a_y, a_z)` for the whole block in one call of
    /// [`atan2_slices`] (pitch lanes first, then roll lanes), and the
    /// residuals against the reference, roll wrapped to (−π, π].
    fn fill(&mut self, samples: &RotationSamples, m: &[f64; 9], start: usize, len: usize) {
        use std::f64::consts::{PI, TAU};
        let rows = start..start + len;
        let (dx, dy, dz) = (
            &samples.dx[rows.clone()],
            &samples.dy[rows.clone()],
            &samples.dz[rows.clone()],
        );
        let (y_pitch, y_roll) = self.y.split_at_mut(BLOCK);
        let (x_pitch, x_roll) = self.x.split_at_mut(BLOCK);
        if len < BLOCK {
            // atan2(0, 1) = 0 in the padding lanes.
            for lanes in [&mut y_pitch[len..], &mut y_roll[len..]] {
                lanes.fill(0.0);
            }
            for lanes in [&mut x_pitch[len..], &mut x_roll[len..]] {
                lanes.fill(1.0);
            }
        }
        for i in 0..len {
            let ax = m[0] * dx[i] + m[1] * dy[i] + m[2] * dz[i];
            let ay = m[3] * dx[i] + m[4] * dy[i] + m[5] * dz[i];
            let az = m[6] * dx[i] + m[7] * dy[i] + m[8] * dz[i];
            let h2 = ay * ay + az * az;
            let h = h2.sqrt();
            y_pitch[i] = -ax;
            x_pitch[i] = h;
            y_roll[i] = -ay;
            x_roll[i] = az;
            let live = h2 >= 1e-24;
            let inv_h = if live { 1.0 / h } else { 0.0 };
            let (t, u, w) = (ax * inv_h, ay * inv_h, az * inv_h);
            (self.t[i], self.u[i], self.w[i]) = (t, u, w);
            (self.tu[i], self.tw[i]) = (t * u, t * w);
            self.live[i] = if live { 1.0 } else { 0.0 };
        }
        atan2_slices(&self.y, &self.x, &mut self.angle);
        let (pitch, roll) = self.angle.split_at(BLOCK);
        let (target_pitch, target_roll) = (&samples.pitch[rows.clone()], &samples.roll[rows]);
        // `wrap_radians` is one step of ±2π for |d| < 3π, which holds for
        // any roll target within ±2π (roll itself is within ±π).
        let mut far = false;
        for i in 0..len {
            self.ep[i] = pitch[i] - target_pitch[i];
            let d = roll[i] - target_roll[i];
            self.er[i] = if d > PI {
                d - TAU
            } else if d <= -PI {
                d + TAU
            } else {
                d
            };
            far |= d.abs() >= 3.0 * PI;
        }
        if far {
            for i in 0..len {
                self.er[i] = wrap_radians(roll[i] - target_roll[i]);
            }
        }
        if len < BLOCK {
            for column in [
                &mut self.ep,
                &mut self.er,
                &mut self.t,
                &mut self.u,
                &mut self.w,
                &mut self.tu,
                &mut self.tw,
                &mut self.live,
            ] {
                column[len..].fill(0.0);
            }
        }
    }
}

/// One streaming pass over the rows: cost, `JᵀJ` and `Jᵀe` at rotation `r`
/// for the left perturbation `R ← exp([δ]×) R` (so `∂a/∂δ = −[a]×`), per
/// axis, and with `CURVATURE` the second-order terms `Σ e ∇²e`.
///
/// Per row, with `a = R d`, `h = √(a_y² + a_z²)`, `u = a_y/h`, `w = a_z/h`,
/// `t = a_x/h`, the Jacobian rows `∇f(a)ᵀ(−[a]×) = (a × ∇f(a))ᵀ` simplify to
/// `J_pitch = (0, −w, u)` and `J_roll = (1, −tu, −tw)`. The Hessian of a
/// residual `f(exp([δ]×) a)` at `δ = 0` is the symmetric part of
/// `D(a × ∇f)(a) · (−[a]×)` (the antisymmetric rest comes from the
/// exponential map and cancels); with `k = 1 + 2t²`:
/// `∇²pitch = [[0, −u/2, −w/2], [·, tu², tuw], [·, ·, tw²]]`,
/// `∇²roll = [[0, tw/2, −tu/2], [·, −uwk, (u² − w²)k/2], [·, ·, uwk]]`
/// (checked against finite differences in the tests). The symmetric matrices
/// are accumulated as their unique entries.
///
/// Block by block ([`BlockRows::fill`]), then vectorised sweeps over the
/// block's columns, two rows at a time (a [`Pair`] of partial sums per
/// entry) and at most eight sums per sweep, so they stay in registers.
fn accumulate<const CURVATURE: bool>(samples: &RotationSamples, r: &Matrix3<f64>) -> Pass {
    let m = [
        r[(0, 0)],
        r[(0, 1)],
        r[(0, 2)],
        r[(1, 0)],
        r[(1, 1)],
        r[(1, 2)],
        r[(2, 0)],
        r[(2, 1)],
        r[(2, 2)],
    ];
    let [mut cost, mut pitch_sse, mut roll_sse] = [Pair::ZERO; 3];
    // Pitch: J has no x part, so only the (1, 2) block of JᵀJ is non-zero.
    let [mut ph11, mut ph12, mut ph22, mut pg1, mut pg2] = [Pair::ZERO; 5];
    let [mut rh00, mut rh01, mut rh02, mut rh11, mut rh12, mut rh22] = [Pair::ZERO; 6];
    let [mut rg0, mut rg1, mut rg2] = [Pair::ZERO; 3];
    let [mut ps01, mut ps02, mut ps11, mut ps12, mut ps22] = [Pair::ZERO; 5];
    let [mut rs01, mut rs02, mut rs11, mut rs12, mut rs22] = [Pair::ZERO; 5];
    let mut b = BlockRows::ZERO;
    for start in (0..samples.len()).step_by(BLOCK) {
        b.fill(samples, &m, start, BLOCK.min(samples.len() - start));
        // Sweeps of at most eight sums each, so the sums stay in registers
        // (SSE2 has sixteen).
        for c in (0..BLOCK).step_by(LANES) {
            let (ep, er) = (Pair::at(&b.ep, c), Pair::at(&b.er, c));
            let (u, w) = (Pair::at(&b.u, c), Pair::at(&b.w, c));
            let (ep2, er2) = (ep * ep, er * er);
            cost += ep2 + er2;
            pitch_sse += ep2;
            roll_sse += er2;
            ph11 += w * w;
            ph12 -= u * w;
            ph22 += u * u;
            pg1 -= w * ep;
            pg2 += u * ep;
        }
        for c in (0..BLOCK).step_by(LANES) {
            let (er, live) = (Pair::at(&b.er, c), Pair::at(&b.live, c));
            let (tu, tw) = (Pair::at(&b.tu, c), Pair::at(&b.tw, c));
            rh00 += live;
            rh01 -= tu;
            rh02 -= tw;
            rg0 += live * er;
            rg1 -= tu * er;
            rg2 -= tw * er;
        }
        if !CURVATURE {
            for c in (0..BLOCK).step_by(LANES) {
                let (tu, tw) = (Pair::at(&b.tu, c), Pair::at(&b.tw, c));
                rh11 += tu * tu;
                rh12 += tu * tw;
                rh22 += tw * tw;
            }
            continue;
        }
        for c in (0..BLOCK).step_by(LANES) {
            let ep = Pair::at(&b.ep, c);
            let (u, w) = (Pair::at(&b.u, c), Pair::at(&b.w, c));
            let (tu, tw) = (Pair::at(&b.tu, c), Pair::at(&b.tw, c));
            rh11 += tu * tu;
            rh12 += tu * tw;
            rh22 += tw * tw;
            let hp = 0.5 * ep;
            ps01 -= hp * u;
            ps02 -= hp * w;
            ps11 += ep * tu * u;
            ps12 += ep * tu * w;
            ps22 += ep * tw * w;
        }
        for c in (0..BLOCK).step_by(LANES) {
            let (er, t) = (Pair::at(&b.er, c), Pair::at(&b.t, c));
            let (u, w) = (Pair::at(&b.u, c), Pair::at(&b.w, c));
            let (tu, tw) = (Pair::at(&b.tu, c), Pair::at(&b.tw, c));
            let hr = 0.5 * er;
            let erk = er * (Pair([1.0; LANES]) + 2.0 * (t * t));
            let uw = u * w;
            rs01 += hr * tw;
            rs02 -= hr * tu;
            rs11 -= erk * uw;
            rs12 += 0.5 * erk * (u * u - w * w);
            rs22 += erk * uw;
        }
    }
    let sym = |m: [Pair; 6]| symmetric(m.map(Pair::total));
    let zero = Pair::ZERO;
    let pitch = AxisSums {
        h: sym([zero, zero, zero, ph11, ph12, ph22]),
        g: Vector3::new(0.0, pg1.total(), pg2.total()),
        curvature: sym([zero, ps01, ps02, ps11, ps12, ps22]),
        sse: pitch_sse.total(),
    };
    let roll = AxisSums {
        h: sym([rh00, rh01, rh02, rh11, rh12, rh22]),
        g: Vector3::new(rg0.total(), rg1.total(), rg2.total()),
        curvature: sym([zero, rs01, rs02, rs11, rs12, rs22]),
        sse: roll_sse.total(),
    };
    Pass {
        normal: Normal {
            h: pitch.h + roll.h,
            g: pitch.g + roll.g,
            cost: cost.total(),
        },
        pitch,
        roll,
    }
}

/// One streaming pass over all rows: cost, `JᵀJ` and `Jᵀe` at rotation `r`.
fn normal_equations_rotvec(samples: &RotationSamples, r: &Matrix3<f64>) -> Normal {
    accumulate::<false>(samples, r).normal
}

/// The cost and its pitch and roll parts at `r`, without derivatives.
fn residual_sums(samples: &RotationSamples, r: &Matrix3<f64>) -> (f64, f64, f64) {
    let p = accumulate::<false>(samples, r);
    (p.normal.cost, p.pitch.sse, p.roll.sse)
}

#[cfg(test)]
fn cost_at(samples: &RotationSamples, r: &Matrix3<f64>) -> f64 {
    residual_sums(samples, r).0
}

/// Levenberg–Marquardt settings shared by both solvers.
#[derive(Clone, Copy, Debug)]
struct LmSettings {
    max_iterations: usize,
    /// Stop when the step is smaller than this (radians).
    step_tolerance: f64,
    /// Stop when the relative cost decrease is smaller than this.
    cost_tolerance: f64,
    /// Take a Newton step shorter than this (radians) without evaluating
    /// it, and stop (see [`FINAL_STEP_MAX`]).
    final_step_max: f64,
}

const EXACT_LM: LmSettings = LmSettings {
    max_iterations: 100,
    step_tolerance: 1e-12,
    cost_tolerance: 1e-15,
    final_step_max: FINAL_STEP_MAX,
};

/// MATLAB's `lsqcurvefit` defaults (StepTolerance and FunctionTolerance 1e-6,
/// MaxIterations 400), as the paper ran it.
const PAPER_LM: LmSettings = LmSettings {
    max_iterations: 400,
    step_tolerance: 1e-6,
    cost_tolerance: 1e-6,
    final_step_max: 0.0,
};

/// With at least this many rows, the exact solver first converges on every
/// [`SUBSAMPLE_STRIDE`]-th row and only then iterates on all of them. This is
/// a warm start and nothing more: the second stage is the same LM loop with
/// the same tolerances on the full data, so the answer is still the
/// full-data optimum. It saves a full pass (of three): on the simulator's
/// sessions the subsample's optimum is ~4× closer to the full one than the
/// Wahba start, close enough that one Newton step on all rows lands within
/// [`FINAL_STEP_MAX`]. The warm start itself stops at a Newton step under
/// [`WARM_FINAL_STEP_MAX`].
const SUBSAMPLE_MIN_ROWS: usize = 8192;
const SUBSAMPLE_STRIDE: usize = 8;

/// The warm start's `final_step_max`: its optimum is ~1e-3 rad from the
/// full-data one anyway, so converging it past a 1e-5 rad Newton step (one
/// more subsample pass) moved the full stage's start by ~1e-11 rad and
/// changed nothing after it.
const WARM_FINAL_STEP_MAX: f64 = 1e-5;

/// A Newton step shorter than this (radians) is taken without evaluating the
/// cost at its end: the quadratic model is then exact far below rounding
/// (its third-order error is ~N·|δ|³ ≈ 1e-17 rad² against the cost sum's
/// rounding of ~1e-14 relative), and the rotation it lands on is the
/// optimum to ~|δ|² ≈ 1e-16 rad (quadratic convergence). The cost and its
/// per-axis parts at that rotation come from the same model. This saves the
/// last pass, which could only confirm the step (or reject it on rounding
/// noise).
const FINAL_STEP_MAX: f64 = 1e-7;

/// Solves `(H + μ diag H) δ = −g`; `None` if singular.
fn damped_step(n: &Normal, mu: f64) -> Option<Vector3<f64>> {
    let mut a = n.h;
    for i in 0..3 {
        a[(i, i)] += mu * n.h[(i, i)].max(1e-12);
    }
    a.cholesky().map(|c| -c.solve(&n.g))
}

/// The damped Newton step `δ = −(A + μ diag JᵀJ)⁻¹ g` on the exact Hessian
/// `A = JᵀJ + Σ e∇²e` (quadratic convergence, where Gauss–Newton converges
/// only linearly on these non-zero-residual problems), falling back to
/// `A = JᵀJ` where the damped Hessian is not positive definite (far from a
/// minimum). Returns the step, whether it is the Newton one, and `−gᵀδ`,
/// the cost decrease the quadratic model predicts for the undamped Newton
/// step (`gᵀA⁻¹g`); `None` if both matrices are singular.
fn newton_step(p: &Pass, mu: f64) -> Option<(Vector3<f64>, bool, f64)> {
    let n = &p.normal;
    for (model, newton) in [(p.hessian(), true), (n.h, false)] {
        let mut a = model;
        for i in 0..3 {
            a[(i, i)] += mu * n.h[(i, i)].max(1e-12);
        }
        if let Some(c) = a.cholesky() {
            let delta = -c.solve(&n.g);
            return Some((delta, newton, -n.g.dot(&delta)));
        }
    }
    None
}

/// The result of the exact solver's refinement.
struct Refined {
    rotation: Matrix3<f64>,
    cost: f64,
    pitch_sse: f64,
    roll_sse: f64,
    /// Full or subsample passes after the first of each stage.
    iterations: usize,
}

/// LM over a small rotation about the current estimate (no bounds needed,
/// no gimbal lock), with exact Newton steps.
///
/// Every rotation is re-orthonormalised before it is evaluated, so the
/// returned cost is the cost at the returned rotation. The loop stops
/// - after a Newton step shorter than `final_step_max` ([`FINAL_STEP_MAX`]
///   for the full data), taken unevaluated;
/// - before a step whose predicted decrease is below `cost_tolerance` of
///   the cost or shorter than `step_tolerance`: the cost sum cannot resolve
///   it (evaluating such steps only produced rejections on rounding noise);
/// - after an evaluated step that decreased the cost by less than that.
fn lm_rotvec(samples: &RotationSamples, start: &Matrix3<f64>, lm: LmSettings) -> Refined {
    let mut r = nearest_rotation(start).into_inner();
    let mut p = accumulate::<true>(samples, &r);
    let mut mu = 1e-6;
    let mut iterations = 0;
    let done = |r: Matrix3<f64>, p: &Pass, iterations| Refined {
        rotation: r,
        cost: p.normal.cost,
        pitch_sse: p.pitch.sse,
        roll_sse: p.roll.sse,
        iterations,
    };
    while iterations < lm.max_iterations {
        let Some((delta, newton, predicted)) = newton_step(&p, mu) else {
            break;
        };
        let step = delta.norm();
        if step < lm.step_tolerance || predicted <= lm.cost_tolerance * p.normal.cost.max(1e-300) {
            break;
        }
        let candidate = nearest_rotation(&(Rotation3::new(delta).matrix() * r)).into_inner();
        if newton && step < lm.final_step_max {
            let (pitch_sse, roll_sse) = (p.pitch.sse_after(&delta), p.roll.sse_after(&delta));
            if pitch_sse >= 0.0 && roll_sse >= 0.0 {
                return Refined {
                    rotation: candidate,
                    cost: pitch_sse + roll_sse,
                    pitch_sse,
                    roll_sse,
                    iterations: iterations + 1,
                };
            }
        }
        iterations += 1;
        let next = accumulate::<true>(samples, &candidate);
        if next.normal.cost <= p.normal.cost {
            let decrease = p.normal.cost - next.normal.cost;
            r = candidate;
            p = next;
            mu = (mu / 3.0).max(1e-12);
            if decrease <= lm.cost_tolerance * p.normal.cost.max(1e-300) {
                break;
            }
        } else {
            mu *= 4.0;
            if mu > 1e12 {
                break;
            }
        }
    }
    done(r, &p, iterations)
}

/// The exact solver's refinement from `start`: a warm start on a strided
/// subsample for large data sets (see [`SUBSAMPLE_MIN_ROWS`]), then LM on
/// all rows.
fn refine_rotation(samples: &RotationSamples, start: Matrix3<f64>, lm: LmSettings) -> Refined {
    refine_rotation_with(samples, start, lm, SUBSAMPLE_MIN_ROWS)
}

fn refine_rotation_with(
    samples: &RotationSamples,
    start: Matrix3<f64>,
    lm: LmSettings,
    subsample_min_rows: usize,
) -> Refined {
    let mut r = start;
    let mut iterations = 0;
    if samples.len() >= subsample_min_rows {
        let warm_lm = LmSettings {
            final_step_max: WARM_FINAL_STEP_MAX,
            ..lm
        };
        let warm = lm_rotvec(&samples.every(SUBSAMPLE_STRIDE), &r, warm_lm);
        r = warm.rotation;
        iterations += warm.iterations;
    }
    let mut full = lm_rotvec(samples, &r, lm);
    full.iterations += iterations;
    full
}

/// Normal equations in the Euler angles themselves (the paper's variables),
/// by the chain rule through the rotation-vector ones: a change `dq` of the
/// angles turns the rotation by `ω = E dq` with `[ω_j]× = (∂R/∂q_j) Rᵀ`, so
/// `J_q = J_ω E`, `H_q = Eᵀ H_ω E` and `g_q = Eᵀ g_ω`.
fn normal_equations_euler(samples: &RotationSamples, q: &EulerAngles) -> Normal {
    let r = q.matrix();
    let parts = q.matrix_partials();
    let vee = |m: Matrix3<f64>| Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)]);
    let e = Matrix3::from_columns(&[
        vee(parts[0] * r.transpose()),
        vee(parts[1] * r.transpose()),
        vee(parts[2] * r.transpose()),
    ]);
    let n = normal_equations_rotvec(samples, &r);
    Normal {
        h: e.transpose() * n.h * e,
        g: e.transpose() * n.g,
        cost: n.cost,
    }
}

/// Bounded LM in (φ, θ, ψ) ∈ [0, 2π]³: steps are projected onto the box, as a
/// simple stand-in for `lsqcurvefit`'s trust-region-reflective bounds.
fn refine_euler_bounded(
    samples: &RotationSamples,
    start: EulerAngles,
    lm: LmSettings,
) -> (EulerAngles, f64, usize) {
    use std::f64::consts::TAU;
    let project = |q: EulerAngles| {
        EulerAngles::new(
            q.phi.0.clamp(0.0, TAU),
            q.theta.0.clamp(0.0, TAU),
            q.psi.0.clamp(0.0, TAU),
        )
    };
    let mut q = start;
    let mut n = normal_equations_euler(samples, &q);
    let mut mu = 1e-2;
    let mut iterations = 0;
    while iterations < lm.max_iterations {
        iterations += 1;
        let Some(step) = damped_step(&n, mu) else {
            break;
        };
        let candidate = project(EulerAngles::new(
            q.phi.0 + step.x,
            q.theta.0 + step.y,
            q.psi.0 + step.z,
        ));
        let moved = Vector3::new(
            candidate.phi.0 - q.phi.0,
            candidate.theta.0 - q.theta.0,
            candidate.psi.0 - q.psi.0,
        )
        .norm();
        let next = normal_equations_euler(samples, &candidate);
        if next.cost <= n.cost {
            let decrease = n.cost - next.cost;
            q = candidate;
            n = next;
            mu = (mu / 3.0).max(1e-12);
            if moved < lm.step_tolerance || decrease <= lm.cost_tolerance * n.cost.max(1e-300) {
                break;
            }
        } else {
            mu *= 4.0;
            if mu > 1e12 || moved < lm.step_tolerance {
                break;
            }
        }
    }
    (q, n.cost, iterations)
}

/// Fits one sensor's rotation with the chosen solver.
pub fn fit_rotation(samples: &RotationSamples, solver: Solver) -> Result<RotationFit, FitError> {
    fit_rotation_until(samples, solver, &|| false)
}

/// [`fit_rotation`], asking `stop` before each of the paper solver's starts
/// (one start can take a tenth of a second on a long session, and a job of
/// thousands of starts must still be cancellable).
pub fn fit_rotation_until(
    samples: &RotationSamples,
    solver: Solver,
    stop: &dyn Fn() -> bool,
) -> Result<RotationFit, FitError> {
    if samples.is_empty() {
        return Err(FitError::NoSamples);
    }
    let (wahba_r, wahba) = wahba_rotation(samples);
    let (r, cost, iterations, (sp, sr)) = match solver {
        Solver::Exact => {
            let fit = refine_rotation(samples, *wahba_r.matrix(), EXACT_LM);
            (
                fit.rotation,
                fit.cost,
                fit.iterations,
                (fit.pitch_sse, fit.roll_sse),
            )
        }
        Solver::Paper { starts, seed } => {
            if starts == 0 {
                return Err(FitError::NoStarts);
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut best: Option<(EulerAngles, f64)> = None;
            let mut total = 0;
            for _ in 0..starts {
                use std::f64::consts::TAU;
                if stop() {
                    return Err(FitError::Stopped);
                }
                let start = EulerAngles::new(
                    rng.random_range(0.0..TAU),
                    rng.random_range(0.0..TAU),
                    rng.random_range(0.0..TAU),
                );
                let (q, cost, it) = refine_euler_bounded(samples, start, PAPER_LM);
                total += it;
                if best.is_none_or(|(_, c)| cost < c) {
                    best = Some((q, cost));
                }
            }
            let (q, cost) = best.expect("starts > 0");
            let r = q.matrix();
            let (_, sp, sr) = residual_sums(samples, &r);
            (r, cost, total, (sp, sr))
        }
    };
    let rotation = Rotation3::from_matrix_unchecked(r);
    let n = samples.len() as f64;
    Ok(RotationFit {
        rotation,
        euler: EulerAngles::from_matrix(&r),
        cost,
        samples: samples.len(),
        pitch_rms_deg: (sp / n).sqrt().to_degrees(),
        roll_rms_deg: (sr / n).sqrt().to_degrees(),
        wahba,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inclination::up_vector;
    use crate::rotation::geodesic_angle;
    use crate::units::{Degrees, Radians};
    use proptest::prelude::*;

    /// Readings that a sensor mounted with `truth` (trunk ← sensor) reports
    /// for a set of trunk postures, optionally with angle noise.
    fn samples_for(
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

    fn protocol_postures() -> Vec<(f64, f64)> {
        let mut v = Vec::new();
        for k in 0..200 {
            let s = (k as f64 / 200.0 * std::f64::consts::TAU).sin();
            v.push((35.0 * s, 0.0));
            v.push((0.0, -40.0 * s));
            v.push((10.0 * s, 12.0 * s));
        }
        v
    }

    fn random_rotation(seed: u64) -> Rotation3<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        Rotation3::new(axis.normalize() * rng.random_range(0.0..std::f64::consts::PI))
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn exact_recovers_a_known_rotation(seed in 0u64..10_000) {
            let truth = random_rotation(seed);
            let fit = fit_rotation(&samples_for(&truth, &protocol_postures(), 0.0, seed), Solver::Exact).unwrap();
            prop_assert!(geodesic_angle(&fit.rotation, &truth).to_degrees().0 < 1e-6);
            prop_assert!(fit.cost < 1e-18, "cost {}", fit.cost);
        }
    }

    #[test]
    fn paper_recovers_a_known_rotation() {
        for seed in 0..4 {
            let truth = random_rotation(seed);
            let s = samples_for(&truth, &protocol_postures(), 0.0, seed);
            let fit = fit_rotation(
                &s,
                Solver::Paper {
                    starts: 50,
                    seed: 7,
                },
            )
            .unwrap();
            assert!(
                geodesic_angle(&fit.rotation, &truth).to_degrees().0 < 0.05,
                "seed {seed}: {} deg, cost {}",
                geodesic_angle(&fit.rotation, &truth).to_degrees().0,
                fit.cost
            );
        }
    }

    #[test]
    fn exact_is_never_worse_than_paper_with_noise() {
        for seed in 0..6 {
            let truth = random_rotation(100 + seed);
            let s = samples_for(&truth, &protocol_postures(), 3.0, seed);
            let exact = fit_rotation(&s, Solver::Exact).unwrap();
            let paper = fit_rotation(&s, Solver::Paper { starts: 50, seed }).unwrap();
            assert!(
                exact.cost <= paper.cost * (1.0 + 1e-9),
                "seed {seed}: {} > {}",
                exact.cost,
                paper.cost
            );
        }
    }

    /// The blocked, vectorised pass against a plain per-row evaluation with
    /// the standard library's `atan2` and the formulas of [`accumulate`]'s
    /// documentation: a length that is no multiple of the block, a row at
    /// pitch ±90° exactly (no gradient), and roll targets beyond ±3π (the
    /// general wrap).
    #[test]
    fn accumulate_matches_a_plain_evaluation() {
        let truth = random_rotation(21);
        let mut postures = protocol_postures();
        postures.truncate(1001);
        let mut s = samples_for(&truth, &postures, 3.0, 21);
        for (i, roll) in s.roll.iter_mut().enumerate().step_by(97) {
            *roll += if i % 2 == 0 { 4.0 } else { -4.0 } * std::f64::consts::TAU;
        }
        let r = *(truth * Rotation3::new(Vector3::new(0.01, -0.02, 0.015))).matrix();
        // A reading that `r` takes exactly onto the trunk's −x axis.
        let d = r.transpose() * Vector3::new(-1.0, 0.0, 0.0);
        (s.dx[500], s.dy[500], s.dz[500]) = (d.x, d.y, d.z);
        let pass = accumulate::<true>(&s, &r);

        let (mut cost, mut g) = (0.0, Vector3::zeros());
        let (mut h, mut curvature) = (Matrix3::zeros(), Matrix3::zeros());
        for i in 0..s.len() {
            let a = r * Vector3::new(s.dx[i], s.dy[i], s.dz[i]);
            let h2 = a.y * a.y + a.z * a.z;
            let ep = (-a.x).atan2(h2.sqrt()) - s.pitch[i];
            let er = wrap_radians((-a.y).atan2(a.z) - s.roll[i]);
            cost += ep * ep + er * er;
            if h2 < 1e-24 {
                continue;
            }
            let (u, w, t) = (a.y / h2.sqrt(), a.z / h2.sqrt(), a.x / h2.sqrt());
            let jp = Vector3::new(0.0, -w, u);
            let jr = Vector3::new(1.0, -t * u, -t * w);
            h += jp * jp.transpose() + jr * jr.transpose();
            g += jp * ep + jr * er;
            let k = 1.0 + 2.0 * t * t;
            let hp = Matrix3::new(
                0.0,
                -u / 2.0,
                -w / 2.0,
                -u / 2.0,
                t * u * u,
                t * u * w,
                -w / 2.0,
                t * u * w,
                t * w * w,
            );
            let hr = Matrix3::new(
                0.0,
                t * w / 2.0,
                -t * u / 2.0,
                t * w / 2.0,
                -u * w * k,
                (u * u - w * w) * k / 2.0,
                -t * u / 2.0,
                (u * u - w * w) * k / 2.0,
                u * w * k,
            );
            curvature += hp * ep + hr * er;
        }
        let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-12 * scale;
        assert!(
            close(pass.normal.cost, cost, cost),
            "{} {cost}",
            pass.normal.cost
        );
        let n = s.len() as f64;
        for i in 0..3 {
            assert!(close(pass.normal.g[i], g[i], n), "g {i}");
            for j in 0..3 {
                assert!(close(pass.normal.h[(i, j)], h[(i, j)], n), "h {i} {j}");
                let c = pass.pitch.curvature[(i, j)] + pass.roll.curvature[(i, j)];
                assert!(close(c, curvature[(i, j)], n), "curvature {i} {j}");
            }
        }
    }

    #[test]
    fn euler_normal_equations_match_finite_differences() {
        let truth = random_rotation(11);
        let s = samples_for(&truth, &protocol_postures(), 3.0, 11);
        let q = EulerAngles::new(1.0, 2.0, 3.0);
        let n = normal_equations_euler(&s, &q);
        let h = 1e-6;
        for j in 0..3 {
            let mut plus = [q.phi.0, q.theta.0, q.psi.0];
            let mut minus = plus;
            plus[j] += h;
            minus[j] -= h;
            let c = |v: [f64; 3]| cost_at(&s, &EulerAngles::new(v[0], v[1], v[2]).matrix());
            // d(cost)/dq = 2 Jᵀe = 2 g.
            let fd = (c(plus) - c(minus)) / (2.0 * h);
            assert!(
                (fd - 2.0 * n.g[j]).abs() < 1e-5 * fd.abs().max(1.0),
                "{j}: {fd} vs {}",
                2.0 * n.g[j]
            );
        }
    }

    #[test]
    fn exact_is_deterministic() {
        let truth = random_rotation(3);
        let s = samples_for(&truth, &protocol_postures(), 2.0, 3);
        let a = fit_rotation(&s, Solver::Exact).unwrap();
        let b = fit_rotation(&s, Solver::Exact).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn exact_reaches_a_stationary_point() {
        // Gradient of the angle objective vanishes at the exact solution.
        let truth = random_rotation(9);
        let s = samples_for(&truth, &protocol_postures(), 4.0, 9);
        let fit = fit_rotation(&s, Solver::Exact).unwrap();
        let n = normal_equations_rotvec(&s, fit.rotation.matrix());
        assert!(
            n.g.norm() < 1e-9 * s.len() as f64,
            "gradient {}",
            n.g.norm()
        );
    }

    #[test]
    fn one_posture_is_flagged_as_unidentifiable() {
        let truth = random_rotation(5);
        let s = samples_for(&truth, &vec![(0.0, 0.0); 50], 0.0, 5);
        let fit = fit_rotation(&s, Solver::Exact).unwrap();
        assert!(fit.wahba.is_poorly_determined());
        let good = fit_rotation(
            &samples_for(&truth, &protocol_postures(), 0.0, 5),
            Solver::Exact,
        )
        .unwrap();
        assert!(!good.wahba.is_poorly_determined(), "{:?}", good.wahba);
    }

    #[test]
    fn empty_samples_are_an_error() {
        let s = RotationSamples::new(vec![(
            Vector3::new(f64::NAN, 0.0, 0.0),
            Inclination {
                pitch: Radians(0.0),
                roll: Radians(0.0),
            },
        )]);
        assert_eq!(fit_rotation(&s, Solver::Exact), Err(FitError::NoSamples));
    }
}
