//! CalibrationService: start a fit (a job), list, read, activate and
//! evaluate calibration versions.

use tonic::{Request, Response, Status};
use tracing::{info, instrument};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::calibration_service_server::CalibrationService;

use super::ApiState;
use super::access::{Action, actor_label, caller};
use super::convert::{
    calibration_pb, job_pb, method, metrics_pb, page_size, parse_calibration, parse_recipient,
    parse_session, solver,
};
use super::error::{ApiError, internal, invalid};
use super::idempotency::{Once, request_key};
use super::own_prior::LeanRequest;
use super::text_limits::{ACTOR, REASON, TRIALS};
use crate::jobs::JobSpec;
use crate::store::{SessionKind, SessionRecord};
use trunkcal_engine::calibration::{
    CalibrationError, DEFAULT_HOLD_SECONDS, Method, check_training_selection, evaluate,
};
use trunkcal_engine::session::{Session, TrialSet};

#[derive(Debug, Clone)]
pub(crate) struct CalibrationsService {
    state: ApiState,
}

impl CalibrationsService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }

    /// A session of `recipient`, named in `field`; NOT_FOUND if it belongs to
    /// someone else.
    async fn own_session(
        &self,
        field: &str,
        recipient: &str,
        name: &str,
    ) -> Result<String, ApiError> {
        Ok(self.own_session_record(field, recipient, name).await?.id)
    }

    /// [`Self::own_session`]'s record (kind, stats).
    async fn own_session_record(
        &self,
        field: &str,
        recipient: &str,
        name: &str,
    ) -> Result<SessionRecord, ApiError> {
        let (r, s) = parse_session(field, name)?;
        if r != recipient {
            return Err(invalid(
                field,
                format!("{name} is not a session of recipients/{recipient}"),
            ));
        }
        let rec = self.state.store.get_session(&s).await?;
        if rec.recipient_id != recipient {
            return Err(ApiError::NotFound(format!("session {s} not found")));
        }
        Ok(rec)
    }
}

/// A method must fit the kind of session it trains on: the goniometer
/// method reads labelled holds, the mocap method continuous references. A
/// goniometer fit on a mocap session would be scored on its own training
/// error and look best (issue 12), so it is refused, naming the field.
fn method_fits(method: Method, training: &SessionRecord) -> Result<(), ApiError> {
    let fits = match (method, training.kind) {
        (Method::Mocap, SessionKind::Mocap) | (Method::Goniometer, SessionKind::Goniometer) => true,
        // A wear session has no references: the selection check says so.
        (_, SessionKind::Wear) => true,
        _ => false,
    };
    if fits {
        return Ok(());
    }
    Err(invalid(
        "spec.method",
        format!(
            "the {} method does not fit spec.training_session, a {} session: use the {} method",
            method.name(),
            training.kind.as_str(),
            training.kind.as_str()
        ),
    ))
}

/// Every trial of `wanted` must be in `session`, or the job would fail
/// later (or quietly score fewer trials than asked for).
fn trials_exist(field: &str, wanted: &TrialSet, session: &Session) -> Result<(), ApiError> {
    let have = session.trials();
    let missing: Vec<u32> = wanted
        .as_slice()
        .iter()
        .copied()
        .filter(|t| have.binary_search(t).is_err())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    Err(invalid(
        field,
        format!(
            "trial{} {} not in the session, whose trials are {}",
            if missing.len() == 1 { "" } else { "s" },
            TrialSet::new(missing),
            TrialSet::new(have)
        ),
    ))
}

/// A trial selection, parsed once; empty is none (the method's default).
fn trials(field: &str, s: &str) -> Result<Option<TrialSet>, ApiError> {
    if s.is_empty() {
        return Ok(None);
    }
    TRIALS.check(field, s)?;
    TrialSet::parse(s).map(Some).map_err(|e| invalid(field, e))
}

#[tonic::async_trait]
impl CalibrationService for CalibrationsService {
    #[instrument(skip_all, fields(rpc = "StartCalibration", recipient_id, job_id))]
    async fn start_calibration(
        &self,
        req: Request<pb::StartCalibrationRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let p = caller(&req)?;
        let mut req = req.into_inner();
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(&p, "StartCalibration", &request_id, &req)?;
        let recipient = parse_recipient("parent", &req.parent)?;
        tracing::Span::current().record("recipient_id", recipient.as_str());
        self.state
            .recipient_for(&p, &recipient, Action::Write)
            .await?;
        let spec = req.spec.ok_or_else(|| invalid("spec", "required"))?;
        let lean_on = LeanRequest::of(&spec);
        if spec.training_session.is_empty() {
            return Err(invalid("spec.training_session", "required").into());
        }
        let training_record = self
            .own_session_record("spec.training_session", &recipient, &spec.training_session)
            .await?;
        let training_session = training_record.id.clone();
        let test_session = if spec.test_session.is_empty() {
            if !spec.test_trials.is_empty() {
                return Err(invalid("spec.test_trials", "given without spec.test_session").into());
            }
            None
        } else {
            Some(
                self.own_session("spec.test_session", &recipient, &spec.test_session)
                    .await?,
            )
        };
        if !(spec.hold_seconds.is_finite() && spec.hold_seconds >= 0.0) {
            return Err(invalid(
                "spec.hold_seconds",
                "must be a non-negative number of seconds",
            )
            .into());
        }
        let mut job_spec = JobSpec {
            training_session,
            training_trials: trials("spec.training_trials", &spec.training_trials)?,
            test_session,
            test_trials: trials("spec.test_trials", &spec.test_trials)?,
            method: method("spec.method", spec.method)?,
            solver: solver("spec.solver", spec.solver, spec.starts, 1)?,
            hold_seconds: if spec.hold_seconds == 0.0 {
                DEFAULT_HOLD_SECONDS
            } else {
                spec.hold_seconds
            },
            reweight: None,
            merge: None,
            lean_on: None,
        };
        // Refuse a selection the fit cannot use now, as INVALID_ARGUMENT,
        // instead of queueing a job that is bound to fail.
        method_fits(job_spec.method, &training_record)?;
        let training = self
            .state
            .store
            .load_session(&job_spec.training_session)
            .await?;
        if let Some(t) = &job_spec.training_trials {
            trials_exist("spec.training_trials", t, &training)?;
        }
        if let (Some(test), Some(t)) = (&job_spec.test_session, &job_spec.test_trials) {
            if *test == job_spec.training_session {
                trials_exist("spec.test_trials", t, &training)?;
            } else {
                let test = self.state.store.load_session(test).await?;
                trials_exist("spec.test_trials", t, &test)?;
            }
        }
        let sensors = training.sensors().to_vec();
        let opts = job_spec.options(String::new());
        tokio::task::spawn_blocking(move || check_training_selection(&training, &opts))
            .await
            .map_err(|e| internal("training selection", e))?
            .map_err(|e| {
                let field = match e {
                    CalibrationError::BadHoldSeconds(_) => "spec.hold_seconds",
                    _ => "spec.training_trials",
                };
                invalid(field, e)
            })?;
        // Fixed now, so a retry leans on the same version (the spec is the
        // job's durable record).
        job_spec.lean_on = self
            .state
            .resolve_lean_on(&recipient, job_spec.method, lean_on, &sensors)
            .await?;
        let spec_json = serde_json::to_string(&job_spec).map_err(|e| internal("job spec", e))?;
        let enqueue = self
            .state
            .store
            .enqueue_job_keyed(&recipient, &spec_json, key.as_ref());
        let job = match self.state.once(key.as_ref(), enqueue).await? {
            Once::Acted(job) => {
                info!(job_id = %job.id, "calibration queued");
                self.state.events.queued(&job.id);
                job
            }
            Once::Replayed(name) => self.state.replayed_job(&name).await?,
        };
        tracing::Span::current().record("job_id", job.id.as_str());
        Ok(Response::new(job_pb(&job)))
    }

    #[instrument(skip_all, fields(rpc = "ListCalibrations"))]
    async fn list_calibrations(
        &self,
        req: Request<pb::ListCalibrationsRequest>,
    ) -> Result<Response<pb::ListCalibrationsResponse>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = parse_recipient("parent", &req.parent)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        let list = format!("ListCalibrations|{r}");
        let position = self.state.page_tokens.open(&list, &req.page_token)?;
        let page = self
            .state
            .store
            .list_calibrations(
                &r,
                page_size("page_size", req.page_size)?,
                position.as_deref(),
            )
            .await?;
        Ok(Response::new(pb::ListCalibrationsResponse {
            calibrations: page
                .items
                .iter()
                .map(calibration_pb)
                .collect::<Result<_, _>>()?,
            next_page_token: self.state.page_tokens.seal(&list, page.next_page_token)?,
        }))
    }

    #[instrument(skip_all, fields(rpc = "GetCalibration"))]
    async fn get_calibration(
        &self,
        req: Request<pb::GetCalibrationRequest>,
    ) -> Result<Response<pb::Calibration>, Status> {
        let p = caller(&req)?;
        let (r, v) = parse_calibration("name", &req.into_inner().name)?;
        // A device may read only the version it is served.
        let recipient = self.state.recipient_for(&p, &r, Action::Read).await;
        let recipient = match recipient {
            Ok(rec) => rec,
            Err(ApiError::PermissionDenied(_)) => {
                let rec = self.state.store.get_recipient(&r).await?;
                super::access::authorize(
                    &p,
                    &rec,
                    Action::ReadCalibration {
                        active: rec.active_version == Some(v),
                    },
                )?;
                rec
            }
            Err(e) => return Err(e.into()),
        };
        let _ = recipient;
        let c = self.state.store.get_calibration(&r, v).await?;
        Ok(Response::new(calibration_pb(&c)?))
    }

    #[instrument(skip_all, fields(rpc = "ActivateCalibration"))]
    async fn activate_calibration(
        &self,
        req: Request<pb::ActivateCalibrationRequest>,
    ) -> Result<Response<pb::Calibration>, Status> {
        let p = caller(&req)?;
        let mut req = req.into_inner();
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(&p, "ActivateCalibration", &request_id, &req)?;
        let (r, v) = parse_calibration("name", &req.name)?;
        // Checked before anything is written: a refused activation changes nothing.
        ACTOR.check("actor", req.actor.trim())?;
        let reason = req.reason.trim();
        REASON.check("reason", reason)?;
        self.state.recipient_for(&p, &r, Action::Write).await?;
        let actor = actor_label(&p, &req.actor);
        let activate =
            self.state
                .store
                .activate_calibration_with_reason(&r, v, &actor, reason, key.as_ref());
        let c = match self.state.once(key.as_ref(), activate).await? {
            Once::Acted(c) => {
                info!(recipient_id = %r, version = v, %actor, %reason, "calibration activated");
                c
            }
            Once::Replayed(name) => self.state.replayed_calibration(&name).await?,
        };
        Ok(Response::new(calibration_pb(&c)?))
    }

    #[instrument(skip_all, fields(rpc = "EvaluateCalibration"))]
    async fn evaluate_calibration(
        &self,
        req: Request<pb::EvaluateCalibrationRequest>,
    ) -> Result<Response<pb::EvaluateCalibrationResponse>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let (r, v) = parse_calibration("name", &req.name)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        let c = self.state.store.get_calibration(&r, v).await?;
        let s = self.own_session("session", &r, &req.session).await?;
        let trials = trials("trials", &req.trials)?;
        let compiled = self.state.compiled(&r, v, &c.document_json)?;
        let session = self.state.store.load_session(&s).await?;
        let metrics = tokio::task::spawn_blocking(move || {
            evaluate(&compiled.document, &session, trials.as_ref())
        })
        .await
        .map_err(|e| internal("evaluation", e))?
        .map_err(|e| ApiError::FailedPrecondition(format!("session: {e}")))?;
        Ok(Response::new(pb::EvaluateCalibrationResponse {
            metrics: Some(metrics_pb(&metrics)),
        }))
    }
}
