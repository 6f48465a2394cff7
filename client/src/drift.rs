//! The drift commands of the CLI: `trunkcal drift` (history and the
//! monitor's verdict), `trunkcal recalibration …` (advice and requests),
//! the drift-related `calibrations` subcommands, and `plot drift`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use serde_json::{Value, json};

use crate::cli::print_json;
use crate::local::table;
use crate::plot;
use crate::remote::{
    Client, calibration_name, job_name, method_name, pb, recipient_name, solver_name,
};
use crate::render;

#[derive(Args, Debug)]
pub struct DriftArgs {
    #[arg(long)]
    pub recipient: String,
    /// Calibration version to judge (default: the active one).
    #[arg(long, default_value_t = 0)]
    pub version: i64,
    /// Degrees over a sensor's baseline that count as drift (default: the
    /// calibration's own error, at least 3°).
    #[arg(long, allow_negative_numbers = true)]
    pub threshold: Option<f64>,
}

#[derive(Subcommand, Debug)]
pub enum RecalibrationCommand {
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
pub struct PlotDriftArgs {
    #[arg(long)]
    pub recipient: String,
    /// Calibration version (default: the active one).
    #[arg(long, default_value_t = 0)]
    pub version: i64,
    /// As for `trunkcal drift`.
    #[arg(long, allow_negative_numbers = true)]
    pub threshold: Option<f64>,
    /// Folder for drift.png and drift.svg.
    #[arg(long)]
    pub out: PathBuf,
}

fn drift_state_name(s: pb::DriftState) -> &'static str {
    match s {
        pb::DriftState::Unspecified => "unspecified",
        pb::DriftState::InsufficientData => "insufficient data",
        pb::DriftState::Stable => "stable",
        pb::DriftState::Drifted => "DRIFTED",
        pb::DriftState::Ambiguous => "ambiguous",
    }
}

fn action_name(a: pb::RecalibrationAction) -> &'static str {
    match a {
        pb::RecalibrationAction::Unspecified => "unspecified",
        pb::RecalibrationAction::None => "none",
        pb::RecalibrationAction::Goniometer => "goniometer",
        pb::RecalibrationAction::MocapLab => "mocap lab",
    }
}

fn request_state_name(s: pb::RecalibrationRequestState) -> &'static str {
    match s {
        pb::RecalibrationRequestState::Unspecified => "unspecified",
        pb::RecalibrationRequestState::Open => "open",
        pb::RecalibrationRequestState::Calibrating => "calibrating",
        pb::RecalibrationRequestState::Review => "review",
        pb::RecalibrationRequestState::Resolved => "resolved",
    }
}

fn verdict_name(v: pb::ReviewVerdict) -> &'static str {
    match v {
        pb::ReviewVerdict::Unspecified => "unspecified",
        pb::ReviewVerdict::Better => "better",
        pb::ReviewVerdict::Similar => "similar",
        pb::ReviewVerdict::Worse => "WORSE",
        pb::ReviewVerdict::NoActive => "no active version",
    }
}

fn f2(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "-".into()
    }
}

pub fn history_json(h: &pb::CalibrationHistoryEntry) -> Value {
    json!({
        "name": h.name,
        "version": h.version,
        "created": render::time(h.create_time.as_ref()),
        "method": method_name(h.method()),
        "solver": solver_name(h.solver()),
        "active": h.active,
        "training_metrics": h.training_metrics.as_ref().map(render::metrics_json),
        "test_metrics": h.test_metrics.as_ref().map(render::metrics_json),
        "active_periods": h.active_periods.iter().map(|p| json!({
            "start": render::time(p.start_time.as_ref()),
            "end": p.end_time.as_ref().map(|t| render::time(Some(t))),
            "actor": p.actor,
        })).collect::<Vec<_>>(),
        "reweighted_from_version": (h.reweighted_from_version > 0).then_some(h.reweighted_from_version),
        "excluded_sensors": h.excluded_sensors,
        "merged_base_version": (h.merged_base_version > 0).then_some(h.merged_base_version),
        "merged_candidate_version": (h.merged_candidate_version > 0).then_some(h.merged_candidate_version),
        "merged_sensors": h.merged_sensors,
    })
}

pub fn history_table(hs: &[pb::CalibrationHistoryEntry]) -> String {
    let rows: Vec<Vec<String>> = hs
        .iter()
        .map(|h| {
            let m = h.test_metrics.as_ref().or(h.training_metrics.as_ref());
            let (p, r) = m
                .and_then(render::default_rmse)
                .unwrap_or((f64::NAN, f64::NAN));
            let periods = h
                .active_periods
                .iter()
                .map(|p| {
                    let end = p
                        .end_time
                        .as_ref()
                        .map_or("now".to_string(), |t| day(&render::time(Some(t))));
                    format!("{}..{end}", day(&render::time(p.start_time.as_ref())))
                })
                .collect::<Vec<_>>()
                .join(", ");
            let derived = if h.reweighted_from_version > 0 {
                format!(
                    "v{} without {}",
                    h.reweighted_from_version,
                    h.excluded_sensors.join(",")
                )
            } else if h.merged_base_version > 0 {
                format!(
                    "v{} with {} from v{}",
                    h.merged_base_version,
                    h.merged_sensors.join(","),
                    h.merged_candidate_version
                )
            } else {
                String::new()
            };
            vec![
                h.version.to_string(),
                if h.active { "*".into() } else { String::new() },
                day(&render::time(h.create_time.as_ref())),
                method_name(h.method()).into(),
                solver_name(h.solver()).into(),
                f2(p),
                f2(r),
                periods,
                derived,
            ]
        })
        .collect();
    table(
        &[
            "version",
            "active",
            "created",
            "method",
            "solver",
            "pitch RMSE°",
            "roll RMSE°",
            "active periods",
            "derived",
        ],
        &rows,
    )
}

fn day(rfc3339: &str) -> String {
    rfc3339.chars().take(10).collect()
}

pub fn sensor_drift_json(s: &pb::SensorDrift) -> Value {
    json!({
        "sensor": s.sensor,
        "state": drift_state_name(s.state()),
        "baseline_deg": s.baseline_deg,
        "threshold_deg": s.threshold_deg,
        "latest_deg": s.latest_deg,
        "excess_deg": s.excess_deg,
        "trend_deg_per_day": s.trend_deg_per_day,
        "since": s.since.as_ref().map(|t| render::time(Some(t))),
        "estimated_rotation_change_deg": s.estimated_rotation_change_deg,
        "points": s.points.iter().map(|p| json!({
            "time": render::time(p.time.as_ref()),
            "median_deg": p.median_deg,
            "windows": p.windows,
        })).collect::<Vec<_>>(),
    })
}

pub fn drift_table(sensors: &[pb::SensorDrift]) -> String {
    let rows: Vec<Vec<String>> = sensors
        .iter()
        .map(|s| {
            vec![
                s.sensor.clone(),
                drift_state_name(s.state()).into(),
                f2(s.latest_deg),
                f2(s.baseline_deg),
                f2(s.threshold_deg),
                f2(s.trend_deg_per_day),
                f2(s.estimated_rotation_change_deg),
                s.since
                    .as_ref()
                    .map(|t| day(&render::time(Some(t))))
                    .unwrap_or_default(),
                s.points.len().to_string(),
            ]
        })
        .collect();
    table(
        &[
            "sensor",
            "verdict",
            "latest°",
            "baseline°",
            "threshold°",
            "trend°/day",
            "moved°",
            "since",
            "recordings",
        ],
        &rows,
    )
}

fn request_json(q: &pb::RecalibrationRequest) -> Value {
    json!({
        "name": q.name,
        "state": request_state_name(q.state()),
        "reason": q.reason,
        "requested_by": q.requested_by,
        "created": render::time(q.create_time.as_ref()),
        "session": q.session,
        "job": q.job,
        "calibration": q.calibration,
        "job_error": q.job_error,
        "resolved_by": q.resolved_by,
        "resolved": q.resolve_time.as_ref().map(|t| render::time(Some(t))),
        "resolution": q.resolution,
    })
}

fn requests_table(qs: &[pb::RecalibrationRequest]) -> String {
    let rows: Vec<Vec<String>> = qs
        .iter()
        .map(|q| {
            vec![
                q.name.clone(),
                request_state_name(q.state()).into(),
                render::time(q.create_time.as_ref()),
                q.calibration.clone(),
                q.reason.clone(),
            ]
        })
        .collect();
    table(
        &["name", "state", "created", "calibration", "reason"],
        &rows,
    )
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
pub async fn drift(client: &Client, json_out: bool, a: DriftArgs) -> Result<()> {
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

pub async fn recalibration(client: &Client, json_out: bool, c: RecalibrationCommand) -> Result<()> {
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
pub async fn compare(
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
            f2(pa),
            f2(ra),
            c.b,
            f2(pb_),
            f2(rb),
            f2(x.cost_of_not_recalibrating_deg)
        );
    }
    Ok(())
}

fn comparison_json(c: &pb::CalibrationComparison) -> Value {
    json!({
        "a": c.a,
        "b": c.b,
        "sensors": c.sensors.iter().map(sensor_comparison_json).collect::<Vec<_>>(),
        "cross_evaluation": c.cross_evaluation.as_ref().map(|x| json!({
            "session": x.session,
            "trials": x.trials,
            "a_metrics": x.a_metrics.as_ref().map(render::metrics_json),
            "b_metrics": x.b_metrics.as_ref().map(render::metrics_json),
            "cost_of_not_recalibrating_deg": x.cost_of_not_recalibrating_deg,
        })),
    })
}

fn sensor_comparison_json(s: &pb::SensorComparison) -> Value {
    json!({
        "sensor": s.sensor,
        "in_both": s.in_both,
        "rotation_change_deg": s.in_both.then_some(s.rotation_change_deg),
        "excluded_in_a": s.excluded_in_a,
        "excluded_in_b": s.excluded_in_b,
        "weights": s.weights.iter().map(|w| json!({
            "fusion": crate::remote::fusion_name(w.fusion()),
            "pitch": [w.pitch_before, w.pitch_after],
            "roll": [w.roll_before, w.roll_after],
        })).collect::<Vec<_>>(),
    })
}

fn sensors_table(ss: &[pb::SensorComparison]) -> String {
    let rows: Vec<Vec<String>> = ss
        .iter()
        .map(|s| {
            let w = s
                .weights
                .iter()
                .find(|w| w.fusion() == pb::Fusion::Weighted);
            vec![
                s.sensor.clone(),
                if s.in_both {
                    f2(s.rotation_change_deg)
                } else {
                    "only in one".into()
                },
                w.map(|w| format!("{} → {}", f2(w.pitch_before), f2(w.pitch_after)))
                    .unwrap_or_default(),
                w.map(|w| format!("{} → {}", f2(w.roll_before), f2(w.roll_after)))
                    .unwrap_or_default(),
                match (s.excluded_in_a, s.excluded_in_b) {
                    (false, false) => String::new(),
                    (true, false) => "excluded in A".into(),
                    (false, true) => "excluded in B".into(),
                    (true, true) => "excluded in both".into(),
                },
            ]
        })
        .collect();
    table(
        &[
            "sensor",
            "rotation change°",
            "weight pitch",
            "weight roll",
            "fusion",
        ],
        &rows,
    )
}

/// `calibrations reweight`: queues the job and prints it (or, with
/// `wait`, the new version).
pub async fn reweight(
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
pub struct RefitMoved<'a> {
    pub candidate: &'a str,
    pub base: Option<&'a str>,
    pub recipient: Option<&'a str>,
    pub sensors: &'a [String],
}

/// `calibrations refit-moved`: queues the merge and prints the job (or,
/// with `wait`, the new version and where its rotations came from).
pub async fn refit_moved(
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
        let cal = crate::cli::wait_for_calibration(client, &job_name(&job.name)).await?;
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
pub async fn review(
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
pub async fn history(client: &Client, json_out: bool, recipient: &str) -> Result<()> {
    let hs = client.calibration_history(recipient).await?;
    if json_out {
        return print_json(&Value::Array(hs.iter().map(history_json).collect()));
    }
    print!("{}", history_table(&hs));
    Ok(())
}

/// `plot drift`: disagreement per sensor over the months, with each
/// sensor's threshold line (baseline + threshold).
pub async fn plot_drift(client: &Client, json_out: bool, a: PlotDriftArgs) -> Result<()> {
    let report = client
        .drift_report(&a.recipient, a.version, threshold_deg(a.threshold)?)
        .await?;
    let series: Vec<plot::DriftSeries> = report
        .sensors
        .iter()
        .map(|s| plot::DriftSeries {
            sensor: s.sensor.clone(),
            drifted: s.state() == pb::DriftState::Drifted,
            limit_deg: s.baseline_deg + s.threshold_deg,
            points: s
                .points
                .iter()
                .filter_map(|p| {
                    p.time
                        .as_ref()
                        .map(|t| (t.seconds as f64 / 86_400.0, p.median_deg))
                })
                .collect(),
        })
        .collect();
    // The error names the calibration (no data) or the file (drawing).
    let files = plot::write_drift(&a.out, &report.calibration, &series)?;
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
