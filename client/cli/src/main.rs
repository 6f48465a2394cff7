//! The `trunkcal` command line.

mod commands;
mod companion;
mod demo;
mod fusing;
mod labels;
mod local;
mod output;
mod plot;
mod progress;
mod render;

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

use crate::commands::local::LocalCommand;
use crate::commands::{RemoteCommand, SERVER_OPTIONS, ServerArgs};
use crate::output::Output;

#[derive(Parser, Debug)]
#[command(
    name = "trunkcal",
    version,
    about = "Trunk pitch and roll from randomly oriented accelerometers"
)]
struct Cli {
    /// Show error causes in full.
    #[arg(long, global = true)]
    verbose: bool,
    /// Print one JSON value instead of tables.
    #[arg(long, global = true)]
    json: bool,
    #[command(flatten)]
    server: ServerArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the calibration engine on local CSV files (no server: the
    /// server options do not apply).
    #[command(subcommand)]
    Local(LocalCommand),
    #[command(flatten)]
    Remote(RemoteCommand),
}

fn run(cli: Cli) -> Result<()> {
    let json = cli.json;
    match cli.command {
        Command::Remote(cmd) => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("starting the async runtime")?;
            rt.block_on(commands::run(&cli.server, Output { json }, cmd))?;
        }
        Command::Local(cmd) => commands::local::run(cmd, json)?,
    }
    Ok(())
}

/// The command line, with the server options (`--server`, `--token`,
/// `--ca`, …) hidden from `local` and its subcommands: they talk to no
/// server, so their help should not offer them. A hidden copy on `local`
/// stops clap propagating the visible global one there.
fn command() -> clap::Command {
    let cmd = Cli::command();
    let server: Vec<clap::Arg> = cmd
        .get_arguments()
        .filter(|a| a.is_global_set() && a.get_help_heading() == Some(SERVER_OPTIONS))
        .map(|a| a.clone().hide(true))
        .collect();
    cmd.mut_subcommand("local", |local| {
        server.into_iter().fold(local, |c, a| c.arg(a))
    })
}

fn main() -> ExitCode {
    let cli = match Cli::from_arg_matches(&command().get_matches()) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let verbose = cli.verbose;
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if verbose {
                eprintln!("error: {e:?}");
                if let Some(detail) = e
                    .downcast_ref::<trunkcal::ClientError>()
                    .and_then(trunkcal::ClientError::detail)
                {
                    eprintln!("detail: {detail}");
                }
            } else {
                eprintln!("error: {}", cli_hints(one_line(&e)));
            }
            ExitCode::FAILURE
        }
    }
}

/// RPC names in the server's hints (it words them for every gRPC client)
/// and the CLI commands that do the same.
const HINTS: &[(&str, &str)] = &[(
    "run StartCalibration, then ActivateCalibration",
    "run `trunkcal calibrate --recipient R … --wait`, then `trunkcal calibrations activate R/calibrations/N`",
)];

/// `line` with the server's RPC hints put as CLI commands.
fn cli_hints(line: String) -> String {
    HINTS.iter().fold(line, |l, (rpc, cli)| l.replace(rpc, cli))
}

/// The error and its causes on one line, as `{:#}` joins them, except a
/// cause that its wrapper's message already ends with (an error that both
/// prints and reports its source would otherwise say it twice).
fn one_line(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let m = cause.to_string();
        if out.ends_with(&m) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&m);
    }
    out
}
