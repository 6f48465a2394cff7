//! The drift commands of the CLI: `trunkcal drift` (history and the
//! monitor's verdict), `trunkcal recalibration …` (advice and requests),
//! the drift-related `calibrations` subcommands, and `plot drift`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use serde_json::{Value, json};
use trunkcal::names::{calibration_name, job_name, recipient_name};
use trunkcal::{Client, pb};

use crate::labels::{action_name, verdict_name};
use crate::output::{fixed, print_json};
use crate::plot;
use crate::progress::wait_for_calibration;
use crate::render;
use crate::render::drift::{
    comparison_json, drift_table, history_json, history_table, request_json, requests_table,
    sensor_comparison_json, sensor_drift_json, sensors_table,
};

#[derive(Args, Debug)]
pub(crate) struct DriftArgs {
    #[arg(long)]
    pub(crate) recipient: String,
    /// Calibration version to judge (default: the active one).
    #[arg(long, default_value_t = 0)]
    pub(crate) version: i64,
    /// Degrees over a sensor's baseline that count as drift (default: the
    /// calibration's own error, at least 3°).
    #[arg(long, allow_negative_numbers = true)]
    pub(crate) threshold: Option<f64>,
}

#[derive(Subcommand, Debug)]
pub(crate) enum RecalibrationCommand {
    /// Should this recipient recalibrate, why, and how.
    Advice {
        #[arg(long)]
        recipient: String,
    },
    /// Ask the clinic for a recalibration (a goniometer session uploaded
    /// while it is open starts the calibration).
    Request {
        #[arg(long)]
        recipient: String,
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// Requests, newest first.
    List {
        /// One recipient's (default: every one you may see).
        #[arg(long)]
        recipient: Option<String>,
        /// Only unresolved requests.
        #[arg(long)]
        open: bool,
    },
    /// Close a request, optionally activating the version it produced.
    Resolve {
        /// "recipients/{r}/recalibrationRequests/{id}".
        name: String,
        #[arg(long, default_value = "")]
        resolution: String,
        #[arg(long)]
        activate: bool,
    },
}

#[derive(Args, Debug)]
pub(crate) struct PlotDriftArgs {
    #[arg(long)]
    pub(crate) recipient: String,
    /// Calibration version (default: the active one).
    #[arg(long, default_value_t = 0)]
    pub(crate) version: i64,
    /// As for `trunkcal drift`.
    #[arg(long, allow_negative_numbers = true)]
    pub(crate) threshold: Option<f64>,
    /// Folder for drift.png and drift.svg.
    #[arg(long)]
    pub(crate) out: PathBuf,
}

/// `--threshold` on the wire, where 0 asks for the calibration's own.
fn threshold_deg(t: Option<f64>) -> Result<f64> {
    match t {
        None => Ok(0.0),
        Some(t) if t.is_finite() && t > 0.0 => Ok(t),
        Some(t) => bail!("--threshold: {t} is not a positive number of degrees"),
    }
}

/// `trunkcal drift`: the history, then the monitor's verdict per sensor.
pub(crate) async fn drift(client: &Client, json_out: bool, mut a: DriftArgs) -> Result<()> {
    a.recipient = client.recipient_ref(&a.recipient).await?;
    let history = client.calibration_history(&a.recipient).await?;
    let report = client
        .drift_report(&a.recipient, a.version, threshold_deg(a.threshold)?)
        .await?;
    if json_out {
        return print_json(&json!({
            "history": history.iter().map(history_json).collect::<Vec<_>>(),
            "report": {
                "calibration": report.calibration,
                "recommend_recalibration": report.recommend_recalibration,
                "reason": report.reason,
                "recordings": report.recordings,
                "still_windows": report.still_windows,
                "sensors": report.sensors.iter().map(sensor_drift_json).collect::<Vec<_>>(),
            },
        }));
    }
    println!("calibration history of {}:", recipient_name(&a.recipient));
    print!("{}", history_table(&history));
    println!();
    println!(
        "drift monitor for {} ({} wear recordings, {} still windows since it was made):",
        report.calibration, report.recordings, report.still_windows
    );
    print!("{}", drift_table(&report.sensors));
    println!(
        "{}: {}",
        if report.recommend_recalibration {
            "RECALIBRATE"
        } else {
            "ok"
        },
        report.reason
    );
    Ok(())
}

pub(crate) async fn recalibration(
    client: &Client,
    json_out: bool,
    mut c: RecalibrationCommand,
) -> Result<()> {
    let recipient = match &mut c {
        RecalibrationCommand::Advice { recipient }
        | RecalibrationCommand::Request { recipient, .. } => Some(recipient),
        RecalibrationCommand::List { recipient, .. } => recipient.as_mut(),
        RecalibrationCommand::Resolve { .. } => None,
    };
    super::recipients::resolve_in_place(client, recipient).await?;
    match c {
        RecalibrationCommand::Advice { recipient } => {
            let a = client.recalibration_advice(&recipient).await?;
            if json_out {
                return print_json(&json!({
                    "recommended": a.recommended,
                    "action": action_name(a.action()),
                    "reason": a.reason,
                    "calibration": a.calibration,
                    "interim_reweight_possible": a.interim_reweight_possible,
                    "open_request": a.open_request,
                    "sensors": a.sensors.iter().map(sensor_drift_json).collect::<Vec<_>>(),
                    "affected_since": a.affected_since.as_ref().map(|t| render::time(Some(t))),
                    "affected": a.affected.iter().map(|r| json!({
                        "session": r.session,
                        "kind": crate::labels::session_kind_name(r.kind()),
                        "streamed": r.streamed,
                        "time": render::time(r.time.as_ref()),
                    })).collect::<Vec<_>>(),
                    "affected_total": a.affected_total,
                    "next_check_due": render::time(a.next_check_due.as_ref()),
                    "next_check_reason": a.next_check_reason,
                }));
            }
            println!(
                "{} ({}): {}",
                if a.recommended {
                    "recalibrate"
                } else {
                    "no need to recalibrate"
                },
                action_name(a.action()),
                a.reason
            );
            if a.interim_reweight_possible {
                println!(
                    "meanwhile: `trunkcal calibrations reweight {} --exclude …` serves the \
                     remaining sensors",
                    a.calibration
                );
            }
            if !a.open_request.is_empty() {
                println!("open request: {}", a.open_request);
            }
            if let Some(t) = &a.affected_since {
                println!(
                    "affected since {}: {} recording(s) made with this calibration after it \
                     (`--json` lists them)",
                    render::time(Some(t)),
                    a.affected_total
                );
            }
            println!(
                "next check due {}: {}",
                render::time(a.next_check_due.as_ref()),
                a.next_check_reason
            );
        }
        RecalibrationCommand::Request { recipient, reason } => {
            let q = client.request_recalibration(&recipient, &reason).await?;
            if json_out {
                return print_json(&request_json(&q));
            }
            println!("{}", q.name);
        }
        RecalibrationCommand::List { recipient, open } => {
            let qs = client
                .list_recalibration_requests(recipient.as_deref(), open)
                .await?;
            if json_out {
                return print_json(&Value::Array(qs.iter().map(request_json).collect()));
            }
            print!("{}", requests_table(&qs));
        }
        RecalibrationCommand::Resolve {
            name,
            resolution,
            activate,
        } => {
            let q = client
                .resolve_recalibration_request(&name, &resolution, activate)
                .await?;
            if json_out {
                return print_json(&request_json(&q));
            }
            println!("resolved {}", q.name);
            if activate && !q.calibration.is_empty() {
                println!("activated {}", q.calibration);
            }
        }
    }
    Ok(())
}

/// `calibrations compare`.
pub(crate) async fn compare(
    client: &Client,
    json_out: bool,
    a: &str,
    b: &str,
    recipient: Option<&str>,
) -> Result<()> {
    let a = calibration_name(a, recipient)?;
    let b = calibration_name(b, recipient)?;
    let c = client.compare_calibrations(&a, &b).await?;
    if json_out {
        return print_json(&comparison_json(&c));
    }
    println!("{} → {}:", c.a, c.b);
    print!("{}", sensors_table(&c.sensors));
    if let Some(x) = &c.cross_evaluation {
        let (pa, ra) = x
            .a_metrics
            .as_ref()
            .and_then(render::default_rmse)
            .unwrap_or((f64::NAN, f64::NAN));
        let (pb_, rb) = x
            .b_metrics
            .as_ref()
            .and_then(render::default_rmse)
            .unwrap_or((f64::NAN, f64::NAN));
        println!(
            "on {} ({}): {} pitch/roll RMSE {}/{}°, {} {}/{}°; not recalibrating costs {}°",
            x.session,
            if x.trials.is_empty() {
                "default trials"
            } else {
                &x.trials
            },
            c.a,
            fixed(pa, 2),
            fixed(ra, 2),
            c.b,
            fixed(pb_, 2),
            fixed(rb, 2),
            fixed(x.cost_of_not_recalibrating_deg, 2)
        );
    }
    Ok(())
}

/// `calibrations reweight`: queues the job and prints it (or, with
/// `wait`, the new version).
pub(crate) async fn reweight(
    client: &Client,
    json_out: bool,
    name: &str,
    recipient: Option<&str>,
    exclude: &[String],
    wait: bool,
) -> Result<()> {
    let name = calibration_name(name, recipient)?;
    let job = client.reweight_calibration(&name, exclude).await?;
    let how = format!("re-weighted from {name} without {}", exclude.join(", "));
    queued_version(client, json_out, &job, wait, &how).await
}

/// What `calibrations refit-moved` asks for.
#[derive(Debug)]
pub(crate) struct RefitMoved<'a> {
    pub(crate) candidate: &'a str,
    pub(crate) base: Option<&'a str>,
    pub(crate) recipient: Option<&'a str>,
    pub(crate) sensors: &'a [String],
}

/// `calibrations refit-moved`: queues the merge and prints the job (or,
/// with `wait`, the new version and where its rotations came from).
pub(crate) async fn refit_moved(
    client: &Client,
    json_out: bool,
    r: RefitMoved<'_>,
    wait: bool,
) -> Result<()> {
    let candidate = calibration_name(r.candidate, r.recipient)?;
    let base = r
        .base
        .map(|b| calibration_name(b, r.recipient))
        .transpose()?;
    let job = client
        .refit_moved_sensors(&candidate, base.as_deref().unwrap_or(""), r.sensors)
        .await?;
    let sensors = if r.sensors.is_empty() {
        "the moved sensors".to_string()
    } else {
        r.sensors.join(", ")
    };
    let how = format!(
        "rotations of {sensors} from {candidate}, the rest from {}",
        base.as_deref().unwrap_or("the active version")
    );
    queued_version(client, json_out, &job, wait, &how).await
}

/// A job that makes a version: prints the job, or with `wait` the version.
async fn queued_version(
    client: &Client,
    json_out: bool,
    job: &pb::Job,
    wait: bool,
    how: &str,
) -> Result<()> {
    if wait {
        let cal = wait_for_calibration(client, &job_name(&job.name)).await?;
        if json_out {
            return print_json(&render::calibration_json(&cal, false));
        }
        println!("{} ({how})", cal.name);
        return Ok(());
    }
    if json_out {
        return print_json(&render::job_json(job));
    }
    println!("{}", job.name);
    Ok(())
}

/// `calibrations review`.
pub(crate) async fn review(
    client: &Client,
    json_out: bool,
    name: &str,
    recipient: Option<&str>,
) -> Result<()> {
    let name = calibration_name(name, recipient)?;
    let r = client.review_calibration(&name).await?;
    if json_out {
        return print_json(&json!({
            "candidate": r.candidate,
            "active": r.active,
            "verdict": verdict_name(r.verdict()),
            "summary": r.summary,
            "candidate_consistency_deg": r.candidate_consistency_deg,
            "active_consistency_deg": r.active_consistency_deg,
            "still_windows": r.still_windows,
            "candidate_metrics": r.candidate_metrics.as_ref().map(render::metrics_json),
            "active_metrics": r.active_metrics.as_ref().map(render::metrics_json),
            "moved_sensors": r.moved_sensors,
            "sensors": r.sensors.iter().map(sensor_comparison_json).collect::<Vec<_>>(),
        }));
    }
    println!("{}: {}", verdict_name(r.verdict()), r.summary);
    if !r.sensors.is_empty() {
        print!("{}", sensors_table(&r.sensors));
    }
    Ok(())
}

/// `calibrations history`.
pub(crate) async fn history(client: &Client, json_out: bool, recipient: &str) -> Result<()> {
    let hs = client.calibration_history(recipient).await?;
    if json_out {
        return print_json(&Value::Array(hs.iter().map(history_json).collect()));
    }
    print!("{}", history_table(&hs));
    Ok(())
}

/// `plot drift`: per sensor and recording the rotation since the baseline,
/// the quantity the monitor's sequential test compares with the threshold,
/// with onsets, flags and calibration changes.
pub(crate) async fn plot_drift(
    client: &Client,
    json_out: bool,
    mut a: PlotDriftArgs,
) -> Result<()> {
    a.recipient = client.recipient_ref(&a.recipient).await?;
    let report = client
        .drift_report(&a.recipient, a.version, threshold_deg(a.threshold)?)
        .await?;
    let history = client.calibration_history(&a.recipient).await?;
    let seconds = |t: &prost_types::Timestamp| t.seconds as f64 + f64::from(t.nanos) * 1e-9;
    let series: Vec<plot::drift::DriftSeries> = report
        .sensors
        .iter()
        .map(|s| plot::drift::DriftSeries {
            sensor: s.sensor.clone(),
            state: crate::labels::drift_state_name(s.state()).to_string(),
            threshold_deg: s.threshold_deg,
            points: s
                .points
                .iter()
                .filter(|p| p.rotation_since_baseline_deg.is_finite())
                .filter_map(|p| {
                    p.time
                        .as_ref()
                        .map(|t| (seconds(t), p.rotation_since_baseline_deg))
                })
                .collect(),
            onset_s: s.since.as_ref().map(seconds),
            flagged_s: s.flagged.as_ref().map(seconds),
        })
        .collect();
    let marks = calibration_marks(&history, &series);
    let person = client.get_recipient(&a.recipient).await?;
    // The version, not its full name: a subtitle of UUIDs tells a clinician
    // nothing the code and body sites do not (issue 12).
    let subtitle = format!(
        "{} — calibration v{}, {} wear recordings",
        render::recipient_label(&person),
        report.calibration.rsplit('/').next().unwrap_or_default(),
        report.recordings
    );
    // The error names the calibration (no data) or the file (drawing).
    let mut recordings: Vec<f64> = report
        .sensors
        .iter()
        .flat_map(|s| s.points.iter().filter_map(|p| p.time.as_ref().map(seconds)))
        .collect();
    recordings.sort_by(f64::total_cmp);
    recordings.dedup();
    let files = plot::drift::write_drift(
        &a.out,
        &subtitle,
        &series,
        &marks,
        &recordings,
        report.recordings.max(0) as usize,
    )?;
    if json_out {
        return print_json(&json!({
            "out": a.out.display().to_string(),
            "calibration": report.calibration,
            "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        }));
    }
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

/// Every activation of a version, and the creation of each version, that
/// falls within the recordings plotted (or just before the first).
fn calibration_marks(
    history: &[pb::CalibrationHistoryEntry],
    series: &[plot::drift::DriftSeries],
) -> Vec<plot::drift::CalibrationMark> {
    let times = series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let (lo, hi) = times.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
        (lo.min(t), hi.max(t))
    });
    // A version activated a few days before the first recording is the one
    // the recordings were made with: show it.
    let lo = lo - 7.0 * 86_400.0;
    let mut marks: Vec<plot::drift::CalibrationMark> = history
        .iter()
        .flat_map(|h| {
            h.active_periods.iter().filter_map(move |p| {
                let t = p.start_time.as_ref()?;
                Some(plot::drift::CalibrationMark {
                    at_s: t.seconds as f64,
                    label: format!("v{} active", h.version),
                })
            })
        })
        .filter(|m| (lo..=hi).contains(&m.at_s))
        .collect();
    marks.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    marks
}
