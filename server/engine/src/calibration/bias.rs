//! Whether a calibration corrects each accelerometer by a constant offset,
//! and with which ridge weight (docs/accuracy.md §10): by the same
//! leave-one-group-out folds as the fusion, or fixed, or not at all.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::error::CalibrationError;
use crate::fit::{
    BiasRidge, BiasRow, SensorBias, WahbaDiagnostics, corrected_samples, fit_bias, held_out_sse,
    wahba_rotation,
};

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
}

/// One candidate of the cross-validation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BiasCvScore {
    /// The ridge weight; `None` = ∞ (no bias).
    pub lambda: Option<f64>,
    /// Held-out RMS of pitch and roll errors pooled over sensors and folds,
    /// degrees; `None` if a fold's fit failed.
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
    };
    // With postures that barely tilt, an offset across gravity is a
    // rotation and one along it a scale: nothing to learn.
    for (name, r) in names.iter().zip(rows) {
        let (_, w) = wahba_rotation(&corrected_samples(r, None));
        if w.is_poorly_determined() {
            let why = format!(
                "sensor {name}: rotation poorly determined (Wahba conditioning s2/s1 = {:.4} < {}), so an offset cannot be told from the rotation",
                w.conditioning,
                WahbaDiagnostics::WARN_BELOW
            );
            return match fixed {
                Some(_) => Err(CalibrationError::Bias(format!(
                    "{why}; calibrate without a bias"
                ))),
                None => Ok(none(Some(why))),
            };
        }
    }
    let ridge = match fixed {
        Some(l) => l,
        None => {
            let mut distinct = groups.to_vec();
            distinct.sort_unstable();
            distinct.dedup();
            if distinct.len() < 2 {
                return Ok(none(Some(
                    "cross-validation needs at least two trials or holds".into(),
                )));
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
