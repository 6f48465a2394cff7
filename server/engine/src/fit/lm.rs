//! Levenberg–Marquardt settings shared by both solvers.

/// Levenberg–Marquardt settings shared by both solvers.
#[derive(Clone, Copy, Debug)]
pub(super) struct LmSettings {
    pub(super) max_iterations: usize,
    /// Stop when the step is smaller than this (radians).
    pub(super) step_tolerance: f64,
    /// Stop when the relative cost decrease is smaller than this.
    pub(super) cost_tolerance: f64,
    /// Take a Newton step shorter than this (radians) without evaluating
    /// it, and stop (see [`FINAL_STEP_MAX`]).
    pub(super) final_step_max: f64,
}

pub(super) const EXACT_LM: LmSettings = LmSettings {
    max_iterations: 100,
    step_tolerance: 1e-12,
    cost_tolerance: 1e-15,
    final_step_max: FINAL_STEP_MAX,
};

/// MATLAB's `lsqcurvefit` defaults (StepTolerance and FunctionTolerance 1e-6,
/// MaxIterations 400), as the paper ran it.
pub(super) const PAPER_LM: LmSettings = LmSettings {
    max_iterations: 400,
    step_tolerance: 1e-6,
    cost_tolerance: 1e-6,
    final_step_max: 0.0,
};

/// A Newton step shorter than this (radians) is taken without evaluating the
/// cost at its end: the quadratic model is then exact far below rounding
/// (its third-order error is ~N·|δ|³ ≈ 1e-17 rad² against the cost sum's
/// rounding of ~1e-14 relative), and the rotation it lands on is the
/// optimum to ~|δ|² ≈ 1e-16 rad (quadratic convergence). The cost and its
/// per-axis parts at that rotation come from the same model. This saves the
/// last pass, which could only confirm the step (or reject it on rounding
/// noise).
pub(super) const FINAL_STEP_MAX: f64 = 1e-7;
