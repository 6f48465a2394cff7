//! The exact solver's refinement: Levenberg–Marquardt with exact Newton
//! steps over a small rotation about the Wahba start (no bounds, no gimbal
//! lock), warm-started on a subsample for large data sets.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::lm::LmSettings;
use super::pass::{Pass, accumulate};
use super::samples::RotationSamples;
use crate::rotation::nearest_rotation;

/// With at least this many rows, the exact solver first converges on every
/// [`SUBSAMPLE_STRIDE`]-th row and only then iterates on all of them. This is
/// a warm start and nothing more: the second stage is the same LM loop with
/// the same tolerances on the full data, so the answer is still the
/// full-data optimum. It saves a full pass (of three): on the simulator's
/// sessions the subsample's optimum is ~4× closer to the full one than the
/// Wahba start, close enough that one Newton step on all rows lands within
/// [`FINAL_STEP_MAX`](super::lm::FINAL_STEP_MAX). The warm start itself stops at a Newton step under
/// [`WARM_FINAL_STEP_MAX`].
const SUBSAMPLE_MIN_ROWS: usize = 8192;
const SUBSAMPLE_STRIDE: usize = 8;

/// The warm start's `final_step_max`: its optimum is ~1e-3 rad from the
/// full-data one anyway, so converging it past a 1e-5 rad Newton step (one
/// more subsample pass) moved the full stage's start by ~1e-11 rad and
/// changed nothing after it.
const WARM_FINAL_STEP_MAX: f64 = 1e-5;

/// The damped Newton step `δ = −(A + μ diag JᵀJ)⁻¹ g` on the exact Hessian
/// `A = JᵀJ + Σ e∇²e` (quadratic convergence, where Gauss–Newton converges
/// only linearly on these non-zero-residual problems), falling back to
/// `A = JᵀJ` where the damped Hessian is not positive definite (far from a
/// minimum). Returns the step, whether it is the Newton one, and `−gᵀδ`,
/// the cost decrease the quadratic model predicts for the undamped Newton
/// step (`gᵀA⁻¹g`); `None` if both matrices are singular.
fn newton_step(p: &Pass, mu: f64) -> Option<(Vector3<f64>, bool, f64)> {
    let n = &p.normal;
    for (model, newton) in [(p.hessian(), true), (n.h, false)] {
        let mut a = model;
        for i in 0..3 {
            a[(i, i)] += mu * n.h[(i, i)].max(1e-12);
        }
        if let Some(c) = a.cholesky() {
            let delta = -c.solve(&n.g);
            return Some((delta, newton, -n.g.dot(&delta)));
        }
    }
    None
}

/// The result of the exact solver's refinement.
pub(super) struct Refined {
    pub(super) rotation: Matrix3<f64>,
    pub(super) cost: f64,
    pub(super) pitch_sse: f64,
    pub(super) roll_sse: f64,
    /// Full or subsample passes after the first of each stage.
    pub(super) iterations: usize,
}

/// LM over a small rotation about the current estimate (no bounds needed,
/// no gimbal lock), with exact Newton steps.
///
/// Every rotation is re-orthonormalised before it is evaluated, so the
/// returned cost is the cost at the returned rotation. The loop stops
/// - after a Newton step shorter than `final_step_max` ([`FINAL_STEP_MAX`](super::lm::FINAL_STEP_MAX)
///   for the full data), taken unevaluated;
/// - before a step whose predicted decrease is below `cost_tolerance` of
///   the cost or shorter than `step_tolerance`: the cost sum cannot resolve
///   it (evaluating such steps only produced rejections on rounding noise);
/// - after an evaluated step that decreased the cost by less than that.
fn lm_rotvec(samples: &RotationSamples, start: &Matrix3<f64>, lm: LmSettings) -> Refined {
    let mut r = nearest_rotation(start).into_inner();
    let mut p = accumulate::<true>(samples, &r);
    let mut mu = 1e-6;
    let mut iterations = 0;
    let done = |r: Matrix3<f64>, p: &Pass, iterations| Refined {
        rotation: r,
        cost: p.normal.cost,
        pitch_sse: p.pitch.sse,
        roll_sse: p.roll.sse,
        iterations,
    };
    while iterations < lm.max_iterations {
        let Some((delta, newton, predicted)) = newton_step(&p, mu) else {
            break;
        };
        let step = delta.norm();
        if step < lm.step_tolerance || predicted <= lm.cost_tolerance * p.normal.cost.max(1e-300) {
            break;
        }
        let candidate = nearest_rotation(&(Rotation3::new(delta).matrix() * r)).into_inner();
        if newton && step < lm.final_step_max {
            let (pitch_sse, roll_sse) = (p.pitch.sse_after(&delta), p.roll.sse_after(&delta));
            if pitch_sse >= 0.0 && roll_sse >= 0.0 {
                return Refined {
                    rotation: candidate,
                    cost: pitch_sse + roll_sse,
                    pitch_sse,
                    roll_sse,
                    iterations: iterations + 1,
                };
            }
        }
        iterations += 1;
        let next = accumulate::<true>(samples, &candidate);
        if next.normal.cost <= p.normal.cost {
            let decrease = p.normal.cost - next.normal.cost;
            r = candidate;
            p = next;
            mu = (mu / 3.0).max(1e-12);
            if decrease <= lm.cost_tolerance * p.normal.cost.max(1e-300) {
                break;
            }
        } else {
            mu *= 4.0;
            if mu > 1e12 {
                break;
            }
        }
    }
    done(r, &p, iterations)
}

/// The exact solver's refinement from `start`: a warm start on a strided
/// subsample for large data sets (see [`SUBSAMPLE_MIN_ROWS`]), then LM on
/// all rows.
pub(super) fn refine_rotation(
    samples: &RotationSamples,
    start: Matrix3<f64>,
    lm: LmSettings,
) -> Refined {
    refine_rotation_with(samples, start, lm, SUBSAMPLE_MIN_ROWS)
}

fn refine_rotation_with(
    samples: &RotationSamples,
    start: Matrix3<f64>,
    lm: LmSettings,
    subsample_min_rows: usize,
) -> Refined {
    let mut r = start;
    let mut iterations = 0;
    if samples.len() >= subsample_min_rows {
        let warm_lm = LmSettings {
            final_step_max: WARM_FINAL_STEP_MAX,
            ..lm
        };
        let warm = lm_rotvec(&samples.every(SUBSAMPLE_STRIDE), &r, warm_lm);
        r = warm.rotation;
        iterations += warm.iterations;
    }
    let mut full = lm_rotvec(samples, &r, lm);
    full.iterations += iterations;
    full
}
