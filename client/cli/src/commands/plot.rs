//! `trunkcal plot`: the paper's Figures 5-7 for a stored session (and
//! `plot drift`, in `drift`).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use serde_json::json;
use trunkcal::Client;
use trunkcal::names::{parent_recipient, session_name};
use trunkcal::remote::fuse_frames_of;
use trunkcal_engine::session::TrialSet;

use super::drift::{self, PlotDriftArgs};
use crate::fusing::{fuse_every_fusion, has_references};
use crate::output::{Output, print_json};
use crate::plot;

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub(crate) struct PlotArgs {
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
pub(crate) enum PlotWhat {
    /// Disagreement per sensor over months, with the threshold line.
    Drift(PlotDriftArgs),
}

pub(crate) async fn run(client: &Client, out: Output, a: PlotArgs) -> Result<()> {
    if let Some(PlotWhat::Drift(d)) = a.what {
        return drift::plot_drift(client, out.json, d).await;
    }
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
    let fused = fuse_every_fusion(client, &recipient, a.version, &frames, "fusing").await?;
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
