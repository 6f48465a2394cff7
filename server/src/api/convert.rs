//! Protobuf ⇄ domain conversions and field checks: resource names, page
//! parameters, times, enums and the resources themselves. What arrives as
//! frames (uploads, Fuse) is checked in [`super::decode`].

use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::calibration_spec::LeanOn as LeanOnPb;
use trunkcal_proto::wire::{
    CalibrationName, ClinicName, JobName, NameError, RecalibrationRequestName, RecipientName,
    SessionName, TokenName,
};

use super::error::{ApiError, echo, internal, invalid};
use super::text_limits::RESOURCE_NAME;
use crate::jobs::{JobSpec, LeanOn};
use crate::store::{
    CalibrationRecord, JobRecord, JobState, Recipient, SessionKind, SessionRecord, SessionState,
    UnixMs,
};
use trunkcal_engine::calibration::{Evaluation, Method, OwnPriorUse};
use trunkcal_engine::fit::Solver;
use trunkcal_engine::fusion::FusionKind;
use trunkcal_engine::metrics::Metric;
use trunkcal_engine::session::TrialSet;

// ---------------------------------------------------------------------------
// Resource names: the types are `trunkcal_proto::wire`'s; these name the
// field a malformed one came in.

fn parse_name<N: std::str::FromStr<Err = NameError>>(
    field: &str,
    name: &str,
) -> Result<N, ApiError> {
    RESOURCE_NAME.check(field, name)?;
    name.parse()
        .map_err(|e: NameError| invalid(field, format!("{} is not {}", echo(&e.name), e.expected)))
}

pub(crate) fn recipient_name(id: &str) -> String {
    RecipientName::new(id).to_string()
}

pub(crate) fn session_name(recipient: &str, id: &str) -> String {
    SessionName {
        recipient: recipient.to_string(),
        id: id.to_string(),
    }
    .to_string()
}

pub(crate) fn calibration_name(recipient: &str, version: i64) -> String {
    CalibrationName {
        recipient: recipient.to_string(),
        version,
    }
    .to_string()
}

pub(crate) fn clinic_name(id: &str) -> String {
    ClinicName { id: id.to_string() }.to_string()
}

pub(crate) fn token_name(id: &str) -> String {
    TokenName { id: id.to_string() }.to_string()
}

pub(crate) fn job_name(id: &str) -> String {
    JobName::new(id).to_string()
}

pub(crate) fn request_name(recipient: &str, id: &str) -> String {
    RecalibrationRequestName {
        recipient: recipient.to_string(),
        id: id.to_string(),
    }
    .to_string()
}

/// `clinics/{id}` → id.
pub(crate) fn parse_clinic(field: &str, name: &str) -> Result<String, ApiError> {
    parse_name::<ClinicName>(field, name).map(|n| n.id)
}

/// `tokens/{id}` → id.
pub(crate) fn parse_token_name(field: &str, name: &str) -> Result<String, ApiError> {
    parse_name::<TokenName>(field, name).map(|n| n.id)
}

/// `recipients/{id}` → id.
pub(crate) fn parse_recipient(field: &str, name: &str) -> Result<String, ApiError> {
    parse_name::<RecipientName>(field, name).map(|n| n.id)
}

/// `recipients/{r}/sessions/{s}` → (r, s).
pub(crate) fn parse_session(field: &str, name: &str) -> Result<(String, String), ApiError> {
    parse_name::<SessionName>(field, name).map(|n| (n.recipient, n.id))
}

/// `recipients/{r}/calibrations/{version}` → (r, version).
pub(crate) fn parse_calibration(field: &str, name: &str) -> Result<(String, i64), ApiError> {
    parse_name::<CalibrationName>(field, name).map(|n| (n.recipient, n.version))
}

/// `jobs/{id}` → id.
pub(crate) fn parse_job(field: &str, name: &str) -> Result<String, ApiError> {
    parse_name::<JobName>(field, name).map(|n| n.id)
}

/// `recipients/{r}/recalibrationRequests/{q}` → (r, q).
pub(crate) fn parse_request(field: &str, name: &str) -> Result<(String, String), ApiError> {
    parse_name::<RecalibrationRequestName>(field, name).map(|n| (n.recipient, n.id))
}

pub(crate) fn page_size(field: &str, v: i32) -> Result<u32, ApiError> {
    if v < 0 {
        return Err(invalid(field, "must not be negative"));
    }
    Ok(v as u32)
}

// ---------------------------------------------------------------------------
// Times

pub(crate) fn timestamp(t: UnixMs) -> prost_types::Timestamp {
    prost_types::Timestamp {
        seconds: t.0.div_euclid(1000),
        nanos: (t.0.rem_euclid(1000) * 1_000_000) as i32,
    }
}

/// The first second a `google.protobuf.Timestamp` may hold,
/// 0001-01-01T00:00:00Z, as unix seconds (its definition's valid range);
/// JSON clients cannot render a time outside it.
pub(crate) const MIN_TIMESTAMP_SECONDS: i64 = -62_135_596_800;
/// The last second, 9999-12-31T23:59:59Z.
pub(crate) const MAX_TIMESTAMP_SECONDS: i64 = 253_402_300_799;

pub(crate) fn unix_ms(field: &str, t: &prost_types::Timestamp) -> Result<UnixMs, ApiError> {
    if !(0..1_000_000_000).contains(&t.nanos) {
        return Err(invalid(field, "nanos must be in [0, 1e9)"));
    }
    if !(MIN_TIMESTAMP_SECONDS..=MAX_TIMESTAMP_SECONDS).contains(&t.seconds) {
        return Err(invalid(
            field,
            format!(
                "seconds {} is outside the Timestamp range 0001-01-01T00:00:00Z to \
                 9999-12-31T23:59:59Z",
                t.seconds
            ),
        ));
    }
    // In range, so this cannot overflow.
    Ok(UnixMs(t.seconds * 1000 + i64::from(t.nanos / 1_000_000)))
}

/// A recording time no later than `now + skew` (`Limits::max_recording_skew`:
/// the phone's and the server's clocks may disagree by that much).
pub(crate) fn not_in_future(
    field: &str,
    at: UnixMs,
    now: UnixMs,
    skew: std::time::Duration,
) -> Result<(), ApiError> {
    if at > now.plus(skew) {
        return Err(invalid(
            field,
            format!(
                "{:.0} s in the future; a recording time may be at most {} s ahead of the \
                 server's clock (max_recording_skew_seconds)",
                (at.0 - now.0) as f64 / 1000.0,
                skew.as_secs()
            ),
        ));
    }
    Ok(())
}

/// [`unix_ms`] of a timestamp the request may leave unset.
pub(crate) fn optional_unix_ms(
    field: &str,
    t: Option<&prost_types::Timestamp>,
) -> Result<Option<UnixMs>, ApiError> {
    t.map(|t| unix_ms(field, t)).transpose()
}

// ---------------------------------------------------------------------------
// Enums

pub(crate) fn session_kind(field: &str, k: i32) -> Result<SessionKind, ApiError> {
    match pb::SessionKind::try_from(k) {
        Ok(pb::SessionKind::Mocap) => Ok(SessionKind::Mocap),
        Ok(pb::SessionKind::Goniometer) => Ok(SessionKind::Goniometer),
        Ok(pb::SessionKind::Wear) => Ok(SessionKind::Wear),
        _ => Err(invalid(field, "required: mocap, goniometer or wear")),
    }
}

pub(crate) fn session_kind_pb(k: SessionKind) -> pb::SessionKind {
    match k {
        SessionKind::Mocap => pb::SessionKind::Mocap,
        SessionKind::Goniometer => pb::SessionKind::Goniometer,
        SessionKind::Wear => pb::SessionKind::Wear,
    }
}

pub(crate) fn method(field: &str, m: i32) -> Result<Method, ApiError> {
    match pb::CalibrationMethod::try_from(m) {
        Ok(pb::CalibrationMethod::Mocap) => Ok(Method::Mocap),
        Ok(pb::CalibrationMethod::Goniometer) => Ok(Method::Goniometer),
        _ => Err(invalid(field, "required: mocap or goniometer")),
    }
}

pub(crate) fn method_pb(m: Method) -> pb::CalibrationMethod {
    match m {
        Method::Mocap => pb::CalibrationMethod::Mocap,
        Method::Goniometer => pb::CalibrationMethod::Goniometer,
    }
}

/// The paper solver's starts per sensor: each takes up to ~0.2 s on a
/// full mocap session, so this bounds a job to hours, not days.
pub(crate) const MAX_PAPER_STARTS: usize = 10_000;

pub(crate) fn solver(field: &str, s: i32, starts: i32, seed: u64) -> Result<Solver, ApiError> {
    if starts < 0 {
        return Err(invalid("spec.starts", "must not be negative"));
    }
    if starts as usize > MAX_PAPER_STARTS {
        return Err(invalid(
            "spec.starts",
            format!("at most {MAX_PAPER_STARTS} starts (the paper used 50)"),
        ));
    }
    match pb::Solver::try_from(s) {
        Ok(pb::Solver::Unspecified | pb::Solver::Exact) => Ok(Solver::Exact),
        Ok(pb::Solver::Paper) => Ok(Solver::Paper {
            starts: if starts == 0 {
                Solver::DEFAULT_STARTS
            } else {
                starts as usize
            },
            seed,
        }),
        Err(_) => Err(invalid(field, format!("unknown solver {s}"))),
    }
}

pub(crate) fn fusion_pb(k: FusionKind) -> pb::Fusion {
    match k {
        FusionKind::Weighted => pb::Fusion::Weighted,
        FusionKind::Townsend => pb::Fusion::Townsend,
        FusionKind::Gain => pb::Fusion::Gain,
    }
}

/// `None` = the calibration's default.
pub(crate) fn fusion(field: &str, f: i32) -> Result<Option<FusionKind>, ApiError> {
    match pb::Fusion::try_from(f) {
        Ok(pb::Fusion::Unspecified) => Ok(None),
        Ok(pb::Fusion::Weighted) => Ok(Some(FusionKind::Weighted)),
        Ok(pb::Fusion::Townsend) => Ok(Some(FusionKind::Townsend)),
        Ok(pb::Fusion::Gain) => Ok(Some(FusionKind::Gain)),
        Err(_) => Err(invalid(field, format!("unknown fusion {f}"))),
    }
}

fn job_state_pb(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

// ---------------------------------------------------------------------------
// Resources

pub(crate) fn recipient_pb(r: &Recipient) -> pb::Recipient {
    pb::Recipient {
        name: recipient_name(&r.id),
        external_code: r.external_code.clone(),
        display_name: r.display_name.clone(),
        sensors: r
            .sensors
            .iter()
            .map(|s| pb::Sensor {
                name: s.name.clone(),
                site: s.site.clone(),
            })
            .collect(),
        notes: r.notes.clone(),
        create_time: Some(timestamp(r.created_at)),
        update_time: Some(timestamp(r.updated_at)),
        active_calibration_version: r.active_version.unwrap_or(0),
        clinic: r.clinic_id.as_deref().map(clinic_name).unwrap_or_default(),
    }
}

pub(crate) fn session_pb(s: &SessionRecord) -> pb::Session {
    let frames = s.stats.frames;
    pb::Session {
        name: session_name(&s.recipient_id, &s.id),
        kind: session_kind_pb(s.kind) as i32,
        sample_rate_hz: s.sample_rate_hz,
        sensors: s.sensors.clone(),
        recorded_at: Some(timestamp(s.recorded_at)),
        notes: s.notes.clone(),
        create_time: Some(timestamp(s.created_at)),
        stats: Some(pb::SessionStats {
            frames: frames as i64,
            trials: s.stats.trials as i32,
            duration_s: s.stats.duration_s,
            reference_frames: s.stats.reference_frames as i64,
            reference_coverage: if frames > 0 {
                s.stats.reference_frames as f64 / frames as f64
            } else {
                0.0
            },
        }),
        state: match s.state {
            SessionState::Complete => pb::SessionState::Complete,
            SessionState::Recording => pb::SessionState::Recording,
            SessionState::Interrupted => pb::SessionState::Interrupted,
        } as i32,
    }
}

fn metric_pb(m: &Metric) -> pb::AxisMetric {
    pb::AxisMetric {
        rmse_deg: m.rmse_deg,
        r: m.r,
    }
}

pub(crate) fn metrics_pb(e: &Evaluation) -> pb::Metrics {
    pb::Metrics {
        samples: e.samples as i64,
        default_fusion: fusion_pb(e.default_fusion) as i32,
        fusions: e
            .fusion
            .iter()
            .map(|(k, m)| pb::FusionMetrics {
                fusion: fusion_pb(*k) as i32,
                metrics: Some(pb::AxisMetrics {
                    pitch: Some(metric_pb(&m.pitch)),
                    roll: Some(metric_pb(&m.roll)),
                }),
            })
            .collect(),
        sensors: e
            .sensors
            .iter()
            .map(|s| pb::SensorMetrics {
                sensor: s.name.clone(),
                metrics: Some(pb::AxisMetrics {
                    pitch: Some(metric_pb(&s.pitch)),
                    roll: Some(metric_pb(&s.roll)),
                }),
            })
            .collect(),
        no_estimate: e.no_estimate as i64,
    }
}

/// A trial selection as the API writes it (`0-4,7`); none is empty.
pub(crate) fn trials_text(t: Option<&TrialSet>) -> String {
    t.map(ToString::to_string).unwrap_or_default()
}

/// How a version was derived without a fit, in the API's fields
/// (reweighted_from_version, excluded_sensors, merged_base_version,
/// merged_candidate_version, merged_sensors): zero and empty for a fit.
pub(crate) fn derivation(spec: &JobSpec) -> (i64, Vec<String>, i64, i64, Vec<String>) {
    let (from, excluded) = spec
        .reweight
        .as_ref()
        .map_or((0, vec![]), |r| (r.from_version, r.exclude.clone()));
    let (base, candidate, merged) = spec.merge.as_ref().map_or((0, 0, vec![]), |m| {
        (m.base_version, m.candidate_version, m.sensors.clone())
    });
    (from, excluded, base, candidate, merged)
}

pub(crate) fn spec_pb(recipient: &str, spec: &JobSpec) -> pb::CalibrationSpec {
    let (starts, solver) = match spec.solver {
        Solver::Exact => (0, pb::Solver::Exact),
        Solver::Paper { starts, .. } => (starts as i32, pb::Solver::Paper),
    };
    let (from, excluded, base, candidate, merged) = derivation(spec);
    pb::CalibrationSpec {
        training_session: session_name(recipient, &spec.training_session),
        training_trials: trials_text(spec.training_trials.as_ref()),
        test_session: spec
            .test_session
            .as_deref()
            .map(|s| session_name(recipient, s))
            .unwrap_or_default(),
        test_trials: trials_text(spec.test_trials.as_ref()),
        method: method_pb(spec.method) as i32,
        solver: solver as i32,
        starts,
        hold_seconds: spec.hold_seconds,
        reweighted_from_version: from,
        excluded_sensors: excluded,
        merged_base_version: base,
        merged_candidate_version: candidate,
        merged_sensors: merged,
        lean_on: match &spec.lean_on {
            Some(LeanOn::Named { version }) => Some(LeanOnPb::LeanOnCalibration(calibration_name(
                recipient, *version,
            ))),
            Some(LeanOn::Nothing) => Some(LeanOnPb::LeanOnNothing(true)),
            Some(LeanOn::Newest { .. } | LeanOn::NoneAvailable { .. }) | None => None,
        },
        leaned_on_version: spec.lean_on.as_ref().and_then(LeanOn::version).unwrap_or(0),
    }
}

/// What a goniometer version leaned on: the choice from its spec, each
/// sensor's part (`used`) from its document.
pub(crate) fn own_prior_pb(
    recipient: &str,
    lean_on: &LeanOn,
    used: Option<OwnPriorUse>,
) -> pb::OwnPriorUse {
    let version = lean_on.version();
    pb::OwnPriorUse {
        calibration: version
            .map(|v| calibration_name(recipient, v))
            .unwrap_or_default(),
        version: version.unwrap_or(0),
        reason: lean_on.reason(),
        sensors: used
            .filter(|_| version.is_some())
            .map(|u| u.sensors)
            .unwrap_or_default()
            .into_iter()
            .map(|s| pb::OwnPriorSensor {
                name: s.name,
                leaned: s.leaned,
                rotation_change_deg: s.rotation_change_deg,
            })
            .collect(),
    }
}

/// A stored document's `own_prior`, decoding only that key (a listing
/// must not pay for whole documents).
fn own_prior_of(document_json: &str) -> Result<Option<OwnPriorUse>, ApiError> {
    #[derive(serde::Deserialize)]
    struct OwnPriorOf {
        #[serde(default)]
        own_prior: Option<OwnPriorUse>,
    }
    serde_json::from_str::<OwnPriorOf>(document_json)
        .map(|d| d.own_prior)
        .map_err(|e| internal("calibration document", e))
}

pub(crate) fn calibration_pb(c: &CalibrationRecord) -> Result<pb::Calibration, ApiError> {
    let spec: JobSpec =
        serde_json::from_str(&c.spec_json).map_err(|e| internal("calibration spec", e))?;
    let training: Evaluation = serde_json::from_str(&c.training_metrics_json)
        .map_err(|e| internal("training metrics", e))?;
    let test: Option<Evaluation> = c
        .test_metrics_json
        .as_deref()
        .map(serde_json::from_str)
        .transpose()
        .map_err(|e| internal("test metrics", e))?;
    let warnings: Vec<String> =
        serde_json::from_str(&c.warnings_json).map_err(|e| internal("warnings", e))?;
    let default = FusionKind::parse(&c.default_fusion)
        .ok_or_else(|| internal("default fusion", &c.default_fusion))?;
    Ok(pb::Calibration {
        name: calibration_name(&c.recipient_id, c.version),
        version: c.version,
        spec: Some(spec_pb(&c.recipient_id, &spec)),
        create_time: Some(timestamp(c.created_at)),
        job: job_name(&c.job_id),
        default_fusion: fusion_pb(default) as i32,
        training_metrics: Some(metrics_pb(&training)),
        test_metrics: test.as_ref().map(metrics_pb),
        active: c.active,
        activations: c
            .activations
            .iter()
            .map(|a| pb::Activation {
                activate_time: Some(timestamp(a.activated_at)),
                actor: a.actor.clone(),
                reason: a.reason.clone(),
            })
            .collect(),
        warnings,
        document_json: c.document_json.clone(),
        own_prior: match &spec.lean_on {
            Some(l) if l.version().is_some() => Some(own_prior_pb(
                &c.recipient_id,
                l,
                own_prior_of(&c.document_json)?,
            )),
            Some(l) => Some(own_prior_pb(&c.recipient_id, l, None)),
            None => None,
        },
    })
}

pub(crate) fn job_pb(j: &JobRecord) -> pb::Job {
    let state = job_state_pb(j.state);
    pb::Job {
        name: job_name(&j.id),
        recipient: recipient_name(&j.recipient_id),
        state: state as i32,
        done: j.state.is_terminal(),
        progress: j.progress,
        stage: j.stage.clone(),
        create_time: Some(timestamp(j.created_at)),
        start_time: j.started_at.map(timestamp),
        end_time: j.finished_at.map(timestamp),
        error: j.error.clone().unwrap_or_default(),
        calibration: j
            .calibration_version
            .map(|v| calibration_name(&j.recipient_id, v))
            .unwrap_or_default(),
        attempts: j.attempts as i32,
        wait_reason: String::new(),
        cancel_requested: j.cancel_requested,
    }
}
