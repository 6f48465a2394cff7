//! The paper's Tables 2 and 3 regenerated on simulated recipients: both
//! calibration methods, both solvers, every fusion, trained and tested the
//! paper's way (mocap trials 0–4 or the goniometer holds; test on mocap
//! trials 5–9).

use serde::{Deserialize, Serialize};

use super::calibration::{
    BiasSearch, Calibration, CalibrationError, CalibrationOptions, Evaluation, Method, OwnPrior,
    PreFilterSearch, calibrate, evaluate,
};
use super::fit::Solver;
use super::fusion::{FusionKind, ModelSearch};
use super::session::{Session, TrialSet};
use super::simulate::{SimConfig, SimError, SimulatedRecipient, simulate};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplicateOptions {
    pub subjects: usize,
    /// Subject i is simulated with seed `seed + i`.
    pub seed: u64,
    /// MultiStart starts of the paper solver.
    pub starts: usize,
}

impl Default for ReplicateOptions {
    fn default() -> Self {
        ReplicateOptions {
            subjects: 6,
            seed: 1,
            starts: Solver::DEFAULT_STARTS,
        }
    }
}

/// One calibration of one simulated subject, scored on its test trials.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubjectRun {
    pub subject: usize,
    pub seed: u64,
    pub method: Method,
    pub solver: String,
    pub test: Evaluation,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplicateError {
    #[error("simulation: {0}")]
    Simulate(#[from] SimError),
    #[error("subject {subject} ({method}, {solver}): {source}")]
    Calibrate {
        subject: usize,
        method: &'static str,
        solver: &'static str,
        #[source]
        source: CalibrationError,
    },
}

/// Runs every subject, method and solver. `on_run` sees each result as it
/// is produced (for progress output).
pub fn replicate(
    opts: &ReplicateOptions,
    mut on_run: impl FnMut(&SubjectRun),
) -> Result<Vec<SubjectRun>, ReplicateError> {
    let mut runs = Vec::new();
    for subject in 0..opts.subjects {
        let seed = opts.seed + subject as u64;
        let config = SimConfig {
            seed,
            ..SimConfig::default()
        };
        let sim = simulate(&config)?;
        for method in [Method::Mocap, Method::Goniometer] {
            for solver in [
                Solver::Paper {
                    starts: opts.starts,
                    seed,
                },
                Solver::Exact,
            ] {
                let err = |source| ReplicateError::Calibrate {
                    subject,
                    method: method.name(),
                    solver: solver.name(),
                    source,
                };
                let (_, test) = paper_split(
                    &sim,
                    method,
                    solver,
                    PreFilterSearch::Off,
                    None,
                    BiasSearch::Off,
                )
                .map_err(err)?;
                let run = SubjectRun {
                    subject,
                    seed,
                    method,
                    solver: solver.name().to_string(),
                    test,
                };
                on_run(&run);
                runs.push(run);
            }
        }
    }
    Ok(runs)
}

/// One calibration of a simulated recipient the paper's way (mocap trials
/// 0–4, or the goniometer holds), and its score on mocap trials 5–9.
pub(crate) fn paper_split(
    sim: &SimulatedRecipient,
    method: Method,
    solver: Solver,
    prefilter: PreFilterSearch,
    model_search: Option<ModelSearch>,
    bias: BiasSearch,
) -> Result<(Calibration, Evaluation), CalibrationError> {
    let (train, trials) = match method {
        Method::Mocap => (&sim.mocap, Some(TrialSet::parse("0-4").expect("valid"))),
        Method::Goniometer => (&sim.goniometer, None),
    };
    let cal = calibrate(
        train,
        &CalibrationOptions {
            method,
            solver,
            trials,
            prefilter,
            model_search,
            bias,
            ..CalibrationOptions::default()
        },
    )?;
    let test = evaluate(
        &cal,
        &sim.mocap,
        Some(&TrialSet::parse("5-9").expect("valid")),
    )?;
    Ok((cal, test))
}

/// A follow-up goniometer calibration of `goniometer` that leans on the
/// recipient's own earlier motion-capture calibration `earlier`
/// (docs/accuracy.md section 6, the rule unchanged: `OwnPrior`, the moved-
/// module check, `model_search` `None` for the default with a prior), and
/// its score on `test`'s trials 5–9. Its eq. (8) model is the one without
/// the prior: the prior touches only the gain model. `prefilter` and `bias`
/// as for the sweep's other fits (a goniometer fit never cross-validates a
/// filter; the defaults, `Off`, are the follow-up of section 12 exactly).
pub fn own_prior_split(
    earlier: &Calibration,
    goniometer: &Session,
    test: &Session,
    model_search: Option<ModelSearch>,
    prefilter: PreFilterSearch,
    bias: BiasSearch,
) -> Result<(Calibration, Evaluation), CalibrationError> {
    let own = OwnPrior::from_calibration(earlier, goniometer.sensors())
        .map_err(|e| CalibrationError::OwnPrior(e.to_string()))?;
    let cal = calibrate(
        goniometer,
        &CalibrationOptions {
            method: Method::Goniometer,
            model_search,
            own_prior: Some(own),
            prefilter,
            bias,
            ..CalibrationOptions::default()
        },
    )?;
    let scored = evaluate(&cal, test, Some(&TrialSet::parse("5-9").expect("valid")))?;
    Ok((cal, scored))
}

/// Test RMSEs closer than this count as equal: the paper solver stops at
/// MATLAB's default tolerances (1e-6), so where both solvers find the same
/// optimum its answer differs from the exact one by this order, either way.
pub const EQUAL_WITHIN_DEG: f64 = 1e-3;

/// How the default fusion compares with the paper's method for one
/// calibration method.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodSummary {
    /// Mean over subjects and both axes of the default fusion's test RMSE
    /// (exact solver).
    pub default_mean_rmse: f64,
    /// The same for the paper's method: paper solver, weighted average.
    pub paper_weighted_mean_rmse: f64,
    /// `100 · (1 − default / paper)`.
    pub reduction_pct: f64,
    /// Subjects where the default's mean (pitch, roll) RMSE is not above the
    /// paper method's.
    pub subjects_not_worse: usize,
    pub subjects: usize,
}

/// The acceptance numbers of a replication.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// `exact` test RMSE ≤ `paper` on every subject and method, weighted and
    /// Townsend, pitch and roll, within [`EQUAL_WITHIN_DEG`].
    pub exact_never_worse: bool,
    /// The largest `exact − paper` test RMSE over those comparisons, degrees
    /// (negative: exact was better everywhere).
    pub max_exact_minus_paper_deg: f64,
    pub mocap: MethodSummary,
    pub goniometer: MethodSummary,
}

fn find<'a>(
    runs: &'a [SubjectRun],
    subject: usize,
    method: Method,
    solver: &str,
) -> Option<&'a SubjectRun> {
    runs.iter()
        .find(|r| r.subject == subject && r.method == method && r.solver == solver)
}

fn mean_rmse(e: &Evaluation, kind: FusionKind) -> Option<f64> {
    e.fusion
        .get(&kind)
        .map(|m| 0.5 * (m.pitch.rmse_deg + m.roll.rmse_deg))
}

pub fn summarise(runs: &[SubjectRun]) -> Summary {
    let subjects: Vec<usize> = {
        let mut v: Vec<usize> = runs.iter().map(|r| r.subject).collect();
        v.dedup();
        v
    };
    let mut never_worse = true;
    let mut max_diff = f64::NEG_INFINITY;
    for &s in &subjects {
        for method in [Method::Mocap, Method::Goniometer] {
            let (Some(e), Some(p)) = (
                find(runs, s, method, "exact"),
                find(runs, s, method, "paper"),
            ) else {
                never_worse = false;
                continue;
            };
            for kind in [FusionKind::Weighted, FusionKind::Townsend] {
                match (e.test.fusion.get(&kind), p.test.fusion.get(&kind)) {
                    (Some(a), Some(b)) => {
                        let d = (a.pitch.rmse_deg - b.pitch.rmse_deg)
                            .max(a.roll.rmse_deg - b.roll.rmse_deg);
                        max_diff = max_diff.max(d);
                        if d > EQUAL_WITHIN_DEG {
                            never_worse = false;
                        }
                    }
                    _ => never_worse = false,
                }
            }
        }
    }
    let method_summary = |method: Method| {
        let mut d = Vec::new();
        let mut p = Vec::new();
        let mut not_worse = 0;
        for &s in &subjects {
            let (Some(e), Some(pp)) = (
                find(runs, s, method, "exact"),
                find(runs, s, method, "paper"),
            ) else {
                continue;
            };
            let (Some(dv), Some(pv)) = (
                mean_rmse(&e.test, e.test.default_fusion),
                mean_rmse(&pp.test, FusionKind::Weighted),
            ) else {
                continue;
            };
            if dv <= pv + EQUAL_WITHIN_DEG {
                not_worse += 1;
            }
            d.push(dv);
            p.push(pv);
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let (dm, pm) = (mean(&d), mean(&p));
        MethodSummary {
            default_mean_rmse: dm,
            paper_weighted_mean_rmse: pm,
            reduction_pct: 100.0 * (1.0 - dm / pm),
            subjects_not_worse: not_worse,
            subjects: d.len(),
        }
    };
    Summary {
        exact_never_worse: never_worse,
        max_exact_minus_paper_deg: max_diff,
        mocap: method_summary(Method::Mocap),
        goniometer: method_summary(Method::Goniometer),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The follow-up fit leans every unmoved sensor on the subject's own
    /// mocap calibration, leaves eq. (8) exactly as without it, and is
    /// scored on the same trials.
    #[test]
    fn a_follow_up_leans_on_the_own_mocap_calibration_and_keeps_eq_8() {
        let sim = simulate(&SimConfig {
            seed: 3,
            ..SimConfig::default()
        })
        .unwrap();
        let split = |method| {
            paper_split(
                &sim,
                method,
                Solver::Exact,
                PreFilterSearch::Off,
                None,
                BiasSearch::Off,
            )
            .unwrap()
        };
        let (mocap, _) = split(Method::Mocap);
        let (plain, plain_test) = split(Method::Goniometer);
        let (cal, test) = own_prior_split(
            &mocap,
            &sim.goniometer,
            &sim.mocap,
            None,
            PreFilterSearch::Off,
            BiasSearch::Off,
        )
        .unwrap();
        let used = cal.own_prior.as_ref().expect("it leaned");
        assert!(used.sensors.iter().all(|s| s.leaned), "{used:?}");
        assert_eq!(cal.fusions.weighted, plain.fusions.weighted);
        assert_eq!(
            test.fusion[&FusionKind::Weighted],
            plain_test.fusion[&FusionKind::Weighted]
        );
        assert_eq!(test.samples, plain_test.samples);
        assert_ne!(cal.fusions.gain, plain.fusions.gain);
    }

    /// The acceptance on the default simulation, six seeded
    /// recipients, the paper solver with its 50 starts.
    #[test]
    fn default_simulation_meets_the_acceptance_bar() {
        let runs = replicate(&ReplicateOptions::default(), |_| {}).unwrap();
        assert_eq!(runs.len(), 6 * 2 * 2);
        let s = summarise(&runs);
        assert!(s.exact_never_worse, "{s:?}");
        assert!(s.mocap.reduction_pct >= 20.0, "mocap: {:?}", s.mocap);
        // Goniometer: the cross-validated default is never worse on average
        // than the paper's weighted average.
        assert!(
            s.goniometer.default_mean_rmse <= s.goniometer.paper_weighted_mean_rmse + 1e-9,
            "goniometer: {:?}",
            s.goniometer
        );
    }
}
