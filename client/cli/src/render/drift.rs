//! How the CLI shows the drift service's answers: calibration history, the
//! monitor's verdict per sensor, recalibration requests and comparisons of
//! two versions.

use serde_json::{Value, json};
use trunkcal::pb;

use super::{default_rmse, metrics_json, time};
use crate::labels::{drift_state_name, fusion_name, method_name, request_state_name, solver_name};
use crate::output::{fixed, table};

pub(crate) fn history_json(h: &pb::CalibrationHistoryEntry) -> Value {
    json!({
        "name": h.name,
        "version": h.version,
        "created": time(h.create_time.as_ref()),
        "method": method_name(h.method()),
        "solver": solver_name(h.solver()),
        "active": h.active,
        "training_metrics": h.training_metrics.as_ref().map(metrics_json),
        "test_metrics": h.test_metrics.as_ref().map(metrics_json),
        "active_periods": h.active_periods.iter().map(|p| json!({
            "start": time(p.start_time.as_ref()),
            "end": p.end_time.as_ref().map(|t| time(Some(t))),
            "actor": p.actor,
            "reason": p.reason,
        })).collect::<Vec<_>>(),
        "reweighted_from_version": (h.reweighted_from_version > 0).then_some(h.reweighted_from_version),
        "excluded_sensors": h.excluded_sensors,
        "merged_base_version": (h.merged_base_version > 0).then_some(h.merged_base_version),
        "merged_candidate_version": (h.merged_candidate_version > 0).then_some(h.merged_candidate_version),
        "merged_sensors": h.merged_sensors,
    })
}

pub(crate) fn history_table(hs: &[pb::CalibrationHistoryEntry]) -> String {
    let rows: Vec<Vec<String>> = hs
        .iter()
        .map(|h| {
            let m = h.test_metrics.as_ref().or(h.training_metrics.as_ref());
            let (p, r) = m.and_then(default_rmse).unwrap_or((f64::NAN, f64::NAN));
            let periods = h
                .active_periods
                .iter()
                .map(|p| {
                    let end = p
                        .end_time
                        .as_ref()
                        .map_or("now".to_string(), |t| day(&time(Some(t))));
                    format!("{}..{end}", day(&time(p.start_time.as_ref())))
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
                day(&time(h.create_time.as_ref())),
                method_name(h.method()).into(),
                solver_name(h.solver()).into(),
                fixed(p, 2),
                fixed(r, 2),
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

pub(crate) fn sensor_drift_json(s: &pb::SensorDrift) -> Value {
    json!({
        "sensor": s.sensor,
        "state": drift_state_name(s.state()),
        "baseline_deg": s.baseline_deg,
        "threshold_deg": s.threshold_deg,
        "latest_deg": s.latest_deg,
        "excess_deg": s.excess_deg,
        "trend_deg_per_day": s.trend_deg_per_day,
        "since": s.since.as_ref().map(|t| time(Some(t))),
        "flagged": s.flagged.as_ref().map(|t| time(Some(t))),
        "last_agreed": s.last_agreed.as_ref().map(|t| time(Some(t))),
        "rotation_since_baseline_deg": s.rotation_since_baseline_deg,
        "estimated_rotation_change_deg": s.estimated_rotation_change_deg,
        "points": s.points.iter().map(|p| json!({
            "time": time(p.time.as_ref()),
            "median_deg": p.median_deg,
            "windows": p.windows,
            "rotation_since_baseline_deg": p.rotation_since_baseline_deg,
        })).collect::<Vec<_>>(),
    })
}

pub(crate) fn drift_table(sensors: &[pb::SensorDrift]) -> String {
    let rows: Vec<Vec<String>> = sensors
        .iter()
        .map(|s| {
            vec![
                s.sensor.clone(),
                drift_state_name(s.state()).into(),
                fixed(s.latest_deg, 2),
                fixed(s.baseline_deg, 2),
                fixed(s.threshold_deg, 2),
                fixed(s.trend_deg_per_day, 2),
                fixed(s.estimated_rotation_change_deg, 2),
                s.since
                    .as_ref()
                    .map(|t| day(&time(Some(t))))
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

pub(crate) fn request_json(q: &pb::RecalibrationRequest) -> Value {
    json!({
        "name": q.name,
        "state": request_state_name(q.state()),
        "reason": q.reason,
        "requested_by": q.requested_by,
        "created": time(q.create_time.as_ref()),
        "session": q.session,
        "job": q.job,
        "calibration": q.calibration,
        "job_error": q.job_error,
        "resolved_by": q.resolved_by,
        "resolved": q.resolve_time.as_ref().map(|t| time(Some(t))),
        "resolution": q.resolution,
    })
}

pub(crate) fn requests_table(qs: &[pb::RecalibrationRequest]) -> String {
    let rows: Vec<Vec<String>> = qs
        .iter()
        .map(|q| {
            vec![
                q.name.clone(),
                request_state_name(q.state()).into(),
                time(q.create_time.as_ref()),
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

pub(crate) fn comparison_json(c: &pb::CalibrationComparison) -> Value {
    json!({
        "a": c.a,
        "b": c.b,
        "sensors": c.sensors.iter().map(sensor_comparison_json).collect::<Vec<_>>(),
        "cross_evaluation": c.cross_evaluation.as_ref().map(|x| json!({
            "session": x.session,
            "trials": x.trials,
            "a_metrics": x.a_metrics.as_ref().map(metrics_json),
            "b_metrics": x.b_metrics.as_ref().map(metrics_json),
            "cost_of_not_recalibrating_deg": x.cost_of_not_recalibrating_deg,
        })),
    })
}

pub(crate) fn sensor_comparison_json(s: &pb::SensorComparison) -> Value {
    json!({
        "sensor": s.sensor,
        "in_both": s.in_both,
        "rotation_change_deg": s.in_both.then_some(s.rotation_change_deg),
        "excluded_in_a": s.excluded_in_a,
        "excluded_in_b": s.excluded_in_b,
        "weights": s.weights.iter().map(|w| json!({
            "fusion": fusion_name(w.fusion()),
            "pitch": [w.pitch_before, w.pitch_after],
            "roll": [w.roll_before, w.roll_after],
        })).collect::<Vec<_>>(),
    })
}

pub(crate) fn sensors_table(ss: &[pb::SensorComparison]) -> String {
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
                    fixed(s.rotation_change_deg, 2)
                } else {
                    "only in one".into()
                },
                w.map(|w| format!("{} → {}", fixed(w.pitch_before, 2), fixed(w.pitch_after, 2)))
                    .unwrap_or_default(),
                w.map(|w| format!("{} → {}", fixed(w.roll_before, 2), fixed(w.roll_after, 2)))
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
