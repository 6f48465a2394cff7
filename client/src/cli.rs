//! The server commands of the `trunkcal` CLI: their arguments (clap) and
//! what each does. The binary only parses and dispatches.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::{Duration, SystemTime};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::{Value, json};
use trunkcal_engine::session::TrialSet;

use crate::companion::{CompanionOptions, run_companion};
use crate::csv::{read_session_path, write_session_path};
use crate::demo::{DemoOptions, run_demo};
use crate::drift::{self, DriftArgs, PlotDriftArgs, RecalibrationCommand};
use crate::fusing::{
    Score, counts, fusion_label, has_references, score, score_table, write_fused_csv_path,
};
use crate::plot;
use crate::progress;
use crate::remote::{
    Client, DEFAULT_SERVER, FuseOptions, NewRecipient, UploadOptions, calibration_name,
    fuse_frames_of, fusion_name, job_name, job_state_name, parent_recipient, pb, recipient_name,
    reorder_sensors, session_name,
};
use crate::render;
use crate::transport::{ConnectOptions, Token, TrustedCa, is_https, is_local_url};

/// Options every server command shares.
#[derive(Args, Debug, Clone)]
pub struct ServerArgs {
    /// The trunkcal server: http://HOST:PORT, or https://HOST:PORT for TLS.
    #[arg(long, global = true, env = "TRUNKCAL_SERVER", default_value = DEFAULT_SERVER)]
    pub server: String,
    /// How long to wait for the server to answer a connection.
    #[arg(
        long,
        global = true,
        alias = "timeout",
        default_value = "5s",
        value_parser = humantime::parse_duration
    )]
    pub connect_timeout: Duration,
    /// Bearer token sent with every request (its value is never printed).
    #[arg(
        long,
        global = true,
        env = "TRUNKCAL_TOKEN",
        hide_env_values = true,
        value_name = "TOKEN"
    )]
    pub token: Option<Token>,
    /// For an https:// server: trust this PEM CA (or self-signed server)
    /// certificate instead of the system's roots.
    #[arg(long, global = true, env = "TRUNKCAL_CA", value_name = "FILE")]
    pub ca: Option<PathBuf>,
    /// For an https:// server: the name its certificate must carry, when it
    /// is not the URL's host (e.g. the URL has an IP address).
    #[arg(long, global = true, env = "TRUNKCAL_TLS_DOMAIN", value_name = "NAME")]
    pub tls_domain: Option<String>,
}

impl ServerArgs {
    /// The connection options these flags give: the token checked, the CA
    /// file read. Errors name the flag or the file, never the token.
    pub fn connect_options(&self) -> Result<ConnectOptions> {
        let mut opts = ConnectOptions::new().timeout(self.connect_timeout);
        if let Some(t) = &self.token {
            t.validate().context("--token (or TRUNKCAL_TOKEN)")?;
            opts.token = Some(t.clone());
        }
        if let Some(path) = &self.ca {
            opts.ca = Some(TrustedCa::from_file(path).context("--ca (or TRUNKCAL_CA)")?);
        }
        opts.tls_domain = self.tls_domain.clone();
        Ok(opts)
    }

    /// Connects as the flags say. A token about to travel unencrypted off
    /// this machine is warned about (once, on stderr).
    pub async fn connect(&self) -> Result<Client> {
        let opts = self.connect_options()?;
        if opts.token.is_some() && !is_https(&self.server) && !is_local_url(&self.server) {
            eprintln!(
                "warning: the bearer token is sent unencrypted to {}: use an https:// server URL",
                self.server
            );
        }
        Ok(Client::connect_with(&self.server, &opts).await?)
    }
}

#[derive(Subcommand, Debug)]
pub enum RemoteCommand {
    /// People wearing sensors.
    #[command(subcommand)]
    Recipients(RecipientsCommand),
    /// Recorded sessions.
    #[command(subcommand)]
    Sessions(SessionsCommand),
    /// Start a calibration job (with --wait: follow it and show the result).
    Calibrate(CalibrateArgs),
    /// Calibration versions.
    #[command(subcommand)]
    Calibrations(CalibrationsCommand),
    /// Background calibration jobs.
    #[command(subcommand)]
    Jobs(JobsCommand),
    /// Fuse a session CSV through the live Fuse stream.
    Fuse(FuseArgs),
    /// Stream a simulated recipient's sensors live through Fuse (100 Hz).
    Companion(CompanionArgs),
    /// Figures 5-7 of the paper for a stored session and a calibration
    /// (`plot drift`: the drift monitor's evidence over months).
    Plot(PlotArgs),
    /// Calibration history and the drift monitor's verdict per sensor.
    Drift(DriftArgs),
    /// Recalibration advice and requests between the app and the clinic.
    #[command(subcommand)]
    Recalibration(RecalibrationCommand),
    /// The whole service end to end on a simulated recipient, in-process.
    Demo(DemoArgs),
}

#[derive(Subcommand, Debug)]
pub enum RecipientsCommand {
    /// Register a recipient and their ordered sensors.
    Create {
        /// The clinic's code (unique).
        #[arg(long)]
        code: String,
        /// Display name.
        #[arg(long)]
        name: String,
        /// Ordered sensors: NAME:SITE,NAME:SITE,… (site optional).
        #[arg(long)]
        sensors: String,
        #[arg(long, default_value = "")]
        notes: String,
    },
    List,
    /// One recipient (ID or recipients/ID).
    Show {
        id: String,
    },
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub enum KindArg {
    Mocap,
    Goniometer,
    Wear,
}

impl KindArg {
    fn pb(self) -> pb::SessionKind {
        match self {
            KindArg::Mocap => pb::SessionKind::Mocap,
            KindArg::Goniometer => pb::SessionKind::Goniometer,
            KindArg::Wear => pb::SessionKind::Wear,
        }
    }
}

#[derive(Subcommand, Debug)]
pub enum SessionsCommand {
    /// Upload a Session CSV v1 file; prints the new session's name.
    Upload {
        file: PathBuf,
        #[arg(long)]
        recipient: String,
        #[arg(long, value_enum)]
        kind: KindArg,
        #[arg(long, default_value = "")]
        notes: String,
        /// Hz (default: from the frame times).
        #[arg(long)]
        sample_rate: Option<f64>,
        /// When the recording started, RFC 3339 in UTC, e.g.
        /// 2026-03-01T08:00:00Z (default: the server's now). The drift
        /// monitor counts wear recorded after a version was made.
        #[arg(long, value_name = "RFC3339", value_parser = humantime::parse_rfc3339_weak)]
        recorded_at: Option<SystemTime>,
    },
    List {
        #[arg(long)]
        recipient: String,
        #[arg(long, value_enum)]
        kind: Option<KindArg>,
    },
    /// One session (full name, or ID with --recipient).
    Show {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
    },
    /// Write a stored session as Session CSV v1.
    Export {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub enum MethodArg {
    Mocap,
    Goniometer,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub enum SolverArg {
    Exact,
    Paper,
}

impl SolverArg {
    pub fn pb(self) -> pb::Solver {
        match self {
            SolverArg::Exact => pb::Solver::Exact,
            SolverArg::Paper => pb::Solver::Paper,
        }
    }
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub enum FusionArg {
    Default,
    Weighted,
    Townsend,
    Gain,
}

impl FusionArg {
    fn pb(self) -> pb::Fusion {
        match self {
            FusionArg::Default => pb::Fusion::Unspecified,
            FusionArg::Weighted => pb::Fusion::Weighted,
            FusionArg::Townsend => pb::Fusion::Townsend,
            FusionArg::Gain => pb::Fusion::Gain,
        }
    }
}

#[derive(Args, Debug)]
pub struct CalibrateArgs {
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
    /// Follow the job and print the new version's metrics.
    #[arg(long)]
    wait: bool,
}

#[derive(Subcommand, Debug)]
pub enum CalibrationsCommand {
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

#[derive(Subcommand, Debug)]
pub enum JobsCommand {
    List {
        #[arg(long)]
        recipient: Option<String>,
    },
    Show {
        name: String,
    },
    Cancel {
        name: String,
    },
}

#[derive(Args, Debug)]
pub struct FuseArgs {
    #[arg(long)]
    recipient: String,
    /// A Session CSV v1 file with the recipient's sensors.
    #[arg(long)]
    input: PathBuf,
    /// Calibration version (default: the active one).
    #[arg(long, default_value_t = 0)]
    version: i64,
    #[arg(long, value_enum, default_value = "default")]
    fusion: FusionArg,
    /// Output CSV: t,pitch,roll,sensors_used.
    #[arg(long)]
    out: PathBuf,
    /// Send frames at the pace of their timestamps.
    #[arg(long)]
    realtime: bool,
    /// Frames per batch (default 2000, or 10 with --realtime).
    #[arg(long)]
    batch: Option<usize>,
    /// Store the stream on the server as a wear session.
    #[arg(long)]
    record: bool,
}

#[derive(Args, Debug)]
pub struct CompanionArgs {
    #[arg(long)]
    recipient: String,
    /// Simulation seed: the body is `local simulate --seed S`'s.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "60s", value_parser = humantime::parse_duration)]
    duration: Duration,
    /// Store the stream as a wear session.
    #[arg(long)]
    record: bool,
    /// Calibration version (default: the active one).
    #[arg(long, default_value_t = 0)]
    version: i64,
    /// A frame answered later than this after its sample time is late.
    #[arg(long, default_value = "100ms", value_parser = humantime::parse_duration)]
    late_after: Duration,
}

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct PlotArgs {
    #[command(subcommand)]
    what: Option<PlotWhat>,
    /// Session (full name, or ID with --recipient).
    #[arg(long, required = true)]
    session: Option<String>,
    #[arg(long)]
    recipient: Option<String>,
    /// Calibration version (default: the active one).
    #[arg(long, default_value_t = 0)]
    version: i64,
    /// Only these trials, e.g. 5 or 5-9 (default: every frame).
    #[arg(long)]
    trials: Option<String>,
    /// Folder for pitch/roll/weights .png and .svg.
    #[arg(long, required = true)]
    out: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
pub enum PlotWhat {
    /// Disagreement per sensor over months, with the threshold line.
    Drift(PlotDriftArgs),
}

#[derive(Args, Debug)]
pub struct DemoArgs {
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 6)]
    sensors: usize,
    /// SQLite database (default: a temporary one).
    #[arg(long)]
    db: Option<PathBuf>,
    /// Folder for the figures (default: ./trunkcal-demo-seed{SEED}).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "exact")]
    solver: SolverArg,
}

/// Output choices of the whole invocation.
#[derive(Debug, Clone, Copy)]
pub struct Output {
    pub json: bool,
}

/// `--json`: one value on one line.
pub(crate) fn print_json(v: &Value) -> Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer(&mut out, v)?;
    writeln!(out)?;
    Ok(())
}

fn parse_sensors(spec: &str) -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (name, site) = match item.split_once(':') {
            Some((n, s)) => (n.trim(), s.trim()),
            None => (item, ""),
        };
        if name.is_empty() {
            bail!("--sensors: {item:?} has no sensor name (expected NAME:SITE)");
        }
        out.push((name.to_string(), site.to_string()));
    }
    if out.is_empty() {
        bail!("--sensors: at least one sensor, e.g. s1:right-chest,s2:left-chest");
    }
    Ok(out)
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

/// Runs one server command.
pub async fn run(server: &ServerArgs, out: Output, cmd: RemoteCommand) -> Result<()> {
    if let RemoteCommand::Demo(a) = cmd {
        return demo(out, a).await;
    }
    let client = server.connect().await?;
    match cmd {
        RemoteCommand::Recipients(c) => recipients(&client, out, c).await,
        RemoteCommand::Sessions(c) => sessions(&client, out, c).await,
        RemoteCommand::Calibrate(a) => calibrate(&client, out, a).await,
        RemoteCommand::Calibrations(c) => calibrations(&client, out, c).await,
        RemoteCommand::Jobs(c) => jobs(&client, out, c).await,
        RemoteCommand::Fuse(a) => fuse(&client, out, a).await,
        RemoteCommand::Companion(a) => companion(&client, out, a).await,
        RemoteCommand::Plot(PlotArgs {
            what: Some(PlotWhat::Drift(a)),
            ..
        }) => drift::plot_drift(&client, out.json, a).await,
        RemoteCommand::Plot(a) => plot_cmd(&client, out, a).await,
        RemoteCommand::Drift(a) => drift::drift(&client, out.json, a).await,
        RemoteCommand::Recalibration(c) => drift::recalibration(&client, out.json, c).await,
        RemoteCommand::Demo(_) => unreachable!("handled above"),
    }
}

async fn recipients(client: &Client, out: Output, c: RecipientsCommand) -> Result<()> {
    match c {
        RecipientsCommand::Create {
            code,
            name,
            sensors,
            notes,
        } => {
            let r = client
                .create_recipient(NewRecipient {
                    external_code: code,
                    display_name: name,
                    sensors: parse_sensors(&sensors)?,
                    notes,
                })
                .await?;
            if out.json {
                print_json(&render::recipient_json(&r))?;
            } else {
                println!("{}", r.name);
            }
        }
        RecipientsCommand::List => {
            let rs = client.list_recipients().await?;
            if out.json {
                print_json(&Value::Array(
                    rs.iter().map(render::recipient_json).collect(),
                ))?;
            } else {
                print!("{}", render::recipients_table(&rs));
            }
        }
        RecipientsCommand::Show { id } => {
            let r = client.get_recipient(&id).await?;
            if out.json {
                print_json(&render::recipient_json(&r))?;
            } else {
                print!("{}", render::recipient_text(&r));
            }
        }
    }
    Ok(())
}

async fn sessions(client: &Client, out: Output, c: SessionsCommand) -> Result<()> {
    match c {
        SessionsCommand::Upload {
            file,
            recipient,
            kind,
            notes,
            sample_rate,
            recorded_at,
        } => {
            let f = read_session_path(&file)?;
            let bar = progress::frames_bar_if_large(f.session.len(), "uploading");
            let s = client
                .upload_session(
                    &recipient,
                    kind.pb(),
                    &f,
                    &UploadOptions {
                        notes,
                        sample_rate_hz: sample_rate,
                        recorded_at: recorded_at.map(prost_types::Timestamp::from),
                        ..UploadOptions::default()
                    },
                    |done, _| bar.set_position(done as u64),
                )
                .await?;
            bar.finish_and_clear();
            if out.json {
                print_json(&render::session_json(&s))?;
            } else {
                println!("{}", s.name);
            }
        }
        SessionsCommand::List { recipient, kind } => {
            let ss = client
                .list_sessions(
                    &recipient,
                    kind.map_or(pb::SessionKind::Unspecified, KindArg::pb),
                )
                .await?;
            if out.json {
                print_json(&Value::Array(ss.iter().map(render::session_json).collect()))?;
            } else {
                print!("{}", render::sessions_table(&ss));
            }
        }
        SessionsCommand::Show { name, recipient } => {
            let s = client
                .get_session(&session_name(&name, recipient.as_deref())?)
                .await?;
            if out.json {
                print_json(&render::session_json(&s))?;
            } else {
                print!("{}", render::session_text(&s));
            }
        }
        SessionsCommand::Export {
            name,
            recipient,
            out: path,
        } => {
            let name = session_name(&name, recipient.as_deref())?;
            let (meta, session) = client.export_session(&name).await?;
            write_session_path(&path, &session, None, &[])?;
            if out.json {
                print_json(&json!({
                    "session": meta.name,
                    "frames": session.len(),
                    "out": path.display().to_string(),
                }))?;
            } else {
                println!(
                    "wrote {} ({} frames of {})",
                    path.display(),
                    session.len(),
                    meta.name
                );
            }
        }
    }
    Ok(())
}

/// Follows a job with a progress bar; the calibration it made, or an error
/// saying how it ended.
pub async fn wait_for_calibration(client: &Client, job: &str) -> Result<pb::Calibration> {
    let bar = progress::job_bar(None, "calibrating");
    let done = client.watch_job(job, |j| progress::show_job(&bar, j)).await;
    bar.finish_and_clear();
    let job = done?;
    match job.state() {
        pb::JobState::Succeeded => Ok(client.get_calibration(&job.calibration).await?),
        state => bail!(
            "{} {}{}",
            job.name,
            job_state_name(state),
            if job.error.is_empty() {
                String::new()
            } else {
                format!(": {}", job.error)
            }
        ),
    }
}

async fn calibrate(client: &Client, out: Output, a: CalibrateArgs) -> Result<()> {
    let r = recipient_name(&a.recipient);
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

async fn calibrations(client: &Client, out: Output, c: CalibrationsCommand) -> Result<()> {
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
        } => {
            let actor = actor
                .or_else(|| std::env::var("USER").ok())
                .unwrap_or_else(|| "trunkcal-cli".into());
            let c = client
                .activate_calibration(&calibration_name(&name, recipient.as_deref())?, &actor)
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

async fn jobs(client: &Client, out: Output, c: JobsCommand) -> Result<()> {
    let one = |j: &pb::Job| -> Result<()> {
        if out.json {
            print_json(&render::job_json(j))
        } else {
            print!("{}", render::job_text(j));
            Ok(())
        }
    };
    match c {
        JobsCommand::List { recipient } => {
            let js = client.list_jobs(recipient.as_deref()).await?;
            if out.json {
                print_json(&Value::Array(js.iter().map(render::job_json).collect()))?;
            } else {
                print!("{}", render::jobs_table(&js));
            }
        }
        JobsCommand::Show { name } => one(&client.get_job(&job_name(&name)).await?)?,
        JobsCommand::Cancel { name } => one(&client.cancel_job(&job_name(&name)).await?)?,
    }
    Ok(())
}

async fn fuse(client: &Client, out: Output, a: FuseArgs) -> Result<()> {
    let file = read_session_path(&a.input)?;
    let recipient = client.get_recipient(&a.recipient).await?;
    let order: Vec<String> = recipient.sensors.iter().map(|s| s.name.clone()).collect();
    let session =
        reorder_sensors(&file.session, &order).with_context(|| a.input.display().to_string())?;
    let frames = fuse_frames_of(&session);
    let bar = if a.realtime {
        progress::frames_bar(frames.len(), "fusing")
    } else {
        progress::frames_bar_if_large(frames.len(), "fusing")
    };
    let rate = crate::remote::estimate_sample_rate(&session).unwrap_or(100.0);
    let batch = a.batch.unwrap_or(if a.realtime { 10 } else { 2000 });
    let result = client
        .fuse_frames(
            &recipient.name,
            &FuseOptions {
                version: a.version,
                fusion: a.fusion.pb(),
                all_fusions: false,
                record: a.record,
                sample_rate_hz: rate,
            },
            &frames,
            batch,
            a.realtime.then_some(1.0),
            |done, _| bar.set_position(done as u64),
        )
        .await?;
    bar.finish_and_clear();
    write_fused_csv_path(&a.out, &result.frames)
        .with_context(|| format!("writing {}", a.out.display()))?;
    let c = counts(&result.frames);
    let scored: Option<Score> =
        has_references(&session).then(|| score(&session, &result.frames, |_| true));
    let fusion = fusion_name(result.opened.fusion());
    if out.json {
        print_json(&json!({
            "out": a.out.display().to_string(),
            "recipient": recipient.name,
            "version": result.opened.version,
            "fusion": fusion,
            "frames": c.frames,
            "no_estimate": c.no_estimate,
            "errors": c.errors,
            "recorded_session": result.recorded_session,
            "metrics": scored.as_ref().and_then(|s| s.metrics.as_ref()).map(serde_json::to_value).transpose()?,
        }))?;
        return Ok(());
    }
    println!(
        "fused {} frames with {} calibration v{} ({fusion} fusion): wrote {}",
        c.frames,
        recipient.name,
        result.opened.version,
        a.out.display()
    );
    if c.no_estimate > 0 {
        println!(
            "{} frames without an estimate (no usable sensor)",
            c.no_estimate
        );
    }
    if let Some(e) = &c.first_error {
        eprintln!("warning: {} malformed frames; first: {e}", c.errors);
    }
    if let Some(s) = &scored {
        let label = fusion_label(result.opened.fusion, result.opened.fusion);
        print!("{}", score_table(&[(format!("vs reference: {label}"), s)]));
    }
    if let Some(name) = &result.recorded_session {
        println!("recorded {name}");
    }
    Ok(())
}

fn signed(v: f64) -> String {
    format!("{v:+6.1}°")
}

async fn companion(client: &Client, out: Output, a: CompanionArgs) -> Result<()> {
    let opts = CompanionOptions {
        seed: a.seed,
        duration: a.duration,
        version: a.version,
        record: a.record,
        late_after: a.late_after,
        ..CompanionOptions::default()
    };
    let line = progress::status_line();
    let report = run_companion(client, &a.recipient, &opts, |s| {
        let est = match s.estimate {
            Some((p, r)) => format!("pitch {} roll {}", signed(p), signed(r)),
            None => "no estimate".to_string(),
        };
        let reference = match s.reference {
            Some((p, r)) => format!("  (truth {} {})", signed(p), signed(r)),
            None => String::new(),
        };
        line.set_message(format!(
            "t {:6.2} s  {est}{reference}  sensors {}/{}  latency {:.1} ms  late {}",
            s.t, s.sensors_used, s.sensors, s.latency_ms, s.late
        ));
    })
    .await;
    line.finish_and_clear();
    let r = report?;
    let metrics = r.score.metrics.as_ref();
    if out.json {
        print_json(&json!({
            "recipient": r.recipient,
            "version": r.version,
            "fusion": fusion_name(r.fusion),
            "rate_hz": r.rate_hz,
            "frames_planned": r.frames_planned,
            "frames_sent": r.frames_sent,
            "frames_fused": r.frames_fused,
            "dropped": r.dropped,
            "errors": r.errors,
            "late": r.late,
            "late_after_ms": r.late_after_ms,
            "sent_behind_schedule": r.sent_behind,
            "no_estimate": r.no_estimate,
            "latency_ms": {"p50": r.latency_ms_p50, "p99": r.latency_ms_p99, "max": r.latency_ms_max},
            "metrics": metrics.map(serde_json::to_value).transpose()?,
            "recorded_session": r.recorded_session,
            "interrupted": r.interrupted,
        }))?;
    } else {
        println!(
            "streamed {} of {} frames at {} Hz through {} calibration v{} ({} fusion){}",
            r.frames_sent,
            r.frames_planned,
            r.rate_hz,
            r.recipient,
            r.version,
            fusion_name(r.fusion),
            if r.interrupted { ", interrupted" } else { "" }
        );
        println!(
            "fused {}, dropped {}, late {} (answered > {:.0} ms after the sample), sent behind schedule {}, no estimate {}",
            r.frames_fused, r.dropped, r.late, r.late_after_ms, r.sent_behind, r.no_estimate
        );
        println!(
            "latency: median {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            r.latency_ms_p50, r.latency_ms_p99, r.latency_ms_max
        );
        if let Some(m) = metrics {
            println!(
                "vs the simulated reference: pitch RMSE {:.2}° r {:.3}, roll RMSE {:.2}° r {:.3}",
                m.pitch.rmse_deg, m.pitch.r, m.roll.rmse_deg, m.roll.r
            );
        }
        if let Some(s) = &r.recorded_session {
            println!("recorded {s}");
        }
    }
    Ok(())
}

async fn plot_cmd(client: &Client, out: Output, a: PlotArgs) -> Result<()> {
    let (Some(session), Some(out_dir)) = (&a.session, &a.out) else {
        bail!("plot needs --session and --out (or: plot drift --recipient R --out DIR)");
    };
    let session_name = session_name(session, a.recipient.as_deref())?;
    let recipient = parent_recipient(&session_name)
        .with_context(|| format!("{session_name:?} is not a session name"))?;
    let (_, session) = client.export_session(&session_name).await?;
    if !has_references(&session) {
        bail!("{session_name} has no reference angles to plot against");
    }
    let rows: Vec<usize> = match &a.trials {
        None => (0..session.len()).collect(),
        Some(t) => {
            let set = TrialSet::parse(t).context("--trials")?;
            let rows: Vec<usize> = (0..session.len())
                .filter(|&i| set.contains(session.trial(i)))
                .collect();
            if rows.is_empty() {
                bail!("{session_name} has no frames in trials {set}");
            }
            rows
        }
    };
    let frames = fuse_frames_of(&session);
    let bar = progress::frames_bar_if_large(frames.len(), "fusing");
    let fused = client
        .fuse_frames(
            &recipient,
            &FuseOptions {
                version: a.version,
                all_fusions: true,
                ..FuseOptions::default()
            },
            &frames,
            2000,
            None,
            |done, _| bar.set_position(done as u64),
        )
        .await?;
    bar.finish_and_clear();
    let version = fused.opened.version;
    let cal = client
        .get_calibration(&format!("{recipient}/calibrations/{version}"))
        .await?;
    let subtitle = match &a.trials {
        Some(t) => format!("{session_name} trials {t}, calibration v{version}"),
        None => format!("{session_name}, calibration v{version}"),
    };
    let figs = plot::figures(
        subtitle,
        &session,
        &fused.frames,
        &rows,
        &fused.opened,
        &cal.document_json,
    )?;
    let files = plot::write_figures(out_dir, &figs)?;
    if out.json {
        print_json(&json!({
            "out": out_dir.display().to_string(),
            "version": version,
            "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        }))?;
    } else {
        for f in files {
            println!("wrote {}", f.display());
        }
    }
    Ok(())
}

async fn demo(out: Output, a: DemoArgs) -> Result<()> {
    let opts = DemoOptions {
        seed: a.seed,
        sensors: a.sensors,
        db: a.db,
        out: a.out,
        solver: a.solver.pb(),
    };
    let json = out.json;
    let mut say = |line: String| {
        if json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    let summary = run_demo(&opts, &mut say).await?;
    if json {
        print_json(&summary)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sensors_parse() {
        assert_eq!(
            parse_sensors("s1:right chest, s2").unwrap(),
            vec![
                ("s1".to_string(), "right chest".to_string()),
                ("s2".to_string(), String::new())
            ]
        );
        assert!(parse_sensors("").is_err());
        assert!(parse_sensors(":x").is_err());
    }
}
