//! `trunkcal fuse`: a session CSV through the live Fuse stream.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use serde_json::json;
use trunkcal::csv::read_session_path;
use trunkcal::remote::{FuseOptions, estimate_sample_rate, fuse_frames_of, reorder_sensors};
use trunkcal::{Client, pb};
use trunkcal_engine::session::TrialSet;

use crate::fusing::{
    Score, counts, fusion_label, has_references, score, score_table, write_fused_csv_path,
};
use crate::labels::fusion_name;
use crate::output::{Output, print_json};
use crate::progress;

#[derive(Copy, Clone, Debug, ValueEnum)]
pub(crate) enum FusionArg {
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
pub(crate) struct FuseArgs {
    /// The recipient: code (SCI-003), ID or recipients/ID.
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
    /// Score only these trials against the file's references (e.g. the
    /// test trials 5-9); default: every trial, training trials included.
    /// The whole file is fused and written either way.
    #[arg(long, value_name = "SEL")]
    trials: Option<String>,
}

pub(crate) async fn run(client: &Client, out: Output, a: FuseArgs) -> Result<()> {
    let file = read_session_path(&a.input)?;
    let trials = a
        .trials
        .as_deref()
        .map(TrialSet::parse)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--trials: {e}"))?;
    if let Some(t) = &trials {
        let have = file.session.trials();
        let missing: Vec<u32> = t
            .as_slice()
            .iter()
            .copied()
            .filter(|x| have.binary_search(x).is_err())
            .collect();
        if !missing.is_empty() {
            bail!(
                "--trials: {} not in {}, whose trials are {}",
                TrialSet::new(missing),
                a.input.display(),
                TrialSet::new(have)
            );
        }
    }
    let recipient = client.find_recipient(&a.recipient).await?;
    let order: Vec<String> = recipient.sensors.iter().map(|s| s.name.clone()).collect();
    let session =
        reorder_sensors(&file.session, &order).with_context(|| a.input.display().to_string())?;
    let frames = fuse_frames_of(&session);
    let bar = if a.realtime {
        progress::frames_bar(frames.len(), "fusing")
    } else {
        progress::frames_bar_if_large(frames.len(), "fusing")
    };
    let rate = estimate_sample_rate(&session).unwrap_or(100.0);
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
    let scored: Option<Score> = has_references(&session).then(|| {
        score(&session, &result.frames, |i| {
            trials.as_ref().is_none_or(|t| t.contains(session.trial(i)))
        })
    });
    // What was scored, said with the numbers: all trials of a file usually
    // include the ones the calibration trained on.
    let scored_on = match &trials {
        Some(t) => format!("trials {t}"),
        None => format!(
            "all trials ({}), training trials included",
            TrialSet::new(session.trials())
        ),
    };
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
            "scored_trials": trials.as_ref().map_or("all".to_string(), ToString::to_string),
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
        println!("scored on {scored_on}:");
        print!("{}", score_table(&[(format!("vs reference: {label}"), s)]));
    }
    if let Some(name) = &result.recorded_session {
        println!("recorded {name}");
    }
    Ok(())
}
