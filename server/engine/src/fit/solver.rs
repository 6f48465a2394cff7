//! Fitting one sensor's rotation with the chosen solver.

use nalgebra::Rotation3;
use serde::{Deserialize, Serialize};

use super::exact::refine_rotation;
use super::lm::EXACT_LM;
use super::paper::multistart;
use super::pass::residual_sums;
use super::samples::RotationSamples;
use super::wahba::{WahbaDiagnostics, wahba_rotation};
use crate::rotation::EulerAngles;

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

/// Fits one sensor's rotation with the chosen solver.
pub fn fit_rotation(samples: &RotationSamples, solver: Solver) -> Result<RotationFit, FitError> {
    fit_rotation_until(samples, solver, &|| false)
}

/// [`fit_rotation`], asking `stop` before each of the paper solver's starts
/// (one start can take a tenth of a second on a long session, and a job of
/// thousands of starts must still be cancellable).
pub(crate) fn fit_rotation_until(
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
            let (q, cost, total) =
                multistart(samples, starts, seed, stop).ok_or(FitError::Stopped)?;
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
    use crate::fit::pass::normal_equations_rotvec;
    use crate::fit::test_support::{protocol_postures, random_rotation, samples_for};
    use crate::inclination::Inclination;
    use crate::rotation::geodesic_angle;
    use crate::units::Radians;
    use nalgebra::Vector3;
    use proptest::prelude::*;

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
