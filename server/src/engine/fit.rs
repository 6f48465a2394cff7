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

use super::inclination::{Inclination, inclination_jacobian, pitch_of, roll_of, up_vector};
use super::rotation::{EulerAngles, nearest_rotation};
use super::units::wrap_radians;

/// Which rotation solver to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum Solver {
    /// Closed-form Wahba start + Levenberg–Marquardt polish (the default).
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

impl Default for Solver {
    fn default() -> Self {
        Solver::Exact
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("no usable training rows (need a finite, non-zero reading with a known reference)")]
    NoSamples,
    #[error("the paper solver needs at least one start")]
    NoStarts,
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
    /// LM iterations (summed over starts for the paper solver).
    pub iterations: usize,
}

/// The training data of one sensor: normalised readings and reference angles.
#[derive(Clone, Debug, Default)]
pub struct RotationSamples {
    dirs: Vec<Vector3<f64>>,
    /// (pitch, roll) in radians.
    targets: Vec<(f64, f64)>,
}

impl RotationSamples {
    /// Keeps the pairs whose reading is finite and non-zero; pitch and roll
    /// of a vector do not depend on its length, so readings are normalised.
    pub fn new(readings: impl IntoIterator<Item = (Vector3<f64>, Inclination)>) -> Self {
        let mut s = Self::default();
        for (a, target) in readings {
            let n = a.norm();
            if n.is_finite() && n > 1e-9 {
                s.dirs.push(a / n);
                s.targets.push((target.pitch.0, target.roll.0));
            }
        }
        s
    }

    pub fn len(&self) -> usize {
        self.dirs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dirs.is_empty()
    }
}

/// Wahba's problem: the rotation `R` minimising `Σ |u_t − R â_t|²`, by SVD of
/// `B = Σ u_t â_tᵀ` (Markley's solution, with the sign fix for a proper
/// rotation).
pub fn wahba_rotation(samples: &RotationSamples) -> (Rotation3<f64>, WahbaDiagnostics) {
    let mut b = Matrix3::zeros();
    for (d, &(p, r)) in samples.dirs.iter().zip(&samples.targets) {
        let u = up_vector(Inclination {
            pitch: super::units::Radians(p),
            roll: super::units::Radians(r),
        });
        b += u.0 * d.transpose();
    }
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

/// The paper's residuals for one row: pitch error and wrapped roll error.
#[inline]
fn residuals(a: &Vector3<f64>, target: (f64, f64)) -> (f64, f64) {
    (pitch_of(a) - target.0, wrap_radians(roll_of(a) - target.1))
}

/// Normal equations of one Gauss–Newton step.
struct Normal {
    h: Matrix3<f64>,
    g: Vector3<f64>,
    cost: f64,
}

/// One streaming pass: cost, `JᵀJ` and `Jᵀe` at rotation `r`, for the
/// left-perturbation `R ← exp([δ]×) R` (so `∂a/∂δ = −[a]×`).
fn normal_equations_rotvec(samples: &RotationSamples, r: &Matrix3<f64>) -> Normal {
    let mut h = Matrix3::zeros();
    let mut g = Vector3::zeros();
    let mut cost = 0.0;
    for (d, &target) in samples.dirs.iter().zip(&samples.targets) {
        let a = r * d;
        let (ep, er) = residuals(&a, target);
        cost += ep * ep + er * er;
        let j = inclination_jacobian(&a) * (-a.cross_matrix());
        let (jp, jr) = (j.row(0).transpose(), j.row(1).transpose());
        h += jp * jp.transpose() + jr * jr.transpose();
        g += jp * ep + jr * er;
    }
    Normal { h, g, cost }
}

fn cost_at(samples: &RotationSamples, r: &Matrix3<f64>) -> f64 {
    samples
        .dirs
        .iter()
        .zip(&samples.targets)
        .map(|(d, &t)| {
            let (ep, er) = residuals(&(r * d), t);
            ep * ep + er * er
        })
        .sum()
}

/// Levenberg–Marquardt settings shared by both solvers.
#[derive(Clone, Copy, Debug)]
struct LmSettings {
    max_iterations: usize,
    /// Stop when the step is smaller than this (radians).
    step_tolerance: f64,
    /// Stop when the relative cost decrease is smaller than this.
    cost_tolerance: f64,
}

const EXACT_LM: LmSettings = LmSettings {
    max_iterations: 100,
    step_tolerance: 1e-12,
    cost_tolerance: 1e-15,
};

/// MATLAB's `lsqcurvefit` defaults (StepTolerance and FunctionTolerance 1e-6,
/// MaxIterations 400), as the paper ran it.
const PAPER_LM: LmSettings = LmSettings {
    max_iterations: 400,
    step_tolerance: 1e-6,
    cost_tolerance: 1e-6,
};

/// Solves `(H + μ diag H) δ = −g`; `None` if singular.
fn damped_step(n: &Normal, mu: f64) -> Option<Vector3<f64>> {
    let mut a = n.h;
    for i in 0..3 {
        a[(i, i)] += mu * n.h[(i, i)].max(1e-12);
    }
    a.cholesky().map(|c| -c.solve(&n.g))
}

/// LM over a small rotation about the current estimate: no bounds needed,
/// no gimbal lock.
fn refine_rotation(
    samples: &RotationSamples,
    start: Matrix3<f64>,
    lm: LmSettings,
) -> (Matrix3<f64>, f64, usize) {
    let mut r = start;
    let mut n = normal_equations_rotvec(samples, &r);
    let mut mu = 1e-6;
    let mut iterations = 0;
    while iterations < lm.max_iterations {
        iterations += 1;
        let Some(delta) = damped_step(&n, mu) else {
            break;
        };
        let candidate = Rotation3::new(delta).matrix() * r;
        let next = normal_equations_rotvec(samples, &candidate);
        if next.cost <= n.cost {
            let decrease = n.cost - next.cost;
            r = candidate;
            n = next;
            mu = (mu / 3.0).max(1e-12);
            if delta.norm() < lm.step_tolerance
                || decrease <= lm.cost_tolerance * n.cost.max(1e-300)
            {
                break;
            }
        } else {
            mu *= 4.0;
            if mu > 1e12 || delta.norm() < lm.step_tolerance {
                break;
            }
        }
    }
    // Re-orthonormalise: many small products accumulate rounding.
    let r = nearest_rotation(&r).into_inner();
    (r, cost_at(samples, &r), iterations)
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
    if samples.is_empty() {
        return Err(FitError::NoSamples);
    }
    let (wahba_r, wahba) = wahba_rotation(samples);
    let (r, cost, iterations) = match solver {
        Solver::Exact => refine_rotation(samples, *wahba_r.matrix(), EXACT_LM),
        Solver::Paper { starts, seed } => {
            if starts == 0 {
                return Err(FitError::NoStarts);
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut best: Option<(EulerAngles, f64)> = None;
            let mut total = 0;
            for _ in 0..starts {
                use std::f64::consts::TAU;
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
            (q.matrix(), cost, total)
        }
    };
    let rotation = Rotation3::from_matrix_unchecked(r);
    let (mut sp, mut sr) = (0.0, 0.0);
    for (d, &t) in samples.dirs.iter().zip(&samples.targets) {
        let (ep, er) = residuals(&(r * d), t);
        sp += ep * ep;
        sr += er * er;
    }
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
    use crate::engine::rotation::geodesic_angle;
    use crate::engine::units::{Degrees, Radians};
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
