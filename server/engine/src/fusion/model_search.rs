//! Choosing the gain model's terms and penalty by leave-one-group-out
//! cross-validation, under one of two rules ([`ModelSearch`]), and the nested
//! cross-validation that measures what the choice itself costs.

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use super::gain::{GAIN_LAMBDAS, GainTerms, fit_gain, weighted_coefs};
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
}

impl ModelSearch {
    pub const ALL: [ModelSearch; 7] = [
        ModelSearch::Conservative,
        ModelSearch::ConservativeGated,
        ModelSearch::CvMinimum,
        ModelSearch::CvMinimumGated,
        ModelSearch::WeightedDefault,
        ModelSearch::EmpiricalPrior,
        ModelSearch::EmpiricalPriorCv,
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
        }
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
        matches!(self, ModelSearch::CvMinimum | ModelSearch::CvMinimumGated)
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

/// One cross-validation fold: the statistics it trains on, the group it
/// holds out and the weighted (eq. 8) prior fitted on its training rows.
pub(super) struct Fold<'a> {
    pub(super) train: GramStats,
    pub(super) held: &'a GramStats,
    pub(super) w: PerAxis<DVector<f64>>,
}

/// The leave-one-group-out folds of `groups`, whose sum is `total`.
pub(super) fn folds_of<'a>(
    total: &GramStats,
    groups: impl Iterator<Item = &'a GramStats>,
    layout: Layout,
) -> Result<Vec<Fold<'a>>, FusionError> {
    let full = SensorMask::all(layout.n);
    groups
        .map(|held| {
            let train = total.combine(held, -1.0);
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
    pub(super) fold_sse: Vec<f64>,
}

/// Every candidate on `folds` for `axis`, from most to least regularised:
/// the weighted model first, then decreasing λ, for each λ the fewest terms
/// first (ties go to the earlier one under both rules).
pub(super) fn candidates(
    folds: &[Fold<'_>],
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
        fold_sse: weighted,
    }];
    for &lambda in GAIN_LAMBDAS.iter().rev() {
        for &terms in search.terms(layout) {
            let idx = terms.indices(layout, axis, full);
            let fold_sse: Option<Vec<f64>> = folds
                .iter()
                .map(|f| {
                    fit_gain(&f.train, layout, axis, terms, full, lambda, f.w.get(axis))
                        .map(|beta| f.held.sse(axis, &idx, &beta))
                })
                .collect();
            if let Some(fold_sse) = fold_sse {
                out.push(Candidate {
                    terms,
                    lambda: Some(lambda),
                    fold_sse,
                });
            }
        }
    }
    out
}

/// The gain model shrunk toward `prior` as a candidate on `folds`, each
/// fold with the empirical-Bayes strength of its own training rows; its
/// `lambda` is the strength on `total` (what the calibration stores).
pub(super) fn prior_candidate(
    folds: &[Fold<'_>],
    total: &GramStats,
    layout: Layout,
    axis: Axis,
    prior: &AxisPrior,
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
            fit_toward_prior(&f.train, layout, axis, full, prior, f.w.get(axis), kappa)
                .map(|beta| f.held.sse(axis, &idx, &beta))
                .ok_or_else(singular)
        })
        .collect::<Result<_, _>>()?;
    let w = fit_weights(total, layout, axis, full)?;
    Ok(Candidate {
        terms: GainTerms::CrossSensorRate,
        lambda: Some(strength(total, &w, folds.len())),
        fold_sse,
    })
}

/// The index of the candidate `search` chooses (`candidates[0]`, the
/// weighted model, is always a valid answer).
pub(super) fn choose(search: ModelSearch, candidates: &[Candidate], folds: &[Fold<'_>]) -> usize {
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
fn one_standard_error_choice(candidates: &[Candidate], folds: &[Fold<'_>], rows: f64) -> usize {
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

/// Nested leave-one-group-out cross-validation of the whole choice: for
/// each outer group, `search` chooses terms and penalty by cross-validation
/// on the *other* groups only, the choice is fitted on them and scored on
/// the outer group. The gap between this RMSE and the chosen candidate's
/// own CV RMSE is what the selection costs (optimism of the minimum).
/// `None` with fewer than three groups (the inner CV needs two).
pub(super) fn nested_cv(
    groups: &[&GramStats],
    total: &GramStats,
    layout: Layout,
    search: ModelSearch,
) -> Result<Option<PerAxis<f64>>, FusionError> {
    if groups.len() < 3 {
        return Ok(None);
    }
    let full = SensorMask::all(layout.n);
    let mut sse = [0.0f64; 2];
    for (o, &outer) in groups.iter().enumerate() {
        let train = total.combine(outer, -1.0);
        let inner = folds_of(
            &train,
            groups
                .iter()
                .enumerate()
                .filter(|&(i, _)| i != o)
                .map(|(_, g)| *g),
            layout,
        )?;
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
                    fit_gain(&train, layout, axis, pick.terms, full, lambda, &w).ok_or_else(
                        || FusionError::Inconsistent("gain model is singular".into()),
                    )?,
                ),
            };
            sse[axis as usize] += outer.sse(axis, &idx, &beta);
        }
    }
    let rows = total.rows.max(1) as f64;
    Ok(Some(PerAxis::from_fn(|axis| {
        (sse[axis as usize] / rows).sqrt()
    })))
}
