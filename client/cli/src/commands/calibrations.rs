//! `trunkcal calibrate` and `trunkcal calibrations …` (the drift-related
//! subcommands run in `drift`).

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::Value;
use trunkcal::names::{calibration_name, parent_recipient, recipient_name, session_name};
use trunkcal::pb::calibration_spec::LeanOn;
use trunkcal::{Client, pb};
use trunkcal_engine::session::TrialSet;

use super::drift;
use super::recipients::resolve_in_place;
use crate::output::{Output, print_json};
use crate::progress::wait_for_calibration;
use crate::render;

#[derive(Copy, Clone, Debug, ValueEnum)]
pub(crate) enum MethodArg {
    Mocap,
    Goniometer,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub(crate) enum SolverArg {
    Exact,
    Paper,
}

impl SolverArg {
    pub(crate) fn pb(self) -> pb::Solver {
        match self {
            SolverArg::Exact => pb::Solver::Exact,
            SolverArg::Paper => pb::Solver::Paper,
        }
    }
}

#[derive(Args, Debug)]
pub(crate) struct CalibrateArgs {
    #[arg(long)]
    recipient: String,
    /// Training session (full name or ID).
    #[arg(long)]
    train: String,
    /// Training trials, e.g. 0-4 (default: first half for mocap, all holds
    /// for goniometer).
    #[arg(long)]
    trials: Option<String>,
    /// Held-out test session (full name or ID).
    #[arg(long)]
    test: Option<String>,
    /// Test trials (default: the second half of the test session's trials).
    #[arg(long, requires = "test")]
    test_trials: Option<String>,
    #[arg(long, value_enum)]
    method: MethodArg,
    #[arg(long, value_enum, default_value = "exact")]
    solver: SolverArg,
    /// MultiStart starts of the paper solver (default 50).
    #[arg(long)]
    starts: Option<u32>,
    /// Goniometer: seconds of each hold used for training (default 2.5).
    #[arg(long)]
    hold_seconds: Option<f64>,
    /// Goniometer: the motion-capture version whose soft-tissue gain and
    /// lag the fit leans on (VERSION or its full name), or `none` for the
    /// paper's weighted average alone (default: the recipient's newest
    /// motion-capture version with these sensors).
    #[arg(long, value_name = "VERSION|none")]
    lean_on: Option<String>,
    /// Follow the job and print the new version's metrics.
    #[arg(long)]
    wait: bool,
}

/// `--lean-on` as the spec's `lean_on`: `none`, or a version of `recipient`.
fn lean_on(arg: Option<&str>, recipient: &str) -> Result<Option<LeanOn>> {
    let Some(v) = arg else {
        return Ok(None);
    };
    if v.eq_ignore_ascii_case("none") {
        return Ok(Some(LeanOn::LeanOnNothing(true)));
    }
    // A full name is the server's to check; a bare one must be a version.
    if !v.contains('/') && !v.parse::<i64>().is_ok_and(|n| n > 0) {
        bail!("--lean-on: expected a calibration VERSION (e.g. 3) or `none`, got {v:?}");
    }
    Ok(Some(LeanOn::LeanOnCalibration(calibration_name(
        v,
        Some(recipient),
    )?)))
}

#[derive(Subcommand, Debug)]
pub(crate) enum CalibrationsCommand {
    /// A recipient's versions, newest first.
    List {
        #[arg(long)]
        recipient: String,
    },
    /// One version (full name, or VERSION with --recipient).
    Show {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        /// With --json: include the whole calibration document.
        #[arg(long)]
        document: bool,
    },
    /// Make a version the one Fuse uses by default.
    Activate {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        /// Recorded with the activation (default: $USER).
        #[arg(long)]
        actor: Option<String>,
        /// Why (a roll back, a review's verdict): recorded with the
        /// activation and in the audit trail.
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// Every version oldest first, with its metrics and active periods.
    History {
        #[arg(long)]
        recipient: String,
    },
    /// Two versions side by side: rotation and weight change per sensor,
    /// and each scored on B's data.
    Compare {
        a: String,
        b: String,
        #[arg(long)]
        recipient: Option<String>,
    },
    /// A new version without the named sensors (weights refitted, no new data).
    Reweight {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        /// Sensor to leave out (repeat, or comma-separated).
        #[arg(long, required = true, value_delimiter = ',')]
        exclude: Vec<String>,
        /// Wait for the new version and show it.
        #[arg(long)]
        wait: bool,
    },
    /// When only some sensors moved: a new version with the candidate's
    /// rotations for those sensors and the base's for the rest, every fusion
    /// refitted on the candidate's training session.
    RefitMoved {
        /// The fresh fit whose rotations the moved sensors take.
        candidate: String,
        #[arg(long)]
        recipient: Option<String>,
        /// The version whose other rotations are kept (default: the active one).
        #[arg(long)]
        base: Option<String>,
        /// Sensors to take from the candidate (repeat, or comma-separated;
        /// default: those whose rotation changed by more than 3°).
        #[arg(long, value_delimiter = ',')]
        sensors: Vec<String>,
        /// Wait for the new version and show it.
        #[arg(long)]
        wait: bool,
    },
    /// Before activating: the version against the active one on the same evidence.
    Review {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
    },
    /// Score a version on a stored session.
    Evaluate {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        /// Session (full name or ID).
        #[arg(long)]
        session: String,
        /// Default: the second half of the session's trials.
        #[arg(long)]
        trials: Option<String>,
    },
}

fn check_trials(flag: &str, s: &Option<String>) -> Result<String> {
    match s {
        None => Ok(String::new()),
        Some(s) => {
            TrialSet::parse(s).with_context(|| flag.to_string())?;
            Ok(s.clone())
        }
    }
}

impl CalibrationsCommand {
    /// The `--recipient` given, to resolve a code in.
    fn recipient_mut(&mut self) -> Option<&mut String> {
        match self {
            Self::List { recipient } | Self::History { recipient } => Some(recipient),
            Self::Show { recipient, .. }
            | Self::Activate { recipient, .. }
            | Self::Compare { recipient, .. }
            | Self::Reweight { recipient, .. }
            | Self::RefitMoved { recipient, .. }
            | Self::Review { recipient, .. }
            | Self::Evaluate { recipient, .. } => recipient.as_mut(),
        }
    }
}

pub(crate) async fn calibrate(client: &Client, out: Output, a: CalibrateArgs) -> Result<()> {
    let r = client.recipient_ref(&a.recipient).await?;
    let spec = pb::CalibrationSpec {
        training_session: session_name(&a.train, Some(&r))?,
        training_trials: check_trials("--trials", &a.trials)?,
        test_session: match &a.test {
            Some(t) => session_name(t, Some(&r))?,
            None => String::new(),
        },
        test_trials: check_trials("--test-trials", &a.test_trials)?,
        method: match a.method {
            MethodArg::Mocap => pb::CalibrationMethod::Mocap,
            MethodArg::Goniometer => pb::CalibrationMethod::Goniometer,
        } as i32,
        solver: a.solver.pb() as i32,
        starts: a.starts.map_or(0, |s| s.min(i32::MAX as u32) as i32),
        hold_seconds: a.hold_seconds.unwrap_or(0.0),
        lean_on: lean_on(a.lean_on.as_deref(), &r)?,
        ..Default::default()
    };
    let job = client.start_calibration(&r, spec).await?;
    if !a.wait {
        if out.json {
            print_json(&render::job_json(&job))?;
        } else {
            println!("{}", job.name);
        }
        return Ok(());
    }
    eprintln!("queued {}", job.name);
    let cal = wait_for_calibration(client, &job.name).await?;
    if out.json {
        print_json(&render::calibration_json(&cal, false))?;
    } else {
        print!("{}", render::calibration_text(&cal));
    }
    Ok(())
}

pub(crate) async fn run(client: &Client, out: Output, mut c: CalibrationsCommand) -> Result<()> {
    resolve_in_place(client, c.recipient_mut()).await?;
    match c {
        CalibrationsCommand::List { recipient } => {
            let cs = client.list_calibrations(&recipient).await?;
            if out.json {
                print_json(&Value::Array(
                    cs.iter()
                        .map(|c| render::calibration_json(c, false))
                        .collect(),
                ))?;
            } else {
                print!("{}", render::calibrations_table(&cs));
            }
        }
        CalibrationsCommand::Show {
            name,
            recipient,
            document,
        } => {
            let c = client
                .get_calibration(&calibration_name(&name, recipient.as_deref())?)
                .await?;
            if out.json {
                print_json(&render::calibration_json(&c, document))?;
            } else {
                print!("{}", render::calibration_text(&c));
            }
        }
        CalibrationsCommand::Activate {
            name,
            recipient,
            actor,
            reason,
        } => {
            let actor = actor
                .or_else(|| std::env::var("USER").ok())
                .unwrap_or_else(|| "trunkcal-cli".into());
            let c = client
                .activate_calibration_with_reason(
                    &calibration_name(&name, recipient.as_deref())?,
                    &actor,
                    &reason,
                )
                .await?;
            if out.json {
                print_json(&render::calibration_json(&c, false))?;
            } else {
                println!("activated {}", c.name);
            }
        }
        CalibrationsCommand::History { recipient } => {
            drift::history(client, out.json, &recipient).await?;
        }
        CalibrationsCommand::Compare { a, b, recipient } => {
            drift::compare(client, out.json, &a, &b, recipient.as_deref()).await?;
        }
        CalibrationsCommand::Reweight {
            name,
            recipient,
            exclude,
            wait,
        } => {
            drift::reweight(
                client,
                out.json,
                &name,
                recipient.as_deref(),
                &exclude,
                wait,
            )
            .await?;
        }
        CalibrationsCommand::RefitMoved {
            candidate,
            recipient,
            base,
            sensors,
            wait,
        } => {
            drift::refit_moved(
                client,
                out.json,
                drift::RefitMoved {
                    candidate: &candidate,
                    base: base.as_deref(),
                    recipient: recipient.as_deref(),
                    sensors: &sensors,
                },
                wait,
            )
            .await?;
        }
        CalibrationsCommand::Review { name, recipient } => {
            drift::review(client, out.json, &name, recipient.as_deref()).await?;
        }
        CalibrationsCommand::Evaluate {
            name,
            recipient,
            session,
            trials,
        } => {
            let name = calibration_name(&name, recipient.as_deref())?;
            let owner = parent_recipient(&name).or(recipient.map(|r| recipient_name(&r)));
            let session = session_name(&session, owner.as_deref())?;
            let m = client
                .evaluate_calibration(&name, &session, &check_trials("--trials", &trials)?)
                .await?;
            if out.json {
                print_json(&render::metrics_json(&m))?;
            } else {
                println!("{name} on {session}:");
                print!("{}", render::metrics_table(&m));
            }
        }
    }
    Ok(())
}
