//! A constant accelerometer offset per sensor (issue 11, docs/accuracy.md
//! §10): the reading is used as `a − b` before the rotation of eq. (5).
//!
//! The offset comes from the vector form of the rotation fit with a ridge
//! penalty,
//! `min_{R, s, b} Σ_t ‖a_t − b − s Rᵀu_t‖² + Nλ‖b‖²`
//! (`u_t` the reference up-vector of eqs. 6–7 inverted, `s` a common scale
//! that takes a gain error of the sensor so that it does not leak into `b`).
//! For fixed `R` and `s` the optimal `b` is `(ā − s Rᵀū)/(1+λ)`; put back,
//! the objective is linear in `R`, `−2s tr(Rᵀ B′)` with
//! `B′ = Σ u_t a_tᵀ − N/(1+λ) ū āᵀ`, so `R` is Wahba's closed form on `B′`
//! for every `s > 0`, then `s` and `b` follow. λ = ∞ gives `b = 0`; the
//! rotation that is stored is then fitted as always (eqs. 5–7, angle
//! residuals) on the corrected readings.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::pass::residual_sums;
use super::samples::RotationSamples;
use super::solver::{FitError, Solver, fit_rotation};
use super::wahba::proper_rotation_of;
use crate::inclination::{Inclination, up_vector};

/// A constant offset of one accelerometer, in its own (sensor) frame, in g:
/// the reading is used as `a − b`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct SensorBias([f64; 3]);

impl SensorBias {
    /// `None` unless every component is finite.
    pub fn from_g(g: [f64; 3]) -> Option<SensorBias> {
        g.iter().all(|v| v.is_finite()).then_some(SensorBias(g))
    }

    /// The offset, g, sensor frame.
    pub fn g(&self) -> [f64; 3] {
        self.0
    }

    pub fn vector(&self) -> Vector3<f64> {
        Vector3::from(self.0)
    }

    /// The corrected reading `a − b`.
    pub fn correct(&self, a: &Vector3<f64>) -> Vector3<f64> {
        a - self.vector()
    }
}

/// The ridge weight λ of a bias fit, per training row (dimensionless): the
/// penalty is `Nλ‖b‖²`, so the fitted offset shrinks by `1/(1+λ)` whatever
/// the session's length. Finite and ≥ 0; "no bias" (λ = ∞) is the absence
/// of a fit.
#[derive(Clone, Copy, Debug, PartialEq, PartialOrd, Serialize, Deserialize)]
#[serde(transparent)]
pub struct BiasRidge(f64);

impl BiasRidge {
    pub fn new(lambda: f64) -> Option<BiasRidge> {
        (lambda.is_finite() && lambda >= 0.0).then_some(BiasRidge(lambda))
    }

    pub fn value(self) -> f64 {
        self.0
    }
}

/// One raw training row of a sensor: its reading (g, sensor frame) and the
/// reference inclination.
#[derive(Clone, Copy, Debug)]
pub struct BiasRow {
    pub reading: Vector3<f64>,
    pub reference: Inclination,
}

/// A row whose reading the rotation fit uses too ([`RotationSamples::new`]).
fn usable(a: &Vector3<f64>) -> bool {
    let n = a.norm();
    n.is_finite() && n > 1e-9
}

/// The ridge-regularised offset of one sensor (see the module docs); `None`
/// if the rows do not determine it (none usable, or a degenerate scale).
pub(crate) fn fit_bias<'a>(
    rows: impl IntoIterator<Item = &'a BiasRow>,
    ridge: BiasRidge,
) -> Option<SensorBias> {
    let (mut n, mut sum_a, mut sum_u, mut m) =
        (0usize, Vector3::zeros(), Vector3::zeros(), Matrix3::zeros());
    for row in rows {
        if !usable(&row.reading) {
            continue;
        }
        let u = up_vector(row.reference).0;
        n += 1;
        sum_a += row.reading;
        sum_u += u;
        m += u * row.reading.transpose();
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let shrink = 1.0 / (1.0 + ridge.0);
    let b_prime = m - sum_u * sum_a.transpose() * (shrink / nf);
    let (r, _) = proper_rotation_of(&b_prime);
    let (mean_a, mean_u) = (sum_a / nf, sum_u / nf);
    // ∂/∂s = 0 with b = (ā − s Rᵀū)/(1+λ) put in: s = tr(RᵀB′) / N(1 − ‖ū‖²/(1+λ)).
    let denominator = nf * (1.0 - mean_u.norm_squared() * shrink);
    let s = r.component_mul(&b_prime).sum() / denominator;
    if !(denominator > 1e-12 * nf && s.is_finite() && s > 0.0) {
        return None;
    }
    let b = (mean_a - r.transpose() * mean_u * s) * shrink;
    SensorBias::from_g([b.x, b.y, b.z])
}

/// The rotation fit's samples of `rows`, each reading corrected by `bias`
/// (none: the raw readings, exactly as without a bias).
pub(crate) fn corrected_samples<'a>(
    rows: impl IntoIterator<Item = &'a BiasRow>,
    bias: Option<SensorBias>,
) -> RotationSamples {
    RotationSamples::new(rows.into_iter().map(|r| {
        let a = match bias {
            Some(b) => b.correct(&r.reading),
            None => r.reading,
        };
        (a, r.reference)
    }))
}

/// One cross-validation fold of one sensor: bias (if `ridge`) and rotation
/// (exact solver) fitted on `train`, scored on `held`. Returns the held-out
/// sum of squared pitch and roll errors (rad²) and its row count.
pub(crate) fn held_out_sse(
    train: &[&BiasRow],
    held: &[&BiasRow],
    ridge: Option<BiasRidge>,
) -> Result<(f64, usize), FitError> {
    let bias = match ridge {
        Some(l) => Some(fit_bias(train.iter().copied(), l).ok_or(FitError::NoSamples)?),
        None => None,
    };
    let fit = fit_rotation(
        &corrected_samples(train.iter().copied(), bias),
        Solver::Exact,
    )?;
    let held = corrected_samples(held.iter().copied(), bias);
    let (_, pitch, roll) = residual_sums(&held, fit.rotation.matrix());
    Ok((pitch + roll, held.len()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::test_support::{protocol_postures, random_rotation};
    use crate::rotation::geodesic_angle;
    use crate::units::Degrees;
    use proptest::prelude::*;

    /// Rows a sensor mounted with `truth` reports with a constant offset
    /// `bias` and a gain error `scale`.
    fn rows(
        truth: &nalgebra::Rotation3<f64>,
        postures: &[(f64, f64)],
        bias: Vector3<f64>,
        scale: f64,
    ) -> Vec<BiasRow> {
        postures
            .iter()
            .map(|&(p, r)| {
                let reference = Inclination {
                    pitch: Degrees(p).to_radians(),
                    roll: Degrees(r).to_radians(),
                };
                BiasRow {
                    reading: truth.inverse() * up_vector(reference).0 * scale + bias,
                    reference,
                }
            })
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// Postures that tilt both ways pin the offset: without a penalty it
        /// is recovered exactly, and the rotation fitted on the corrected
        /// readings is the true one.
        #[test]
        fn a_known_bias_is_recovered(seed in 0u64..10_000, bx in -0.05f64..0.05, by in -0.05f64..0.05, bz in -0.05f64..0.05) {
            let truth = random_rotation(seed);
            let b = Vector3::new(bx, by, bz);
            let rows = rows(&truth, &protocol_postures(), b, 0.98);
            let fitted = fit_bias(&rows, BiasRidge::new(0.0).unwrap()).unwrap();
            prop_assert!((fitted.vector() - b).norm() < 1e-9, "{:?} vs {b:?}", fitted);
            let fit = fit_rotation(&corrected_samples(&rows, Some(fitted)), Solver::Exact).unwrap();
            prop_assert!(geodesic_angle(&fit.rotation, &truth).to_degrees().0 < 1e-6);
            // Without the correction the rotation is off.
            let raw = fit_rotation(&corrected_samples(&rows, None), Solver::Exact).unwrap();
            prop_assert!(fit.cost < raw.cost || b.norm() < 1e-3);
        }
    }

    #[test]
    fn the_penalty_shrinks_toward_no_bias() {
        let truth = random_rotation(4);
        let b = Vector3::new(0.03, -0.02, 0.01);
        let rows = rows(&truth, &protocol_postures(), b, 1.0);
        let mut last = f64::INFINITY;
        for lambda in [0.0, 0.01, 0.1, 1.0, 10.0, 1e6] {
            let n = fit_bias(&rows, BiasRidge::new(lambda).unwrap())
                .unwrap()
                .vector()
                .norm();
            assert!(n < last, "λ {lambda}: {n} ≥ {last}");
            last = n;
        }
        assert!(last < 1e-7, "{last}");
    }

    #[test]
    fn no_bias_is_the_plain_rotation_fit_exactly() {
        let truth = random_rotation(8);
        let rows = rows(
            &truth,
            &protocol_postures(),
            Vector3::new(0.02, 0.0, 0.0),
            1.0,
        );
        let raw = RotationSamples::new(rows.iter().map(|r| (r.reading, r.reference)));
        assert_eq!(
            fit_rotation(&corrected_samples(&rows, None), Solver::Exact).unwrap(),
            fit_rotation(&raw, Solver::Exact).unwrap()
        );
    }

    #[test]
    fn bad_values_are_refused() {
        assert_eq!(BiasRidge::new(-1.0), None);
        assert_eq!(BiasRidge::new(f64::INFINITY), None);
        assert_eq!(BiasRidge::new(f64::NAN), None);
        assert_eq!(SensorBias::from_g([0.0, f64::NAN, 0.0]), None);
        assert_eq!(fit_bias(&[], BiasRidge::new(1.0).unwrap()), None);
        // One posture without a penalty: the offset along gravity cannot be
        // told from the scale.
        let truth = random_rotation(2);
        let one = rows(&truth, &[(0.0, 0.0); 20], Vector3::zeros(), 1.0);
        assert_eq!(fit_bias(&one, BiasRidge::new(0.0).unwrap()), None);
    }
}
