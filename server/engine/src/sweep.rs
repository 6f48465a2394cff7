//! Robustness sweeps (issue 11): the default fusion against the paper's
//! weighted average (eq. 8) on many simulated recipients of each tissue
//! variant ([`TissueVariant`]), with the worst subject, not only the mean.
//!
//! Both fusions come from the same `exact` calibration (the paper solver
//! finds the same rotations within 1e-3°, see [`crate::replicate`], at
//! ~2000× the cost), trained and tested the paper's way: mocap trials 0–4 or
//! the goniometer holds, tested on mocap trials 5–9. For the goniometer a
//! third score: the follow-up session's fit leaning on the subject's own
//! motion-capture calibration ([`own_prior_split`], docs/accuracy.md
//! section 6).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::calibration::{BiasSearch, CalibrationError, Evaluation, Method, PreFilterSearch};
use super::fit::Solver;
use super::fusion::{FusionKind, ModelSearch};
use super::replicate::{EQUAL_WITHIN_DEG, own_prior_split, paper_split};
use super::simulate::{SimConfig, SimError, TissueVariant, simulate};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepOptions {
    pub variants: Vec<TissueVariant>,
    /// Subjects per variant; subject i has seed `seed + i` (the same bodies
    /// and protocols in every variant).
    pub subjects: usize,
    pub seed: u64,
    pub prefilter: PreFilterSearch,
    pub model_search: Option<ModelSearch>,
    /// Accelerometer offsets (docs/accuracy.md §10).
    #[serde(default)]
    pub bias: BiasSearch,
}

impl Default for SweepOptions {
    fn default() -> Self {
        SweepOptions {
            variants: TissueVariant::ALL.to_vec(),
            subjects: 30,
            seed: 1,
            prefilter: PreFilterSearch::default(),
            model_search: None,
            bias: BiasSearch::Off,
        }
    }
}

/// One calibration of one simulated subject, scored on mocap trials 5–9.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepRun {
    pub variant: TissueVariant,
    pub method: Method,
    pub subject: usize,
    pub seed: u64,
    pub default_fusion: FusionKind,
    /// Mean of the pitch and roll test RMSE, degrees.
    pub default_rmse_deg: f64,
    pub weighted_rmse_deg: f64,
    /// The pre-filter's cut-off the calibration chose (`None`: no filter).
    pub prefilter_hz: Option<f64>,
    /// The offsets' ridge weight the calibration chose, if it fitted any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_lambda: Option<f64>,
    /// Goniometer: the default fusion's test RMSE of the follow-up fit that
    /// leans on this subject's own mocap calibration (the mocap run's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub own_prior_rmse_deg: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("simulation ({variant}, seed {seed}): {source}")]
    Simulate {
        variant: &'static str,
        seed: u64,
        #[source]
        source: SimError,
    },
    #[error("calibration ({variant}, seed {seed}, {method}): {source}")]
    Calibrate {
        variant: &'static str,
        seed: u64,
        method: &'static str,
        #[source]
        source: CalibrationError,
    },
}

fn mean_rmse(e: &Evaluation, kind: FusionKind) -> f64 {
    e.fusion
        .get(&kind)
        .map_or(f64::NAN, |m| 0.5 * (m.pitch.rmse_deg + m.roll.rmse_deg))
}

/// Both calibrations of one subject.
fn subject_runs(
    variant: TissueVariant,
    subject: usize,
    seed: u64,
    opts: &SweepOptions,
) -> Result<[SweepRun; 2], SweepError> {
    let mut config = SimConfig {
        seed,
        ..SimConfig::default()
    };
    config.realism.variant = variant;
    let sim = simulate(&config).map_err(|source| SweepError::Simulate {
        variant: variant.name(),
        seed,
        source,
    })?;
    let failed = |method: Method| {
        move |source| SweepError::Calibrate {
            variant: variant.name(),
            seed,
            method: method.name(),
            source,
        }
    };
    let run = |method: Method| {
        let (cal, test) = paper_split(
            &sim,
            method,
            Solver::Exact,
            opts.prefilter,
            opts.model_search,
            opts.bias,
        )
        .map_err(failed(method))?;
        let run = SweepRun {
            variant,
            method,
            subject,
            seed,
            default_fusion: test.default_fusion,
            default_rmse_deg: mean_rmse(&test, test.default_fusion),
            weighted_rmse_deg: mean_rmse(&test, FusionKind::Weighted),
            prefilter_hz: cal.fusions.prefilter.map(|f| f.cutoff_hz),
            bias_lambda: cal.bias.as_ref().and_then(|b| b.lambda),
            own_prior_rmse_deg: None,
        };
        Ok::<_, SweepError>((run, cal))
    };
    let (mocap, earlier) = run(Method::Mocap)?;
    let (mut gonio, _) = run(Method::Goniometer)?;
    // The same options as the first fits (a `--bias cv` sweep's follow-up
    // corrects the offsets too).
    let (_, follow_up) = own_prior_split(
        &earlier,
        &sim.goniometer,
        &sim.mocap,
        None,
        opts.prefilter,
        opts.bias,
    )
    .map_err(failed(Method::Goniometer))?;
    gonio.own_prior_rmse_deg = Some(mean_rmse(&follow_up, follow_up.default_fusion));
    Ok([mocap, gonio])
}

/// Runs every variant × subject (in parallel); `on_run` hears of each
/// subject as it finishes (in any order).
pub fn sweep(
    opts: &SweepOptions,
    on_run: impl Fn(&SweepRun) + Sync,
) -> Result<Vec<SweepRun>, SweepError> {
    let jobs: Vec<(TissueVariant, usize)> = opts
        .variants
        .iter()
        .flat_map(|&v| (0..opts.subjects).map(move |s| (v, s)))
        .collect();
    let done: Vec<[SweepRun; 2]> = jobs
        .par_iter()
        .map(|&(v, s)| {
            let runs = subject_runs(v, s, opts.seed + s as u64, opts)?;
            runs.iter().for_each(&on_run);
            Ok(runs)
        })
        .collect::<Result<_, SweepError>>()?;
    Ok(done.into_iter().flatten().collect())
}

/// A variant's result for one calibration method.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantSummary {
    pub variant: TissueVariant,
    pub method: Method,
    pub subjects: usize,
    pub default_mean_rmse_deg: f64,
    pub weighted_mean_rmse_deg: f64,
    /// Mean default / mean weighted.
    pub ratio: f64,
    /// Subjects where the default is not worse than the weighted average
    /// (within [`crate::replicate::EQUAL_WITHIN_DEG`]).
    pub subjects_not_worse: usize,
    /// Subjects whose default fusion is the gain model.
    pub gain_chosen: usize,
    /// Subjects whose calibration chose a pre-filter.
    pub filter_chosen: usize,
    /// The subject where default − weighted is largest.
    pub worst: SweepRun,
    /// Goniometer: the follow-up fit leaning on each subject's own mocap
    /// calibration, against the same weighted average.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub follow_up: Option<FollowUpSummary>,
}

/// The follow-up goniometer fits of a variant ([`SweepRun::own_prior_rmse_deg`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FollowUpSummary {
    pub mean_rmse_deg: f64,
    /// Mean follow-up / mean weighted.
    pub ratio: f64,
    /// Subjects where it is not worse than the weighted average (within
    /// [`EQUAL_WITHIN_DEG`]).
    pub subjects_not_worse: usize,
    /// The subject where follow-up − weighted is largest.
    pub worst: SweepRun,
}

fn follow_up_summary(sel: &[&SweepRun]) -> Option<FollowUpSummary> {
    let own: Vec<(&SweepRun, f64)> = sel
        .iter()
        .map(|r| r.own_prior_rmse_deg.map(|o| (*r, o)))
        .collect::<Option<_>>()?;
    let (worst, _) = own
        .iter()
        .max_by(|(a, x), (b, y)| (x - a.weighted_rmse_deg).total_cmp(&(y - b.weighted_rmse_deg)))?;
    let n = own.len() as f64;
    let mean = own.iter().map(|(_, o)| o).sum::<f64>() / n;
    let weighted = own.iter().map(|(r, _)| r.weighted_rmse_deg).sum::<f64>() / n;
    Some(FollowUpSummary {
        mean_rmse_deg: mean,
        ratio: mean / weighted,
        subjects_not_worse: own
            .iter()
            .filter(|(r, o)| *o <= r.weighted_rmse_deg + EQUAL_WITHIN_DEG)
            .count(),
        worst: (*worst).clone(),
    })
}

/// One summary per (variant, method) present in `runs`, in the order of
/// [`TissueVariant::EVERY`], mocap first.
pub fn summarise_sweep(runs: &[SweepRun]) -> Vec<VariantSummary> {
    let mut out = Vec::new();
    for variant in TissueVariant::EVERY {
        for method in [Method::Mocap, Method::Goniometer] {
            let sel: Vec<&SweepRun> = runs
                .iter()
                .filter(|r| r.variant == variant && r.method == method)
                .collect();
            let Some(worst) = sel.iter().copied().max_by(|a, b| {
                (a.default_rmse_deg - a.weighted_rmse_deg)
                    .total_cmp(&(b.default_rmse_deg - b.weighted_rmse_deg))
            }) else {
                continue;
            };
            let n = sel.len() as f64;
            let d = sel.iter().map(|r| r.default_rmse_deg).sum::<f64>() / n;
            let w = sel.iter().map(|r| r.weighted_rmse_deg).sum::<f64>() / n;
            out.push(VariantSummary {
                variant,
                method,
                subjects: sel.len(),
                default_mean_rmse_deg: d,
                weighted_mean_rmse_deg: w,
                ratio: d / w,
                subjects_not_worse: sel
                    .iter()
                    .filter(|r| r.default_rmse_deg <= r.weighted_rmse_deg + EQUAL_WITHIN_DEG)
                    .count(),
                gain_chosen: sel
                    .iter()
                    .filter(|r| r.default_fusion == FusionKind::Gain)
                    .count(),
                filter_chosen: sel.iter().filter(|r| r.prefilter_hz.is_some()).count(),
                worst: worst.clone(),
                follow_up: follow_up_summary(&sel),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::{CalibrationOptions, OwnPrior, calibrate, evaluate};
    use crate::session::TrialSet;

    /// Two subjects of two variants: every run is scored, the summary has
    /// one row per variant and method, and its worst subject is one of the
    /// runs with the largest default − weighted gap.
    #[test]
    fn a_small_sweep_scores_and_summarises_every_run() {
        let opts = SweepOptions {
            variants: vec![TissueVariant::Hysteresis, TissueVariant::Propulsion],
            subjects: 2,
            seed: 3,
            ..SweepOptions::default()
        };
        let runs = sweep(&opts, |_| {}).unwrap();
        assert_eq!(runs.len(), 2 * 2 * 2);
        for r in &runs {
            assert!(r.default_rmse_deg.is_finite() && r.weighted_rmse_deg.is_finite());
            assert!((0.1..20.0).contains(&r.weighted_rmse_deg), "{r:?}");
        }
        let s = summarise_sweep(&runs);
        assert_eq!(s.len(), 4);
        for v in &s {
            assert_eq!(v.subjects, 2);
            let gap = |r: &SweepRun| r.default_rmse_deg - r.weighted_rmse_deg;
            let max = runs
                .iter()
                .filter(|r| r.variant == v.variant && r.method == v.method)
                .map(gap)
                .fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(gap(&v.worst), max);
            // The follow-up column: goniometer rows only, from every subject.
            let f = v.follow_up.as_ref();
            assert_eq!(f.is_some(), v.method == Method::Goniometer, "{v:?}");
            if let Some(f) = f {
                let own: Vec<f64> = runs
                    .iter()
                    .filter(|r| r.variant == v.variant && r.method == v.method)
                    .map(|r| r.own_prior_rmse_deg.unwrap())
                    .collect();
                assert_eq!(f.mean_rmse_deg, (own[0] + own[1]) / 2.0);
                assert!((f.ratio - f.mean_rmse_deg / v.weighted_mean_rmse_deg).abs() < 1e-12);
                assert!(own.contains(&f.worst.own_prior_rmse_deg.unwrap()));
            }
        }
    }

    /// The follow-up column fits with the sweep's own options: with `--bias
    /// cv` it is the follow-up fit *with* the offsets (not the one without,
    /// which the column used to be), and with the defaults it is the fit of
    /// `CalibrationOptions::default()` leaning on the own calibration, bit
    /// for bit (the column before the options were passed on).
    #[test]
    fn the_follow_up_column_fits_with_the_sweeps_options() {
        let (variant, seed) = (TissueVariant::Hysteresis, 3);
        let mut config = SimConfig {
            seed,
            ..SimConfig::default()
        };
        config.realism.variant = variant;
        let sim = simulate(&config).unwrap();
        let follow_up = |earlier: &_, bias| {
            let (_, e) = own_prior_split(
                earlier,
                &sim.goniometer,
                &sim.mocap,
                None,
                PreFilterSearch::Off,
                bias,
            )
            .unwrap();
            mean_rmse(&e, e.default_fusion)
        };
        let column = |bias| {
            let opts = SweepOptions {
                bias,
                ..SweepOptions::default()
            };
            subject_runs(variant, 0, seed, &opts).unwrap()[1]
                .own_prior_rmse_deg
                .unwrap()
        };
        let earlier = |bias| {
            paper_split(
                &sim,
                Method::Mocap,
                Solver::Exact,
                PreFilterSearch::Off,
                None,
                bias,
            )
            .unwrap()
            .0
        };

        let cv = BiasSearch::CrossValidated;
        let with = column(cv);
        let earlier_cv = earlier(cv);
        assert_eq!(with, follow_up(&earlier_cv, cv));
        assert_ne!(with, follow_up(&earlier_cv, BiasSearch::Off));

        let own = OwnPrior::from_calibration(&earlier(BiasSearch::Off), sim.goniometer.sensors())
            .unwrap();
        let before = calibrate(
            &sim.goniometer,
            &CalibrationOptions {
                method: Method::Goniometer,
                own_prior: Some(own),
                ..CalibrationOptions::default()
            },
        )
        .unwrap();
        let e = evaluate(&before, &sim.mocap, Some(&TrialSet::parse("5-9").unwrap())).unwrap();
        assert_eq!(
            column(BiasSearch::Off).to_bits(),
            mean_rmse(&e, e.default_fusion).to_bits()
        );
    }
}
