//! The server commands of the `trunkcal` CLI, one module per command group:
//! their arguments (clap) and what each does. `main` only parses and
//! dispatches; `local` holds the commands that need no server.

mod admin;
mod calibrations;
mod companion;
mod connect;
mod demo;
mod drift;
mod fuse;
mod jobs;
pub(crate) mod local;
mod plot;
mod recipients;
mod sessions;

use anyhow::Result;
use clap::Subcommand;

use crate::output::Output;

pub(crate) use connect::{SERVER_OPTIONS, ServerArgs};

#[derive(Subcommand, Debug)]
pub(crate) enum RemoteCommand {
    /// People wearing sensors.
    #[command(subcommand)]
    Recipients(recipients::RecipientsCommand),
    /// Recorded sessions.
    #[command(subcommand)]
    Sessions(sessions::SessionsCommand),
    /// Start a calibration job (with --wait: follow it and show the result).
    Calibrate(calibrations::CalibrateArgs),
    /// Calibration versions.
    #[command(subcommand)]
    Calibrations(calibrations::CalibrationsCommand),
    /// Background calibration jobs.
    #[command(subcommand)]
    Jobs(jobs::JobsCommand),
    /// Fuse a session CSV through the live Fuse stream.
    Fuse(fuse::FuseArgs),
    /// Stream a simulated recipient's sensors live through Fuse (100 Hz).
    Companion(companion::CompanionArgs),
    /// Figures 5-7 of the paper for a stored session and a calibration
    /// (`plot drift`: the drift monitor's evidence over months).
    Plot(plot::PlotArgs),
    /// Calibration history and the drift monitor's verdict per sensor.
    Drift(drift::DriftArgs),
    /// Recalibration advice and requests between the app and the clinic.
    #[command(subcommand)]
    Recalibration(drift::RecalibrationCommand),
    /// Clinics (admin tokens).
    #[command(subcommand)]
    Clinics(admin::ClinicsCommand),
    /// Bearer tokens: create, list, revoke (admin tokens).
    #[command(subcommand)]
    Tokens(admin::TokensCommand),
    /// The audit trail (admin tokens).
    #[command(subcommand)]
    Audit(admin::AuditCommand),
    /// Check that the server answers (with --wait: keep trying that long,
    /// for a script that has just started it).
    Ping(PingArgs),
    /// The whole service end to end on a simulated recipient, in-process.
    Demo(demo::DemoArgs),
}

#[derive(clap::Args, Debug)]
pub(crate) struct PingArgs {
    /// How long to keep trying while the server cannot be reached.
    #[arg(long, default_value = "0s", value_parser = humantime::parse_duration)]
    wait: std::time::Duration,
}

/// Runs one server command.
pub(crate) async fn run(server: &ServerArgs, out: Output, cmd: RemoteCommand) -> Result<()> {
    if let RemoteCommand::Demo(a) = cmd {
        return demo::run(out, a).await;
    }
    if let RemoteCommand::Ping(a) = cmd {
        // The HTTP/2 handshake (and TLS, if any) succeeded: it is serving.
        server.connect_waiting(a.wait).await?;
        if !out.json {
            println!("{} answers", server.server());
        }
        return Ok(());
    }
    let client = server.connect().await?;
    match cmd {
        RemoteCommand::Recipients(c) => recipients::run(&client, out, c).await,
        RemoteCommand::Sessions(c) => sessions::run(&client, out, c).await,
        RemoteCommand::Calibrate(a) => calibrations::calibrate(&client, out, a).await,
        RemoteCommand::Calibrations(c) => calibrations::run(&client, out, c).await,
        RemoteCommand::Jobs(c) => jobs::run(&client, out, c).await,
        RemoteCommand::Fuse(a) => fuse::run(&client, out, a).await,
        RemoteCommand::Companion(a) => companion::run(&client, out, a).await,
        RemoteCommand::Plot(a) => plot::run(&client, out, a).await,
        RemoteCommand::Drift(a) => drift::drift(&client, out.json, a).await,
        RemoteCommand::Recalibration(c) => drift::recalibration(&client, out.json, c).await,
        RemoteCommand::Clinics(c) => admin::clinics(&client, out, c).await,
        RemoteCommand::Tokens(c) => admin::tokens(&client, out, c).await,
        RemoteCommand::Audit(c) => admin::audit(&client, out, c).await,
        RemoteCommand::Demo(_) | RemoteCommand::Ping(_) => unreachable!("handled above"),
    }
}
