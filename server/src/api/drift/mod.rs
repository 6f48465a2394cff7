//! DriftService: calibration history and comparison ([`history`],
//! [`compare`]), the drift monitor's verdict and advice ([`report`]),
//! recalibration requests ([`requests`]), and versions derived without a
//! new fit ([`derived`]). The trait is implemented here, each RPC in one line
//! that hands the caller and the request to its module.

mod compare;
mod derived;
mod history;
mod report;
mod requests;

use tonic::{Request, Response, Status};
use tracing::instrument;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::drift_service_server::DriftService;

use super::ApiState;
use super::access::{Action, caller};
use super::convert::parse_calibration;
use super::error::{ApiError, internal};
use crate::auth::Principal;
use crate::jobs::JobSpec;
use crate::monitor;
use crate::store::CalibrationRecord;
use trunkcal_engine::calibration::Calibration;

#[derive(Debug, Clone)]
pub(crate) struct DriftsService {
    state: ApiState,
}

impl DriftsService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }

    /// The calibration version named in `field`, if `p` may do `action` to
    /// its recipient.
    async fn calibration(
        &self,
        p: &Principal,
        field: &str,
        name: &str,
        action: Action,
    ) -> Result<CalibrationRecord, ApiError> {
        let (r, v) = parse_calibration(field, name)?;
        self.state.recipient_for(p, &r, action).await?;
        Ok(self.state.store.get_calibration(&r, v).await?)
    }
}

fn spec_of(c: &CalibrationRecord) -> Result<JobSpec, ApiError> {
    serde_json::from_str(&c.spec_json).map_err(|e| internal("calibration spec", e))
}

fn document_of(c: &CalibrationRecord) -> Result<Calibration, ApiError> {
    Ok(monitor::document(c)?)
}

/// Runs one RPC's module function with the caller the auth layer
/// established.
macro_rules! rpc {
    ($self:ident, $req:ident, $f:ident) => {{
        let p = caller(&$req)?;
        Ok(Response::new($self.$f(&p, $req.into_inner()).await?))
    }};
}

#[tonic::async_trait]
impl DriftService for DriftsService {
    #[instrument(skip_all, fields(rpc = "ListCalibrationHistory"))]
    async fn list_calibration_history(
        &self,
        req: Request<pb::ListCalibrationHistoryRequest>,
    ) -> Result<Response<pb::ListCalibrationHistoryResponse>, Status> {
        rpc!(self, req, history)
    }

    #[instrument(skip_all, fields(rpc = "CompareCalibrations"))]
    async fn compare_calibrations(
        &self,
        req: Request<pb::CompareCalibrationsRequest>,
    ) -> Result<Response<pb::CalibrationComparison>, Status> {
        rpc!(self, req, compare)
    }

    #[instrument(skip_all, fields(rpc = "GetDriftReport"))]
    async fn get_drift_report(
        &self,
        req: Request<pb::GetDriftReportRequest>,
    ) -> Result<Response<pb::DriftReport>, Status> {
        rpc!(self, req, drift_report)
    }

    #[instrument(skip_all, fields(rpc = "ReweightCalibration", job_id))]
    async fn reweight_calibration(
        &self,
        req: Request<pb::ReweightCalibrationRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        rpc!(self, req, reweight)
    }

    #[instrument(skip_all, fields(rpc = "RefitMovedSensors", job_id))]
    async fn refit_moved_sensors(
        &self,
        req: Request<pb::RefitMovedSensorsRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        rpc!(self, req, refit_moved)
    }

    #[instrument(skip_all, fields(rpc = "GetRecalibrationAdvice"))]
    async fn get_recalibration_advice(
        &self,
        req: Request<pb::GetRecalibrationAdviceRequest>,
    ) -> Result<Response<pb::RecalibrationAdvice>, Status> {
        rpc!(self, req, advice)
    }

    #[instrument(skip_all, fields(rpc = "RequestRecalibration"))]
    async fn request_recalibration(
        &self,
        req: Request<pb::RequestRecalibrationRequest>,
    ) -> Result<Response<pb::RecalibrationRequest>, Status> {
        rpc!(self, req, request)
    }

    #[instrument(skip_all, fields(rpc = "ListRecalibrationRequests"))]
    async fn list_recalibration_requests(
        &self,
        req: Request<pb::ListRecalibrationRequestsRequest>,
    ) -> Result<Response<pb::ListRecalibrationRequestsResponse>, Status> {
        rpc!(self, req, list_requests)
    }

    #[instrument(skip_all, fields(rpc = "ResolveRecalibrationRequest"))]
    async fn resolve_recalibration_request(
        &self,
        req: Request<pb::ResolveRecalibrationRequestRequest>,
    ) -> Result<Response<pb::RecalibrationRequest>, Status> {
        rpc!(self, req, resolve_request)
    }

    #[instrument(skip_all, fields(rpc = "ReviewCalibration"))]
    async fn review_calibration(
        &self,
        req: Request<pb::ReviewCalibrationRequest>,
    ) -> Result<Response<pb::CalibrationReview>, Status> {
        rpc!(self, req, review)
    }
}
