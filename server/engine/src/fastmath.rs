//! `atan2` and `sin_cos` for the engine's hot loops: the inclination of
//! eqs. (6)–(7) in the rotation fits and in run-time fusion, and the
//! up-vectors of the Wahba start.
//!
//! The standard library calls the system libm, whose `atan2` is an opaque
//! call per value and was half of run-time fusion. These versions use the
//! classic Cephes approximations (S. L. Moshier): for `atan` a rational
//! function of degree 4/5 on `[0, 0.66]` (here used up to 2/3), with
//! `atan t = π/4 + atan((t − 1)/(t + 1))` above; for `sin`/`cos` degree-6 polynomials on
//! `[−π/4, π/4]` after a three-part Cody–Waite reduction by `π/2`.
//!
//! The `*_lane` kernels have no branches (the quadrant logic is selects of
//! constants), so a loop over them vectorises. They cover every finite input
//! except a few special cases, which they flag by returning NaN: for `atan2`
//! both arguments zero, an infinity or a NaN, or an argument above
//! `f64::MAX / 4`; for `sin_cos` an argument above [`SIN_COS_MAX`] or not
//! finite. The public functions and the slice helpers hand exactly those
//! values to the standard library, so every special value (signed zeros,
//! infinities, NaN) comes out as `std` gives it.
//!
//! Accuracy, against `std` (glibc) on millions of inputs in the tests below:
//! `atan2` within 2 ulp and 1e-15 rad everywhere; `sin_cos` within 2 ulp, or
//! within `2⁻⁸⁰·max(1, |x|)` absolute next to a zero of `sin` or `cos` away
//! from the origin (where the reduction's last bits of `π/2` are spent; the
//! argument's own rounding is ~2⁻⁵³·|x|).

use std::f64::consts::FRAC_2_PI;

/// `π/4` in two parts: `PIO4_HI` is the double nearest `π/4`, `PIO4_LO` the
/// rest. `k·PIO4_HI` is exact for `k = 0..=4`.
const PIO4_HI: f64 = std::f64::consts::FRAC_PI_4;
const PIO4_LO: f64 = 3.061616997868383e-17;

/// Cephes `atan`: `atan u = u + u·z·P(z)/Q(z)`, `z = u²`, for `|u| ≤ 0.66`
/// (peak relative error of the approximation 2.6e-18). `Q` is monic.
const ATAN_P: [f64; 5] = [
    -0.8750608600031904,
    -16.157537187333652,
    -75.00855792314705,
    -122.88666844901361,
    -64.85021904942025,
];
const ATAN_Q: [f64; 5] = [
    24.858464901423062,
    165.02700983169885,
    432.88106049129027,
    485.3903996359137,
    194.5506571482614,
];
/// Larger arguments would overflow `min + max`: left to `std`.
const ATAN2_MAX_ARG: f64 = f64::MAX / 4.0;

/// `atan2(y, x)` in `[−π, π]`, as [`f64::atan2`] (see the module notes on
/// accuracy).
#[inline]
pub(crate) fn atan2(y: f64, x: f64) -> f64 {
    let r = atan2_lane(y, x);
    if r.is_nan() { y.atan2(x) } else { r }
}

/// `out[i] = atan2(y[i], x[i])`, batch by batch in vectorised stages (see
/// [`atan2_batch`]), then `std` for the flagged special cases. Panics if the
/// slices differ in length.
pub(crate) fn atan2_slices(y: &[f64], x: &[f64], out: &mut [f64]) {
    assert!(y.len() == x.len() && x.len() == out.len());
    let (mut ys, mut xs) = (y.chunks_exact(BATCH), x.chunks_exact(BATCH));
    let mut outs = out.chunks_exact_mut(BATCH);
    for ((y, x), out) in (&mut ys).zip(&mut xs).zip(&mut outs) {
        let (y, x) = (y.try_into().expect("BATCH"), x.try_into().expect("BATCH"));
        atan2_batch(y, x, out.try_into().expect("BATCH"));
    }
    let out = outs.into_remainder();
    let n = out.len();
    if n > 0 {
        // The tail, padded with atan2(0, 1) lanes.
        let (mut y, mut x, mut o) = ([0.0; BATCH], [1.0; BATCH], [0.0; BATCH]);
        y[..n].copy_from_slice(ys.remainder());
        x[..n].copy_from_slice(xs.remainder());
        atan2_batch(&y, &x, &mut o);
        out.copy_from_slice(&o[..n]);
    }
}

/// Lanes per batch of [`atan2_slices`] and [`atan2_batch`]: the pitch and
/// roll of six sensors, the paper's setup, in fusion.
pub(crate) const BATCH: usize = 12;

/// [`BATCH`] lanes of `atan2` in two passes: the reduction with its
/// division, then the rational function with its division and the assembly.
/// A lane computed in one go is a chain of two dependent divisions and two
/// polynomials, whose latency the CPU cannot hide with two lanes per
/// register; each pass is shorter and independent across lanes, so the CPU
/// overlaps the lanes.
#[inline]
pub(crate) fn atan2_batch(y: &[f64; BATCH], x: &[f64; BATCH], out: &mut [f64; BATCH]) {
    let (mut u, mut k, mut s) = ([0.0; BATCH], [0.0; BATCH], [0.0; BATCH]);
    for i in 0..BATCH {
        let r = atan2_reduce(y[i], x[i]);
        (u[i], k[i], s[i]) = (r.u, r.k, r.s);
    }
    for i in 0..BATCH {
        let r = Reduced {
            u: u[i],
            k: k[i],
            s: s[i],
        };
        out[i] = atan2_assemble(y[i], &r, atan_ratio(r.u));
    }
    if out.iter().fold(false, |nan, o| nan | o.is_nan()) {
        for i in 0..BATCH {
            if out[i].is_nan() {
                out[i] = y[i].atan2(x[i]);
            }
        }
    }
}

/// The branch-free `atan2` kernel; NaN for the cases left to `std`.
///
/// With `mn = min(|x|, |y|)`, `mx = max(|x|, |y|)` and `t = mn/mx ∈ [0, 1]`,
/// `atan2(y, x) = ±(k·π/4 + s·atan u)` with `k ∈ 0..=4`, `s = ±1` and `u = t`
/// (or, above `t = 2/3`, `u = (mn − mx)/(mn + mx) ∈ (−0.2, 0]`, whose difference is
/// exact): `k·π/4` is added in two parts so the result takes one rounding
/// after the approximation's own.
#[inline(always)]
pub(crate) fn atan2_lane(y: f64, x: f64) -> f64 {
    let r = atan2_reduce(y, x);
    atan2_assemble(y, &r, atan_ratio(r.u))
}

/// The octant of `(x, y)` and the reduced argument: `|atan2(y, x)| =
/// k·π/4 + s·atan u`.
#[derive(Clone, Copy, Debug, Default)]
struct Reduced {
    u: f64,
    k: f64,
    s: f64,
}

#[inline(always)]
fn atan2_reduce(y: f64, x: f64) -> Reduced {
    let (ay, ax) = (y.abs(), x.abs());
    // The octant: which of |x|, |y| is larger, the sign of x, and t ≷ 2/3.
    let swap = ay > ax;
    let mx = if swap { ay } else { ax };
    let mn = if swap { ax } else { ay };
    // t > 2/3 as 3·mn > 2·mx: no quotient, and no rounding that matters
    // (2·mx is exact; 3·mn can round only where t is within 2⁻⁵³ of 2/3,
    // and never underflows).
    let split = 3.0 * mn > 2.0 * mx;
    let num = if split { mn - mx } else { mn };
    let den = if split { mn + mx } else { mx };
    // Both zero gives 0/0 = NaN by itself; flag infinities and huge values.
    let den = if mx <= ATAN2_MAX_ARG { den } else { f64::NAN };
    // Folding the octants, with θ = [split]·π/4 + atan u: x ≥ 0 and no
    // swap: θ; swap: π/2 − θ; swap and x < 0: π/2 + θ; x < 0: π − θ.
    let x_neg = x < 0.0;
    let s = if swap == x_neg { 1.0 } else { -1.0 };
    let base = if swap {
        2.0
    } else if x_neg {
        4.0
    } else {
        0.0
    };
    Reduced {
        u: num / den,
        k: base + if split { s } else { 0.0 },
        s,
    }
}

/// `P(z)/Q(z)` at `z = u²`, by Estrin's scheme (shorter dependency chains
/// than Horner's).
#[inline(always)]
fn atan_ratio(u: f64) -> f64 {
    let z = u * u;
    let z2 = z * z;
    let [p0, p1, p2, p3, p4] = ATAN_P;
    let [q0, q1, q2, q3, q4] = ATAN_Q;
    let p = (p0 * z2 + (p1 * z + p2)) * z2 + (p3 * z + p4);
    let q = ((z + q0) * z2 + (q1 * z + q2)) * z2 + (q3 * z + q4);
    p / q
}

/// `±(k·π/4 + s·atan u)` with the sign of `y`; `ratio = P(u²)/Q(u²)`.
#[inline(always)]
fn atan2_assemble(y: f64, r: &Reduced, ratio: f64) -> f64 {
    let atan_u = r.u + r.u * (r.u * r.u) * ratio;
    let magnitude = r.k * PIO4_HI + (r.k * PIO4_LO + r.s * atan_u);
    magnitude.copysign(y)
}

/// Cephes `sin` and `cos` on `[−π/4, π/4]`:
/// `sin r = r + r·z·S(z)`, `cos r = 1 − z/2 + z²·C(z)`, `z = r²`.
const SIN: [f64; 6] = [
    1.5896230157654656e-10,
    -2.5050747762857807e-08,
    2.7557313621385722e-06,
    -0.0001984126982958954,
    0.008333333333322118,
    -0.1666666666666663,
];
const COS: [f64; 6] = [
    -1.1358536521387682e-11,
    2.087570084197473e-09,
    -2.755731417929674e-07,
    2.4801587288851704e-05,
    -0.0013888888888873056,
    0.041666666666666595,
];
/// `π/2` in three parts (Cephes' `DP1..DP3` for `π/4`, doubled); the first
/// two have short mantissas, so `n·PIO2_1` and `n·PIO2_2` are exact.
const PIO2_1: f64 = 1.570796251296997;
const PIO2_2: f64 = 7.549789415861596e-08;
const PIO2_3: f64 = 5.390302858158119e-15;
/// `1.5·2⁵²`: adding it rounds a smaller value to an integer (ties to even)
/// and leaves that integer, modulo 2⁵¹, in the low mantissa bits.
const ROUND_TO_INT: f64 = 6_755_399_441_055_744.0;
/// Larger arguments are left to `std` (the reduction's accuracy is meant for
/// angles, not for arguments of millions of radians).
pub(crate) const SIN_COS_MAX: f64 = 65_536.0;

/// `(sin x, cos x)`, as [`f64::sin_cos`] (see the module notes on accuracy).
#[cfg(test)]
#[inline]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    let (s, c) = sin_cos_lane(x);
    if s.is_nan() { x.sin_cos() } else { (s, c) }
}

/// `(sin_out[i], cos_out[i]) = sin_cos(x[i])`: one vectorised pass, then
/// `std` for the flagged lanes. Panics if the slices differ in length.
pub(crate) fn sin_cos_slices(x: &[f64], sin_out: &mut [f64], cos_out: &mut [f64]) {
    assert!(x.len() == sin_out.len() && x.len() == cos_out.len());
    for ((s, c), &x) in sin_out.iter_mut().zip(cos_out.iter_mut()).zip(x) {
        (*s, *c) = sin_cos_lane(x);
    }
    for ((s, c), &x) in sin_out.iter_mut().zip(cos_out.iter_mut()).zip(x) {
        if s.is_nan() {
            (*s, *c) = x.sin_cos();
        }
    }
}

/// The branch-free `sin_cos` kernel; NaN for the cases left to `std`.
#[inline(always)]
pub(crate) fn sin_cos_lane(x: f64) -> (f64, f64) {
    // x = n·π/2 + r with n the nearest integer to 2x/π, |r| ≤ π/4 (a hair
    // more where 2x/π rounds).
    let shifted = x * FRAC_2_PI + ROUND_TO_INT;
    let n = shifted - ROUND_TO_INT;
    let quadrant = shifted.to_bits();
    let r = ((x - n * PIO2_1) - n * PIO2_2) - n * PIO2_3;
    let z = r * r;
    let [s0, s1, s2, s3, s4, s5] = SIN;
    let [c0, c1, c2, c3, c4, c5] = COS;
    let sin_r = r + r * z * (((((s0 * z + s1) * z + s2) * z + s3) * z + s4) * z + s5);
    let cos_r = 1.0 - 0.5 * z + z * z * (((((c0 * z + c1) * z + c2) * z + c3) * z + c4) * z + c5);
    // sin(r + nπ/2), cos(r + nπ/2) by n mod 4: (s, c), (c, −s), (−s, −c), (−c, s).
    let odd = quadrant & 1 != 0;
    let (s, c) = if odd { (cos_r, sin_r) } else { (sin_r, cos_r) };
    let s = if quadrant & 2 != 0 { -s } else { s };
    let c = if quadrant.wrapping_add(1) & 2 != 0 {
        -c
    } else {
        c
    };
    // sin(±0) = ±0 (the polynomial's rounding would lose the sign).
    let s = if x == 0.0 { x } else { s };
    if x.abs() <= SIN_COS_MAX {
        (s, c)
    } else {
        (f64::NAN, f64::NAN)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Distance in units in the last place, with −0 = +0.
    fn ulps(a: f64, b: f64) -> u64 {
        let key = |v: f64| {
            let bits = v.to_bits() as i64;
            if bits < 0 { i64::MIN - bits } else { bits }
        };
        key(a).abs_diff(key(b))
    }

    /// Tracks the worst disagreement with `std` and fails on any over the bound.
    #[derive(Default)]
    struct Worst {
        ulps: u64,
        abs: f64,
        cases: usize,
    }

    fn check_atan2(y: f64, x: f64, worst: &mut Worst) {
        let want = y.atan2(x);
        let got = atan2(y, x);
        worst.cases += 1;
        if want.is_nan() {
            assert!(got.is_nan(), "atan2({y:e}, {x:e}) = {got:e}, want NaN");
            return;
        }
        let (u, d) = (ulps(got, want), (got - want).abs());
        assert!(
            u <= 2 && d <= 1e-15,
            "atan2({y:e}, {x:e}) = {got:e}, std {want:e}: {u} ulp"
        );
        if want == 0.0 || want.is_infinite() {
            assert_eq!(got.to_bits(), want.to_bits(), "atan2({y:e}, {x:e})");
        }
        worst.ulps = worst.ulps.max(u);
        worst.abs = worst.abs.max(d);
    }

    fn special_values() -> Vec<f64> {
        let mut v = vec![
            0.0,
            f64::MIN_POSITIVE,
            f64::MIN_POSITIVE / 3.0,
            5e-324,
            1e-300,
            1e-160,
            0.5,
            0.66,
            2.0 / 3.0,
            1.0,
            2.0,
            1e160,
            1e300,
            ATAN2_MAX_ARG,
            ATAN2_MAX_ARG * 1.5,
            f64::MAX,
            f64::INFINITY,
        ];
        v.extend(v.clone().into_iter().map(|x| -x));
        v.push(f64::NAN);
        v.push(-f64::NAN);
        v
    }

    #[test]
    fn atan2_special_values_match_std() {
        let mut worst = Worst::default();
        let v = special_values();
        for &y in &v {
            for &x in &v {
                check_atan2(y, x, &mut worst);
            }
        }
    }

    /// The accuracy claim: within 2 ulp (and 1e-15 rad) of `std` on every
    /// quadrant, across the whole exponent range, at the kernel's internal
    /// boundaries, and on the engine's own inputs (unit vectors).
    #[test]
    fn atan2_is_within_two_ulp_of_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(20261215);
        let mut worst = Worst::default();
        let sign = |rng: &mut ChaCha8Rng| if rng.random::<bool>() { 1.0 } else { -1.0 };
        const N: usize = 1 << 20;
        for _ in 0..N {
            // Uniform in the square: every quadrant and octant.
            let (y, x) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            check_atan2(y, x, &mut worst);
            // Random bit patterns: every exponent, subnormals, inf and NaN.
            let (y, x) = (f64::from_bits(rng.random()), f64::from_bits(rng.random()));
            check_atan2(y, x, &mut worst);
            // Huge and tiny ratios.
            let x = sign(&mut rng) * 2f64.powf(rng.random_range(-40.0..40.0));
            let y = x * sign(&mut rng) * 2f64.powf(rng.random_range(-70.0..70.0));
            check_atan2(y, x, &mut worst);
            // Ratios near the split at 2/3 and near 1 (the swap of x and y).
            let x = sign(&mut rng) * rng.random_range(0.1..10.0);
            let t = if rng.random::<bool>() { 2.0 / 3.0 } else { 1.0 };
            let y = sign(&mut rng) * x.abs() * t * (1.0 + rng.random_range(-1e-12..1e-12));
            check_atan2(y, x, &mut worst);
            // Eqs. (6)–(7) on a unit reading: roll atan2(−a_y, a_z), pitch
            // atan2(−a_x, √(a_y² + a_z²)).
            let (p, r): (f64, f64) = (rng.random_range(-1.6..1.6), rng.random_range(-3.2..3.2));
            let (sp, cp) = p.sin_cos();
            let (sr, cr) = r.sin_cos();
            let a = [-sp, -sr * cp, cr * cp];
            check_atan2(-a[1], a[2], &mut worst);
            check_atan2(-a[0], (a[1] * a[1] + a[2] * a[2]).sqrt(), &mut worst);
        }
        assert!(worst.cases >= 6 * N);
        assert!(worst.ulps <= 2 && worst.abs <= 1e-15);
    }

    #[test]
    fn atan2_slices_equal_the_scalar_function() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut y: Vec<f64> = (0..1001).map(|_| rng.random_range(-2.0..2.0)).collect();
        let mut x: Vec<f64> = (0..1001).map(|_| rng.random_range(-2.0..2.0)).collect();
        // Special cases mixed in.
        let v = special_values();
        for (i, &s) in v.iter().enumerate() {
            y[3 * i] = s;
            x[3 * i + 1] = s;
            y[3 * i + 2] = s;
            x[3 * i + 2] = -s;
        }
        let mut out = vec![0.0; y.len()];
        atan2_slices(&y, &x, &mut out);
        for ((o, &yi), &xi) in out.iter().zip(&y).zip(&x) {
            assert_eq!(
                o.to_bits(),
                atan2(yi, xi).to_bits(),
                "atan2({yi:e}, {xi:e})"
            );
        }
    }

    #[test]
    fn sin_cos_slices_equal_the_scalar_function() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut x: Vec<f64> = (0..1001).map(|_| rng.random_range(-9.0..9.0)).collect();
        for (i, s) in special_values().into_iter().enumerate() {
            x[5 * i] = s;
        }
        let (mut sin, mut cos) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        sin_cos_slices(&x, &mut sin, &mut cos);
        for ((s, c), &xi) in sin.iter().zip(&cos).zip(&x) {
            let (ws, wc) = sin_cos(xi);
            assert_eq!(
                (s.to_bits(), c.to_bits()),
                (ws.to_bits(), wc.to_bits()),
                "{xi:e}"
            );
        }
    }

    fn check_sin_cos(x: f64, worst: &mut Worst) {
        let (ws, wc) = x.sin_cos();
        let (gs, gc) = sin_cos(x);
        worst.cases += 1;
        for (got, want, what) in [(gs, ws, "sin"), (gc, wc, "cos")] {
            if want.is_nan() {
                assert!(got.is_nan(), "{what}({x:e}) = {got:e}, want NaN");
                continue;
            }
            let (u, d) = (ulps(got, want), (got - want).abs());
            let near_zero = d <= 2f64.powi(-80) * x.abs().max(1.0);
            assert!(
                u <= 2 || near_zero,
                "{what}({x:e}) = {got:e}, std {want:e}: {u} ulp"
            );
            if want == 0.0 {
                assert_eq!(got.to_bits(), want.to_bits(), "{what}({x:e})");
            }
            if !near_zero {
                worst.ulps = worst.ulps.max(u);
            }
            worst.abs = worst.abs.max(d);
        }
    }

    #[test]
    fn sin_cos_is_within_two_ulp_of_std() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut worst = Worst::default();
        for &x in &special_values() {
            check_sin_cos(x, &mut worst);
        }
        const N: usize = 1 << 20;
        for _ in 0..N {
            // Angles, as the engine uses them.
            check_sin_cos(rng.random_range(-7.0..7.0), &mut worst);
            // Up to the fast path's limit, and beyond it.
            check_sin_cos(rng.random_range(-70_000.0..70_000.0), &mut worst);
            // Tiny arguments, down to subnormals.
            let x = 2f64.powf(rng.random_range(-1074.0..0.0));
            check_sin_cos(if rng.random::<bool>() { x } else { -x }, &mut worst);
            // Next to multiples of π/4, where the reduction works hardest.
            let k = rng.random_range(-200i32..200) as f64;
            let x = k * PIO4_HI * (1.0 + rng.random_range(-1e-9..1e-9));
            check_sin_cos(x, &mut worst);
            check_sin_cos(k * PIO4_HI, &mut worst);
        }
        assert!(worst.ulps <= 2);
    }
}
