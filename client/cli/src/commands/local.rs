//! `trunkcal local …`: the engine on local CSV files, no server.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use trunkcal_engine::calibration::{
    BiasSearch, CalibrationOptions, DEFAULT_HOLD_SECONDS, Method, PreFilterSearch,
};
use trunkcal_engine::fit::Solver;
use trunkcal_engine::fusion::ModelSearch;
use trunkcal_engine::replicate::{ReplicateOptions, summarise};
use trunkcal_engine::session::TrialSet;
use trunkcal_engine::simulate::TissueVariant;
use trunkcal_engine::simulate::longterm::LongTermConfig;
use trunkcal_engine::sweep::{SweepOptions, summarise_sweep};

use crate::local;

#[derive(Subcommand, Debug)]
pub(crate) enum LocalCommand {
    /// Simulate a recipient: DIR/mocap.csv, DIR/goniometer.csv, DIR/truth.json
    /// (with --long-term: months of daily wear with migrating modules).
    Simulate {
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 6)]
        sensors: usize,
        #[arg(long)]
        out: PathBuf,
        /// Months of one recipient: DIR/initial_mocap.csv (day 0),
        /// DIR/wear_dayNNN.csv every day, DIR/goniometer_dayNNN.csv every 30
        /// days, DIR/truth.json; the third sensor migrates slowly from day
        /// 20, the fifth jumps 12° on day 45, the others stay put.
        #[arg(long)]
        long_term: bool,
        /// With --long-term: days of wear after the calibration [default: 90].
        #[arg(long, requires = "long_term", value_parser = clap::value_parser!(u32).range(1..=3650))]
        days: Option<u32>,
        /// With --long-term: length of each daily wear session [default: 150s].
        #[arg(long, requires = "long_term", value_parser = humantime::parse_duration)]
        wear: Option<std::time::Duration>,
        /// Record the goniometer session's five holds this many times in a
        /// row, each with its own operator error (docs/accuracy.md,
        /// section 9: two rounds average the misjudged targets).
        #[arg(long, default_value_t = 1, conflicts_with = "long_term", value_parser = clap::value_parser!(u32).range(1..=20))]
        goniometer_rounds: u32,
    },
    /// Calibrate from a session CSV and write the calibration document.
    Fit(FitArgs),
    /// Score a calibration on a session CSV.
    Evaluate {
        #[arg(long)]
        calibration: PathBuf,
        #[arg(long)]
        test: PathBuf,
        /// Test trials, e.g. 5-9 (default: the second half of the file's trials).
        #[arg(long)]
        trials: Option<String>,
    },
    /// Regenerate the paper's Tables 2 and 3 on simulated recipients; with
    /// --variant, sweep tissue variants instead (default vs weighted, exact
    /// solver, mean and worst subject).
    Replicate {
        /// Simulated recipients [default: 6; 30 per variant with --variant].
        #[arg(long)]
        subjects: Option<usize>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// MultiStart starts of the paper solver.
        #[arg(long, default_value_t = Solver::DEFAULT_STARTS)]
        starts: usize,
        /// Tissue variants to sweep (repeatable): standard,
        /// directional_gain, hysteresis, slow_creep, angle_dependent_gain,
        /// propulsion, or `all` of these; breathing, tissue_resonance, or
        /// `held_out` for both (kept out of every design: docs/accuracy.md §8).
        #[arg(long = "variant", value_parser = parse_variant)]
        variants: Vec<VariantArg>,
        /// With --variant: the calibrations' pre-filter: auto
        /// (cross-validated), off, or a cut-off in Hz.
        #[arg(long, default_value = "off", value_parser = parse_prefilter, requires = "variants")]
        prefilter: PreFilterSearch,
        /// With --variant: how the calibrations choose the gain model.
        #[arg(long, value_enum, default_value_t = ModelSearchArg::Default, requires = "variants")]
        model_search: ModelSearchArg,
        /// With --variant: accelerometer offsets: off, cv (ridge weight by
        /// cross-validation, or none), joint (each weight scored by the
        /// whole fusion fit), or a fixed ridge weight ≥ 0.
        #[arg(long, default_value = "off", value_parser = parse_bias, requires = "variants")]
        bias: BiasSearch,
    },
}

/// `--model-search`: how a calibration chooses the gain model's terms and
/// penalty.
#[derive(Copy, Clone, Debug, ValueEnum)]
pub(crate) enum ModelSearchArg {
    /// The engine's default.
    Default,
    /// One common rate term; beat the weighted model fold by fold, then
    /// the one-standard-error rule.
    Conservative,
    /// Conservative, and the gain model kept only where its nested CV
    /// beats the weighted model's CV.
    ConservativeGated,
    /// Also per-sensor rate terms; the plain minimum of the CV error.
    CvMinimum,
    /// cv-minimum with the nested-CV gate.
    CvMinimumGated,
    /// The gain model fitted conservatively, the weighted model the default.
    WeightedDefault,
    /// cv-minimum on smaller folds: each trial cut into 4 blocks,
    /// leave-one-block-out with a 1 s gap (motion capture).
    CvMinimumBlocks,
    /// cv-minimum, plus separate penalties for the rate terms.
    CvMinimumPerTerm,
    /// Both: block folds and per-term penalties.
    CvMinimumBlocksPerTerm,
    /// cv-minimum on the trials' holds and transitions (found from the
    /// reference angle), leave-one-segment-out with a 1 s gap; block folds
    /// if a training trial has no hold (motion capture).
    CvMinimumSegments,
}

impl ModelSearchArg {
    fn search(self) -> Option<ModelSearch> {
        match self {
            ModelSearchArg::Default => None,
            ModelSearchArg::Conservative => Some(ModelSearch::Conservative),
            ModelSearchArg::ConservativeGated => Some(ModelSearch::ConservativeGated),
            ModelSearchArg::CvMinimum => Some(ModelSearch::CvMinimum),
            ModelSearchArg::CvMinimumGated => Some(ModelSearch::CvMinimumGated),
            ModelSearchArg::WeightedDefault => Some(ModelSearch::WeightedDefault),
            ModelSearchArg::CvMinimumBlocks => Some(ModelSearch::CvMinimumBlocks),
            ModelSearchArg::CvMinimumPerTerm => Some(ModelSearch::CvMinimumPerTerm),
            ModelSearchArg::CvMinimumBlocksPerTerm => Some(ModelSearch::CvMinimumBlocksPerTerm),
            ModelSearchArg::CvMinimumSegments => Some(ModelSearch::CvMinimumSegments),
        }
    }
}

/// One `--variant` value: a variant, every design variant, or the held-out
/// ones.
#[derive(Clone, Debug)]
pub(crate) enum VariantArg {
    One(TissueVariant),
    All,
    HeldOut,
}

fn parse_variant(s: &str) -> Result<VariantArg, String> {
    match s {
        "all" => return Ok(VariantArg::All),
        "held_out" => return Ok(VariantArg::HeldOut),
        _ => {}
    }
    TissueVariant::from_name(s)
        .map(VariantArg::One)
        .ok_or_else(|| {
            let names: Vec<&str> = TissueVariant::EVERY.iter().map(|v| v.name()).collect();
            format!(
                "unknown variant {s:?} (expected all, held_out, {})",
                names.join(", ")
            )
        })
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum MethodArg {
    Mocap,
    Goniometer,
}

/// `--prefilter`: `auto` (cross-validation chooses a low-pass of the
/// readings, or none), `off` (never filter), or a cut-off in Hz.
fn parse_prefilter(s: &str) -> Result<PreFilterSearch, String> {
    match s {
        "auto" => Ok(PreFilterSearch::CrossValidated),
        "off" => Ok(PreFilterSearch::Off),
        hz => match hz.parse::<f64>() {
            Ok(cutoff_hz) if cutoff_hz.is_finite() && cutoff_hz > 0.0 => {
                Ok(PreFilterSearch::Fixed { cutoff_hz })
            }
            _ => Err(format!(
                "expected auto, off or a cut-off in Hz (a positive number), got {s:?}"
            )),
        },
    }
}

/// `--bias`: `off` (no offset), `cv` (the ridge weight, or no offset, by
/// cross-validation), `joint` (the same, each weight scored by the whole
/// fusion fit, §14) or a fixed ridge weight ≥ 0 (docs/accuracy.md §10).
fn parse_bias(s: &str) -> Result<BiasSearch, String> {
    match s {
        "off" => Ok(BiasSearch::Off),
        "cv" => Ok(BiasSearch::CrossValidated),
        "joint" => Ok(BiasSearch::Joint),
        l => match l.parse::<f64>() {
            Ok(lambda) if lambda.is_finite() && lambda >= 0.0 => Ok(BiasSearch::Fixed { lambda }),
            _ => Err(format!(
                "expected off, cv, joint or a ridge weight (a number ≥ 0), got {s:?}"
            )),
        },
    }
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum SolverArg {
    Exact,
    Paper,
}

#[derive(Args, Debug)]
pub(crate) struct FitArgs {
    #[arg(long)]
    train: PathBuf,
    #[arg(long, value_enum)]
    method: MethodArg,
    /// Training trials, e.g. 0-4 (mocap default: the first half; goniometer: all holds).
    #[arg(long)]
    trials: Option<String>,
    #[arg(long, value_enum, default_value = "exact")]
    solver: SolverArg,
    /// MultiStart starts (paper solver).
    #[arg(long, default_value_t = Solver::DEFAULT_STARTS)]
    starts: usize,
    /// Seed of the paper solver's random starts.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Goniometer: seconds of each hold used for training.
    #[arg(long, default_value_t = DEFAULT_HOLD_SECONDS)]
    hold_seconds: f64,
    /// Pre-filter of the readings: auto (cross-validation chooses a
    /// low-pass or none), off, or a cut-off in Hz.
    #[arg(long, default_value = "off", value_parser = parse_prefilter)]
    prefilter: PreFilterSearch,
    /// How the gain model's terms and penalty are chosen.
    #[arg(long, value_enum, default_value_t = ModelSearchArg::Default)]
    model_search: ModelSearchArg,
    /// Accelerometer offsets: off, cv (ridge weight by cross-validation, or
    /// none), joint (the same, each weight scored by the whole fusion fit),
    /// or a fixed ridge weight ≥ 0.
    #[arg(long, default_value = "off", value_parser = parse_bias)]
    bias: BiasSearch,
    /// Goniometer: lean on this motion-capture calibration document (one
    /// `local fit --method mocap` wrote) for the sensors that did not move,
    /// as the server's `calibrate --lean-on VERSION` does. Without it: the
    /// paper's weighted average (eq. 8).
    #[arg(long, value_name = "CALIBRATION.json")]
    lean_on: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
}

fn parse_trials(s: Option<&str>) -> Result<Option<TrialSet>> {
    s.map(|s| TrialSet::parse(s).context("--trials"))
        .transpose()
}

/// Runs one local command; `json`: print one JSON value instead of text.
pub(crate) fn run(cmd: LocalCommand, json: bool) -> Result<()> {
    match cmd {
        LocalCommand::Simulate {
            seed,
            sensors,
            out,
            long_term,
            days,
            wear,
            goniometer_rounds,
        } => {
            let print = |path: &std::path::Path| {
                if !json {
                    println!("wrote {}", path.display());
                }
            };
            let (files, migrating) = if long_term {
                let mut config = LongTermConfig::default();
                config.base.seed = seed;
                config.base.sensors = sensors;
                config.days = days.unwrap_or(config.days);
                config.wear_s = wear.map_or(config.wear_s, |d| d.as_secs_f64());
                let done = local::simulate_long_term_to_dir(config, &out, print)?;
                (done.files, Some(done.migrating))
            } else {
                let files = local::simulate_to_dir(seed, sensors, goniometer_rounds, &out)?;
                files.iter().for_each(|p| print(p));
                (files, None)
            };
            if json {
                let mut v = serde_json::json!({
                    "out": out.display().to_string(),
                    "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
                });
                if let Some(m) = migrating {
                    v["migrating_sensors"] = m.into();
                }
                println!("{v}");
            }
        }
        LocalCommand::Fit(a) => {
            if a.starts == 0 {
                bail!("--starts must be at least 1");
            }
            let opts = CalibrationOptions {
                method: match a.method {
                    MethodArg::Mocap => Method::Mocap,
                    MethodArg::Goniometer => Method::Goniometer,
                },
                solver: match a.solver {
                    SolverArg::Exact => Solver::Exact,
                    SolverArg::Paper => Solver::Paper {
                        starts: a.starts,
                        seed: a.seed,
                    },
                },
                trials: parse_trials(a.trials.as_deref())?,
                hold_seconds: a.hold_seconds,
                prefilter: a.prefilter,
                model_search: a.model_search.search(),
                bias: a.bias,
                created_at: humantime::format_rfc3339_seconds(std::time::SystemTime::now())
                    .to_string(),
                ..CalibrationOptions::default()
            };
            let cal = local::fit_file(&a.train, opts, a.lean_on.as_deref(), &a.out)?;
            for w in &cal.warnings {
                eprintln!("warning: {w}");
            }
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "out": a.out.display().to_string(),
                        "lean_on": a.lean_on.as_ref().map(|p| p.display().to_string()),
                        "calibration": cal,
                    })
                );
                return Ok(());
            }
            print!("{}", local::calibration_summary(&cal));
            if let (Some(path), Some(u)) = (&a.lean_on, &cal.own_prior) {
                println!(
                    "{}",
                    crate::render::own_prior::local_own_prior_line(&path.display().to_string(), u)
                );
            }
            println!("wrote {}", a.out.display());
        }
        LocalCommand::Evaluate {
            calibration,
            test,
            trials,
        } => {
            let trials = parse_trials(trials.as_deref())?;
            let e = local::evaluate_file(&calibration, &test, trials.as_ref())?;
            if json {
                println!("{}", serde_json::to_string(&e)?);
            } else {
                print!("{}", local::evaluation_table(&e));
            }
        }
        LocalCommand::Replicate {
            subjects,
            seed,
            starts,
            variants,
            prefilter,
            model_search,
            bias,
        } => {
            if !variants.is_empty() {
                let search = model_search.search();
                return run_sweep(
                    &variants,
                    subjects.unwrap_or(30),
                    seed,
                    prefilter,
                    search,
                    bias,
                    json,
                );
            }
            let subjects = subjects.unwrap_or(6);
            if starts == 0 || subjects == 0 {
                bail!("--subjects and --starts must be at least 1");
            }
            let opts = ReplicateOptions {
                subjects,
                seed,
                starts,
            };
            let runs = local::replicate(&opts, |r| {
                eprintln!(
                    "subject {} of {subjects}: {} calibration, {} solver done",
                    r.subject + 1,
                    r.method.name(),
                    r.solver
                )
            })?;
            let summary = summarise(&runs);
            if json {
                println!(
                    "{}",
                    serde_json::to_string(&serde_json::json!({"runs": runs, "summary": summary}))?
                );
            } else {
                print!("{}", local::replication_tables(&runs, &summary));
            }
        }
    }
    Ok(())
}

/// `local replicate --variant …`.
fn run_sweep(
    variants: &[VariantArg],
    subjects: usize,
    seed: u64,
    prefilter: PreFilterSearch,
    model_search: Option<ModelSearch>,
    bias: BiasSearch,
    json: bool,
) -> Result<()> {
    if subjects == 0 {
        bail!("--subjects must be at least 1");
    }
    let mut chosen: Vec<TissueVariant> = Vec::new();
    for v in variants {
        match v {
            VariantArg::All | VariantArg::HeldOut => {
                let set: &[TissueVariant] = if matches!(v, VariantArg::All) {
                    &TissueVariant::ALL
                } else {
                    &TissueVariant::HELD_OUT
                };
                for v in set {
                    if !chosen.contains(v) {
                        chosen.push(*v);
                    }
                }
            }
            VariantArg::One(v) if !chosen.contains(v) => chosen.push(*v),
            VariantArg::One(_) => {}
        }
    }
    let opts = SweepOptions {
        variants: chosen,
        subjects,
        seed,
        prefilter,
        model_search,
        bias,
    };
    let total = opts.variants.len() * subjects;
    let done = std::sync::atomic::AtomicUsize::new(0);
    let runs = local::sweep(&opts, |r| {
        if r.method == trunkcal_engine::calibration::Method::Goniometer {
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            eprintln!(
                "{n} of {total} subjects done ({}, seed {})",
                r.variant.name(),
                r.seed
            );
        }
    })?;
    let summary = summarise_sweep(&runs);
    if json {
        println!(
            "{}",
            serde_json::to_string(&serde_json::json!({"runs": runs, "summary": summary}))?
        );
    } else {
        print!("{}", local::sweep_table(&summary));
    }
    Ok(())
}
