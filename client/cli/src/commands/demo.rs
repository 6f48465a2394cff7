//! `trunkcal demo`: the whole service in-process on a simulated recipient.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::calibrations::SolverArg;
use crate::demo::{DemoOptions, run_demo};
use crate::output::{Output, print_json};

#[derive(Args, Debug)]
pub(crate) struct DemoArgs {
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
    /// After the run, keep the server up (tokens required) and print the
    /// clinic dashboard's URL and an admin token; Ctrl-C stops it.
    #[arg(long)]
    serve: bool,
}

pub(crate) async fn run(out: Output, a: DemoArgs) -> Result<()> {
    let opts = DemoOptions {
        seed: a.seed,
        sensors: a.sensors,
        db: a.db,
        out: a.out,
        solver: a.solver.pb(),
        serve: a.serve,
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
