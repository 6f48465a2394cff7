//! The paper's solver: bounded least squares over the Euler angles of
//! eq. (4), (φ, θ, ψ) ∈ [0, 2π]³, from seeded random starts (MATLAB's
//! `lsqcurvefit` under `MultiStart`).

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::lm::{LmSettings, PAPER_LM};
use super::pass::{Normal, normal_equations_rotvec};
use super::samples::RotationSamples;
use crate::rotation::EulerAngles;

/// Solves `(H + μ diag H) δ = −g`; `None` if singular.
fn damped_step(n: &Normal, mu: f64) -> Option<Vector3<f64>> {
    let mut a = n.h;
    for i in 0..3 {
        a[(i, i)] += mu * n.h[(i, i)].max(1e-12);
    }
    a.cholesky().map(|c| -c.solve(&n.g))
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

/// `MultiStart`: [`refine_euler_bounded`] from `starts` (at least one)
/// seeded random points of the box, the lowest cost kept. Returns the
/// angles, their cost and the iterations summed over the starts; `None`
/// when `stop`, asked before each start, says so.
pub(super) fn multistart(
    samples: &RotationSamples,
    starts: usize,
    seed: u64,
    stop: &dyn Fn() -> bool,
) -> Option<(EulerAngles, f64, usize)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(EulerAngles, f64)> = None;
    let mut total = 0;
    for _ in 0..starts {
        use std::f64::consts::TAU;
        if stop() {
            return None;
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
    Some((q, cost, total))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::pass::cost_at;
    use crate::fit::test_support::{protocol_postures, random_rotation, samples_for};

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
}
