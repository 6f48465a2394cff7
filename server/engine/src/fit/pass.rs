//! The streaming pass over a sensor's rows: the cost of eqs. (5)–(7)
//! against the reference, and its gradient and Hessian in a small rotation,
//! accumulated block by block in vectorised sweeps without materialising
//! the Jacobian.

use nalgebra::{Matrix3, Vector3};

use super::samples::RotationSamples;
use crate::fastmath::atan2_slices;
use crate::units::wrap_radians;

/// Rows per block of the passes over the samples: each block's per-row
/// intermediates live in arrays on the stack (about 16 KB, within L1).
pub(super) const BLOCK: usize = 128;
/// Partial sums per accumulator in the passes: the two lanes of an SSE2
/// register, so the loops vectorise without reordering any single sum.
pub(super) const LANES: usize = 2;

/// Two rows side by side: the lanes of an SSE2 register. Written as plain
/// pairs of scalar operations, which the compiler packs.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Pair(pub(super) [f64; LANES]);

impl Pair {
    pub(super) const ZERO: Pair = Pair([0.0; LANES]);

    /// Rows `c` and `c + 1` of a block column.
    #[inline(always)]
    pub(super) fn at(column: &[f64; BLOCK], c: usize) -> Pair {
        Pair([column[c], column[c + 1]])
    }

    /// The two partial sums added up.
    pub(super) fn total(self) -> f64 {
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

/// Normal equations of one Gauss–Newton step.
pub(super) struct Normal {
    pub(super) h: Matrix3<f64>,
    pub(super) g: Vector3<f64>,
    pub(super) cost: f64,
}

/// One axis's share of a pass: `JᵀJ`, `Jᵀe`, `Σ e∇²e` and `Σ e²` over the
/// pitch (or the roll) residuals.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct AxisSums {
    h: Matrix3<f64>,
    g: Vector3<f64>,
    curvature: Matrix3<f64>,
    pub(super) sse: f64,
}

impl AxisSums {
    /// The exact Hessian of `sse / 2`.
    pub(super) fn hessian(&self) -> Matrix3<f64> {
        self.h + self.curvature
    }

    /// This axis's `sse` after the step `δ`, from its quadratic model
    /// `sse + 2gᵀδ + δᵀ(JᵀJ + Σe∇²e)δ`.
    pub(super) fn sse_after(&self, delta: &Vector3<f64>) -> f64 {
        self.sse + 2.0 * self.g.dot(delta) + delta.dot(&(self.hessian() * delta))
    }
}

/// Everything one streaming pass over the rows accumulates.
pub(super) struct Pass {
    /// `JᵀJ`, `Jᵀe` and the cost `Σ (e_pitch² + e_roll²)` (summed row by row).
    pub(super) normal: Normal,
    pub(super) pitch: AxisSums,
    pub(super) roll: AxisSums,
}

impl Pass {
    /// `JᵀJ + Σ e∇²e`: the exact Hessian of `cost / 2` (zero curvature if the
    /// pass did not compute it).
    pub(super) fn hessian(&self) -> Matrix3<f64> {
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
    /// roll is undefined, and in the padding.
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
pub(super) fn accumulate<const CURVATURE: bool>(
    samples: &RotationSamples,
    r: &Matrix3<f64>,
) -> Pass {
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
pub(super) fn normal_equations_rotvec(samples: &RotationSamples, r: &Matrix3<f64>) -> Normal {
    accumulate::<false>(samples, r).normal
}

/// The cost and its pitch and roll parts at `r`, without derivatives.
pub(super) fn residual_sums(samples: &RotationSamples, r: &Matrix3<f64>) -> (f64, f64, f64) {
    let p = accumulate::<false>(samples, r);
    (p.normal.cost, p.pitch.sse, p.roll.sse)
}

#[cfg(test)]
pub(super) fn cost_at(samples: &RotationSamples, r: &Matrix3<f64>) -> f64 {
    residual_sums(samples, r).0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::test_support::{protocol_postures, random_rotation, samples_for};
    use nalgebra::Rotation3;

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
}
