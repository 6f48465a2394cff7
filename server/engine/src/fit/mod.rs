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

//!
//! Code map: `samples` (one sensor's training rows), `bias` (a per-sensor
//! accelerometer offset, ridge-regularised), `pass` (the streaming
//! pass that accumulates cost, gradient and Hessian), `wahba` (the
//! closed-form start and its diagnostics), `lm` (the Levenberg–Marquardt
//! settings both solvers share), `exact` (LM over a small rotation),
//! `paper` (bounded LM in the Euler angles from random starts) and `solver`
//! (the entry point, [`fit_rotation`]).

mod bias;
mod exact;
mod lm;
mod paper;
mod pass;
mod samples;
mod solver;
#[cfg(test)]
mod test_support;
mod wahba;

pub use bias::{BiasRidge, BiasRow, SensorBias};
pub(crate) use bias::{corrected_samples, fit_bias, held_out_sse};
pub use samples::RotationSamples;
pub(crate) use solver::fit_rotation_until;
pub use solver::{FitError, RotationFit, Solver, fit_rotation};
pub use wahba::WahbaDiagnostics;
pub(crate) use wahba::wahba_rotation;
