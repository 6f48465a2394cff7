//! The JSON the dashboard API sends: each reply message of the gRPC API,
//! field for field, in the proto3 JSON style — field names as in the
//! `.proto` (snake_case), enums by their proto name (`DRIFT_STATE_DRIFTED`),
//! timestamps as RFC 3339 UTC strings with milliseconds (`null` when
//! unset), int64 as JSON numbers (every int64 here is a count or version far
//! below 2^53), NaN (Pearson's r of a constant series) as `null`. Only
//! messages the API returns are mapped; the proto stays the source of truth.

use serde_json::{Value, json};
use trunkcal_proto::v1 as pb;

/// RFC 3339 with milliseconds, or `null`.
pub(crate) fn time(t: Option<&prost_types::Timestamp>) -> Value {
    let Some(t) = t else { return Value::Null };
    let Ok(st) = std::time::SystemTime::try_from(*t) else {
        return Value::Null;
    };
    Value::String(humantime::format_rfc3339_millis(st).to_string())
}

/// A finite number, or `null` (JSON has no NaN).
fn num(x: f64) -> Value {
    if x.is_finite() { json!(x) } else { Value::Null }
}

/// An enum field by its proto name; an unknown value by its number.
macro_rules! enum_name {
    ($ty:ty, $v:expr) => {
        match <$ty>::try_from($v) {
            Ok(e) => Value::String(e.as_str_name().to_string()),
            Err(_) => json!($v),
        }
    };
}

pub(crate) fn recipient(r: &pb::Recipient) -> Value {
    json!({
        "name": r.name,
        "external_code": r.external_code,
        "display_name": r.display_name,
        "sensors": r.sensors.iter().map(|s| json!({"name": s.name, "site": s.site})).collect::<Vec<_>>(),
        "notes": r.notes,
        "create_time": time(r.create_time.as_ref()),
        "update_time": time(r.update_time.as_ref()),
        "active_calibration_version": r.active_calibration_version,
        "clinic": r.clinic,
    })
}

fn axis(a: Option<&pb::AxisMetric>) -> Value {
    match a {
        Some(a) => json!({"rmse_deg": num(a.rmse_deg), "r": num(a.r)}),
        None => Value::Null,
    }
}

fn axes(m: Option<&pb::AxisMetrics>) -> Value {
    match m {
        Some(m) => json!({"pitch": axis(m.pitch.as_ref()), "roll": axis(m.roll.as_ref())}),
        None => Value::Null,
    }
}

pub(crate) fn metrics(m: Option<&pb::Metrics>) -> Value {
    let Some(m) = m else { return Value::Null };
    json!({
        "samples": m.samples,
        "default_fusion": enum_name!(pb::Fusion, m.default_fusion),
        "fusions": m.fusions.iter().map(|f| json!({
            "fusion": enum_name!(pb::Fusion, f.fusion),
            "metrics": axes(f.metrics.as_ref()),
        })).collect::<Vec<_>>(),
        "sensors": m.sensors.iter().map(|s| json!({
            "sensor": s.sensor,
            "metrics": axes(s.metrics.as_ref()),
        })).collect::<Vec<_>>(),
        "no_estimate": m.no_estimate,
    })
}

pub(crate) fn history_entry(e: &pb::CalibrationHistoryEntry) -> Value {
    json!({
        "name": e.name,
        "version": e.version,
        "create_time": time(e.create_time.as_ref()),
        "method": enum_name!(pb::CalibrationMethod, e.method),
        "solver": enum_name!(pb::Solver, e.solver),
        "training_metrics": metrics(e.training_metrics.as_ref()),
        "test_metrics": metrics(e.test_metrics.as_ref()),
        "active_periods": e.active_periods.iter().map(|p| json!({
            "start_time": time(p.start_time.as_ref()),
            "end_time": time(p.end_time.as_ref()),
            "actor": p.actor,
            "reason": p.reason,
        })).collect::<Vec<_>>(),
        "active": e.active,
        "reweighted_from_version": e.reweighted_from_version,
        "excluded_sensors": e.excluded_sensors,
        "merged_base_version": e.merged_base_version,
        "merged_candidate_version": e.merged_candidate_version,
        "merged_sensors": e.merged_sensors,
        "own_prior": e.own_prior.as_ref().map(own_prior),
    })
}

pub(crate) fn calibration(c: &pb::Calibration) -> Value {
    json!({
        "name": c.name,
        "version": c.version,
        "create_time": time(c.create_time.as_ref()),
        "job": c.job,
        "default_fusion": enum_name!(pb::Fusion, c.default_fusion),
        "training_metrics": metrics(c.training_metrics.as_ref()),
        "test_metrics": metrics(c.test_metrics.as_ref()),
        "active": c.active,
        "activations": c.activations.iter().map(|a| json!({
            "activate_time": time(a.activate_time.as_ref()),
            "actor": a.actor,
            "reason": a.reason,
        })).collect::<Vec<_>>(),
        "warnings": c.warnings,
        "own_prior": c.own_prior.as_ref().map(own_prior),
    })
}

/// What a goniometer version leaned on (CalibrationSpec.lean_on).
fn own_prior(u: &pb::OwnPriorUse) -> Value {
    json!({
        "calibration": u.calibration,
        "version": u.version,
        "reason": u.reason,
        "sensors": u.sensors.iter().map(|s| json!({
            "name": s.name,
            "leaned": s.leaned,
            "rotation_change_deg": s.rotation_change_deg.map(num),
        })).collect::<Vec<_>>(),
    })
}

pub(crate) fn sensor_drift(s: &pb::SensorDrift) -> Value {
    json!({
        "sensor": s.sensor,
        "state": enum_name!(pb::DriftState, s.state),
        "baseline_deg": num(s.baseline_deg),
        "threshold_deg": num(s.threshold_deg),
        "latest_deg": num(s.latest_deg),
        "excess_deg": num(s.excess_deg),
        "trend_deg_per_day": num(s.trend_deg_per_day),
        "since": time(s.since.as_ref()),
        "estimated_rotation_change_deg": num(s.estimated_rotation_change_deg),
        "rotation_since_baseline_deg": num(s.rotation_since_baseline_deg),
        "flagged": time(s.flagged.as_ref()),
        "last_agreed": time(s.last_agreed.as_ref()),
        "points": s.points.iter().map(|p| json!({
            "time": time(p.time.as_ref()),
            "median_deg": num(p.median_deg),
            "rotation_since_baseline_deg": num(p.rotation_since_baseline_deg),
            "windows": p.windows,
        })).collect::<Vec<_>>(),
    })
}

pub(crate) fn drift_report(r: &pb::DriftReport) -> Value {
    json!({
        "calibration": r.calibration,
        "sensors": r.sensors.iter().map(sensor_drift).collect::<Vec<_>>(),
        "recommend_recalibration": r.recommend_recalibration,
        "reason": r.reason,
        "recordings": r.recordings,
        "still_windows": r.still_windows,
    })
}

pub(crate) fn advice(a: &pb::RecalibrationAdvice) -> Value {
    json!({
        "recommended": a.recommended,
        "reason": a.reason,
        "action": enum_name!(pb::RecalibrationAction, a.action),
        // The per-sensor drift is the report's; the page reads it there.
        "calibration": a.calibration,
        "interim_reweight_possible": a.interim_reweight_possible,
        "open_request": a.open_request,
    })
}

pub(crate) fn recalibration_request(r: &pb::RecalibrationRequest) -> Value {
    json!({
        "name": r.name,
        "state": enum_name!(pb::RecalibrationRequestState, r.state),
        "reason": r.reason,
        "requested_by": r.requested_by,
        "create_time": time(r.create_time.as_ref()),
        "session": r.session,
        "job": r.job,
        "calibration": r.calibration,
        "job_error": r.job_error,
        "resolved_by": r.resolved_by,
        "resolve_time": time(r.resolve_time.as_ref()),
        "resolution": r.resolution,
    })
}

pub(crate) fn session(s: &pb::Session) -> Value {
    json!({
        "name": s.name,
        "kind": enum_name!(pb::SessionKind, s.kind),
        "sample_rate_hz": num(s.sample_rate_hz),
        "sensors": s.sensors,
        "recorded_at": time(s.recorded_at.as_ref()),
        "notes": s.notes,
        "create_time": time(s.create_time.as_ref()),
        "stats": s.stats.as_ref().map(|st| json!({
            "frames": st.frames,
            "trials": st.trials,
            "duration_s": num(st.duration_s),
            "reference_frames": st.reference_frames,
            "reference_coverage": num(st.reference_coverage),
        })),
    })
}

pub(crate) fn job(j: &pb::Job) -> Value {
    json!({
        "name": j.name,
        "recipient": j.recipient,
        "state": enum_name!(pb::JobState, j.state),
        "done": j.done,
        "progress": num(j.progress),
        "stage": j.stage,
        "create_time": time(j.create_time.as_ref()),
        "error": j.error,
        "calibration": j.calibration,
        "cancel_requested": j.cancel_requested,
    })
}

fn sensor_comparison(s: &pb::SensorComparison) -> Value {
    json!({
        "sensor": s.sensor,
        "in_both": s.in_both,
        "rotation_change_deg": num(s.rotation_change_deg),
        "excluded_in_a": s.excluded_in_a,
        "excluded_in_b": s.excluded_in_b,
    })
}

pub(crate) fn comparison(c: &pb::CalibrationComparison) -> Value {
    json!({
        "a": c.a,
        "b": c.b,
        "sensors": c.sensors.iter().map(sensor_comparison).collect::<Vec<_>>(),
        "cross_evaluation": c.cross_evaluation.as_ref().map(|x| json!({
            "session": x.session,
            "trials": x.trials,
            "a_metrics": metrics(x.a_metrics.as_ref()),
            "b_metrics": metrics(x.b_metrics.as_ref()),
            "cost_of_not_recalibrating_deg": num(x.cost_of_not_recalibrating_deg),
        })),
    })
}

pub(crate) fn review(r: &pb::CalibrationReview) -> Value {
    json!({
        "candidate": r.candidate,
        "active": r.active,
        "verdict": enum_name!(pb::ReviewVerdict, r.verdict),
        "summary": r.summary,
        "candidate_consistency_deg": num(r.candidate_consistency_deg),
        "active_consistency_deg": num(r.active_consistency_deg),
        "still_windows": r.still_windows,
        "candidate_metrics": metrics(r.candidate_metrics.as_ref()),
        "active_metrics": metrics(r.active_metrics.as_ref()),
        "moved_sensors": r.moved_sensors,
        "sensors": r.sensors.iter().map(sensor_comparison).collect::<Vec<_>>(),
    })
}
