//! Fitting every model on a training set and choosing among them by
//! leave-one-group-out cross-validation (groups = trials, or holds for a
//! one-trial goniometer session).

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::DVector;

use super::consistency::Consistency;
use super::gain::{GainTerms, gain_axis_for, weighted_coefs};
use super::model_search::{
    ModelSearch, block_plans, candidates, choose, folds_of, leave_one_group_out, mean_and_se,
    nested_cv, prior_candidate, segment_plans, segment_trial_plans,
};
use super::prior::AxisPrior;
use super::set::{CvError, FoldBy, FusionSet};
use super::simplex::fit_weights;
use super::stats::FusionTrainingSet;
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

/// Fits every fusion model on the training set with today's conservative
/// search (the tests' form of [`fit_fusions_scored`]).
#[cfg(test)]
pub(crate) fn fit_fusions(
    set: &FusionTrainingSet,
    fold_by: FoldBy,
) -> Result<FusionSet, FusionError> {
    fit_fusions_scored(set, fold_by, ModelSearch::Conservative, None, None).map(|(f, _)| f)
}

/// [`fit_fusions`] under `search`, with the default model's per-fold errors
/// (`None` without cross-validation). `prior`: the gain model's prior, which
/// a search that [uses one](ModelSearch::uses_prior) needs, for exactly
/// this set's sensors. `consistency`: unreferenced rows whose sensors'
/// agreement the prior's fit also weighs (docs/accuracy.md section 13);
/// only with a prior.
pub(crate) fn fit_fusions_scored(
    set: &FusionTrainingSet,
    fold_by: FoldBy,
    search: ModelSearch,
    prior: Option<&PerAxis<AxisPrior>>,
    consistency: Option<Consistency>,
) -> Result<(FusionSet, Option<FoldScores>), FusionError> {
    let layout = set.layout;
    let n = layout.n;
    if set.rows() == 0 {
        return Err(FusionError::NoRows);
    }
    let prior = match (search.uses_prior(), prior) {
        (false, _) => None,
        (true, Some(p)) => {
            for a in [&p.pitch, &p.roll] {
                a.check(n).map_err(FusionError::Inconsistent)?;
            }
            if !layout.sensor_rates {
                return Err(FusionError::Inconsistent(
                    "a gain prior needs each sensor's rates as features".into(),
                ));
            }
            Some(p)
        }
        (true, None) => {
            return Err(FusionError::Inconsistent(format!(
                "model search {} needs a gain prior",
                search.name()
            )));
        }
    };
    if let Some(c) = &consistency {
        if prior.is_none() {
            return Err(FusionError::Inconsistent(
                "consistency rows need a gain prior".into(),
            ));
        }
        if c.stats.dim != layout.dim() {
            return Err(FusionError::Inconsistent(format!(
                "consistency statistics of dimension {} do not fit {} sensors",
                c.stats.dim, n
            )));
        }
    }
    let total = set.total();
    let full = SensorMask::all(n);
    let weighted = PerAxis::try_from_fn(|axis| fit_weights(&total, layout, axis, full))?;
    let townsend = PerAxis::from_fn(|axis| townsend_sigma_for(weighted.get(axis).as_slice()));

    let mut cv_rmse = BTreeMap::new();
    let mut gain = None;
    let mut nested = None;
    // Block or segment folds only where the selection cut the trials so.
    let plans = match fold_by {
        FoldBy::Block => block_plans(&set.groups),
        FoldBy::Segment => segment_plans(&set.groups.keys().copied().collect()),
        FoldBy::Trial | FoldBy::Hold => leave_one_group_out(&set.groups),
    };
    let folds = plans.len();
    // Per axis: the weighted and the chosen gain model's per-fold SSE.
    let mut fold_sse: PerAxis<(Vec<f64>, Vec<f64>)> = PerAxis::default();
    if folds >= 2 {
        let fold_data = folds_of(&total, &set.groups, &plans, &BTreeSet::new(), layout)?;
        let rows = total.rows as f64;
        let mut weighted_cv = [0.0; 2];
        let mut townsend_cv = [0.0; 2];
        let mut chosen = [(GainTerms::Offset, None, None, f64::INFINITY); 2];
        for axis in Axis::BOTH {
            let base_idx = GainTerms::Offset.indices(layout, axis, full);
            let mut sse_t = 0.0;
            for f in &fold_data {
                let eff = townsend_weights(&townsend_sigma_for(f.w.get(axis).as_slice()))
                    .ok_or_else(|| FusionError::Inconsistent("townsend weights".into()))?;
                let eff = DVector::from_vec(eff);
                sse_t += f.held.sse(axis, &base_idx, &weighted_coefs(&eff));
            }
            let mut cands = candidates(&fold_data, layout, axis, search);
            let sse_w = cands[0].fold_sse.clone();
            weighted_cv[axis as usize] = (sse_w.iter().sum::<f64>() / rows).sqrt();
            townsend_cv[axis as usize] = (sse_t / rows).sqrt();
            let best = match prior {
                Some(p) => prior_candidate(
                    &fold_data,
                    &total,
                    layout,
                    axis,
                    p.get(axis),
                    consistency.as_ref(),
                )?,
                None => {
                    let i = choose(search, &cands, &fold_data);
                    cands.swap_remove(i)
                }
            };
            let best_rmse = (best.fold_sse.iter().sum::<f64>() / rows).sqrt();
            chosen[axis as usize] = (best.terms, best.lambda, best.rate_lambda, best_rmse);
            let pair = (sse_w, best.fold_sse.clone());
            match axis {
                Axis::Pitch => fold_sse.pitch = pair,
                Axis::Roll => fold_sse.roll = pair,
            }
        }
        // Not for the conservative search: its documents stay exactly
        // those of engines before the nested CV existed.
        if search != ModelSearch::Conservative && !search.uses_prior() {
            let outer = (fold_by == FoldBy::Segment)
                .then(|| segment_trial_plans(&set.groups.keys().copied().collect()));
            nested = nested_cv(
                &set.groups,
                &plans,
                outer.as_deref(),
                &total,
                layout,
                search,
            )?;
        }
        // The gate: a choice whose nested CV (the honest estimate of the
        // whole selection) does not beat the weighted model's CV falls back
        // to the weighted model on that axis.
        if let (true, Some(nested)) = (search.gated(), nested) {
            for axis in Axis::BOTH {
                let a = axis as usize;
                if *nested.get(axis) >= weighted_cv[a] {
                    chosen[a] = (GainTerms::Offset, None, None, weighted_cv[a]);
                    match axis {
                        Axis::Pitch => fold_sse.pitch.1 = fold_sse.pitch.0.clone(),
                        Axis::Roll => fold_sse.roll.1 = fold_sse.roll.0.clone(),
                    }
                }
            }
        }
        let per_axis = |v: [f64; 2]| PerAxis {
            pitch: v[0],
            roll: v[1],
        };
        cv_rmse.insert(FusionKind::Weighted, per_axis(weighted_cv));
        cv_rmse.insert(FusionKind::Townsend, per_axis(townsend_cv));
        cv_rmse.insert(FusionKind::Gain, per_axis(chosen.map(|c| c.3)));
        gain = Some(PerAxis::try_from_fn(|axis| {
            let (terms, lambda, rate_lambda, _) = chosen[axis as usize];
            gain_axis_for(
                &total,
                layout,
                axis,
                full,
                terms,
                lambda,
                rate_lambda,
                weighted.get(axis),
                prior.map(|p| p.get(axis)),
                consistency
                    .as_ref()
                    .map(|c| (c, c.weight(total.rows, folds))),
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
    if search.gain_always_default() && gain.is_some() {
        default = FusionKind::Gain;
    } else if let (true, Some(base)) = (search.gain_may_default(), score(FusionKind::Weighted)) {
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
        model_search: search,
        nested_cv_rmse_deg: nested,
        consistency: consistency.filter(|_| folds >= 2),
    };
    Ok((fusions, scores))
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

    /// A sensor that reads the trunk angle τ late (soft-tissue lag,
    /// `a(t) = θ(t − τ)`): with its own smoothed rate ρ ≈ θ̇ as a term,
    /// `θ ≈ a + τ ρ`, so the fitted rate coefficient over the angle's is the
    /// lag; and the cross-validated choice takes a rate term and more than
    /// halves the weighted model's error.
    /// One sensor reading the trunk's pitch `tau` late, five trials of
    /// broadband motion.
    fn lagged_set(tau: f64) -> FusionTrainingSet {
        use crate::fusion::StreamState;
        use crate::fusion::types::MAX_SENSORS;
        use crate::units::TrunkAngles;
        let mut set = FusionTrainingSet::new(1, true).unwrap();
        for g in 0..5u32 {
            let mut state = StreamState::default();
            // Broadband motion: three tones, different in every trial.
            let th = |t: f64| {
                let g = g as f64;
                20.0 * (0.7 * t + g).sin()
                    + 10.0 * (1.9 * t + 2.0 * g).sin()
                    + 5.0 * (0.3 * t).cos()
            };
            for i in 0..3000 {
                let t = i as f64 * 0.01;
                let mut angles = [[0.0; 2]; MAX_SENSORS];
                angles[0] = [th(t - tau), 0.5 * th(t - tau - 7.0)];
                let rate = state.update(t, SensorMask(1), &angles);
                let own = state.sensor_rates(SensorMask(1));
                set.push(
                    g,
                    &angles,
                    rate,
                    &own,
                    TrunkAngles::new(th(t), 0.5 * th(t - 7.0)),
                );
            }
        }
        set
    }

    #[test]
    fn a_known_lag_is_recovered_by_the_sensor_rate_term() {
        use crate::fusion::gain::gain_axis_for;
        let tau = 0.2;
        let set = lagged_set(tau);
        let total = set.total();
        let w = DVector::from_vec(vec![1.0]);
        let fit = gain_axis_for(
            &total,
            set.layout,
            Axis::Pitch,
            SensorMask(1),
            GainTerms::SensorRate,
            Some(1e-4),
            None,
            &w,
            None,
            None,
        )
        .unwrap();
        let lag = fit.sensor_rate_s[0] / fit.sensor[0];
        assert!((lag - tau).abs() < 0.1 * tau, "lag {lag} s, fit {fit:?}");
        let (fusions, _) =
            fit_fusions_scored(&set, FoldBy::Trial, ModelSearch::CvMinimum, None, None).unwrap();
        let cv = &fusions.cv_rmse_deg;
        let (g, wt) = (cv[&FusionKind::Gain], cv[&FusionKind::Weighted]);
        assert!(g.pitch < 0.5 * wt.pitch, "gain {g:?} vs weighted {wt:?}");
        assert_eq!(fusions.default, FusionKind::Gain);
        let chosen = fusions.gain.as_ref().unwrap();
        assert!(
            matches!(
                chosen.pitch.terms,
                GainTerms::CrossRate | GainTerms::SensorRate | GainTerms::CrossSensorRate
            ),
            "{:?}",
            chosen.pitch
        );
        // The nested CV of that choice is reported, and close to the CV of
        // the choice itself (the selection costs little here).
        let nested = fusions.nested_cv_rmse_deg.expect("five groups");
        assert!(nested.pitch < 0.5 * wt.pitch, "{nested:?} vs {wt:?}");
    }

    /// Per-term penalties: the rate term's own penalty acts on the rate
    /// alone. With the gains pinned to eq. (8) (a huge penalty) and the rate
    /// free, the lag is still recovered; with the rate pinned it is 0; and a
    /// rate penalty equal to the common one is the single-penalty fit bit
    /// for bit.
    #[test]
    fn a_rate_penalty_of_its_own_shrinks_only_the_rate() {
        use crate::fusion::gain::gain_axis_for;
        let tau = 0.2;
        let set = lagged_set(tau);
        let total = set.total();
        let w = DVector::from_vec(vec![1.0]);
        let fit = |lambda: f64, rate: Option<f64>| {
            gain_axis_for(
                &total,
                set.layout,
                Axis::Pitch,
                SensorMask(1),
                GainTerms::SensorRate,
                Some(lambda),
                rate,
                &w,
                None,
                None,
            )
            .unwrap()
        };
        let free_rate = fit(1e6, Some(1e-4));
        assert!((free_rate.sensor[0] - 1.0).abs() < 1e-3, "{free_rate:?}");
        assert!(free_rate.intercept_deg.abs() < 1e-3, "{free_rate:?}");
        let lag = free_rate.sensor_rate_s[0];
        assert!((lag - tau).abs() < 0.1 * tau, "lag {lag} s");
        assert_eq!(free_rate.rate_lambda, Some(1e-4));
        let pinned_rate = fit(1e-4, Some(1e6));
        assert!(pinned_rate.sensor_rate_s[0].abs() < 1e-3, "{pinned_rate:?}");
        let same = fit(1e-4, Some(1e-4));
        let single = fit(1e-4, None);
        assert_eq!(
            (same.intercept_deg, &same.sensor, &same.sensor_rate_s),
            (single.intercept_deg, &single.sensor, &single.sensor_rate_s)
        );
        assert_eq!(single.rate_lambda, None);
    }

    /// The conservative search on data without per-sensor rates is today's:
    /// no nested CV, no per-sensor rate terms, statistics of dimension
    /// 2n + 3.
    #[test]
    fn the_conservative_search_keeps_the_old_layout() {
        let fusions = fit_fusions(&synthetic(3, &[0.8, 0.85, 0.9], 5, 1), FoldBy::Trial).unwrap();
        assert_eq!(fusions.stats.dim, 2 * 3 + 3);
        assert_eq!(fusions.nested_cv_rmse_deg, None);
        assert_eq!(fusions.model_search, ModelSearch::Conservative);
        for axis in Axis::BOTH {
            assert!(
                fusions
                    .gain
                    .as_ref()
                    .unwrap()
                    .get(axis)
                    .sensor_rate_s
                    .is_empty()
            );
        }
    }
}
