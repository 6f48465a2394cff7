//! Versions derived from stored ones without a new rotation fit, each a job
//! so it is durable and exactly-once like a fit: ReweightCalibration (leave
//! drifted sensors out of the fusion) and RefitMovedSensors (take the moved
//! sensors' rotations from a candidate, keep the rest).

use tracing::info;
use trunkcal_proto::v1 as pb;

use super::{DriftsService, document_of, spec_of};
use crate::api::access::Action;
use crate::api::convert::{job_pb, session_name};
use crate::api::error::{ApiError, echo, echo_list, internal, invalid};
use crate::api::idempotency::{Once, request_key};
use crate::api::text_limits::SENSOR_NAME;
use crate::auth::Principal;
use crate::jobs::{JobSpec, Reweight, RotationMerge};
use crate::monitor;
use crate::store::{RequestKey, StoreError};
use trunkcal_engine::calibration::{MergeError, check_rotation_merge};
use trunkcal_engine::drift::compare_calibrations;
use trunkcal_engine::fusion::MAX_SENSORS;

impl DriftsService {
    /// Queues the job that makes the derived version `spec` describes,
    /// once per request id.
    async fn enqueue(
        &self,
        recipient: &str,
        spec: &JobSpec,
        key: Option<&RequestKey>,
    ) -> Result<(pb::Job, bool), ApiError> {
        let spec_json = serde_json::to_string(spec).map_err(|e| internal("job spec", e))?;
        let enqueue = self
            .state
            .store
            .enqueue_job_keyed(recipient, &spec_json, key);
        let (job, acted) = match self.state.once(key, enqueue).await? {
            Once::Acted(job) => {
                self.state.events.queued(&job.id);
                (job, true)
            }
            Once::Replayed(name) => (self.state.replayed_job(&name).await?, false),
        };
        tracing::Span::current().record("job_id", job.id.as_str());
        Ok((job_pb(&job), acted))
    }

    pub(super) async fn reweight(
        &self,
        p: &Principal,
        mut req: pb::ReweightCalibrationRequest,
    ) -> Result<pb::Job, ApiError> {
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(p, "ReweightCalibration", &request_id, &req)?;
        let source = self
            .calibration(p, "name", &req.name, Action::Write)
            .await?;
        let doc = document_of(&source)?;
        let names = doc.sensor_names();
        if req.exclude_sensors.is_empty() {
            return Err(invalid(
                "exclude_sensors",
                "name at least one sensor to leave out",
            ));
        }
        // Bounded by what the recipient wears, then each name once: the
        // spec stores the list, so 100 000 copies of one name would be
        // stored (and served in every listing) as given.
        let worn = self
            .state
            .store
            .get_recipient(&source.recipient_id)
            .await?
            .sensors
            .len();
        SENSOR_NAME.check_each("exclude_sensors", &req.exclude_sensors, worn)?;
        let mut exclude: Vec<String> = Vec::with_capacity(req.exclude_sensors.len());
        for (i, s) in req.exclude_sensors.iter().enumerate() {
            if !names.contains(s) {
                return Err(invalid(
                    &format!("exclude_sensors[{i}]"),
                    format!(
                        "{} is not a sensor of this calibration: {}",
                        echo(s),
                        echo_list(&names)
                    ),
                ));
            }
            if !exclude.contains(s) {
                exclude.push(s.clone());
            }
        }
        // Check now, so a hopeless request is INVALID_ARGUMENT, not a failed job.
        doc.without_sensors(&exclude)
            .map_err(|e| invalid("exclude_sensors", e))?;
        // The new version's spec is the source's (its sessions still
        // describe where the rotations came from), marked as derived; a
        // source that was itself re-weighted already lacks its sensors.
        let mut spec = spec_of(&source)?;
        let from_version = source.version;
        // Derived, not fitted: what its source leaned on is the source's to show.
        spec.lean_on = None;
        spec.reweight = Some(Reweight {
            from_version,
            exclude: exclude.clone(),
        });
        let (job, acted) = self
            .enqueue(&source.recipient_id, &spec, key.as_ref())
            .await?;
        if acted {
            info!(from_version, excluded = ?exclude, "re-weighting queued");
        }
        Ok(job)
    }

    pub(super) async fn refit_moved(
        &self,
        p: &Principal,
        mut req: pb::RefitMovedSensorsRequest,
    ) -> Result<pb::Job, ApiError> {
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(p, "RefitMovedSensors", &request_id, &req)?;
        if req.candidate.is_empty() {
            return Err(invalid("candidate", "required"));
        }
        SENSOR_NAME.check_each("sensors", &req.sensors, MAX_SENSORS)?;
        let cand = self
            .calibration(p, "candidate", &req.candidate, Action::Write)
            .await?;
        let r = cand.recipient_id.clone();
        let base = if req.base.is_empty() {
            self.state
                .active_calibration(&r, || {
                    format!(
                        "base: recipients/{r} has no active calibration; name the version to keep"
                    )
                })
                .await?
        } else {
            let b = self
                .calibration(p, "base", &req.base, Action::Write)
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
                return Err(ApiError::FailedPrecondition(format!(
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
            Err(StoreError::NotFound { .. }) => {
                return Err(ApiError::FailedPrecondition(format!(
                    "candidate: its training session {} is no longer stored",
                    session_name(&r, &spec.training_session)
                )));
            }
            Err(e) => return Err(e.into()),
        }
        spec.reweight = None;
        // Its fusion is the base's: neither version's lean describes it.
        spec.lean_on = None;
        spec.merge = Some(RotationMerge {
            base_version: base.version,
            candidate_version: cand.version,
            sensors: sensors.clone(),
        });
        let (job, acted) = self.enqueue(&r, &spec, key.as_ref()).await?;
        if acted {
            info!(
                base_version = base.version,
                candidate_version = cand.version,
                ?sensors,
                "rotation merge queued"
            );
        }
        Ok(job)
    }
}
