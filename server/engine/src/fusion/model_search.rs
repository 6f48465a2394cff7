//! Choosing the gain model's terms and penalty by leave-one-group-out
//! cross-validation, under one of two rules ([`ModelSearch`]), and the nested
//! cross-validation that measures what the choice itself costs.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use super::consistency::Consistency;
use super::gain::{
    GAIN_LAMBDAS, GainTerms, PER_TERM_BASE_LAMBDAS, PER_TERM_RATE_LAMBDAS, fit_gain, weighted_coefs,
};
use super::prior::{AxisPrior, eb_strength, fit_toward_prior};
use super::simplex::fit_weights;
use super::stats::{GramStats, Layout};
use super::types::{Axis, FusionError, PerAxis, SensorMask};

/// How a calibration chooses the gain model (issue 11).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelSearch {
    /// The terms of calibrations before issue 11 (one common rate) and the
    /// conservative rule: beat the weighted model fold by fold, then the
    /// one-standard-error rule.
    #[default]
    Conservative,
    /// [`Self::Conservative`], and an axis keeps its gain model only if the
    /// nested cross-validation of that choice beats the weighted model's
    /// cross-validation.
    ConservativeGated,
    /// Also each sensor's own smoothed rate as a term, and the plain
    /// minimum of the pooled leave-one-group-out error.
    CvMinimum,
    /// [`Self::CvMinimum`] with the nested gate of
    /// [`Self::ConservativeGated`].
    CvMinimumGated,
    /// The gain model fitted as [`Self::Conservative`] does (and reported,
    /// selectable), but the default is always the weighted model: five
    /// goniometer holds cannot show which gain terms generalise
    /// (docs/accuracy.md, section 4).
    WeightedDefault,
    /// The gain model (`CrossSensorRate` terms) shrunk toward an
    /// empirical-Bayes prior from other recipients' calibrations at the same
    /// body sites (`fusion::prior`), with its empirical-Bayes strength, and
    /// it is the default: the holds cannot judge the terms the prior brings
    /// (rates), so the evidence for it is other recipients' held-out data
    /// (docs/accuracy.md, section 4). Needs a prior.
    EmpiricalPrior,
    /// [`Self::EmpiricalPrior`], but the default only if its
    /// leave-one-group-out error beats the weighted model's (the usual rule).
    EmpiricalPriorCv,
    /// [`Self::CvMinimum`] on smaller folds: each training trial cut into
    /// [`BLOCKS_PER_TRIAL`] contiguous blocks, leave-one-block-out, with the
    /// neighbouring blocks' rows within [`BLOCK_GAP_S`] of the held-out
    /// block left out of its training (smoothing and tissue lag leak across
    /// a boundary). Motion capture only (round 3, docs/accuracy.md §8).
    CvMinimumBlocks,
    /// [`Self::CvMinimum`] with, besides its candidates, separate penalties
    /// for the rate terms and for the gain and offset terms
    /// ([`PER_TERM_BASE_LAMBDAS`] × [`PER_TERM_RATE_LAMBDAS`]).
    CvMinimumPerTerm,
    /// Both: [`Self::CvMinimumBlocks`]' folds, [`Self::CvMinimumPerTerm`]'s
    /// candidates.
    CvMinimumBlocksPerTerm,
    /// [`Self::CvMinimum`] on the trials' holds and transitions: segments
    /// found from the *reference* angle (known at training), a hold where
    /// its speed stays below [`SEGMENT_STILL_DEG_S`] for at least
    /// [`SEGMENT_MIN_HOLD_S`], a transition between holds;
    /// leave-one-segment-out with a [`BLOCK_GAP_S`] gap at each boundary.
    /// A calibration with a training trial without any hold falls back to
    /// [`Self::CvMinimumBlocks`]' folds (`FusionSet::fold_by` says which
    /// were used). Motion capture only (docs/accuracy.md §11).
    CvMinimumSegments,
}

/// [`ModelSearch::CvMinimumBlocks`]: blocks per training trial.
pub const BLOCKS_PER_TRIAL: u32 = 4;
/// [`ModelSearch::CvMinimumBlocks`]: the gap left out of training on each
/// side of a held-out block, seconds (the 0.1 s rate smoothing and lags of
/// up to ~0.3 s, with margin; fixed before any run).
pub const BLOCK_GAP_S: f64 = 1.0;
/// [`ModelSearch::CvMinimumSegments`]: the reference speed (°/s, norm of
/// pitch and roll rates over [`SEGMENT_SPEED_WINDOW_S`]) below which the
/// trunk is still: about twice the fastest sway plus reference noise seen
/// inside the simulator's holds (7.5–8.8°/s) and half the slowest peak of
/// its posture changes (43°/s; `standard`, seeds 4, 5, 9).
pub const SEGMENT_STILL_DEG_S: f64 = 20.0;
/// A still run this long (s) or longer is a hold; shorter pauses belong to
/// their transition.
pub const SEGMENT_MIN_HOLD_S: f64 = 1.0;
/// The centred window (s) over which the reference speed is measured
/// (averages out optical reference noise: 0.3° per sample in the simulator).
pub const SEGMENT_SPEED_WINDOW_S: f64 = 0.5;

impl ModelSearch {
    pub const ALL: [ModelSearch; 11] = [
        ModelSearch::Conservative,
        ModelSearch::ConservativeGated,
        ModelSearch::CvMinimum,
        ModelSearch::CvMinimumGated,
        ModelSearch::WeightedDefault,
        ModelSearch::EmpiricalPrior,
        ModelSearch::EmpiricalPriorCv,
        ModelSearch::CvMinimumBlocks,
        ModelSearch::CvMinimumPerTerm,
        ModelSearch::CvMinimumBlocksPerTerm,
        ModelSearch::CvMinimumSegments,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ModelSearch::Conservative => "conservative",
            ModelSearch::ConservativeGated => "conservative_gated",
            ModelSearch::CvMinimum => "cv_minimum",
            ModelSearch::CvMinimumGated => "cv_minimum_gated",
            ModelSearch::WeightedDefault => "weighted_default",
            ModelSearch::EmpiricalPrior => "empirical_prior",
            ModelSearch::EmpiricalPriorCv => "empirical_prior_cv",
            ModelSearch::CvMinimumBlocks => "cv_minimum_blocks",
            ModelSearch::CvMinimumPerTerm => "cv_minimum_per_term",
            ModelSearch::CvMinimumBlocksPerTerm => "cv_minimum_blocks_per_term",
            ModelSearch::CvMinimumSegments => "cv_minimum_segments",
        }
    }

    /// Whether the folds are blocks of trials ([`Self::CvMinimumBlocks`]).
    pub fn block_folds(self) -> bool {
        matches!(
            self,
            ModelSearch::CvMinimumBlocks | ModelSearch::CvMinimumBlocksPerTerm
        )
    }

    /// Whether the folds are holds and transitions
    /// ([`Self::CvMinimumSegments`]).
    pub fn segment_folds(self) -> bool {
        self == ModelSearch::CvMinimumSegments
    }

    /// Whether the rate terms get their own penalty among the candidates.
    fn per_term(self) -> bool {
        matches!(
            self,
            ModelSearch::CvMinimumPerTerm | ModelSearch::CvMinimumBlocksPerTerm
        )
    }

    /// Whether the gain model is shrunk toward a prior from other
    /// recipients (which the calibration must then be given).
    pub fn uses_prior(self) -> bool {
        matches!(
            self,
            ModelSearch::EmpiricalPrior | ModelSearch::EmpiricalPriorCv
        )
    }

    /// Whether the gain model is the default whatever its cross-validation.
    pub(super) fn gain_always_default(self) -> bool {
        self == ModelSearch::EmpiricalPrior
    }

    /// Whether the plain minimum (not the conservative rule) chooses.
    fn plain_minimum(self) -> bool {
        matches!(
            self,
            ModelSearch::CvMinimum
                | ModelSearch::CvMinimumGated
                | ModelSearch::CvMinimumBlocks
                | ModelSearch::CvMinimumPerTerm
                | ModelSearch::CvMinimumBlocksPerTerm
                | ModelSearch::CvMinimumSegments
        )
    }

    /// Whether the nested cross-validation may veto the gain model.
    pub(super) fn gated(self) -> bool {
        matches!(
            self,
            ModelSearch::ConservativeGated | ModelSearch::CvMinimumGated
        )
    }

    /// Whether the gain model may become the calibration's default.
    pub(super) fn gain_may_default(self) -> bool {
        self != ModelSearch::WeightedDefault
    }

    /// Whether the training statistics need each sensor's own rates.
    pub(crate) fn sensor_rates(self) -> bool {
        self.plain_minimum() || self.uses_prior()
    }

    fn terms(self, layout: Layout) -> &'static [GainTerms] {
        if self.uses_prior() {
            // Only the prior's model (`prior_candidate`) beside the weighted.
            &[]
        } else if self.plain_minimum() && layout.sensor_rates {
            &GainTerms::ALL
        } else {
            &GainTerms::LEGACY
        }
    }
}

/// One cross-validation fold: the statistics it trains on, the rows it
/// holds out and the weighted (eq. 8) prior fitted on its training rows.
pub(super) struct Fold {
    pub(super) train: GramStats,
    pub(super) held: GramStats,
    pub(super) w: PerAxis<DVector<f64>>,
}

/// Which groups a fold scores (`held`) and which it takes out of its
/// training (`removed`: the held ones and any gap around them).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct FoldPlan {
    pub(crate) held: Vec<u32>,
    pub(crate) removed: Vec<u32>,
}

/// Leave-one-group-out: one fold per group.
pub(super) fn leave_one_group_out(groups: &BTreeMap<u32, GramStats>) -> Vec<FoldPlan> {
    groups
        .keys()
        .map(|&g| FoldPlan {
            held: vec![g],
            removed: vec![g],
        })
        .collect()
}

/// The group of a training row under block folds: block `b` (numbered
/// across trials) has its core `3b + 1` and, within the gap of a boundary
/// with the next or previous block *of the same trial*, its edges `3b` and
/// `3b + 2`.
pub(crate) fn block_group(block: u32, part: BlockPart) -> u32 {
    3 * block + part as u32
}

/// Where in its block a row lies (see [`block_group`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BlockPart {
    /// Within the gap after the previous block of the same trial.
    Start = 0,
    Core = 1,
    /// Within the gap before the next block of the same trial.
    End = 2,
}

/// Leave-one-block-out with a gap: block `b` is scored on all its rows and
/// its neighbours' edges facing it leave the training too.
pub(super) fn block_plans(groups: &BTreeMap<u32, GramStats>) -> Vec<FoldPlan> {
    let blocks: BTreeSet<u32> = groups.keys().map(|g| g / 3).collect();
    blocks
        .into_iter()
        .map(|b| {
            let held: Vec<u32> = (0..3)
                .map(|p| 3 * b + p)
                .filter(|g| groups.contains_key(g))
                .collect();
            let mut removed = held.clone();
            let facing = [
                b.checked_sub(1).map(|p| block_group(p, BlockPart::End)),
                Some(block_group(b + 1, BlockPart::Start)),
            ];
            removed.extend(
                facing
                    .into_iter()
                    .flatten()
                    .filter(|g| groups.contains_key(g)),
            );
            FoldPlan { held, removed }
        })
        .collect()
}

/// Segment folds: at most this many segments per trial (a trial with
/// more falls back to block folds), so that a group names its trial.
pub(crate) const MAX_SEGMENTS_PER_TRIAL: u32 = 1 << 16;

/// The group of a training row under segment folds: segment `s` of the
/// `trial_index`-th training trial (numbered consecutively within the
/// trial, `s < MAX_SEGMENTS_PER_TRIAL - 2`, so no segment of another trial
/// is ever within reach) is `S` (its number across trials), and its rows
/// are split by how many segments *of the same trial* before and after
/// them lie within the gap ([`SegmentPart`]): `9 S + 3 back + fwd`.
pub(crate) fn segment_group(trial_index: u32, segment: u32, part: SegmentPart) -> u32 {
    let s = trial_index * MAX_SEGMENTS_PER_TRIAL + segment;
    9 * s + 3 * part.back as u32 + part.fwd as u32
}

/// How many neighbouring segments a row is within the gap of, on one side.
/// A hold lasts at least [`SEGMENT_MIN_HOLD_S`] ≥ [`BLOCK_GAP_S`] and holds
/// and transitions alternate, so the gap reaches across at most one
/// (short) transition: two segments.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Reach {
    None = 0,
    /// The neighbour.
    One = 1,
    /// The neighbour and the one beyond it.
    Two = 2,
}

/// Where in its segment a row lies (see [`segment_group`]): the segments
/// before (`back`) and after (`fwd`) it within the gap.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct SegmentPart {
    pub(crate) back: Reach,
    pub(crate) fwd: Reach,
}

/// Leave-one-segment-out with a gap: segment `S` is scored on all its rows,
/// and the rows of the segments before and after it that are within the
/// gap of it leave the training too.
pub(crate) fn segment_plans(keys: &BTreeSet<u32>) -> Vec<FoldPlan> {
    let segments: BTreeSet<u32> = keys.iter().map(|g| g / 9).collect();
    let reach = |g: u32| ((g % 9) / 3, g % 3);
    segments
        .into_iter()
        .map(|s| {
            let mut held = Vec::new();
            let mut removed = Vec::new();
            for &g in keys.range(9 * s.saturating_sub(2)..9 * (s + 3)) {
                let (back, fwd) = reach(g);
                let other = g / 9;
                if other == s {
                    held.push(g);
                    removed.push(g);
                } else if (other > s && back >= other - s) || (other < s && fwd >= s - other) {
                    removed.push(g);
                }
            }
            FoldPlan { held, removed }
        })
        .collect()
}

/// Segment folds' outer folds for the nested CV: whole trials (the inner
/// CV of each is leave-one-segment-out on the other trials): the cost of
/// leave-one-segment-out nested in itself grows with the square of ~17
/// segments per trial.
pub(super) fn segment_trial_plans(keys: &BTreeSet<u32>) -> Vec<FoldPlan> {
    let mut trials: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
    for &g in keys {
        trials
            .entry(g / (9 * MAX_SEGMENTS_PER_TRIAL))
            .or_default()
            .push(g);
    }
    trials
        .into_values()
        .map(|held| FoldPlan {
            removed: held.clone(),
            held,
        })
        .collect()
}

/// The sum of `keys`' statistics that are not in `skip` (`None`: none).
fn sum_of(
    groups: &BTreeMap<u32, GramStats>,
    keys: &[u32],
    skip: &BTreeSet<u32>,
) -> Option<GramStats> {
    let mut it = keys
        .iter()
        .filter(|k| !skip.contains(k))
        .filter_map(|k| groups.get(k));
    let first = it.next()?.clone();
    Some(it.fold(first, |acc, g| acc.combine(g, 1.0)))
}

/// The folds of `plans` on `train` (the sum of every group not in `skip`):
/// each fold trains on `train` less its removed groups and scores its held
/// ones, leaving out what `skip` already took. A plan with nothing left to
/// score is no fold.
pub(super) fn folds_of(
    train: &GramStats,
    groups: &BTreeMap<u32, GramStats>,
    plans: &[FoldPlan],
    skip: &BTreeSet<u32>,
    layout: Layout,
) -> Result<Vec<Fold>, FusionError> {
    let full = SensorMask::all(layout.n);
    plans
        .iter()
        .filter_map(|p| {
            let held = sum_of(groups, &p.held, skip)?;
            let removed = sum_of(groups, &p.removed, skip)?;
            Some((held, removed))
        })
        .map(|(held, removed)| {
            let train = train.combine(&removed, -1.0);
            let w = PerAxis::try_from_fn(|axis| fit_weights(&train, layout, axis, full))?;
            Ok(Fold { train, held, w })
        })
        .collect()
}

/// A gain-model candidate and its held-out SSE per fold; `lambda: None` is
/// the weighted model.
pub(super) struct Candidate {
    pub(super) terms: GainTerms,
    pub(super) lambda: Option<f64>,
    /// The rate terms' own penalty (per-term search); `None`: `lambda`.
    pub(super) rate_lambda: Option<f64>,
    pub(super) fold_sse: Vec<f64>,
}

/// Every candidate on `folds` for `axis`, from most to least regularised:
/// the weighted model first, then decreasing λ, for each λ the fewest terms
/// first (ties go to the earlier one under both rules).
pub(super) fn candidates(
    folds: &[Fold],
    layout: Layout,
    axis: Axis,
    search: ModelSearch,
) -> Vec<Candidate> {
    let full = SensorMask::all(layout.n);
    let base_idx = GainTerms::Offset.indices(layout, axis, full);
    let weighted = folds
        .iter()
        .map(|f| f.held.sse(axis, &base_idx, &weighted_coefs(f.w.get(axis))))
        .collect();
    let mut out = vec![Candidate {
        terms: GainTerms::Offset,
        lambda: None,
        rate_lambda: None,
        fold_sse: weighted,
    }];
    let mut push = |terms: GainTerms, lambda: f64, rate_lambda: Option<f64>| {
        let idx = terms.indices(layout, axis, full);
        let fold_sse: Option<Vec<f64>> = folds
            .iter()
            .map(|f| {
                let w = f.w.get(axis);
                fit_gain(&f.train, layout, axis, terms, full, lambda, rate_lambda, w)
                    .map(|beta| f.held.sse(axis, &idx, &beta))
            })
            .collect();
        if let Some(fold_sse) = fold_sse {
            out.push(Candidate {
                terms,
                lambda: Some(lambda),
                rate_lambda,
                fold_sse,
            });
        }
    };
    for &lambda in GAIN_LAMBDAS.iter().rev() {
        for &terms in search.terms(layout) {
            push(terms, lambda, None);
        }
    }
    // After the single-penalty candidates, so that ties keep them.
    if search.per_term() {
        for &lambda in PER_TERM_BASE_LAMBDAS.iter().rev() {
            for &rate in PER_TERM_RATE_LAMBDAS.iter().rev() {
                if rate == lambda {
                    continue;
                }
                for &terms in search.terms(layout) {
                    if terms.has_rates() {
                        push(terms, lambda, Some(rate));
                    }
                }
            }
        }
    }
    out
}

/// The gain model shrunk toward `prior` as a candidate on `folds`, each
/// fold with the empirical-Bayes strength of its own training rows; its
/// `lambda` is the strength on `total` (what the calibration stores).
pub(super) fn prior_candidate(
    folds: &[Fold],
    total: &GramStats,
    layout: Layout,
    axis: Axis,
    prior: &AxisPrior,
    consistency: Option<&Consistency>,
) -> Result<Candidate, FusionError> {
    let full = SensorMask::all(layout.n);
    let idx = GainTerms::CrossSensorRate.indices(layout, axis, full);
    let singular = || FusionError::Inconsistent("gain model toward the prior is singular".into());
    let strength = |train: &GramStats, w: &DVector<f64>, groups: usize| {
        let base_idx = GainTerms::Offset.indices(layout, axis, full);
        let mse = train.sse(axis, &base_idx, &weighted_coefs(w)) / train.rows.max(1) as f64;
        eb_strength(mse, train.rows, groups)
    };
    let fold_sse = folds
        .iter()
        .map(|f| {
            let kappa = strength(&f.train, f.w.get(axis), folds.len() - 1);
            // The consistency rows have no reference: no fold holds them out.
            let c = consistency.map(|c| (c, c.weight(f.train.rows, folds.len() - 1)));
            fit_toward_prior(&f.train, layout, axis, full, prior, f.w.get(axis), kappa, c)
                .map(|beta| f.held.sse(axis, &idx, &beta))
                .ok_or_else(singular)
        })
        .collect::<Result<_, _>>()?;
    let w = fit_weights(total, layout, axis, full)?;
    Ok(Candidate {
        terms: GainTerms::CrossSensorRate,
        lambda: Some(strength(total, &w, folds.len())),
        rate_lambda: None,
        fold_sse,
    })
}

/// The index of the candidate `search` chooses (`candidates[0]`, the
/// weighted model, is always a valid answer).
pub(super) fn choose(search: ModelSearch, candidates: &[Candidate], folds: &[Fold]) -> usize {
    let rows: f64 = folds
        .iter()
        .map(|f| f.held.rows as f64)
        .sum::<f64>()
        .max(1.0);
    let pooled = |c: &Candidate| c.fold_sse.iter().sum::<f64>() / rows;
    if search.plain_minimum() {
        candidates
            .iter()
            .enumerate()
            .min_by(|a, b| pooled(a.1).total_cmp(&pooled(b.1)))
            .map_or(0, |(i, _)| i)
    } else {
        one_standard_error_choice(candidates, folds, rows)
    }
}

/// The conservative rule:
/// 1. a candidate is eligible only if it beats the weighted model (always
///    `candidates[0]`) fold by fold: the mean of the paired per-fold MSE
///    differences must exceed their standard error — with five holds, one
///    lucky fold must not replace the paper's model;
/// 2. among the eligible, the one-standard-error rule (Hastie, Tibshirani &
///    Friedman, ESL §7.10): from most to least regularised, the first whose
///    pooled CV MSE is within one standard error of the best.
fn one_standard_error_choice(candidates: &[Candidate], folds: &[Fold], rows: f64) -> usize {
    let fold_rows: Vec<f64> = folds.iter().map(|f| f.held.rows.max(1) as f64).collect();
    let per_fold =
        |sse: &[f64]| -> Vec<f64> { sse.iter().zip(&fold_rows).map(|(s, r)| s / r).collect() };
    let pooled = |sse: &[f64]| sse.iter().sum::<f64>() / rows;
    let base = per_fold(&candidates[0].fold_sse);
    let eligible: Vec<usize> = (0..candidates.len())
        .filter(|&i| {
            if i == 0 {
                return true;
            }
            let diff: Vec<f64> = base
                .iter()
                .zip(per_fold(&candidates[i].fold_sse))
                .map(|(b, m)| b - m)
                .collect();
            let (mean, se) = mean_and_se(&diff);
            mean > se
        })
        .collect();
    let best = *eligible
        .iter()
        .min_by(|&&a, &&b| {
            pooled(&candidates[a].fold_sse).total_cmp(&pooled(&candidates[b].fold_sse))
        })
        .expect("the weighted model is always eligible");
    let threshold =
        pooled(&candidates[best].fold_sse) + mean_and_se(&per_fold(&candidates[best].fold_sse)).1;
    eligible
        .into_iter()
        .find(|&i| pooled(&candidates[i].fold_sse) <= threshold)
        .expect("the best candidate satisfies its own threshold")
}

/// Mean and standard error of per-fold values.
pub(super) fn mean_and_se(v: &[f64]) -> (f64, f64) {
    let k = v.len() as f64;
    let mean = v.iter().sum::<f64>() / k;
    let var = v.iter().map(|m| (m - mean) * (m - mean)).sum::<f64>() / (k - 1.0).max(1.0);
    (mean, (var / k).sqrt())
}

/// Nested cross-validation of the whole choice: for each outer fold of
/// `plans`, `search` chooses terms and penalty by cross-validation on the
/// *other* folds only (less the outer fold's removed rows), the choice is
/// fitted on the outer fold's training rows and scored on its held rows.
/// The gap between this RMSE and the chosen candidate's own CV RMSE is what
/// the selection costs (optimism of the minimum). `None` with fewer than
/// three folds (the inner CV needs two). `outer`: the outer folds when they
/// are not `plans` themselves (segment folds: whole trials); the inner CV
/// is `plans` less every group an outer fold removes.
pub(super) fn nested_cv(
    groups: &BTreeMap<u32, GramStats>,
    plans: &[FoldPlan],
    outer: Option<&[FoldPlan]>,
    total: &GramStats,
    layout: Layout,
    search: ModelSearch,
) -> Result<Option<PerAxis<f64>>, FusionError> {
    if plans.len() < 3 || outer.is_some_and(|o| o.len() < 3) {
        return Ok(None);
    }
    let full = SensorMask::all(layout.n);
    let mut sse = [0.0f64; 2];
    let mut scored = 0usize;
    for (o, outer_plan) in outer.unwrap_or(plans).iter().enumerate() {
        let skip: BTreeSet<u32> = outer_plan.removed.iter().copied().collect();
        let none = BTreeSet::new();
        let (Some(held), Some(removed)) = (
            sum_of(groups, &outer_plan.held, &none),
            sum_of(groups, &outer_plan.removed, &none),
        ) else {
            continue;
        };
        let train = total.combine(&removed, -1.0);
        // With its own folds as the outer ones, every plan but the outer.
        let others: Vec<FoldPlan> = plans
            .iter()
            .enumerate()
            .filter(|&(i, _)| outer.is_some() || i != o)
            .map(|(_, p)| p.clone())
            .collect();
        let inner = folds_of(&train, groups, &others, &skip, layout)?;
        for axis in Axis::BOTH {
            let cands = candidates(&inner, layout, axis, search);
            let pick = &cands[choose(search, &cands, &inner)];
            let w = fit_weights(&train, layout, axis, full)?;
            let (idx, beta) = match pick.lambda {
                None => (
                    GainTerms::Offset.indices(layout, axis, full),
                    weighted_coefs(&w),
                ),
                Some(lambda) => (
                    pick.terms.indices(layout, axis, full),
                    fit_gain(
                        &train,
                        layout,
                        axis,
                        pick.terms,
                        full,
                        lambda,
                        pick.rate_lambda,
                        &w,
                    )
                    .ok_or_else(|| FusionError::Inconsistent("gain model is singular".into()))?,
                ),
            };
            sse[axis as usize] += held.sse(axis, &idx, &beta);
        }
        scored += held.rows;
    }
    let rows = scored.max(1) as f64;
    Ok(Some(PerAxis::from_fn(|axis| {
        (sse[axis as usize] / rows).sqrt()
    })))
}
