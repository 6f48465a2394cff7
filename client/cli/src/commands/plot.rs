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
    /// Only these trials, e.g. 5 or 5-9, or `all`. Default: the version's
    /// test trials when this is its test session, the trials it did not
    /// train on when this is its training session, else every trial.
    #[arg(long)]
    trials: Option<String>,
    /// Folder for pitch/roll/weights .png and .svg (a session without
    /// references, such as wear: posture.png and .svg, the fused posture
    /// over the recording with the sensors used).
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
    let recipient = match &a.recipient {
        Some(r) => Some(client.recipient_ref(r).await?),
        None => None,
    };
    let session_name = session_name(session, recipient.as_deref())?;
    let recipient = parent_recipient(&session_name)
        .with_context(|| format!("{session_name:?} is not a session name"))?;
    let (meta, session) = client.export_session(&session_name).await?;
    let person = client.get_recipient(&recipient).await?;
    let version = if a.version == 0 {
        person.active_calibration_version
    } else {
        a.version
    };
    if version == 0 {
        bail!("{recipient} has no active calibration: give --version N");
    }
    if !has_references(&session) {
        // Everyday wear: nothing to score against, so show how the
        // recipient sat.
        let frames = fuse_frames_of(&session);
        let fused = fuse_every_fusion(client, &recipient, version, &frames, "fusing").await?;
        // When it was recorded says more to a clinician than the session's
        // ID, which stays as the fallback.
        let recorded = match &meta.recorded_at {
            Some(t) => format!("recorded {}", crate::render::date_time_utc(t)),
            None => format!(
                "session {}",
                session_name.rsplit('/').next().unwrap_or(&session_name)
            ),
        };
        let subtitle = format!(
            "{} — {recorded}, calibration v{}",
            crate::render::recipient_label(&person),
            fused.opened.version
        );
        let posture = plot::posture::Posture {
            subtitle,
            start_s: meta
                .recorded_at
                .as_ref()
                .map(|t| t.seconds as f64 + f64::from(t.nanos) * 1e-9),
            frames: fused
                .frames
                .iter()
                .map(|f| (f.t, f.has_estimate.then_some((f.pitch_deg, f.roll_deg))))
                .collect(),
            used: fused
                .frames
                .iter()
                .map(|f| (f.t, f.sensors_used.len()))
                .collect(),
            sensors: fused.opened.sensors.len(),
            shares: sensor_shares(&person, &fused.opened.sensors, &fused.frames),
        };
        let files = plot::posture::write_posture(out_dir, &posture)?;
        return report_files(
            out.json,
            out_dir,
            version,
            "all (no references: posture)",
            &files,
        );
    }
    let cal = client
        .get_calibration(&format!("{recipient}/calibrations/{version}"))
        .await?;
    let (set, which) = plotted_trials(
        a.trials.as_deref(),
        cal.spec.as_ref(),
        &session_name,
        &session.trials(),
    )?;
    let rows: Vec<usize> = (0..session.len())
        .filter(|&i| set.contains(session.trial(i)))
        .collect();
    if rows.is_empty() {
        bail!("{session_name} has no frames in trials {set}");
    }
    let frames = fuse_frames_of(&session);
    let fused = fuse_every_fusion(client, &recipient, version, &frames, "fusing").await?;
    let subtitle = format!(
        "{} — trials {set} ({which}), calibration v{version}",
        crate::render::recipient_label(&person)
    );
    let figs = plot::figures(
        subtitle,
        &session,
        &fused.frames,
        &rows,
        &fused.opened,
        &cal.document_json,
    )?;
    let files = plot::write_figures(out_dir, &figs)?;
    report_files(out.json, out_dir, version, &set.to_string(), &files)
}

/// What `plot` prints: the files written.
fn report_files(
    json_out: bool,
    out_dir: &std::path::Path,
    version: i64,
    trials: &str,
    files: &[PathBuf],
) -> Result<()> {
    if json_out {
        print_json(&json!({
            "out": out_dir.display().to_string(),
            "version": version,
            "trials": trials,
            "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        }))?;
    } else {
        for f in files {
            println!("wrote {}", f.display());
        }
    }
    Ok(())
}

/// Per calibrated sensor, "name site" and the share of frames it was used in.
fn sensor_shares(
    person: &trunkcal::pb::Recipient,
    sensors: &[String],
    frames: &[trunkcal::pb::FusedFrame],
) -> Vec<(String, f64)> {
    sensors
        .iter()
        .map(|name| {
            let site = person
                .sensors
                .iter()
                .find(|s| &s.name == name)
                .map(|s| s.site.as_str())
                .unwrap_or("");
            let used = frames
                .iter()
                .filter(|f| f.sensors_used.iter().any(|u| u == name))
                .count();
            let label = if site.is_empty() {
                name.clone()
            } else {
                format!("{name} {site}")
            };
            (label, used as f64 / frames.len().max(1) as f64)
        })
        .collect()
}

/// The trials to plot and what they are, by the rule `--trials` states.
fn plotted_trials(
    asked: Option<&str>,
    spec: Option<&trunkcal::pb::CalibrationSpec>,
    session: &str,
    have: &[u32],
) -> Result<(TrialSet, &'static str)> {
    let all = TrialSet::new(have.to_vec());
    match asked {
        Some("all") => return Ok((all, "all trials")),
        Some(t) => return Ok((TrialSet::parse(t).context("--trials")?, "chosen")),
        None => {}
    }
    let parse = |s: &str| TrialSet::parse(s).ok();
    let Some(spec) = spec else {
        return Ok((all, "all trials"));
    };
    let not_trained = || {
        let trained = parse(&spec.training_trials)?;
        let rest: Vec<u32> = have
            .iter()
            .copied()
            .filter(|t| !trained.contains(*t))
            .collect();
        (!rest.is_empty()).then(|| TrialSet::new(rest))
    };
    if spec.test_session == session {
        if let Some(t) = parse(&spec.test_trials) {
            return Ok((t, "test trials"));
        }
        if spec.training_session != session {
            return Ok((all, "test session"));
        }
    }
    if spec.training_session == session {
        if let Some(rest) = not_trained() {
            return Ok((rest, "not trained on"));
        }
        return Ok((all, "all trials, trained on"));
    }
    Ok((all, "all trials"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_default_to_what_the_version_did_not_train_on() {
        let have: Vec<u32> = (0..10).collect();
        let spec = trunkcal::pb::CalibrationSpec {
            training_session: "s".into(),
            training_trials: "0-4".into(),
            test_session: "s".into(),
            test_trials: "5-9".into(),
            ..Default::default()
        };
        let got = |asked, spec: Option<&trunkcal::pb::CalibrationSpec>, session| {
            let (t, w) = plotted_trials(asked, spec, session, &have).unwrap();
            (t.to_string(), w)
        };
        assert_eq!(got(None, Some(&spec), "s"), ("5-9".into(), "test trials"));
        assert_eq!(got(Some("2"), Some(&spec), "s"), ("2".into(), "chosen"));
        assert_eq!(
            got(Some("all"), Some(&spec), "s"),
            ("0-9".into(), "all trials")
        );
        assert_eq!(
            got(None, Some(&spec), "other"),
            ("0-9".into(), "all trials")
        );
        let no_test = trunkcal::pb::CalibrationSpec {
            test_session: String::new(),
            test_trials: String::new(),
            ..spec.clone()
        };
        assert_eq!(
            got(None, Some(&no_test), "s"),
            ("5-9".into(), "not trained on")
        );
    }
}
