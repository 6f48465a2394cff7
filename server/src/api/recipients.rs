//! RecipientService: the people who wear the sensors.

use tonic::{Request, Response, Status};
use tracing::instrument;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::recipient_service_server::RecipientService;

use super::ApiState;
use super::access::{Action, caller};
use super::convert::{page_size, parse_clinic, parse_recipient, recipient_pb};
use super::error::{ApiError, echo, invalid};
use super::idempotency::{Once, request_key};
use super::text_limits::{NAME, NOTES, SENSOR_NAME};
use crate::store::{NewRecipient, TokenScope};
use trunkcal_engine::session::is_valid_sensor_name;

#[derive(Debug, Clone)]
pub(crate) struct RecipientsService {
    state: ApiState,
}

impl RecipientsService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }
}

#[tonic::async_trait]
impl RecipientService for RecipientsService {
    #[instrument(skip_all, fields(rpc = "CreateRecipient"))]
    async fn create_recipient(
        &self,
        req: Request<pb::CreateRecipientRequest>,
    ) -> Result<Response<pb::Recipient>, Status> {
        let p = caller(&req)?;
        let mut req = req.into_inner();
        let request_id = std::mem::take(&mut req.request_id);
        let key = request_key(&p, "CreateRecipient", &request_id, &req)?;
        let r = req
            .recipient
            .ok_or_else(|| invalid("recipient", "required"))?;
        let requested_clinic = if r.clinic.is_empty() {
            None
        } else {
            Some(parse_clinic("recipient.clinic", &r.clinic)?)
        };
        let clinic_id = match (&p.scope, requested_clinic) {
            (TokenScope::Admin, c) => c,
            (TokenScope::Clinic(own), None) => Some(own.clone()),
            (TokenScope::Clinic(own), Some(c)) if &c == own => Some(c),
            (TokenScope::Clinic(_), Some(_)) => {
                return Err(ApiError::PermissionDenied(
                    "recipient.clinic: a clinician creates recipients in their own clinic only"
                        .into(),
                )
                .into());
            }
            (TokenScope::Recipient(_), _) => {
                return Err(ApiError::PermissionDenied(
                    "a device token cannot create recipients".into(),
                )
                .into());
            }
        };
        let code = r.external_code.trim();
        NAME.check("recipient.external_code", code)?;
        if code.is_empty() {
            return Err(invalid("recipient.external_code", "required").into());
        }
        NAME.check("recipient.display_name", &r.display_name)?;
        NOTES.check("recipient.notes", &r.notes)?;
        if let Some(c) = &clinic_id {
            self.state.store.get_clinic(c).await?;
        }
        if r.sensors.is_empty() {
            return Err(invalid("recipient.sensors", "at least one sensor is required").into());
        }
        let max = self.state.limits.max_sensors_per_recipient;
        if r.sensors.len() > max {
            return Err(ApiError::ResourceExhausted(format!(
                "max_sensors_per_recipient: recipient.sensors has {} sensors, this server \
                 allows at most {max}",
                r.sensors.len()
            ))
            .into());
        }
        for (i, s) in r.sensors.iter().enumerate() {
            let field = format!("recipient.sensors[{i}].name");
            SENSOR_NAME.check(&field, &s.name)?;
            if !is_valid_sensor_name(&s.name) {
                return Err(invalid(
                    &field,
                    format!("{} must match [A-Za-z0-9-]+", echo(&s.name)),
                )
                .into());
            }
            if r.sensors[..i].iter().any(|o| o.name == s.name) {
                return Err(invalid(&field, format!("{} appears twice", echo(&s.name))).into());
            }
            NAME.check(&format!("recipient.sensors[{i}].site"), &s.site)?;
        }
        let new = NewRecipient {
            clinic_id,
            external_code: code.to_string(),
            display_name: r.display_name,
            sensors: r.sensors.into_iter().map(|s| (s.name, s.site)).collect(),
            notes: r.notes,
        };
        let insert = self.state.store.insert_recipient_keyed(new, key.as_ref());
        let created = match self.state.once(key.as_ref(), insert).await? {
            Once::Acted(r) => r,
            Once::Replayed(name) => self.state.replayed_recipient(&name).await?,
        };
        Ok(Response::new(recipient_pb(&created)))
    }

    #[instrument(skip_all, fields(rpc = "GetRecipient"))]
    async fn get_recipient(
        &self,
        req: Request<pb::GetRecipientRequest>,
    ) -> Result<Response<pb::Recipient>, Status> {
        let p = caller(&req)?;
        let id = parse_recipient("name", &req.into_inner().name)?;
        let r = self.state.recipient_for(&p, &id, Action::Read).await?;
        Ok(Response::new(recipient_pb(&r)))
    }

    #[instrument(skip_all, fields(rpc = "ListRecipients"))]
    async fn list_recipients(
        &self,
        req: Request<pb::ListRecipientsRequest>,
    ) -> Result<Response<pb::ListRecipientsResponse>, Status> {
        let p = caller(&req)?;
        let clinic = match &p.scope {
            TokenScope::Admin => None,
            TokenScope::Clinic(c) => Some(c.clone()),
            TokenScope::Recipient(_) => {
                return Err(ApiError::PermissionDenied(
                    "a device token cannot list recipients".into(),
                )
                .into());
            }
        };
        let req = req.into_inner();
        let list = format!("ListRecipients|{}", clinic.as_deref().unwrap_or("*"));
        let position = self.state.page_tokens.open(&list, &req.page_token)?;
        let page = self
            .state
            .store
            .list_recipients_in(
                clinic.as_deref(),
                page_size("page_size", req.page_size)?,
                position.as_deref(),
            )
            .await?;
        Ok(Response::new(pb::ListRecipientsResponse {
            recipients: page.items.iter().map(recipient_pb).collect(),
            next_page_token: self.state.page_tokens.seal(&list, page.next_page_token)?,
        }))
    }

    #[instrument(skip_all, fields(rpc = "UpdateRecipient"))]
    async fn update_recipient(
        &self,
        req: Request<pb::UpdateRecipientRequest>,
    ) -> Result<Response<pb::Recipient>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = req
            .recipient
            .ok_or_else(|| invalid("recipient", "required"))?;
        let id = parse_recipient("recipient.name", &r.name)?;
        self.state.recipient_for(&p, &id, Action::Write).await?;
        let mask = req
            .update_mask
            .ok_or_else(|| invalid("update_mask", "required"))?;
        let (mut notes, mut display_name) = (None, None);
        for path in &mask.paths {
            match path.as_str() {
                "notes" => {
                    NOTES.check("recipient.notes", &r.notes)?;
                    notes = Some(r.notes.clone());
                }
                "display_name" => {
                    NAME.check("recipient.display_name", &r.display_name)?;
                    display_name = Some(r.display_name.clone());
                }
                other => {
                    return Err(invalid(
                        "update_mask",
                        format!(
                            "{} cannot be updated (only notes, display_name)",
                            echo(other)
                        ),
                    )
                    .into());
                }
            }
        }
        let updated = self
            .state
            .store
            .update_recipient(&id, notes, display_name)
            .await?;
        Ok(Response::new(recipient_pb(&updated)))
    }

    #[instrument(skip_all, fields(rpc = "DeleteRecipient"))]
    async fn delete_recipient(
        &self,
        req: Request<pb::DeleteRecipientRequest>,
    ) -> Result<Response<()>, Status> {
        let p = caller(&req)?;
        let id = parse_recipient("name", &req.into_inner().name)?;
        self.state.recipient_for(&p, &id, Action::Delete).await?;
        self.state.store.delete_recipient(&id, &p.actor).await?;
        tracing::info!(recipient_id = %id, actor = %p.actor, "recipient deleted");
        Ok(Response::new(()))
    }
}
