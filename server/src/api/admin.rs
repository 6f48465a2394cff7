//! Clinics, tokens and the audit trail: admin only.

use std::time::Duration;

use tonic::{Request, Response, Status};
use tracing::{info, instrument};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::admin_service_server::AdminService;

use super::ApiState;
use super::access::{caller, require_admin};
use super::convert::{
    clinic_name, page_size, parse_clinic, parse_recipient, parse_token_name, recipient_name,
    timestamp, token_name,
};
use super::error::invalid;
use super::text_limits::NAME;
use crate::auth::{generate_secret, hash_secret};
use crate::store::{Clinic, NewToken, TokenRecord, TokenScope, UnixMs};

#[derive(Debug, Clone)]
pub(crate) struct AdminsService {
    state: ApiState,
}

impl AdminsService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }
}

fn clinic_pb(c: &Clinic) -> pb::Clinic {
    pb::Clinic {
        name: clinic_name(&c.id),
        display_name: c.display_name.clone(),
        create_time: Some(timestamp(c.created_at)),
    }
}

pub(crate) fn token_pb(t: &TokenRecord) -> pb::Token {
    let (role, clinic, recipient) = match &t.scope {
        TokenScope::Admin => (pb::Role::Admin, String::new(), String::new()),
        TokenScope::Clinic(c) => (pb::Role::Clinician, clinic_name(c), String::new()),
        TokenScope::Recipient(r) => (pb::Role::Device, String::new(), recipient_name(r)),
    };
    pb::Token {
        name: token_name(&t.id),
        role: role as i32,
        clinic,
        recipient,
        label: t.label.clone(),
        create_time: Some(timestamp(t.created_at)),
        created_by: t.created_by.clone(),
        expire_time: t.expires_at.map(timestamp),
        revoke_time: t.revoked_at.map(timestamp),
    }
}

/// The longest lifetime a token may be given: ten years.
const MAX_TTL_SECONDS: i64 = 10 * 365 * 24 * 3600;

#[tonic::async_trait]
impl AdminService for AdminsService {
    #[instrument(skip_all, fields(rpc = "CreateClinic"))]
    async fn create_clinic(
        &self,
        req: Request<pb::CreateClinicRequest>,
    ) -> Result<Response<pb::Clinic>, Status> {
        let p = caller(&req)?;
        require_admin(&p)?;
        let c = req
            .into_inner()
            .clinic
            .ok_or_else(|| invalid("clinic", "required"))?;
        let name = c.display_name.trim();
        NAME.check("clinic.display_name", name)?;
        if name.is_empty() {
            return Err(invalid("clinic.display_name", "required").into());
        }
        let clinic = self.state.store.insert_clinic(name, &p.actor).await?;
        Ok(Response::new(clinic_pb(&clinic)))
    }

    #[instrument(skip_all, fields(rpc = "ListClinics"))]
    async fn list_clinics(
        &self,
        req: Request<pb::ListClinicsRequest>,
    ) -> Result<Response<pb::ListClinicsResponse>, Status> {
        let p = caller(&req)?;
        require_admin(&p)?;
        let req = req.into_inner();
        const LIST: &str = "ListClinics";
        let position = self.state.page_tokens.open(LIST, &req.page_token)?;
        let page = self
            .state
            .store
            .list_clinics(page_size("page_size", req.page_size)?, position.as_deref())
            .await?;
        Ok(Response::new(pb::ListClinicsResponse {
            clinics: page.items.iter().map(clinic_pb).collect(),
            next_page_token: self.state.page_tokens.seal(LIST, page.next_page_token)?,
        }))
    }

    #[instrument(skip_all, fields(rpc = "CreateToken"))]
    async fn create_token(
        &self,
        req: Request<pb::CreateTokenRequest>,
    ) -> Result<Response<pb::CreateTokenResponse>, Status> {
        let p = caller(&req)?;
        require_admin(&p)?;
        let req = req.into_inner();
        NAME.check("label", req.label.trim())?;
        let scope = match pb::Role::try_from(req.role) {
            Ok(pb::Role::Admin) => TokenScope::Admin,
            Ok(pb::Role::Clinician) => {
                TokenScope::Clinic(parse_clinic("clinic", &req.clinic).map_err(|_| {
                    invalid("clinic", "a clinician token needs clinic (clinics/{id})")
                })?)
            }
            Ok(pb::Role::Device) => TokenScope::Recipient(
                parse_recipient("recipient", &req.recipient).map_err(|_| {
                    invalid(
                        "recipient",
                        "a device token needs recipient (recipients/{id})",
                    )
                })?,
            ),
            _ => return Err(invalid("role", "admin, clinician or device").into()),
        };
        if !(0..=MAX_TTL_SECONDS).contains(&req.ttl_seconds) {
            return Err(invalid(
                "ttl_seconds",
                format!("0 (no expiry) to {MAX_TTL_SECONDS} seconds"),
            )
            .into());
        }
        let expires_at = (req.ttl_seconds > 0)
            .then(|| UnixMs::now().plus(Duration::from_secs(req.ttl_seconds as u64)));
        let secret = generate_secret();
        let token = self
            .state
            .store
            .insert_token(
                NewToken {
                    scope,
                    label: req.label.trim().to_string(),
                    expires_at,
                    created_by: p.actor.clone(),
                },
                &hash_secret(&secret),
            )
            .await?;
        info!(token = %token.id, role = token.scope.role().as_str(), "token created");
        Ok(Response::new(pb::CreateTokenResponse {
            token: Some(token_pb(&token)),
            secret,
        }))
    }

    #[instrument(skip_all, fields(rpc = "ListTokens"))]
    async fn list_tokens(
        &self,
        req: Request<pb::ListTokensRequest>,
    ) -> Result<Response<pb::ListTokensResponse>, Status> {
        let p = caller(&req)?;
        require_admin(&p)?;
        let req = req.into_inner();
        const LIST: &str = "ListTokens";
        let position = self.state.page_tokens.open(LIST, &req.page_token)?;
        let page = self
            .state
            .store
            .list_tokens(page_size("page_size", req.page_size)?, position.as_deref())
            .await?;
        Ok(Response::new(pb::ListTokensResponse {
            tokens: page.items.iter().map(token_pb).collect(),
            next_page_token: self.state.page_tokens.seal(LIST, page.next_page_token)?,
        }))
    }

    #[instrument(skip_all, fields(rpc = "RevokeToken"))]
    async fn revoke_token(
        &self,
        req: Request<pb::RevokeTokenRequest>,
    ) -> Result<Response<pb::Token>, Status> {
        let p = caller(&req)?;
        require_admin(&p)?;
        let id = parse_token_name("name", &req.into_inner().name)?;
        let t = self.state.store.revoke_token(&id, &p.actor).await?;
        info!(token = %t.id, "token revoked");
        Ok(Response::new(token_pb(&t)))
    }

    #[instrument(skip_all, fields(rpc = "ListAuditEvents"))]
    async fn list_audit_events(
        &self,
        req: Request<pb::ListAuditEventsRequest>,
    ) -> Result<Response<pb::ListAuditEventsResponse>, Status> {
        let p = caller(&req)?;
        require_admin(&p)?;
        let req = req.into_inner();
        const LIST: &str = "ListAuditEvents";
        let position = self.state.page_tokens.open(LIST, &req.page_token)?;
        let page = self
            .state
            .store
            .list_audit_events(page_size("page_size", req.page_size)?, position.as_deref())
            .await?;
        Ok(Response::new(pb::ListAuditEventsResponse {
            events: page
                .items
                .iter()
                .map(|e| pb::AuditEvent {
                    time: Some(timestamp(e.at)),
                    actor: e.actor.clone(),
                    action: e.action.clone(),
                    target: e.target.clone(),
                    detail: e.detail.clone(),
                })
                .collect(),
            next_page_token: self.state.page_tokens.seal(LIST, page.next_page_token)?,
        }))
    }
}
