//! What a goniometer fit leans on (`CalibrationSpec.lean_on`,
//! docs/accuracy.md sections 6 and 7), decided when the job is queued: the
//! caller's choice is checked here, so a bad one queues nothing, and the
//! version chosen is written into the job's spec, so a retry after a crash
//! leans on the same one.

use trunkcal_engine::calibration::{Calibration, Method, OwnPrior};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::calibration_spec::LeanOn as LeanOnPb;

use super::ApiState;
use super::convert::{calibration_name, parse_calibration};
use super::error::{ApiError, echo_list, internal, invalid, own_prior_refused};
use crate::jobs::{JobSpec, LeanOn};

/// The request field that names a version to lean on.
pub(crate) const FIELD: &str = "spec.lean_on_calibration";

/// What the caller asked for, before it is resolved.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum LeanRequest {
    /// The newest usable motion-capture version with the session's sensors.
    Default,
    /// A calibration resource name.
    Named(String),
    /// Nothing: eq. (8) as before.
    Nothing,
}

impl LeanRequest {
    pub(crate) fn of(spec: &pb::CalibrationSpec) -> LeanRequest {
        match &spec.lean_on {
            None | Some(LeanOnPb::LeanOnNothing(false)) => LeanRequest::Default,
            Some(LeanOnPb::LeanOnNothing(true)) => LeanRequest::Nothing,
            Some(LeanOnPb::LeanOnCalibration(name)) => LeanRequest::Named(name.clone()),
        }
    }
}

impl ApiState {
    /// What a fit of `method` on a session with `sensors` (names, in
    /// order) leans on; `None` for a motion-capture fit (its session shows
    /// the gain and lag itself).
    pub(crate) async fn resolve_lean_on(
        &self,
        recipient: &str,
        method: Method,
        asked: LeanRequest,
        sensors: &[String],
    ) -> Result<Option<LeanOn>, ApiError> {
        match (method, asked) {
            (Method::Mocap, LeanRequest::Named(_)) => Err(invalid(
                FIELD,
                "only a goniometer fit leans on an earlier calibration: a motion-capture \
                 session shows the soft-tissue gain and lag itself",
            )),
            (Method::Mocap, _) => Ok(None),
            (Method::Goniometer, LeanRequest::Nothing) => Ok(Some(LeanOn::Nothing)),
            (Method::Goniometer, LeanRequest::Named(name)) => {
                let version = self.named_prior(recipient, &name, sensors).await?;
                Ok(Some(LeanOn::Named { version }))
            }
            (Method::Goniometer, LeanRequest::Default) => {
                self.newest_prior(recipient, sensors).await.map(Some)
            }
        }
    }

    /// The version `name` names, checked: this recipient's, existing, and
    /// usable as a prior for `sensors`.
    async fn named_prior(
        &self,
        recipient: &str,
        name: &str,
        sensors: &[String],
    ) -> Result<i64, ApiError> {
        let (r, version) = parse_calibration(FIELD, name)?;
        if r != recipient {
            return Err(invalid(
                FIELD,
                format!("{name} is not a calibration of recipients/{recipient}"),
            ));
        }
        let document = match self.document(recipient, version).await {
            Err(ApiError::NotFound(_)) => {
                return Err(ApiError::NotFound(format!("{FIELD}: {name} not found")));
            }
            d => d?,
        };
        OwnPrior::from_calibration(&document, sensors)
            .map_err(|e| own_prior_refused(FIELD, name, e))?;
        Ok(version)
    }

    /// The default: the newest motion-capture version that is a fit of its
    /// own (not re-weighted) with exactly the session's sensors. If it
    /// cannot be leaned on (it predates per-sensor rates, say), the fit
    /// leans on nothing and says why, rather than on an older, staler one.
    async fn newest_prior(&self, recipient: &str, sensors: &[String]) -> Result<LeanOn, ApiError> {
        let mut wanted = sensors.to_vec();
        wanted.sort();
        for (version, spec_json) in self.store.calibration_specs(recipient).await? {
            let spec: JobSpec =
                serde_json::from_str(&spec_json).map_err(|e| internal("calibration spec", e))?;
            if spec.method != Method::Mocap || spec.reweight.is_some() {
                continue;
            }
            let document = self.document(recipient, version).await?;
            let mut has: Vec<String> = document.sensors.iter().map(|s| s.name.clone()).collect();
            has.sort();
            if has != wanted {
                continue;
            }
            return Ok(match OwnPrior::from_calibration(&document, sensors) {
                Ok(_) => LeanOn::Newest { version },
                Err(e) => LeanOn::NoneAvailable {
                    why: format!(
                        "the newest motion-capture version with these sensors, {}, cannot be \
                         leaned on: {e}",
                        calibration_name(recipient, version)
                    ),
                },
            });
        }
        Ok(LeanOn::NoneAvailable {
            why: format!(
                "no motion-capture version with sensors {}",
                echo_list(sensors)
            ),
        })
    }

    async fn document(&self, recipient: &str, version: i64) -> Result<Calibration, ApiError> {
        let record = self.store.get_calibration(recipient, version).await?;
        serde_json::from_str(&record.document_json).map_err(|e| internal("calibration document", e))
    }
}
