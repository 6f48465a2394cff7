//! RecipientService: the people wearing sensors.

use super::client::{Client, all_pages};
use crate::error::{ClientError, Result};
use crate::names::recipient_name;
use crate::pb;

/// A recipient to create.
#[derive(Clone, Debug, Default)]
pub struct NewRecipient {
    pub external_code: String,
    pub display_name: String,
    /// (name, site) in order.
    pub sensors: Vec<(String, String)>,
    pub notes: String,
    /// `clinics/{id}`, or empty: an admin's recipient may belong to no
    /// clinic; a clinician's always belongs to the clinician's.
    pub clinic: String,
}

impl Client {
    /// Creates a recipient, once: retried on UNAVAILABLE with one request id.
    pub async fn create_recipient(&self, r: NewRecipient) -> Result<pb::Recipient> {
        let req = pb::CreateRecipientRequest {
            recipient: Some(pb::Recipient {
                external_code: r.external_code,
                display_name: r.display_name,
                sensors: r
                    .sensors
                    .into_iter()
                    .map(|(name, site)| pb::Sensor { name, site })
                    .collect(),
                notes: r.notes,
                clinic: r.clinic,
                ..Default::default()
            }),
            request_id: String::new(),
        };
        self.once(|request_id| {
            let mut client = self.recipients.clone();
            let req = pb::CreateRecipientRequest {
                request_id,
                ..req.clone()
            };
            async move { Ok(client.create_recipient(req).await?.into_inner()) }
        })
        .await
    }

    /// `name`: `recipients/{id}` or the bare id.
    pub async fn get_recipient(&self, name: &str) -> Result<pb::Recipient> {
        let req = pb::GetRecipientRequest {
            name: recipient_name(name),
        };
        Ok(self
            .recipients
            .clone()
            .get_recipient(req)
            .await?
            .into_inner())
    }

    /// The recipient `which` names: `recipients/{id}`, a bare id, or the
    /// clinic's code for the person (`SCI-003`), looked up among the
    /// recipients the caller may see. A code two clinics share (an admin
    /// sees both) is refused as ambiguous rather than guessed.
    pub async fn find_recipient(&self, which: &str) -> Result<pb::Recipient> {
        if which.starts_with("recipients/") || is_id(which) {
            return self.get_recipient(which).await;
        }
        let found: Vec<pb::Recipient> = self
            .list_recipients()
            .await?
            .into_iter()
            .filter(|r| r.external_code == which)
            .collect();
        match found.len() {
            1 => Ok(found.into_iter().next().expect("one")),
            0 => Err(ClientError::Invalid(format!(
                "recipient {which:?} not found (give its code, ID or recipients/ID; \
                 `trunkcal recipients list` shows them)"
            ))),
            n => Err(ClientError::Invalid(format!(
                "recipient code {which:?} is used by {n} recipients (in different clinics): \
                 give recipients/ID"
            ))),
        }
    }

    /// The name (`recipients/{id}`) of the recipient `which` names, as
    /// [`Client::find_recipient`] reads it, but without a call when `which`
    /// already is an ID or a full name (the server then answers for it).
    pub async fn recipient_ref(&self, which: &str) -> Result<String> {
        if which.starts_with("recipients/") || is_id(which) {
            return Ok(recipient_name(which));
        }
        Ok(self.find_recipient(which).await?.name)
    }

    /// Every recipient (all pages).
    pub async fn list_recipients(&self) -> Result<Vec<pb::Recipient>> {
        all_pages(|page_token| {
            let mut client = self.recipients.clone();
            let req = pb::ListRecipientsRequest {
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_recipients(req).await?.into_inner();
                Ok((resp.recipients, resp.next_page_token))
            }
        })
        .await
    }

    /// Updates the fields given (`None` leaves a field alone).
    pub async fn update_recipient(
        &self,
        name: &str,
        display_name: Option<String>,
        notes: Option<String>,
    ) -> Result<pb::Recipient> {
        let mut paths = Vec::new();
        if display_name.is_some() {
            paths.push("display_name".to_string());
        }
        if notes.is_some() {
            paths.push("notes".to_string());
        }
        let req = pb::UpdateRecipientRequest {
            recipient: Some(pb::Recipient {
                name: recipient_name(name),
                display_name: display_name.unwrap_or_default(),
                notes: notes.unwrap_or_default(),
                ..Default::default()
            }),
            update_mask: Some(prost_types::FieldMask { paths }),
        };
        Ok(self
            .recipients
            .clone()
            .update_recipient(req)
            .await?
            .into_inner())
    }
}

/// A server-made id: 32 lowercase hex digits (a UUID without dashes), which
/// no clinic code is expected to look like.
fn is_id(s: &str) -> bool {
    s.len() == 32
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}
