//! Eq. (8), the weighted average: `ā = Σ w_k a_k / Σ w_k` with `w ∈ [0,1]`.
//! Only the normalised weights matter, so fitting it is least squares over
//! the simplex, a convex QP solved to its exact optimum.

use nalgebra::{DMatrix, DVector};

use super::stats::{GramStats, Layout};
use super::types::{Axis, FusionError, SensorMask};

/// The exact minimiser of `wᵀGw − 2cᵀw` subject to `w ≥ 0`, `Σw = 1`: a
/// primal active-set method (Nocedal & Wright, Algorithm 16.3), finite and
/// exact at a KKT point. A ridge of 1e-12·tr(G)/n keeps the subproblems
/// nonsingular when sensors are identical (any split of their weight is then
/// optimal anyway).
fn simplex_least_squares(g: &DMatrix<f64>, c: &DVector<f64>) -> Result<DVector<f64>, FusionError> {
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

/// Weights over the sensors in `mask` (in index order) fitted on `stats`.
pub(super) fn fit_weights(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    mask: SensorMask,
) -> Result<DVector<f64>, FusionError> {
    let idx: Vec<usize> = mask.indices().map(|k| layout.angle(axis, k)).collect();
    simplex_least_squares(&stats.sub_matrix(&idx), &stats.sub_vector(axis, &idx))
}

#[cfg(test)]
mod tests {
    use super::*;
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
    }
}
