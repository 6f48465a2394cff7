//! AdminService: clinics, bearer tokens and the audit trail (admin tokens
//! only). Clinics are found by their display name as well as their name,
//! since people know a clinic as "north", not by its id.

use super::client::{Client, all_pages};
use crate::error::{ClientError, Result};
use crate::pb;

/// What a new token may reach.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TokenScopeSpec {
    Admin,
    /// `clinics/{id}`.
    Clinic(String),
    /// `recipients/{id}`.
    Recipient(String),
}

impl Client {
    /// Creates a clinic; display names are unique.
    pub async fn create_clinic(&self, display_name: &str) -> Result<pb::Clinic> {
        let req = pb::CreateClinicRequest {
            clinic: Some(pb::Clinic {
                display_name: display_name.to_string(),
                ..Default::default()
            }),
        };
        Ok(self.admin.clone().create_clinic(req).await?.into_inner())
    }

    /// Every clinic (all pages).
    pub async fn list_clinics(&self) -> Result<Vec<pb::Clinic>> {
        all_pages(|page_token| {
            let mut client = self.admin.clone();
            let req = pb::ListClinicsRequest {
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_clinics(req).await?.into_inner();
                Ok((resp.clinics, resp.next_page_token))
            }
        })
        .await
    }

    /// The clinic `which` names: `clinics/{id}`, a bare id or a display
    /// name. Unknown: `ClientError::Invalid` naming what was looked for.
    pub async fn find_clinic(&self, which: &str) -> Result<pb::Clinic> {
        let clinics = self.list_clinics().await?;
        let id = which.strip_prefix("clinics/").unwrap_or(which);
        clinics
            .iter()
            .find(|c| c.name.strip_prefix("clinics/") == Some(id))
            .or_else(|| clinics.iter().find(|c| c.display_name == which))
            .cloned()
            .ok_or_else(|| {
                ClientError::Invalid(format!(
                    "clinic {which:?} not found (give its name or clinics/ID; `trunkcal clinics list` shows them)"
                ))
            })
    }

    /// Creates a token; the response carries the secret, shown once.
    pub async fn create_token(
        &self,
        scope: TokenScopeSpec,
        label: &str,
        ttl_seconds: i64,
    ) -> Result<pb::CreateTokenResponse> {
        let (role, clinic, recipient) = match scope {
            TokenScopeSpec::Admin => (pb::Role::Admin, String::new(), String::new()),
            TokenScopeSpec::Clinic(c) => (pb::Role::Clinician, c, String::new()),
            TokenScopeSpec::Recipient(r) => (pb::Role::Device, String::new(), r),
        };
        let req = pb::CreateTokenRequest {
            role: role as i32,
            clinic,
            recipient,
            label: label.to_string(),
            ttl_seconds,
        };
        Ok(self.admin.clone().create_token(req).await?.into_inner())
    }

    /// Every token (all pages; secrets are never listed).
    pub async fn list_tokens(&self) -> Result<Vec<pb::Token>> {
        all_pages(|page_token| {
            let mut client = self.admin.clone();
            let req = pb::ListTokensRequest {
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_tokens(req).await?.into_inner();
                Ok((resp.tokens, resp.next_page_token))
            }
        })
        .await
    }

    /// `name`: `tokens/{id}` or the bare id.
    pub async fn revoke_token(&self, name: &str) -> Result<pb::Token> {
        let name = if name.starts_with("tokens/") {
            name.to_string()
        } else {
            format!("tokens/{name}")
        };
        Ok(self
            .admin
            .clone()
            .revoke_token(pb::RevokeTokenRequest { name })
            .await?
            .into_inner())
    }

    /// Every audit event (all pages), in the server's order.
    pub async fn list_audit_events(&self) -> Result<Vec<pb::AuditEvent>> {
        all_pages(|page_token| {
            let mut client = self.admin.clone();
            let req = pb::ListAuditEventsRequest {
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_audit_events(req).await?.into_inner();
                Ok((resp.events, resp.next_page_token))
            }
        })
        .await
    }
}
