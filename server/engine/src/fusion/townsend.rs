//! Eq. (9), Townsend's weights from σ, and the σ that reproduce given
//! weights: eq. (9)'s weights are inverse-variance weights, which reach
//! every point of the simplex, so the Townsend optimum is the eq. (8) one.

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
pub(super) fn townsend_sigma_for(w: &[f64]) -> Vec<f64> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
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
}
