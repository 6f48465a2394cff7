//! Fusing the calibrated sensors into one trunk pitch and roll (paper §2.3,
//! eqs. 8–9), and a gain-corrected model that goes beyond the paper.
//!
//! Every model is linear in per-row features, so each is fitted from the
//! sufficient statistics `XᵀX`, `Xᵀy`, `yᵀy` of the training rows
//! ([`GramStats`]) — per cross-validation fold, per sensor subset — without
//! touching the rows again. The feature vector of a row is
//! `z = [1, P_1..P_n, R_1..R_n, ρ_P, ρ_R]`: intercept, each sensor's pitch and
//! roll (degrees, after its rotation), and the smoothed angular rates
//! (degrees/second) of the sensors ([`StreamState`]).
//!
//! Models (pitch and roll fitted separately):
//! - **weighted** (eq. 8): `ā = Σ w_k a_k / Σ w_k`, `w ∈ [0,1]`. Dividing by the
//!   sum makes only the normalised weights matter, so this is least squares
//!   over the simplex: a convex QP, solved to its exact optimum by an
//!   active-set method (`simplex::simplex_least_squares`).
//! - **townsend** (eq. 9): the effective weight of sensor k is
//!   `Π_{i≠k} σ_i² / Σ_i Π_{j≠i} σ_j²`, which equals `(1/σ_k²) / Σ_i 1/σ_i²`
//!   when no σ is zero: inverse-variance weights. With σ ∈ [−1, 1] these reach
//!   every point of the open simplex (and its vertices), so the Townsend
//!   least-squares optimum *is* the weighted optimum (approached in the
//!   limit where a weight is zero) — which is why the paper's Table 3 columns
//!   coincide. We fit it exactly by mapping the optimal weights to σ.
//! - **gain**: `ā = c + Σ β_k a_k [+ Σ γ_k b_k] [+ δ ρ_a]` with weights free in
//!   sum (a per-sensor gain: soft tissue tilts less or more than the trunk, an
//!   error no rotation and no weights summing to one can undo — paper §3.1 and
//!   §4), an offset, optional cross-terms from the other axis (tissue couples
//!   pitch and roll) and an optional rate term (tissue lags the trunk:
//!   `a_k(t) ≈ g·θ(t − τ) ≈ g(θ − τθ̇)`). It is ridge-regularised *toward the
//!   weighted solution* (`c = 0, β = w*, γ = 0, δ = 0`): an infinite penalty
//!   gives back exactly the paper's model, so the family nests it. The terms
//!   and the penalty are chosen by leave-one-group-out cross-validation
//!   (groups = trials, or holds for a one-trial goniometer session), so a
//!   five-posture calibration cannot buy a low training error with overfit
//!   gains: when nothing generalises, the penalty goes to infinity.

//!
//! Code map: `types` (the vocabulary every model shares), `stats` (features
//! and sufficient statistics), `simplex` (eq. 8), `townsend` (eq. 9), `gain`
//! (the gain-corrected model), `model_search` (choosing its terms and
//! penalty), `prior` (its empirical-Bayes prior from other recipients'
//! calibrations), `consistency` (the sensors' agreement on a goniometer
//! session's unreferenced rows, added to that prior's fit), `set` (the fitted [`FusionSet`] and its refits
//! on fewer sensors), `cross_validation` (fitting every model and choosing
//! the default), `angles` (eqs. 5–7 for a frame's sensors), `stream` (the
//! rate history) and `fuser` (the compiled run-time [`Fuser`]).

mod angles;
mod consistency;
mod cross_validation;
mod fuser;
mod gain;
mod model_search;
mod prefilter;
mod prior;
mod set;
mod simplex;
mod stats;
mod stream;
#[cfg(test)]
mod test_support;
mod townsend;
mod types;

pub use angles::UsableRange;
pub use consistency::{Consistency, ConsistencyMean, ConsistencyRows, ConsistencyWeight};

pub(crate) use cross_validation::{FoldScores, beats_fold_by_fold, fit_fusions_scored};
pub(crate) use fuser::frame_features;
pub use fuser::{FusedFrame, Fuser};
pub use gain::{GainAxis, GainTerms};
#[cfg(test)]
pub(crate) use model_search::segment_plans;
pub use model_search::{
    BLOCK_GAP_S, BLOCKS_PER_TRIAL, ModelSearch, SEGMENT_MIN_HOLD_S, SEGMENT_SPEED_WINDOW_S,
    SEGMENT_STILL_DEG_S,
};
pub(crate) use model_search::{
    BlockPart, MAX_SEGMENTS_PER_TRIAL, Reach, SegmentPart, block_group, segment_group,
};
pub(crate) use prefilter::CANDIDATE_CUTOFFS_HZ;
pub use prefilter::PreFilter;
pub(crate) use prior::corrections;
pub use prior::{
    AxisPrior, MIN_PRIOR_CALIBRATIONS, Moments, PriorError, PriorSource, SitePrior, empirical_prior,
};
pub use set::{CvError, FoldBy, FusionSet, PreFilterScore};
pub(crate) use stats::FusionTrainingSet;
pub use stats::GramStats;
pub use stream::StreamState;
pub use townsend::townsend_weights;
pub use types::{FusionError, FusionKind, MAX_SENSORS, PerAxis, SensorMask};
