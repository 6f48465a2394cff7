//! DriftService: calibration history and comparison, the drift monitor's
//! verdict, recalibration advice and requests, and the review of a new
//! version against the active one.

use tonic::{Request, Response, Status};
use tracing::{info, instrument};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::drift_service_server::DriftService;

use super::ApiState;
use super::access::{Action, actor_label, caller};
use super::convert::{
    calibration_name, fusion_pb, job_name, job_pb, method_pb, metrics_pb, optional_unix_ms,
    page_size, page_token, parse_calibration, parse_recipient, parse_request, request_name,
    session_name, timestamp,
};
use super::error::{internal, invalid, store_status};
use crate::auth::Principal;
use crate::jobs::{JobSpec, Reweight, RotationMerge};
use crate::monitor::{self, MonitorError, Report};
use crate::store::{CalibrationRecord, JobState, RecalibrationRequestRecord, TokenScope, UnixMs};
use trunkcal_engine::calibration::{
    Calibration, Evaluation, MergeError, check_rotation_merge, evaluate,
};
use trunkcal_engine::drift::{
    CalibrationComparison, DriftStatus, DriftVerdict, SensorDrift, WeightChange,
    compare_calibrations,
};
use trunkcal_engine::fit::Solver;
use trunkcal_engine::fusion::{FusionKind, PerAxis};
use trunkcal_engine::session::TrialSet;

#[derive(Debug, Clone)]
pub struct DriftsService {
    state: ApiState,
}

impl DriftsService {
    pub fn new(state: ApiState) -> Self {
        Self { state }
    }
}

fn monitor_status(e: MonitorError) -> Status {
    match e {
        MonitorError::Store(e) => store_status(e),
        MonitorError::Corrupt(what) => internal("drift evidence", what),
        MonitorError::Drift(e) => Status::failed_precondition(format!("drift analysis: {e}")),
    }
}

fn spec_of(c: &CalibrationRecord) -> Result<JobSpec, Status> {
    serde_json::from_str(&c.spec_json).map_err(|e| internal("calibration spec", e))
}

fn document_of(c: &CalibrationRecord) -> Result<Calibration, Status> {
    monitor::document(c).map_err(monitor_status)
}

fn evaluation_of(json: Option<&str>) -> Result<Option<Evaluation>, Status> {
    json.map(serde_json::from_str)
        .transpose()
        .map_err(|e| internal("stored metrics", e))
}

/// Mean of pitch and roll RMSE of the default fusion, degrees.
fn headline_rmse(e: &Evaluation) -> Option<f64> {
    e.fusion
        .get(&e.default_fusion)
        .map(|m| (m.pitch.rmse_deg + m.roll.rmse_deg) / 2.0)
}

fn drift_state_pb(s: DriftStatus) -> pb::DriftState {
    match s {
        DriftStatus::Insufficient => pb::DriftState::InsufficientData,
        DriftStatus::Stable => pb::DriftState::Stable,
        DriftStatus::Drifted => pb::DriftState::Drifted,
        DriftStatus::Ambiguous => pb::DriftState::Ambiguous,
    }
}

fn unix_s(t: f64) -> UnixMs {
    UnixMs((t * 1000.0).round() as i64)
}

fn sensor_drift_pb(s: &SensorDrift, report: &Report) -> pb::SensorDrift {
    let nan = f64::NAN;
    pb::SensorDrift {
        sensor: s.name.clone(),
        state: drift_state_pb(s.status) as i32,
        baseline_deg: s.baseline_deg.unwrap_or(nan),
        threshold_deg: s.threshold_deg,
        latest_deg: s.latest_deg.unwrap_or(nan),
        excess_deg: s.excess_deg.unwrap_or(nan),
        trend_deg_per_day: s.trend_deg_per_day.unwrap_or(nan),
        since: s.since_s.map(|t| timestamp(unix_s(t))),
        estimated_rotation_change_deg: s.rotation_change.as_ref().map_or(nan, |r| r.angle_deg),
        points: report
            .points
            .get(&s.name)
            .map(|ps| {
                ps.iter()
                    .map(|&(at, median_deg, windows)| pb::DisagreementPoint {
                        time: Some(timestamp(at)),
                        median_deg,
                        windows: windows as i32,
                    })
                    .collect()
            })
            .unwrap_or_default(),
    }
}

fn comparison_pb(c: &CalibrationComparison) -> Vec<pb::SensorComparison> {
    let change = |fusion: FusionKind, w: &PerAxis<WeightChange>| pb::FusionWeightChange {
        fusion: fusion_pb(fusion) as i32,
        pitch_before: w.pitch.a,
        pitch_after: w.pitch.b,
        roll_before: w.roll.a,
        roll_after: w.roll.b,
    };
    let only = |name: &String| pb::SensorComparison {
        sensor: name.clone(),
        in_both: false,
        ..Default::default()
    };
    c.sensors
        .iter()
        .map(|s| pb::SensorComparison {
            sensor: s.name.clone(),
            in_both: true,
            rotation_change_deg: s.rotation_change_deg,
            excluded_in_a: s.excluded[0],
            excluded_in_b: s.excluded[1],
            weights: vec![
                change(FusionKind::Weighted, &s.weighted),
                change(FusionKind::Townsend, &s.townsend),
            ],
        })
        .chain(c.only_in_a.iter().map(only))
        .chain(c.only_in_b.iter().map(only))
        .collect()
}

/// Plain-language advice from the monitor's verdict.
pub(crate) struct Advice {
    pub recommended: bool,
    pub action: pb::RecalibrationAction,
    pub reason: String,
    pub interim_reweight_possible: bool,
}

fn day(t: f64) -> String {
    humantime::format_rfc3339_seconds(
        std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(t.max(0.0)),
    )
    .to_string()
    .chars()
    .take(10)
    .collect()
}

pub(crate) fn advise(verdict: &DriftVerdict) -> Advice {
    let n = verdict.sensors.len();
    let drifted: Vec<&SensorDrift> = verdict
        .sensors
        .iter()
        .filter(|s| s.status == DriftStatus::Drifted)
        .collect();
    let ambiguous = verdict
        .sensors
        .iter()
        .any(|s| s.status == DriftStatus::Ambiguous);
    if !verdict.recommend_recalibration {
        return Advice {
            recommended: false,
            action: pb::RecalibrationAction::None,
            reason: if verdict.reason.is_empty() {
                "every sensor agrees with the others in still periods".into()
            } else {
                verdict.reason.clone()
            },
            interim_reweight_possible: false,
        };
    }
    let mut parts: Vec<String> = drifted
        .iter()
        .map(|s| {
            let since = s
                .since_s
                .map(|t| format!(" since {}", day(t)))
                .unwrap_or_default();
            let moved = s
                .rotation_change
                .as_ref()
                .map(|r| format!(", an estimated {:.1}° rotation", r.angle_deg))
                .unwrap_or_default();
            format!(
                "sensor {} disagrees with the others by {:.1}° ({:.1}° over its baseline){moved}{since}",
                s.name,
                s.latest_deg.unwrap_or(f64::NAN),
                s.excess_deg.unwrap_or(f64::NAN)
            )
        })
        .collect();
    if ambiguous {
        parts.push("the sensors disagree but the monitor cannot tell which one moved".to_string());
    }
    if parts.is_empty() {
        parts.push(verdict.reason.clone());
    }
    let remaining = n - drifted.len();
    // A goniometer session fixes one or a few moved modules; when most moved
    // or the monitor cannot tell which, only the lab's reference will do.
    let lab = ambiguous || drifted.len() * 2 > n || remaining < 2;
    Advice {
        recommended: true,
        action: if lab {
            pb::RecalibrationAction::MocapLab
        } else {
            pb::RecalibrationAction::Goniometer
        },
        reason: format!(
            "recalibrate: {}. {}",
            parts.join("; "),
            if lab {
                "Book a motion-capture calibration in the lab."
            } else {
                "A goniometer calibration at home or in the clinic is enough."
            }
        ),
        interim_reweight_possible: !ambiguous && !drifted.is_empty() && remaining >= 2,
    }
}

impl DriftsService {
    async fn calibration(
        &self,
        p: &Principal,
        field: &str,
        name: &str,
        action: Action,
    ) -> Result<CalibrationRecord, Status> {
        let (r, v) = parse_calibration(field, name)?;
        self.state.recipient_for(p, &r, action).await?;
        self.state
            .store
            .get_calibration(&r, v)
            .await
            .map_err(store_status)
    }

    /// The version a drift question is about: `version`, or the active one.
    async fn subject(&self, recipient: &str, version: i64) -> Result<CalibrationRecord, Status> {
        if version < 0 {
            return Err(invalid("version", "must not be negative"));
        }
        if version > 0 {
            return self
                .state
                .store
                .get_calibration(recipient, version)
                .await
                .map_err(store_status);
        }
        self.state
            .store
            .get_active_calibration(recipient)
            .await
            .map_err(store_status)?
            .ok_or_else(|| {
                Status::failed_precondition(format!(
                    "recipients/{recipient} has no active calibration to monitor"
                ))
            })
    }

    async fn report(
        &self,
        record: &CalibrationRecord,
        threshold_deg: Option<f64>,
    ) -> Result<Report, Status> {
        monitor::drift_report(&self.state.store, record, threshold_deg)
            .await
            .map_err(monitor_status)
    }

    async fn request_pb(&self, q: &RecalibrationRequestRecord) -> pb::RecalibrationRequest {
        use pb::RecalibrationRequestState as S;
        let state = if q.resolved_at.is_some() {
            S::Resolved
        } else {
            match q.job_state {
                None => S::Open,
                Some(JobState::Queued | JobState::Running) => S::Calibrating,
                Some(_) => S::Review,
            }
        };
        pb::RecalibrationRequest {
            name: request_name(&q.recipient_id, &q.id),
            state: state as i32,
            reason: q.reason.clone(),
            requested_by: q.requested_by.clone(),
            create_time: Some(timestamp(q.created_at)),
            session: q
                .session_id
                .as_deref()
                .map(|s| session_name(&q.recipient_id, s))
                .unwrap_or_default(),
            job: q.job_id.as_deref().map(job_name).unwrap_or_default(),
            calibration: q
                .job_version
                .map(|v| calibration_name(&q.recipient_id, v))
                .unwrap_or_default(),
            job_error: q.job_error.clone().unwrap_or_default(),
            resolved_by: q.resolved_by.clone().unwrap_or_default(),
            resolve_time: q.resolved_at.map(timestamp),
            resolution: q.resolution.clone().unwrap_or_default(),
        }
    }
}

#[tonic::async_trait]
impl DriftService for DriftsService {
    #[instrument(skip_all, fields(rpc = "ListCalibrationHistory"))]
    async fn list_calibration_history(
        &self,
        req: Request<pb::ListCalibrationHistoryRequest>,
    ) -> Result<Response<pb::ListCalibrationHistoryResponse>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = parse_recipient("parent", &req.parent)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        let after = optional_unix_ms("created_after", req.created_after.as_ref())?;
        let before = optional_unix_ms("created_before", req.created_before.as_ref())?;
        let store = &self.state.store;
        let page = store
            .list_calibration_history(
                &r,
                after,
                before,
                page_size("page_size", req.page_size)?,
                page_token(&req.page_token),
            )
            .await
            .map_err(store_status)?;
        // A version's active period ends at the next activation of any version.
        let timeline = store
            .list_recipient_activations(&r)
            .await
            .map_err(store_status)?;
        let mut entries = Vec::with_capacity(page.items.len());
        for c in &page.items {
            let spec = spec_of(c)?;
            let doc = document_of(c)?;
            let active_periods = timeline
                .iter()
                .enumerate()
                .filter(|(_, (v, _))| *v == c.version)
                .map(|(i, (_, a))| pb::ActivePeriod {
                    start_time: Some(timestamp(a.activated_at)),
                    end_time: timeline
                        .get(i + 1)
                        .map(|(_, next)| timestamp(next.activated_at)),
                    actor: a.actor.clone(),
                })
                .collect();
            entries.push(pb::CalibrationHistoryEntry {
                name: calibration_name(&r, c.version),
                version: c.version,
                create_time: Some(timestamp(c.created_at)),
                method: method_pb(doc.method) as i32,
                solver: match spec.solver {
                    Solver::Exact => pb::Solver::Exact,
                    Solver::Paper { .. } => pb::Solver::Paper,
                } as i32,
                training_metrics: evaluation_of(Some(&c.training_metrics_json))?
                    .as_ref()
                    .map(metrics_pb),
                test_metrics: evaluation_of(c.test_metrics_json.as_deref())?
                    .as_ref()
                    .map(metrics_pb),
                active_periods,
                active: c.active,
                reweighted_from_version: spec.reweight.as_ref().map_or(0, |w| w.from_version),
                excluded_sensors: spec
                    .reweight
                    .as_ref()
                    .map(|w| w.exclude.clone())
                    .unwrap_or_default(),
                merged_base_version: spec.merge.as_ref().map_or(0, |m| m.base_version),
                merged_candidate_version: spec.merge.as_ref().map_or(0, |m| m.candidate_version),
                merged_sensors: spec.merge.map(|m| m.sensors).unwrap_or_default(),
            });
        }
        Ok(Response::new(pb::ListCalibrationHistoryResponse {
            entries,
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    #[instrument(skip_all, fields(rpc = "CompareCalibrations"))]
    async fn compare_calibrations(
        &self,
        req: Request<pb::CompareCalibrationsRequest>,
    ) -> Result<Response<pb::CalibrationComparison>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let a = self.calibration(&p, "a", &req.a, Action::Read).await?;
        let b = self.calibration(&p, "b", &req.b, Action::Read).await?;
        if a.recipient_id != b.recipient_id {
            return Err(invalid("b", "must be a version of the same recipient as a"));
        }
        let (da, db) = (document_of(&a)?, document_of(&b)?);
        let comparison = compare_calibrations(&da, &db);
        // Cross-evaluation on b's held-out data (or its training session).
        let spec_b = spec_of(&b)?;
        let (session_id, trials) = match &spec_b.test_session {
            Some(t) => (t.clone(), spec_b.test_trials.clone()),
            None => (spec_b.training_session.clone(), None),
        };
        let trial_set = trials
            .as_deref()
            .map(TrialSet::parse)
            .transpose()
            .map_err(|e| internal("stored trials", e))?;
        let cross = match self.state.store.load_session(&session_id).await {
            Ok(session) => {
                let (ea, eb) = tokio::task::spawn_blocking(move || {
                    (
                        evaluate(&da, &session, trial_set.as_ref()),
                        evaluate(&db, &session, trial_set.as_ref()),
                    )
                })
                .await
                .map_err(|e| internal("cross-evaluation", e))?;
                match (ea, eb) {
                    (Ok(ea), Ok(eb)) => Some(pb::CrossEvaluation {
                        session: session_name(&b.recipient_id, &session_id),
                        trials: trials.unwrap_or_default(),
                        cost_of_not_recalibrating_deg: headline_rmse(&ea).unwrap_or(f64::NAN)
                            - headline_rmse(&eb).unwrap_or(f64::NAN),
                        a_metrics: Some(metrics_pb(&ea)),
                        b_metrics: Some(metrics_pb(&eb)),
                    }),
                    _ => None,
                }
            }
            // Retention may have pruned it; the comparison stands without.
            Err(crate::store::StoreError::NotFound { .. }) => None,
            Err(e) => return Err(store_status(e)),
        };
        Ok(Response::new(pb::CalibrationComparison {
            a: calibration_name(&a.recipient_id, a.version),
            b: calibration_name(&b.recipient_id, b.version),
            sensors: comparison_pb(&comparison),
            cross_evaluation: cross,
        }))
    }

    #[instrument(skip_all, fields(rpc = "GetDriftReport"))]
    async fn get_drift_report(
        &self,
        req: Request<pb::GetDriftReportRequest>,
    ) -> Result<Response<pb::DriftReport>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = parse_recipient("recipient", &req.recipient)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        if !(req.threshold_deg.is_finite() && req.threshold_deg >= 0.0) {
            return Err(invalid(
                "threshold_deg",
                "must be a non-negative number of degrees",
            ));
        }
        let record = self.subject(&r, req.version).await?;
        let threshold = (req.threshold_deg > 0.0).then_some(req.threshold_deg);
        let report = self.report(&record, threshold).await?;
        Ok(Response::new(pb::DriftReport {
            calibration: calibration_name(&r, record.version),
            sensors: report
                .verdict
                .sensors
                .iter()
                .map(|s| sensor_drift_pb(s, &report))
                .collect(),
            recommend_recalibration: report.verdict.recommend_recalibration,
            reason: report.verdict.reason.clone(),
            recordings: report.recordings as i32,
            still_windows: report.still_windows as i64,
        }))
    }

    #[instrument(skip_all, fields(rpc = "ReweightCalibration", job_id))]
    async fn reweight_calibration(
        &self,
        req: Request<pb::ReweightCalibrationRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let source = self
            .calibration(&p, "name", &req.name, Action::Write)
            .await?;
        let doc = document_of(&source)?;
        let names = doc.sensor_names();
        if req.exclude_sensors.is_empty() {
            return Err(invalid(
                "exclude_sensors",
                "name at least one sensor to leave out",
            ));
        }
        for (i, s) in req.exclude_sensors.iter().enumerate() {
            if !names.contains(s) {
                return Err(invalid(
                    &format!("exclude_sensors[{i}]"),
                    format!("{s:?} is not a sensor of this calibration: {names:?}"),
                ));
            }
        }
        // Check now, so a hopeless request is INVALID_ARGUMENT, not a failed job.
        doc.without_sensors(&req.exclude_sensors)
            .map_err(|e| invalid("exclude_sensors", e))?;
        // The new version's spec is the source's (its sessions still
        // describe where the rotations came from), marked as derived; a
        // source that was itself re-weighted already lacks its sensors.
        let mut spec = spec_of(&source)?;
        let from_version = source.version;
        spec.reweight = Some(Reweight {
            from_version,
            exclude: req.exclude_sensors.clone(),
        });
        let spec_json = serde_json::to_string(&spec).map_err(|e| internal("job spec", e))?;
        let job = self
            .state
            .store
            .enqueue_job(&source.recipient_id, &spec_json)
            .await
            .map_err(store_status)?;
        tracing::Span::current().record("job_id", job.id.as_str());
        info!(from_version, excluded = ?req.exclude_sensors, "re-weighting queued");
        self.state.events.queued(&job.id);
        Ok(Response::new(job_pb(&job)))
    }

    #[instrument(skip_all, fields(rpc = "RefitMovedSensors", job_id))]
    async fn refit_moved_sensors(
        &self,
        req: Request<pb::RefitMovedSensorsRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        if req.candidate.is_empty() {
            return Err(invalid("candidate", "required"));
        }
        let cand = self
            .calibration(&p, "candidate", &req.candidate, Action::Write)
            .await?;
        let r = cand.recipient_id.clone();
        let base = if req.base.is_empty() {
            self.state
                .store
                .get_active_calibration(&r)
                .await
                .map_err(store_status)?
                .ok_or_else(|| {
                    Status::failed_precondition(format!(
                        "base: recipients/{r} has no active calibration; name the version to keep"
                    ))
                })?
        } else {
            let b = self
                .calibration(&p, "base", &req.base, Action::Write)
                .await?;
            if b.recipient_id != r {
                return Err(invalid(
                    "base",
                    "must be a version of the same recipient as candidate",
                ));
            }
            b
        };
        if base.version == cand.version {
            return Err(invalid("base", "must be another version than candidate"));
        }
        let (db, dc) = (document_of(&base)?, document_of(&cand)?);
        let sensors = if req.sensors.is_empty() {
            let moved = monitor::moved_sensors(&compare_calibrations(&db, &dc));
            if moved.is_empty() {
                return Err(Status::failed_precondition(format!(
                    "sensors: no sensor's rotation changed by more than {}° between versions {} \
                     and {}; name the sensors to take from the candidate",
                    monitor::MOVED_SENSOR_DEG,
                    base.version,
                    cand.version
                )));
            }
            moved
        } else {
            req.sensors.clone()
        };
        check_rotation_merge(&db, &dc, &sensors).map_err(|e| {
            let field = match &e {
                MergeError::SensorSetsDiffer { .. } => "candidate".to_string(),
                MergeError::UnknownSensor(s) | MergeError::DuplicateSensor(s) => sensors
                    .iter()
                    .position(|n| n == s)
                    .map_or("sensors".into(), |i| format!("sensors[{i}]")),
                _ => "sensors".to_string(),
            };
            invalid(&field, e)
        })?;
        // The new version's spec is the candidate's (its training session
        // refits the fusion, its test session scores it), marked as merged.
        let mut spec = spec_of(&cand)?;
        match self.state.store.get_session(&spec.training_session).await {
            Ok(_) => {}
            Err(crate::store::StoreError::NotFound { .. }) => {
                return Err(Status::failed_precondition(format!(
                    "candidate: its training session {} is no longer stored",
                    session_name(&r, &spec.training_session)
                )));
            }
            Err(e) => return Err(store_status(e)),
        }
        spec.reweight = None;
        spec.merge = Some(RotationMerge {
            base_version: base.version,
            candidate_version: cand.version,
            sensors: sensors.clone(),
        });
        let spec_json = serde_json::to_string(&spec).map_err(|e| internal("job spec", e))?;
        let job = self
            .state
            .store
            .enqueue_job(&r, &spec_json)
            .await
            .map_err(store_status)?;
        tracing::Span::current().record("job_id", job.id.as_str());
        info!(
            base_version = base.version,
            candidate_version = cand.version,
            ?sensors,
            "rotation merge queued"
        );
        self.state.events.queued(&job.id);
        Ok(Response::new(job_pb(&job)))
    }

    #[instrument(skip_all, fields(rpc = "GetRecalibrationAdvice"))]
    async fn get_recalibration_advice(
        &self,
        req: Request<pb::GetRecalibrationAdviceRequest>,
    ) -> Result<Response<pb::RecalibrationAdvice>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = parse_recipient("recipient", &req.recipient)?;
        self.state
            .recipient_for(&p, &r, Action::Recalibration)
            .await?;
        let record = self.subject(&r, 0).await?;
        let report = self.report(&record, None).await?;
        let advice = advise(&report.verdict);
        let open = self
            .state
            .store
            .open_recalibration_request(&r)
            .await
            .map_err(store_status)?;
        Ok(Response::new(pb::RecalibrationAdvice {
            recommended: advice.recommended,
            reason: advice.reason,
            action: advice.action as i32,
            sensors: report
                .verdict
                .sensors
                .iter()
                .map(|s| sensor_drift_pb(s, &report))
                .collect(),
            calibration: calibration_name(&r, record.version),
            interim_reweight_possible: advice.interim_reweight_possible,
            open_request: open
                .map(|q| request_name(&q.recipient_id, &q.id))
                .unwrap_or_default(),
        }))
    }

    #[instrument(skip_all, fields(rpc = "RequestRecalibration"))]
    async fn request_recalibration(
        &self,
        req: Request<pb::RequestRecalibrationRequest>,
    ) -> Result<Response<pb::RecalibrationRequest>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = parse_recipient("recipient", &req.recipient)?;
        self.state
            .recipient_for(&p, &r, Action::Recalibration)
            .await?;
        if req.reason.len() > 2000 {
            return Err(invalid("reason", "at most 2000 bytes"));
        }
        let q = self
            .state
            .store
            .insert_recalibration_request(&r, req.reason.trim(), &actor_label(&p, ""))
            .await
            .map_err(|e| match e {
                crate::store::StoreError::Conflict { message, .. } => {
                    Status::already_exists(format!("recipient: {message}"))
                }
                e => store_status(e),
            })?;
        info!(recipient_id = %r, request = %q.id, "recalibration requested");
        Ok(Response::new(self.request_pb(&q).await))
    }

    #[instrument(skip_all, fields(rpc = "ListRecalibrationRequests"))]
    async fn list_recalibration_requests(
        &self,
        req: Request<pb::ListRecalibrationRequestsRequest>,
    ) -> Result<Response<pb::ListRecalibrationRequestsResponse>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let (recipient, clinic) = if req.parent.is_empty() {
            match &p.scope {
                TokenScope::Admin => (None, None),
                TokenScope::Clinic(c) => (None, Some(c.clone())),
                TokenScope::Recipient(_) => {
                    return Err(Status::permission_denied(
                        "a device token may not list recalibration requests",
                    ));
                }
            }
        } else {
            let r = parse_recipient("parent", &req.parent)?;
            self.state.recipient_for(&p, &r, Action::Read).await?;
            (Some(r), None)
        };
        let page = self
            .state
            .store
            .list_recalibration_requests(
                recipient.as_deref(),
                clinic.as_deref(),
                req.open_only,
                page_size("page_size", req.page_size)?,
                page_token(&req.page_token),
            )
            .await
            .map_err(store_status)?;
        let mut requests = Vec::with_capacity(page.items.len());
        for q in &page.items {
            requests.push(self.request_pb(q).await);
        }
        Ok(Response::new(pb::ListRecalibrationRequestsResponse {
            requests,
            next_page_token: page.next_page_token.unwrap_or_default(),
        }))
    }

    #[instrument(skip_all, fields(rpc = "ResolveRecalibrationRequest"))]
    async fn resolve_recalibration_request(
        &self,
        req: Request<pb::ResolveRecalibrationRequestRequest>,
    ) -> Result<Response<pb::RecalibrationRequest>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let (r, id) = parse_request("name", &req.name)?;
        self.state.recipient_for(&p, &r, Action::Write).await?;
        let existing = self
            .state
            .store
            .get_recalibration_request(&id)
            .await
            .map_err(store_status)?;
        if existing.recipient_id != r {
            return Err(Status::not_found(format!(
                "recalibration request {id} not found"
            )));
        }
        let q = self
            .state
            .store
            .resolve_recalibration_request(
                &id,
                &actor_label(&p, ""),
                req.resolution.trim(),
                req.activate,
            )
            .await
            .map_err(|e| match e {
                crate::store::StoreError::Conflict { field, message } => {
                    Status::failed_precondition(format!("{field}: {message}"))
                }
                e => store_status(e),
            })?;
        info!(recipient_id = %r, request = %id, activate = req.activate, "recalibration request resolved");
        Ok(Response::new(self.request_pb(&q).await))
    }

    #[instrument(skip_all, fields(rpc = "ReviewCalibration"))]
    async fn review_calibration(
        &self,
        req: Request<pb::ReviewCalibrationRequest>,
    ) -> Result<Response<pb::CalibrationReview>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let cand = self
            .calibration(&p, "name", &req.name, Action::Read)
            .await?;
        let r = cand.recipient_id.clone();
        let candidate_name = calibration_name(&r, cand.version);
        let Some(active) = self
            .state
            .store
            .get_active_calibration(&r)
            .await
            .map_err(store_status)?
        else {
            return Ok(Response::new(pb::CalibrationReview {
                candidate: candidate_name,
                verdict: pb::ReviewVerdict::NoActive as i32,
                summary: "there is no active version to compare against: activating this one \
                          is the only choice"
                    .into(),
                ..Default::default()
            }));
        };
        let (dc, da) = (document_of(&cand)?, document_of(&active)?);
        let review = monitor::review(&self.state.store, &r, &cand, &dc, &active, &da)
            .await
            .map_err(monitor_status)?;
        let comparison = compare_calibrations(&da, &dc);
        Ok(Response::new(pb::CalibrationReview {
            candidate: candidate_name,
            active: calibration_name(&r, active.version),
            verdict: match review.verdict {
                monitor::ReviewVerdict::Better => pb::ReviewVerdict::Better,
                monitor::ReviewVerdict::Similar => pb::ReviewVerdict::Similar,
                monitor::ReviewVerdict::Worse => pb::ReviewVerdict::Worse,
            } as i32,
            summary: review.summary,
            candidate_consistency_deg: review.consistency[0],
            active_consistency_deg: review.consistency[1],
            still_windows: review.still_windows as i64,
            candidate_metrics: review.metrics[0].as_ref().map(metrics_pb),
            active_metrics: review.metrics[1].as_ref().map(metrics_pb),
            moved_sensors: review.moved_sensors,
            sensors: comparison_pb(&comparison),
        }))
    }
}

/// Which sensors the monitor flagged for a version, for Fuse's opening
/// message; an empty list when there is too little evidence.
pub(crate) async fn drifted_sensors(
    state: &ApiState,
    record: &CalibrationRecord,
) -> Result<Vec<String>, Status> {
    let report = monitor::drift_report(&state.store, record, None)
        .await
        .map_err(monitor_status)?;
    Ok(report
        .verdict
        .sensors
        .iter()
        .filter(|s| s.status == DriftStatus::Drifted)
        .map(|s| s.name.clone())
        .collect())
}
