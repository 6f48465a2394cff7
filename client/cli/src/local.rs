//! `trunkcal local …`: the engine on CSV files, no server involved.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;
use thiserror::Error;
use trunkcal::csv::{CsvFileError, read_session_path, write_session_path};
use trunkcal_engine::calibration::{
    BiasChoice, BiasSearch, Calibration, CalibrationError, CalibrationOptions, Evaluation,
    FitControl, Method, OwnPrior, calibrate_with, evaluate,
};
use trunkcal_engine::fusion::FusionKind;
use trunkcal_engine::metrics::Metric;
use trunkcal_engine::replicate::{ReplicateError, ReplicateOptions, SubjectRun, Summary};
use trunkcal_engine::session::{Session, TrialSet};
use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim, MigrationKind};
use trunkcal_engine::simulate::{SimConfig, SimError, simulate};
use trunkcal_engine::sweep::{SweepError, SweepOptions, SweepRun, VariantSummary};

use crate::output::{fixed, scores_table, table};

#[derive(Debug, Error)]
pub(crate) enum LocalError {
    #[error(transparent)]
    Csv(#[from] CsvFileError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a calibration document: {source}")]
    BadCalibration {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// `local fit --lean-on FILE` refused before anything is fitted.
    #[error("--lean-on {}: {why}", path.display())]
    LeanOn { path: PathBuf, why: String },
    // Transparent: `{0}` with `#[from]` (a source) printed the message
    // twice in the one-line error.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    #[error(transparent)]
    Simulate(#[from] SimError),
    #[error(transparent)]
    Replicate(#[from] ReplicateError),
    #[error(transparent)]
    Sweep(#[from] SweepError),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> LocalError + '_ {
    move |source| LocalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `local simulate`: writes mocap.csv, goniometer.csv and truth.json.
pub(crate) fn simulate_to_dir(
    seed: u64,
    sensors: usize,
    goniometer_rounds: u32,
    out: &Path,
) -> Result<Vec<PathBuf>, LocalError> {
    let mut config = SimConfig {
        seed,
        sensors,
        ..SimConfig::default()
    };
    config.protocol.goniometer_rounds = goniometer_rounds;
    let sim = simulate(&config)?;
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let mocap = out.join("mocap.csv");
    let gonio = out.join("goniometer.csv");
    let truth = out.join("truth.json");
    let header = format!("trunkcal simulated recipient, seed {seed}");
    write_session_path(
        &mocap,
        &sim.mocap,
        Some(&sim.mocap_markers),
        &[&header, "kind: mocap"],
    )?;
    write_session_path(
        &gonio,
        &sim.goniometer,
        None,
        &[&header, "kind: goniometer"],
    )?;
    let json = serde_json::to_string_pretty(&sim.truth).expect("truth serialises");
    std::fs::write(&truth, json + "\n").map_err(io_err(&truth))?;
    Ok(vec![mocap, gonio, truth])
}

/// `truth.json` of `local simulate --long-term`: the scenario, and each
/// day's true mountings by sensor name.
#[derive(Debug, Serialize)]
pub(crate) struct LongTermTruth {
    pub(crate) seed: u64,
    pub(crate) days: u32,
    pub(crate) wear_s: f64,
    pub(crate) sample_rate_hz: f64,
    pub(crate) sensors: Vec<String>,
    /// The sensors that move, and how.
    pub(crate) migrations: Vec<NamedMigration>,
    pub(crate) goniometer_days: Vec<u32>,
    /// Day 0 (the initial mocap session) to `days`.
    pub(crate) truth: Vec<DayTruthByName>,
}

#[derive(Debug, Serialize)]
pub(crate) struct NamedMigration {
    pub(crate) sensor: String,
    /// Trunk frame.
    pub(crate) axis: [f64; 3],
    pub(crate) kind: MigrationKind,
}

#[derive(Debug, Serialize)]
pub(crate) struct DayTruthByName {
    pub(crate) day: u32,
    pub(crate) sensors: Vec<SensorDayTruth>,
}

#[derive(Debug, Serialize)]
pub(crate) struct SensorDayTruth {
    pub(crate) name: String,
    /// The rotation away from the day-0 mounting, degrees.
    pub(crate) migration_deg: f64,
    /// The true mounting (trunk ← sensor, `a_trunk = R a_raw`), row-major.
    pub(crate) rotation: [[f64; 3]; 3],
}

/// What `local simulate --long-term` wrote.
#[derive(Debug)]
pub(crate) struct LongTermFiles {
    pub(crate) files: Vec<PathBuf>,
    /// Names of the sensors that migrate during the scenario.
    pub(crate) migrating: Vec<String>,
}

/// `local simulate --long-term`: `initial_mocap.csv` (day 0),
/// `wear_dayNNN.csv` for days 1..=days, `goniometer_dayNNN.csv` on the
/// goniometer days, and `truth.json`. One day is in memory at a time;
/// `on_file` hears of each file once it is written.
pub(crate) fn simulate_long_term_to_dir(
    config: LongTermConfig,
    out: &Path,
    mut on_file: impl FnMut(&Path),
) -> Result<LongTermFiles, LocalError> {
    let sim = LongTermSim::new(config)?;
    let cfg = &sim.config;
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let names = sim.body.sensor_names();
    let header = format!(
        "trunkcal long-term simulated recipient, seed {}",
        cfg.base.seed
    );
    let mut files = Vec::new();
    let mut write =
        |name: String, session: &Session, kind: &str, day: u32| -> Result<(), LocalError> {
            let path = out.join(name);
            let day_line = format!("day: {day}");
            write_session_path(&path, session, None, &[&header, kind, &day_line])?;
            on_file(&path);
            files.push(path);
            Ok(())
        };
    write(
        "initial_mocap.csv".into(),
        &sim.initial_session()?,
        "kind: mocap",
        0,
    )?;
    let goniometer_days = sim.goniometer_days();
    for day in 1..=cfg.days {
        write(
            format!("wear_day{day:03}.csv"),
            &sim.wear_session(day)?,
            "kind: wear",
            day,
        )?;
        if goniometer_days.contains(&day) {
            write(
                format!("goniometer_day{day:03}.csv"),
                &sim.goniometer_session(day)?,
                "kind: goniometer",
                day,
            )?;
        }
    }
    let migrations: Vec<NamedMigration> = cfg
        .migrations
        .iter()
        .map(|m| NamedMigration {
            sensor: names[m.sensor].clone(),
            axis: m.axis,
            kind: m.kind,
        })
        .collect();
    let mut migrating: Vec<String> = Vec::new();
    for m in &migrations {
        if !migrating.contains(&m.sensor) {
            migrating.push(m.sensor.clone());
        }
    }
    let truth = LongTermTruth {
        seed: cfg.base.seed,
        days: cfg.days,
        wear_s: cfg.wear_s,
        sample_rate_hz: cfg.base.sample_rate_hz,
        sensors: names.clone(),
        migrations,
        goniometer_days,
        truth: (0..=cfg.days)
            .map(|day| {
                let t = sim.truth(day);
                DayTruthByName {
                    day,
                    sensors: names
                        .iter()
                        .zip(t.rotations)
                        .zip(t.migration_deg)
                        .map(|((name, rotation), migration_deg)| SensorDayTruth {
                            name: name.clone(),
                            migration_deg,
                            rotation,
                        })
                        .collect(),
                }
            })
            .collect(),
    };
    let path = out.join("truth.json");
    let json = serde_json::to_string_pretty(&truth).expect("truth serialises");
    std::fs::write(&path, json + "\n").map_err(io_err(&path))?;
    on_file(&path);
    files.push(path);
    Ok(LongTermFiles { files, migrating })
}

/// The engine's progress reports drawn on a bar.
struct BarControl(indicatif::ProgressBar);

impl FitControl for BarControl {
    fn progress(&self, fraction: f64, stage: &str) {
        self.0
            .set_position((fraction.clamp(0.0, 1.0) * 1000.0) as u64);
        self.0.set_message(stage.to_string());
    }
}

/// `local fit`; with `lean_on`, a goniometer fit that leans on the motion-
/// capture calibration document in that file, by the server's rule for a
/// named version (`OwnPrior::from_calibration`, then the moved-module check
/// inside the fit: docs/accuracy.md sections 6 and 7). Every refusal comes
/// before the fit, so nothing is written.
pub(crate) fn fit_file(
    train: &Path,
    mut opts: CalibrationOptions,
    lean_on: Option<&Path>,
    out: &Path,
) -> Result<Calibration, LocalError> {
    let file = read_session_path(train)?;
    if let Some(path) = lean_on {
        opts.own_prior = Some(own_prior_from_file(path, opts.method, &file.session)?);
    }
    // The paper solver takes seconds per sensor: show how far it is (on a
    // terminal only; the bar is hidden otherwise).
    let bar = crate::progress::job_bar(None, "fitting");
    let cal = calibrate_with(&file.session, &opts, &BarControl(bar.clone()));
    bar.finish_and_clear();
    let cal = cal?;
    let json = serde_json::to_string_pretty(&cal).expect("calibration serialises");
    std::fs::write(out, json + "\n").map_err(io_err(out))?;
    Ok(cal)
}

/// The prior a `--lean-on` file gives a fit of `method` on `session`.
fn own_prior_from_file(
    path: &Path,
    method: Method,
    session: &Session,
) -> Result<OwnPrior, LocalError> {
    let refuse = |why: String| LocalError::LeanOn {
        path: path.to_path_buf(),
        why,
    };
    if method != Method::Goniometer {
        return Err(refuse(
            "only a goniometer fit leans on an earlier calibration: a motion-capture \
             session shows the soft-tissue gain and lag itself"
                .into(),
        ));
    }
    let earlier = match read_calibration(path) {
        Ok(c) => c,
        Err(LocalError::Io { source, .. }) => return Err(refuse(source.to_string())),
        Err(LocalError::BadCalibration { source, .. }) => {
            return Err(refuse(format!("not a calibration document: {source}")));
        }
        Err(e) => return Err(e),
    };
    OwnPrior::from_calibration(&earlier, session.sensors()).map_err(|e| refuse(e.to_string()))
}

fn read_calibration(path: &Path) -> Result<Calibration, LocalError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|source| LocalError::BadCalibration {
        path: path.to_path_buf(),
        source,
    })
}

/// `local evaluate`.
pub(crate) fn evaluate_file(
    calibration: &Path,
    test: &Path,
    trials: Option<&TrialSet>,
) -> Result<Evaluation, LocalError> {
    let cal = read_calibration(calibration)?;
    let file = read_session_path(test)?;
    Ok(evaluate(&cal, &file.session, trials)?)
}

/// `local replicate`.
pub(crate) fn replicate(
    opts: &ReplicateOptions,
    on_run: impl FnMut(&SubjectRun),
) -> Result<Vec<SubjectRun>, LocalError> {
    Ok(trunkcal_engine::replicate::replicate(opts, on_run)?)
}

/// `local replicate --variant …`.
pub(crate) fn sweep(
    opts: &SweepOptions,
    on_run: impl Fn(&SweepRun) + Sync,
) -> Result<Vec<SweepRun>, LocalError> {
    Ok(trunkcal_engine::sweep::sweep(opts, on_run)?)
}

// ---------------------------------------------------------------------------
// Human-readable output

/// The variant sweep: default vs weighted per variant and method, with the
/// worst subject.
pub(crate) fn sweep_table(summary: &[VariantSummary]) -> String {
    let rows: Vec<Vec<String>> = summary
        .iter()
        .map(|s| {
            let w = &s.worst;
            let mut row = vec![
                s.variant.name().to_string(),
                s.method.name().to_string(),
                s.subjects.to_string(),
                fixed(s.weighted_mean_rmse_deg, 2),
                fixed(s.default_mean_rmse_deg, 2),
                fixed(s.ratio, 3),
                format!("{}/{}", s.subjects_not_worse, s.subjects),
                format!("{}/{}", s.gain_chosen, s.subjects),
                format!("{}/{}", s.filter_chosen, s.subjects),
                format!(
                    "seed {}: {} vs {} ({:+.2})",
                    w.seed,
                    fixed(w.default_rmse_deg, 2),
                    fixed(w.weighted_rmse_deg, 2),
                    w.default_rmse_deg - w.weighted_rmse_deg
                ),
            ];
            row.extend(follow_up_cells(s));
            row
        })
        .collect();
    let mut out = table(
        &[
            "variant",
            "method",
            "subjects",
            "weighted RMSE°",
            "default RMSE°",
            "default/weighted",
            "default not worse",
            "gain chosen",
            "filter chosen",
            "worst subject (default vs weighted)",
            "follow-up RMSE°",
            "follow-up/weighted",
            "follow-up not worse",
            "worst subject (follow-up vs weighted)",
        ],
        &rows,
    );
    out += "RMSE: mean over subjects of the mean of pitch and roll test RMSE (mocap trials 5-9); exact solver; weighted = the paper's eq. 8 average.\n";
    out += "follow-up: the goniometer fit leaning on the subject's own motion-capture calibration (trials 0-4) for the sensors that did not move (docs/accuracy.md, section 6).\n";
    out
}

/// The follow-up columns of a sweep row; `-` where there is none (mocap).
fn follow_up_cells(s: &VariantSummary) -> Vec<String> {
    let Some(f) = &s.follow_up else {
        return vec!["-".into(); 4];
    };
    let w = &f.worst;
    let own = w.own_prior_rmse_deg.unwrap_or(f64::NAN);
    vec![
        fixed(f.mean_rmse_deg, 2),
        fixed(f.ratio, 3),
        format!("{}/{}", f.subjects_not_worse, s.subjects),
        format!(
            "seed {}: {} vs {} ({:+.2})",
            w.seed,
            fixed(own, 2),
            fixed(w.weighted_rmse_deg, 2),
            own - w.weighted_rmse_deg
        ),
    ]
}

fn fmt_metric(m: &Metric) -> (String, String) {
    (fixed(m.rmse_deg, 2), fixed(m.r, 3))
}

pub(crate) fn evaluation_table(e: &Evaluation) -> String {
    let mut rows = Vec::new();
    for (kind, m) in &e.fusion {
        let (pr, pc) = fmt_metric(&m.pitch);
        let (rr, rc) = fmt_metric(&m.roll);
        let name = if *kind == e.default_fusion {
            format!("{} (default)", kind.name())
        } else {
            kind.name().to_string()
        };
        rows.push(vec![format!("fusion {name}"), pr, pc, rr, rc]);
    }
    for s in &e.sensors {
        let (pr, pc) = fmt_metric(&s.pitch);
        let (rr, rc) = fmt_metric(&s.roll);
        rows.push(vec![format!("sensor {}", s.name), pr, pc, rr, rc]);
    }
    scores_table(e.samples, e.no_estimate, &rows)
}

/// The accelerometer offsets a calibration chose (docs/accuracy.md §10).
fn bias_summary(cal: &Calibration, b: &BiasChoice) -> String {
    let lambda = |l: Option<f64>| l.map_or_else(|| "none".to_string(), |l| format!("{l}"));
    let mut out = format!("\naccelerometer offsets: ridge weight {}", lambda(b.lambda));
    if let Some(why) = &b.reason {
        let _ = write!(out, " ({why})");
    }
    out += "\n";
    if !b.cv.is_empty() {
        let cv: Vec<String> =
            b.cv.iter()
                .map(|c| {
                    let e = c
                        .rmse_deg
                        .map_or_else(|| "failed".into(), |e| format!("{e:.3}°"));
                    format!("{} {e}", lambda(c.lambda))
                })
                .collect();
        let what = match b.search {
            BiasSearch::Joint => "default fusion",
            _ => "sensor",
        };
        let _ = writeln!(
            out,
            "cross-validated {what} error by ridge weight: {}",
            cv.join(", ")
        );
    }
    for s in &cal.sensors {
        if let Some(g) = s.bias_g {
            let g = g.g();
            let _ = writeln!(
                out,
                "  {}: offset ({:.4}, {:.4}, {:.4}) g",
                s.name, g[0], g[1], g[2]
            );
        }
    }
    out
}

pub(crate) fn calibration_summary(cal: &Calibration) -> String {
    let mut out = format!(
        "{} calibration, solver {}, trained on trials {} ({} rows)\n",
        cal.method.name(),
        cal.solver.name,
        cal.training.trials,
        cal.training.rows
    );
    let rows: Vec<Vec<String>> = cal
        .sensors
        .iter()
        .map(|s| {
            vec![
                s.name.clone(),
                format!("{:.2}", s.euler_deg[0]),
                format!("{:.2}", s.euler_deg[1]),
                format!("{:.2}", s.euler_deg[2]),
                format!("{:.2}", s.training_rms_deg.pitch),
                format!("{:.2}", s.training_rms_deg.roll),
                format!("{:.4}", s.wahba.conditioning),
            ]
        })
        .collect();
    out += &table(
        &[
            "sensor",
            "phi°",
            "theta°",
            "psi°",
            "pitch rms°",
            "roll rms°",
            "wahba s2/s1",
        ],
        &rows,
    );
    if let Some(b) = &cal.bias {
        out += &bias_summary(cal, b);
    }
    let f = &cal.fusions;
    let cv_rows: Vec<Vec<String>> = FusionKind::ALL
        .iter()
        .filter_map(|k| {
            f.cv_rmse_deg.get(k).map(|e| {
                vec![
                    if *k == f.default {
                        format!("{} (default)", k.name())
                    } else {
                        k.name().into()
                    },
                    format!("{:.2}", e.pitch),
                    format!("{:.2}", e.roll),
                ]
            })
        })
        .collect();
    if !cv_rows.is_empty() {
        let _ = writeln!(
            out,
            "\ncross-validated fusion error (leave one {:?} out, {} folds):",
            f.fold_by, f.cv_folds
        );
        out += &table(&["fusion", "pitch RMSE°", "roll RMSE°"], &cv_rows);
    }
    out += "\ntraining fit:\n";
    out += &evaluation_table(&cal.training_metrics);
    out
}

/// The paper's Tables 2 (mocap) and 3 (goniometer), regenerated.
pub(crate) fn replication_tables(runs: &[SubjectRun], summary: &Summary) -> String {
    let mut out = String::new();
    for (method, title) in [
        (
            Method::Mocap,
            "Table 2 — motion-capture calibration (train trials 0-4, test trials 5-9)",
        ),
        (
            Method::Goniometer,
            "Table 3 — clinical (goniometer) calibration (test: mocap trials 5-9)",
        ),
    ] {
        let _ = writeln!(out, "{title}");
        let mut rows = Vec::new();
        for solver in ["paper", "exact"] {
            let sel: Vec<&SubjectRun> = runs
                .iter()
                .filter(|r| r.method == method && r.solver == solver)
                .collect();
            let cell = |r: &SubjectRun,
                        k: FusionKind,
                        f: &dyn Fn(&trunkcal_engine::metrics::AxisMetrics) -> f64,
                        p: usize| {
                r.test
                    .fusion
                    .get(&k)
                    .map(|m| format!("{:.p$}", f(m)))
                    .unwrap_or_else(|| "-".into())
            };
            type Getter = fn(&trunkcal_engine::metrics::AxisMetrics) -> f64;
            let getters: [(Getter, usize); 4] = [
                (|m| m.pitch.r, 3),
                (|m| m.roll.r, 3),
                (|m| m.pitch.rmse_deg, 2),
                (|m| m.roll.rmse_deg, 2),
            ];
            for r in &sel {
                let mut row = vec![format!("S{}", r.subject + 1), solver.to_string()];
                for (g, p) in &getters {
                    for k in FusionKind::ALL {
                        row.push(cell(r, k, g, *p));
                    }
                }
                rows.push(row);
            }
            for (label, stat) in [("mean", 0), ("SD", 1)] {
                let mut row = vec![label.to_string(), solver.to_string()];
                for (g, p) in &getters {
                    for k in FusionKind::ALL {
                        let v: Vec<f64> = sel
                            .iter()
                            .filter_map(|r| r.test.fusion.get(&k).map(g))
                            .collect();
                        let (mean, sd) = mean_sd(&v);
                        row.push(format!("{:.p$}", if stat == 0 { mean } else { sd }));
                    }
                }
                rows.push(row);
            }
        }
        out += &table(
            &[
                "subject", "solver", "r P W", "r P T", "r P G", "r R W", "r R T", "r R G",
                "RMSE P W", "RMSE P T", "RMSE P G", "RMSE R W", "RMSE R T", "RMSE R G",
            ],
            &rows,
        );
        out.push('\n');
    }
    out += "W = weighted average (eq. 8), T = Townsend (eq. 9), G = gain-corrected (cross-validated); P = pitch, R = roll.\n";
    let _ = writeln!(
        out,
        "exact solver test RMSE <= paper solver (within {}°) on every subject, both paper fusions, both axes: {} (largest exact - paper: {:+.5}°)",
        trunkcal_engine::replicate::EQUAL_WITHIN_DEG,
        if summary.exact_never_worse {
            "yes"
        } else {
            "NO"
        },
        summary.max_exact_minus_paper_deg
    );
    for (name, s) in [
        ("mocap", &summary.mocap),
        ("goniometer", &summary.goniometer),
    ] {
        let _ = writeln!(
            out,
            "{name}: mean test RMSE, default fusion (exact) {:.2}° vs the paper's weighted average (paper solver) {:.2}°: {:+.1}%; default not worse on {}/{} subjects",
            s.default_mean_rmse,
            s.paper_weighted_mean_rmse,
            -s.reduction_pct,
            s.subjects_not_worse,
            s.subjects
        );
    }
    out
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}
