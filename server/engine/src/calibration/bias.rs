//! Whether a calibration corrects each accelerometer by a constant offset,
//! and with which ridge weight (docs/accuracy.md §10): by the same
//! leave-one-group-out folds as the fusion, or fixed, or not at all; or
//! (§14) jointly with the gain model, each λ scored by the whole fusion fit.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::error::CalibrationError;
use crate::fit::{
    BiasRidge, BiasRow, SensorBias, WahbaDiagnostics, corrected_samples, fit_bias, held_out_sse,
    wahba_rotation,
};
use crate::fusion::{FoldScores, beats_fold_by_fold};

/// The finite ridge weights cross-validation weighs against "no bias"
/// (λ = ∞), largest first: a finite one must beat every larger one.
pub const BIAS_RIDGES: [f64; 4] = [1.0, 0.1, 0.01, 0.001];

/// How a calibration treats accelerometer offsets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BiasSearch {
    /// No offset: the calibration of every engine before it. The default
    /// (docs/accuracy.md §10 says why).
    #[default]
    Off,
    /// λ from [`BIAS_RIDGES`] or none, by leave-one-group-out CV.
    CrossValidated,
    /// Always this ridge weight (refused where the rotation is poorly
    /// determined).
    Fixed { lambda: f64 },
    /// λ from [`BIAS_RIDGES`] or none, each scored by the whole fusion fit
    /// (rotations, fusion, the gain model's own term and penalty search) on
    /// the fusion's folds, so an offset is kept only where it beats what
    /// the gain model's intercept does alone (docs/accuracy.md §14).
    Joint,
}

/// One candidate of the cross-validation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BiasCvScore {
    /// The ridge weight; `None` = ∞ (no bias).
    pub lambda: Option<f64>,
    /// Held-out RMS of pitch and roll errors pooled over sensors and folds,
    /// degrees ([`BiasSearch::Joint`]: of the default fusion's estimates,
    /// pooled over folds); `None` if a fold's fit failed.
    pub rmse_deg: Option<f64>,
}

/// What a calibration chose about offsets (the offsets themselves are on
/// each sensor, [`SensorCalibration::bias_g`](super::SensorCalibration::bias_g)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BiasChoice {
    pub search: BiasSearch,
    /// The ridge weight used; `None` = no bias.
    pub lambda: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cv: Vec<BiasCvScore>,
    /// Why no bias was fitted although one was asked for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// The offsets of a calibration (`None`: none) and the record of the choice.
pub(super) struct BiasOutcome {
    pub(super) biases: Option<Vec<SensorBias>>,
    pub(super) choice: Option<BiasChoice>,
}

/// Chooses and fits the offsets. `rows[k]` are sensor `k`'s training rows
/// (every sensor the same frames), `groups` their CV group.
pub(super) fn choose_biases(
    search: BiasSearch,
    names: &[String],
    rows: &[Vec<BiasRow>],
    groups: &[u32],
    cancelled: &dyn Fn() -> bool,
) -> Result<BiasOutcome, CalibrationError> {
    let none = |reason: Option<String>| BiasOutcome {
        biases: None,
        choice: Some(BiasChoice {
            search,
            lambda: None,
            cv: Vec::new(),
            reason,
        }),
    };
    let fixed = match search {
        BiasSearch::Off => {
            return Ok(BiasOutcome {
                biases: None,
                choice: None,
            });
        }
        BiasSearch::Fixed { lambda } => Some(BiasRidge::new(lambda).ok_or_else(|| {
            CalibrationError::Bias(format!("lambda must be a finite number ≥ 0, got {lambda}"))
        })?),
        BiasSearch::CrossValidated => None,
        // Chosen with the fusion, by `choose_jointly`.
        BiasSearch::Joint => {
            return Err(CalibrationError::Bias(
                "a joint choice needs the fusion fit".into(),
            ));
        }
    };
    if let Some(why) = undetermined(names, rows) {
        return match fixed {
            Some(_) => Err(CalibrationError::Bias(format!(
                "{why}; calibrate without a bias"
            ))),
            None => Ok(none(Some(why))),
        };
    }
    let ridge = match fixed {
        Some(l) => l,
        None => {
            let distinct = distinct_groups(groups);
            if distinct.len() < 2 {
                return Ok(none(Some(TOO_FEW_GROUPS.into())));
            }
            let (best, cv) = cross_validate(rows, groups, &distinct, cancelled)?;
            let Some(ridge) = best else {
                return Ok(BiasOutcome {
                    biases: None,
                    choice: Some(BiasChoice {
                        search,
                        lambda: None,
                        cv,
                        reason: None,
                    }),
                });
            };
            let mut out = fit_all(names, rows, ridge)?;
            if let Some(c) = &mut out.choice {
                c.search = search;
                c.cv = cv;
            }
            return Ok(out);
        }
    };
    let mut out = fit_all(names, rows, ridge)?;
    if let Some(c) = &mut out.choice {
        c.search = search;
    }
    Ok(out)
}

const TOO_FEW_GROUPS: &str = "cross-validation needs at least two trials or holds";

/// Why no offset can be learned, if so: with postures that barely tilt, an
/// offset across gravity is a rotation and one along it a scale.
fn undetermined(names: &[String], rows: &[Vec<BiasRow>]) -> Option<String> {
    names.iter().zip(rows).find_map(|(name, r)| {
        let (_, w) = wahba_rotation(&corrected_samples(r, None));
        w.is_poorly_determined().then(|| {
            format!(
                "sensor {name}: rotation poorly determined (Wahba conditioning s2/s1 = {:.4} < {}), so an offset cannot be told from the rotation",
                w.conditioning,
                WahbaDiagnostics::WARN_BELOW
            )
        })
    })
}

fn distinct_groups(groups: &[u32]) -> Vec<u32> {
    let mut distinct = groups.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    distinct
}

/// How one whole fit cross-validates, for the joint choice: the pooled
/// squared CV errors (pitch² + roll² of the per-axis RMSE) of the default
/// and the weighted (eq. 8) model, and the default's per-fold errors.
pub(super) struct WholeFitScore {
    pub(super) default_ss: f64,
    pub(super) weighted_ss: f64,
    pub(super) folds: FoldScores,
}

/// One whole calibration fit for the given offsets and candidate index,
/// with its CV score.
pub(super) type WholeFit<'a, T> = dyn FnMut(Option<&[SensorBias]>, usize) -> Result<(T, Option<WholeFitScore>), CalibrationError>
    + 'a;

/// [`BiasSearch::Joint`] (docs/accuracy.md §14): `fit` is the whole
/// calibration fit (rotations and fusion) for the given offsets and the
/// candidate's index (for progress), with its CV score (`None` without
/// cross-validation). "No bias" is fitted first; a finite λ replaces it
/// only if its default model beats no bias's fold by fold and its eq. 8
/// model does not cross-validate worse (the pre-filter's rule: the offsets
/// are fitted on every training row, so a pooled score alone would favour
/// them); among those the lowest pooled default error wins, the larger λ on
/// ties. Returns the chosen fit and the offsets' record.
pub(super) fn choose_jointly<T>(
    names: &[String],
    rows: &[Vec<BiasRow>],
    groups: &[u32],
    fit: &mut WholeFit<'_, T>,
) -> Result<(T, BiasOutcome), CalibrationError> {
    let choice = |lambda: Option<f64>, cv: Vec<BiasCvScore>, reason: Option<String>| {
        Some(BiasChoice {
            search: BiasSearch::Joint,
            lambda,
            cv,
            reason,
        })
    };
    let reason = undetermined(names, rows)
        .or_else(|| (distinct_groups(groups).len() < 2).then(|| TOO_FEW_GROUPS.to_string()));
    let (base, base_score) = fit(None, 0)?;
    let none = |reason, cv| BiasOutcome {
        biases: None,
        choice: choice(None, cv, reason),
    };
    if let Some(why) = reason {
        return Ok((base, none(Some(why), Vec::new())));
    }
    let Some(base_score) = base_score else {
        return Ok((base, none(Some(TOO_FEW_GROUPS.into()), Vec::new())));
    };
    let rmse = |s: &WholeFitScore| (s.default_ss / 2.0).sqrt();
    let mut cv = vec![BiasCvScore {
        lambda: None,
        rmse_deg: Some(rmse(&base_score)),
    }];
    let mut best: (T, Option<(BiasRidge, Vec<SensorBias>)>, f64) =
        (base, None, base_score.default_ss);
    for (i, &l) in BIAS_RIDGES.iter().enumerate() {
        let ridge = BiasRidge::new(l).expect("a valid grid weight");
        let biases: Option<Vec<SensorBias>> = rows.iter().map(|r| fit_bias(r, ridge)).collect();
        // A weight whose offsets or fusion cannot be fitted is no candidate.
        let scored = match biases {
            None => None,
            Some(b) => match fit(Some(&b), i + 1) {
                Ok((t, Some(s))) => Some((t, b, s)),
                Ok((_, None)) => None,
                Err(CalibrationError::Cancelled) => return Err(CalibrationError::Cancelled),
                Err(_) => None,
            },
        };
        cv.push(BiasCvScore {
            lambda: Some(l),
            rmse_deg: scored.as_ref().map(|(_, _, s)| rmse(s)),
        });
        let Some((t, b, s)) = scored else { continue };
        let admitted = s.weighted_ss <= base_score.weighted_ss
            && beats_fold_by_fold(&base_score.folds, &s.folds);
        if admitted && s.default_ss < best.2 * (1.0 - 1e-9) {
            best = (t, Some((ridge, b)), s.default_ss);
        }
    }
    let (t, chosen, _) = best;
    let outcome = match chosen {
        None => none(None, cv),
        Some((ridge, b)) => BiasOutcome {
            biases: Some(b),
            choice: choice(Some(ridge.value()), cv, None),
        },
    };
    Ok((t, outcome))
}

/// Every sensor's offset with ridge weight `ridge`, on all its rows.
fn fit_all(
    names: &[String],
    rows: &[Vec<BiasRow>],
    ridge: BiasRidge,
) -> Result<BiasOutcome, CalibrationError> {
    let biases = names
        .iter()
        .zip(rows)
        .map(|(name, r)| {
            fit_bias(r, ridge).ok_or_else(|| {
                CalibrationError::Bias(format!(
                    "sensor {name}: the training rows do not determine an offset"
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(BiasOutcome {
        biases: Some(biases),
        choice: Some(BiasChoice {
            search: BiasSearch::Off,
            lambda: Some(ridge.value()),
            cv: Vec::new(),
            reason: None,
        }),
    })
}

/// Leave-one-group-out over "no bias" then [`BIAS_RIDGES`]: the plain
/// minimum of the pooled held-out squared error over sensors and folds,
/// "no bias" (then the larger λ) kept on ties. Returns the winner (`None` =
/// no bias) and every candidate's score.
fn cross_validate(
    rows: &[Vec<BiasRow>],
    groups: &[u32],
    distinct: &[u32],
    cancelled: &dyn Fn() -> bool,
) -> Result<(Option<BiasRidge>, Vec<BiasCvScore>), CalibrationError> {
    let candidates = std::iter::once(None).chain(BIAS_RIDGES.iter().map(|&l| BiasRidge::new(l)));
    let mut scores = Vec::new();
    let mut best: Option<(Option<BiasRidge>, f64)> = None;
    for ridge in candidates {
        if cancelled() {
            return Err(CalibrationError::Cancelled);
        }
        let jobs: Vec<(usize, u32)> = (0..rows.len())
            .flat_map(|k| distinct.iter().map(move |&g| (k, g)))
            .collect();
        let folds = jobs
            .par_iter()
            .map(|&(k, g)| {
                let (mut train, mut held) = (Vec::new(), Vec::new());
                for (row, &group) in rows[k].iter().zip(groups) {
                    if group == g {
                        held.push(row);
                    } else {
                        train.push(row);
                    }
                }
                held_out_sse(&train, &held, ridge).ok()
            })
            .collect::<Option<Vec<_>>>();
        let pooled = folds.map(|f| {
            let (sse, n) = f
                .iter()
                .fold((0.0, 0usize), |(s, n), &(fs, fn_)| (s + fs, n + fn_));
            (sse, n)
        });
        scores.push(BiasCvScore {
            lambda: ridge.map(BiasRidge::value),
            rmse_deg: pooled.map(|(sse, n)| (sse / (2 * n.max(1)) as f64).sqrt().to_degrees()),
        });
        if let Some((sse, _)) = pooled {
            let better = match best {
                None => true,
                Some((_, b)) => sse < b * (1.0 - 1e-9),
            };
            if better {
                best = Some((ridge, sse));
            }
        }
    }
    Ok((best.and_then(|(r, _)| r), scores))
}
