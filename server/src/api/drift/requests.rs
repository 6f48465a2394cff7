//! Recalibration requests: the phone app asks (RequestRecalibration), the
//! clinic lists and resolves them; a goniometer upload answers one (in
//! `sessions`).

use tracing::info;
use trunkcal_proto::v1 as pb;

use super::DriftsService;
use crate::api::access::{Action, actor_label};
use crate::api::convert::{
    calibration_name, job_name, page_size, parse_recipient, parse_request, request_name,
    session_name, timestamp,
};
use crate::api::error::ApiError;
use crate::api::idempotency::{Once, request_key};
use crate::api::text_limits::REASON;
use crate::auth::Principal;
use crate::store::{JobState, RecalibrationRequestRecord, TokenScope};

fn request_pb(q: &RecalibrationRequestRecord) -> pb::RecalibrationRequest {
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

impl DriftsService {
    pub(super) async fn request(
        &self,
        p: &Principal,
        mut req: pb::RequestRecalibrationRequest,
    ) -> Result<pb::RecalibrationRequest, ApiError> {
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(p, "RequestRecalibration", &request_id, &req)?;
        let r = parse_recipient("recipient", &req.recipient)?;
        REASON.check("reason", req.reason.trim())?;
        self.state
            .recipient_for(p, &r, Action::Recalibration)
            .await?;
        let requested_by = actor_label(p, "");
        let insert = self.state.store.insert_recalibration_request_keyed(
            &r,
            req.reason.trim(),
            &requested_by,
            key.as_ref(),
        );
        let q = match self.state.once(key.as_ref(), insert).await? {
            Once::Acted(q) => {
                info!(recipient_id = %r, request = %q.id, "recalibration requested");
                q
            }
            Once::Replayed(name) => self.state.replayed_recalibration_request(&name).await?,
        };
        Ok(request_pb(&q))
    }

    pub(super) async fn list_requests(
        &self,
        p: &Principal,
        req: pb::ListRecalibrationRequestsRequest,
    ) -> Result<pb::ListRecalibrationRequestsResponse, ApiError> {
        let (recipient, clinic) = if req.parent.is_empty() {
            match &p.scope {
                TokenScope::Admin => (None, None),
                TokenScope::Clinic(c) => (None, Some(c.clone())),
                TokenScope::Recipient(_) => {
                    return Err(ApiError::PermissionDenied(
                        "a device token may not list recalibration requests".into(),
                    ));
                }
            }
        } else {
            let r = parse_recipient("parent", &req.parent)?;
            self.state.recipient_for(p, &r, Action::Read).await?;
            (Some(r), None)
        };
        let list = format!(
            "ListRecalibrationRequests|{recipient:?}|{clinic:?}|{}",
            req.open_only
        );
        let position = self.state.page_tokens.open(&list, &req.page_token)?;
        let page = self
            .state
            .store
            .list_recalibration_requests(
                recipient.as_deref(),
                clinic.as_deref(),
                req.open_only,
                page_size("page_size", req.page_size)?,
                position.as_deref(),
            )
            .await?;
        Ok(pb::ListRecalibrationRequestsResponse {
            requests: page.items.iter().map(request_pb).collect(),
            next_page_token: self.state.page_tokens.seal(&list, page.next_page_token)?,
        })
    }

    pub(super) async fn resolve_request(
        &self,
        p: &Principal,
        mut req: pb::ResolveRecalibrationRequestRequest,
    ) -> Result<pb::RecalibrationRequest, ApiError> {
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(p, "ResolveRecalibrationRequest", &request_id, &req)?;
        let (r, id) = parse_request("name", &req.name)?;
        REASON.check("resolution", req.resolution.trim())?;
        self.state.recipient_for(p, &r, Action::Write).await?;
        let existing = self.state.store.get_recalibration_request(&id).await?;
        if existing.recipient_id != r {
            return Err(ApiError::NotFound(format!(
                "recalibration request {id} not found"
            )));
        }
        let actor = actor_label(p, "");
        let resolve = self.state.store.resolve_recalibration_request_keyed(
            &id,
            &actor,
            req.resolution.trim(),
            req.activate,
            key.as_ref(),
        );
        let q = match self.state.once(key.as_ref(), resolve).await? {
            Once::Acted(q) => {
                info!(recipient_id = %r, request = %id, activate = req.activate, "recalibration request resolved");
                q
            }
            Once::Replayed(name) => self.state.replayed_recalibration_request(&name).await?,
        };
        Ok(request_pb(&q))
    }
}
