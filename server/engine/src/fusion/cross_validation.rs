//! Fitting every model on a training set and choosing among them by
//! leave-one-group-out cross-validation (groups = trials, or holds for a
//! one-trial goniometer session).

use std::collections::BTreeMap;

use nalgebra::DVector;

use super::gain::{GAIN_LAMBDAS, GainTerms, fit_gain, gain_axis_for, weighted_coefs};
use super::set::{CvError, FoldBy, FusionSet};
use super::simplex::fit_weights;
use super::stats::{FusionTrainingSet, GramStats};
use super::townsend::{townsend_sigma_for, townsend_weights};
use super::types::{Axis, FusionError, FusionKind, PerAxis, SensorMask};

/// Per cross-validation fold (in group order): its held-out rows and the
/// held-out SSE (pitch + roll) of the model the fit defaults to. Lets a
/// caller compare two fits of the same groups fold by fold (the pre-filter
/// choice).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct FoldScores {
    pub(crate) groups: Vec<u32>,
    pub(crate) rows: Vec<f64>,
    pub(crate) default_sse: Vec<f64>,
}

/// Fits every fusion model on the training set (the tests' form of
/// [`fit_fusions_scored`]).
#[cfg(test)]
pub(crate) fn fit_fusions(
    set: &FusionTrainingSet,
    fold_by: FoldBy,
) -> Result<FusionSet, FusionError> {
    fit_fusions_scored(set, fold_by).map(|(f, _)| f)
}

/// [`fit_fusions`], with the default model's per-fold errors (`None`
/// without cross-validation).
pub(crate) fn fit_fusions_scored(
    set: &FusionTrainingSet,
    fold_by: FoldBy,
) -> Result<(FusionSet, Option<FoldScores>), FusionError> {
    let layout = set.layout;
    let n = layout.n;
    if set.rows() == 0 {
        return Err(FusionError::NoRows);
    }
    let total = set.total();
    let full = SensorMask::all(n);
    let weighted = PerAxis::try_from_fn(|axis| fit_weights(&total, layout, axis, full))?;
    let townsend = PerAxis::from_fn(|axis| townsend_sigma_for(weighted.get(axis).as_slice()));

    let mut cv_rmse = BTreeMap::new();
    let mut gain = None;
    let folds = set.group_count();
    // Per axis: the weighted and the chosen gain model's per-fold SSE.
    let mut fold_sse: PerAxis<(Vec<f64>, Vec<f64>)> = PerAxis::default();
    if folds >= 2 {
        // Per fold: training statistics and the weighted prior fitted on them.
        let fold_data: Vec<(GramStats, &GramStats, PerAxis<DVector<f64>>)> = set
            .groups
            .values()
            .map(|held| {
                let train = total.combine(held, -1.0);
                let w = PerAxis::try_from_fn(|axis| fit_weights(&train, layout, axis, full))?;
                Ok((train, held, w))
            })
            .collect::<Result<_, FusionError>>()?;
        let rows = total.rows as f64;
        let mut weighted_cv = PerAxis::default();
        let mut townsend_cv = PerAxis::default();
        let mut chosen: PerAxis<(GainTerms, Option<f64>, f64)> =
            PerAxis::default_with(GainTerms::Offset);
        for axis in Axis::BOTH {
            let base_idx = GainTerms::Offset.indices(layout, axis, full);
            let mut sse_w = Vec::with_capacity(folds);
            let mut sse_t = 0.0;
            for (_, held, w) in &fold_data {
                let wa = w.get(axis);
                sse_w.push(held.sse(axis, &base_idx, &weighted_coefs(wa)));
                let eff = townsend_weights(&townsend_sigma_for(wa.as_slice()))
                    .ok_or_else(|| FusionError::Inconsistent("townsend weights".into()))?;
                let eff = DVector::from_vec(eff);
                sse_t += held.sse(axis, &base_idx, &weighted_coefs(&eff));
            }
            let w_rmse = (sse_w.iter().sum::<f64>() / rows).sqrt();
            let t_rmse = (sse_t / rows).sqrt();
            match axis {
                Axis::Pitch => {
                    weighted_cv.pitch = w_rmse;
                    townsend_cv.pitch = t_rmse;
                }
                Axis::Roll => {
                    weighted_cv.roll = w_rmse;
                    townsend_cv.roll = t_rmse;
                }
            }
            // The gain family, from most to least regularised: an infinite
            // penalty (= the weighted model) first, then decreasing λ, and
            // for each λ the fewest terms first.
            let mut candidates: Vec<(GainTerms, Option<f64>, Vec<f64>)> =
                vec![(GainTerms::Offset, None, sse_w.clone())];
            for &lambda in GAIN_LAMBDAS.iter().rev() {
                for terms in GainTerms::ALL {
                    let idx = terms.indices(layout, axis, full);
                    let fold_sse: Option<Vec<f64>> = fold_data
                        .iter()
                        .map(|(train, held, w)| {
                            fit_gain(train, layout, axis, terms, full, lambda, w.get(axis))
                                .map(|beta| held.sse(axis, &idx, &beta))
                        })
                        .collect();
                    if let Some(fold_sse) = fold_sse {
                        candidates.push((terms, Some(lambda), fold_sse));
                    }
                }
            }
            let (best, best_sse) = one_standard_error_choice(&candidates, &fold_data, rows);
            match axis {
                Axis::Pitch => {
                    chosen.pitch = best;
                    fold_sse.pitch = (sse_w, best_sse);
                }
                Axis::Roll => {
                    chosen.roll = best;
                    fold_sse.roll = (sse_w, best_sse);
                }
            }
        }
        cv_rmse.insert(FusionKind::Weighted, weighted_cv);
        cv_rmse.insert(FusionKind::Townsend, townsend_cv);
        cv_rmse.insert(
            FusionKind::Gain,
            PerAxis {
                pitch: chosen.pitch.2,
                roll: chosen.roll.2,
            },
        );
        gain = Some(PerAxis::try_from_fn(|axis| {
            let (terms, lambda, _) = *chosen.get(axis);
            gain_axis_for(
                &total,
                layout,
                axis,
                full,
                terms,
                lambda,
                weighted.get(axis),
            )
            .ok_or_else(|| FusionError::Inconsistent("gain model is singular".into()))
        })?);
    }
    let score = |k: FusionKind| {
        cv_rmse
            .get(&k)
            .map(|e: &CvError| e.pitch * e.pitch + e.roll * e.roll)
    };
    // Prefer the paper's weighted average unless another model cross-validates
    // strictly better.
    let mut default = FusionKind::Weighted;
    if let Some(base) = score(FusionKind::Weighted) {
        let mut best = base;
        for k in [FusionKind::Gain] {
            if let Some(s) = score(k) {
                if s < best * (1.0 - 1e-9) {
                    best = s;
                    default = k;
                }
            }
        }
    }
    let scores = (folds >= 2).then(|| {
        let pick = |a: &(Vec<f64>, Vec<f64>)| {
            if default == FusionKind::Gain {
                a.1.clone()
            } else {
                a.0.clone()
            }
        };
        let (p, r) = (pick(&fold_sse.pitch), pick(&fold_sse.roll));
        FoldScores {
            groups: set.groups.keys().copied().collect(),
            rows: set.groups.values().map(|g| g.rows as f64).collect(),
            default_sse: p.iter().zip(&r).map(|(a, b)| a + b).collect(),
        }
    });
    let fusions = FusionSet {
        sensors: n,
        weighted: PerAxis {
            pitch: weighted.pitch.as_slice().to_vec(),
            roll: weighted.roll.as_slice().to_vec(),
        },
        townsend,
        gain,
        cv_rmse_deg: cv_rmse,
        cv_folds: if folds >= 2 { folds } else { 0 },
        fold_by,
        default,
        stats: total,
        excluded: SensorMask(0),
        prefilter: None,
        prefilter_cv: Vec::new(),
    };
    Ok((fusions, scores))
}

/// Model choice by cross-validation, conservative on purpose:
/// 1. a candidate is eligible only if it beats the weighted model (always
///    `candidates[0]`) fold by fold: the mean of the paired per-fold MSE
///    differences must exceed their standard error — with five holds, one
///    lucky fold must not replace the paper's model;
/// 2. among the eligible, the one-standard-error rule (Hastie, Tibshirani &
///    Friedman, ESL §7.10): from most to least regularised, the first whose
///    pooled CV MSE is within one standard error of the best.
///
/// Returns the choice and its per-fold SSE.
fn one_standard_error_choice(
    candidates: &[(GainTerms, Option<f64>, Vec<f64>)],
    folds: &[(GramStats, &GramStats, PerAxis<DVector<f64>>)],
    rows: f64,
) -> ((GainTerms, Option<f64>, f64), Vec<f64>) {
    let fold_rows: Vec<f64> = folds
        .iter()
        .map(|(_, held, _)| held.rows.max(1) as f64)
        .collect();
    let per_fold =
        |sse: &[f64]| -> Vec<f64> { sse.iter().zip(&fold_rows).map(|(s, r)| s / r).collect() };
    let mean_se = mean_and_se;
    let pooled = |sse: &[f64]| sse.iter().sum::<f64>() / rows;
    let base = per_fold(&candidates[0].2);
    let eligible: Vec<&(GainTerms, Option<f64>, Vec<f64>)> = candidates
        .iter()
        .enumerate()
        .filter(|(i, c)| {
            if *i == 0 {
                return true;
            }
            let diff: Vec<f64> = base
                .iter()
                .zip(per_fold(&c.2))
                .map(|(b, m)| b - m)
                .collect();
            let (mean, se) = mean_se(&diff);
            mean > se
        })
        .map(|(_, c)| c)
        .collect();
    let best = eligible
        .iter()
        .min_by(|a, b| pooled(&a.2).total_cmp(&pooled(&b.2)))
        .expect("the weighted model is always eligible");
    let threshold = pooled(&best.2) + mean_se(&per_fold(&best.2)).1;
    eligible
        .iter()
        .find(|c| pooled(&c.2) <= threshold)
        .map(|c| ((c.0, c.1, pooled(&c.2).sqrt()), c.2.clone()))
        .expect("the best candidate satisfies its own threshold")
}

/// Mean and standard error of per-fold values.
fn mean_and_se(v: &[f64]) -> (f64, f64) {
    let k = v.len() as f64;
    let mean = v.iter().sum::<f64>() / k;
    let var = v.iter().map(|m| (m - mean) * (m - mean)).sum::<f64>() / (k - 1.0).max(1.0);
    (mean, (var / k).sqrt())
}

/// The rule that lets a gain model replace the weighted one, for two whole
/// fits on the same folds: `candidate` beats `base` fold by fold when the
/// mean of the paired per-fold MSE differences exceeds their standard
/// error. Fits on different folds never do.
pub(crate) fn beats_fold_by_fold(base: &FoldScores, candidate: &FoldScores) -> bool {
    if base.groups != candidate.groups || base.groups.len() < 2 {
        return false;
    }
    let mse = |f: &FoldScores| -> Vec<f64> {
        f.default_sse
            .iter()
            .zip(&f.rows)
            .map(|(s, r)| s / r.max(1.0))
            .collect()
    };
    let diff: Vec<f64> = mse(base)
        .iter()
        .zip(mse(candidate))
        .map(|(b, c)| b - c)
        .collect();
    let (mean, se) = mean_and_se(&diff);
    mean > se
}

impl<T: Default> PerAxis<(GainTerms, Option<T>, f64)> {
    fn default_with(terms: GainTerms) -> Self {
        PerAxis {
            pitch: (terms, None, f64::INFINITY),
            roll: (terms, None, f64::INFINITY),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::test_support::synthetic;

    #[test]
    fn gain_model_corrects_a_common_undershoot() {
        let gains = [0.8, 0.85, 0.9];
        let fusions = fit_fusions(&synthetic(3, &gains, 5, 1), FoldBy::Trial).unwrap();
        let cv = &fusions.cv_rmse_deg;
        let w = cv[&FusionKind::Weighted];
        let g = cv[&FusionKind::Gain];
        assert!(g.pitch < 0.5 * w.pitch, "gain {g:?} vs weighted {w:?}");
        assert_eq!(fusions.default, FusionKind::Gain);
        // Weights stay on the simplex.
        for axis in Axis::BOTH {
            let w = fusions.weighted.get(axis);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(w.iter().all(|&v| (0.0..=1.0).contains(&v)));
        }
    }

    #[test]
    fn rigid_sensors_keep_the_paper_model() {
        // Gains of one: nothing for the gain model to correct, so the
        // calibration's default is the paper's weighted average (eq. 8), and
        // the gain model chosen by cross-validation is that model itself: an
        // infinite penalty, no offset, the weights as its gains.
        let fusions = fit_fusions(&synthetic(3, &[1.0, 1.0, 1.0], 5, 2), FoldBy::Trial).unwrap();
        let cv = &fusions.cv_rmse_deg;
        assert_eq!(fusions.default, FusionKind::Weighted, "{cv:?}");
        assert!(cv[&FusionKind::Gain].pitch <= cv[&FusionKind::Weighted].pitch);
        let gain = fusions.gain.as_ref().expect("five trials cross-validate");
        for axis in Axis::BOTH {
            let g = gain.get(axis);
            assert_eq!(g.lambda, None, "{axis:?}: {g:?}");
            assert_eq!(g.intercept_deg, 0.0, "{axis:?}: {g:?}");
            assert_eq!(&g.sensor, fusions.weighted.get(axis), "{axis:?}");
        }
    }
}
