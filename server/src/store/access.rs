//! Clinics, bearer tokens (stored as hashes) and the audit trail, and the
//! audited destructive operations (deleting a recipient).

use super::db::{self, Conn, Row};

use super::{
    Page, Store, StoreError, UnixMs, clamp_page_size, into_page, map_constraint, new_id,
    parse_token,
};

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Clinic {
    pub(crate) id: String,
    pub(crate) display_name: String,
    pub(crate) created_at: UnixMs,
}

/// The three roles of issue 5.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    Admin,
    Clinician,
    Device,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Clinician => "clinician",
            Role::Device => "device",
        }
    }

    pub(crate) fn parse(s: &str) -> Option<Role> {
        match s {
            "admin" => Some(Role::Admin),
            "clinician" => Some(Role::Clinician),
            "device" => Some(Role::Device),
            _ => None,
        }
    }
}

/// What a token may reach; the database's check constraint keeps role and
/// scope consistent, this type keeps them consistent in memory.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum TokenScope {
    Admin,
    Clinic(String),
    Recipient(String),
}

impl TokenScope {
    pub fn role(&self) -> Role {
        match self {
            TokenScope::Admin => Role::Admin,
            TokenScope::Clinic(_) => Role::Clinician,
            TokenScope::Recipient(_) => Role::Device,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NewToken {
    pub scope: TokenScope,
    pub label: String,
    pub expires_at: Option<UnixMs>,
    /// Who created it (an actor string, e.g. `token:ID` or `cli`).
    pub created_by: String,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TokenRecord {
    pub id: String,
    pub scope: TokenScope,
    pub label: String,
    pub created_at: UnixMs,
    pub created_by: String,
    pub expires_at: Option<UnixMs>,
    pub revoked_at: Option<UnixMs>,
}

impl TokenRecord {
    /// Neither revoked nor expired at `now`.
    pub(crate) fn is_valid_at(&self, now: UnixMs) -> bool {
        self.revoked_at.is_none() && self.expires_at.is_none_or(|e| now < e)
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct AuditEvent {
    pub(crate) at: UnixMs,
    pub(crate) actor: String,
    pub(crate) action: String,
    pub(crate) target: String,
    pub(crate) detail: String,
}

macro_rules! token_columns {
    () => {
        "seq, id, role, clinic_id, recipient_id, label, created_at, created_by, expires_at, revoked_at"
    };
}

fn token_from_row(row: &Row) -> Result<(i64, TokenRecord), StoreError> {
    let role: String = row.try_get("role")?;
    let clinic: Option<String> = row.try_get("clinic_id")?;
    let recipient: Option<String> = row.try_get("recipient_id")?;
    let scope = match (Role::parse(&role), clinic, recipient) {
        (Some(Role::Admin), None, None) => TokenScope::Admin,
        (Some(Role::Clinician), Some(c), None) => TokenScope::Clinic(c),
        (Some(Role::Device), None, Some(r)) => TokenScope::Recipient(r),
        _ => return Err(StoreError::corrupt(format!("token row with role {role:?}"))),
    };
    Ok((
        row.try_get("seq")?,
        TokenRecord {
            id: row.try_get("id")?,
            scope,
            label: row.try_get("label")?,
            created_at: UnixMs(row.try_get("created_at")?),
            created_by: row.try_get("created_by")?,
            expires_at: row.try_get::<Option<i64>, _>("expires_at")?.map(UnixMs),
            revoked_at: row.try_get::<Option<i64>, _>("revoked_at")?.map(UnixMs),
        },
    ))
}

/// Appends an audit row inside the caller's transaction, so the action and
/// its record commit together or not at all.
pub(super) async fn audit(
    conn: &mut Conn,
    actor: &str,
    action: &str,
    target: &str,
    detail: &str,
) -> Result<(), StoreError> {
    db::query(
        "INSERT INTO audit_events (at, actor, action, target, detail) VALUES (?, ?, ?, ?, ?)",
    )
    .bind(UnixMs::now().0)
    .bind(actor)
    .bind(action)
    .bind(target)
    .bind(detail)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

impl Store {
    pub(crate) async fn insert_clinic(
        &self,
        display_name: &str,
        actor: &str,
    ) -> Result<Clinic, StoreError> {
        let clinic = Clinic {
            id: new_id(),
            display_name: display_name.to_string(),
            created_at: UnixMs::now(),
        };
        let mut tx = self.begin_write().await?;
        db::query("INSERT INTO clinics (id, display_name, created_at) VALUES (?, ?, ?)")
            .bind(&clinic.id)
            .bind(&clinic.display_name)
            .bind(clinic.created_at.0)
            .execute(&mut *tx)
            .await
            .map_err(map_constraint)?;
        audit(
            &mut tx,
            actor,
            "create_clinic",
            &format!("clinics/{}", clinic.id),
            display_name,
        )
        .await?;
        tx.commit().await?;
        Ok(clinic)
    }

    pub(crate) async fn get_clinic(&self, id: &str) -> Result<Clinic, StoreError> {
        let row = db::query("SELECT id, display_name, created_at FROM clinics WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("clinic", id))?;
        Ok(Clinic {
            id: row.try_get("id")?,
            display_name: row.try_get("display_name")?,
            created_at: UnixMs(row.try_get("created_at")?),
        })
    }

    /// The id of the clinic `which` names: `clinics/{id}`, a bare id or
    /// its display name (unique), so an operator can name it as people do.
    pub async fn find_clinic_id(&self, which: &str) -> Result<String, StoreError> {
        let id = which.strip_prefix("clinics/").unwrap_or(which);
        let found: Option<String> = db::query_scalar(
            "SELECT id FROM clinics WHERE id = ? OR display_name = ? ORDER BY id = ? DESC LIMIT 1",
        )
        .bind(id)
        .bind(which)
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        found.ok_or_else(|| StoreError::not_found("clinic", which))
    }

    pub(crate) async fn list_clinics(
        &self,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<Clinic>, StoreError> {
        let page_size = clamp_page_size(page_size);
        let after = parse_token::<1>(page_token)?.map_or(0, |[seq]| seq);
        let rows = db::query(
            "SELECT seq, id, display_name, created_at FROM clinics WHERE seq > ? ORDER BY seq LIMIT ?",
        )
        .bind(after)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&self.pool)
        .await?;
        let items = rows
            .iter()
            .map(|r| {
                Ok((
                    r.try_get::<i64, _>("seq")?,
                    Clinic {
                        id: r.try_get("id")?,
                        display_name: r.try_get("display_name")?,
                        created_at: UnixMs(r.try_get("created_at")?),
                    },
                ))
            })
            .collect::<Result<Vec<_>, sqlx::Error>>()?;
        let page = into_page(items, page_size, |(seq, _)| vec![*seq]);
        Ok(Page {
            items: page.items.into_iter().map(|(_, c)| c).collect(),
            next_page_token: page.next_page_token,
        })
    }

    /// Stores a token by the SHA-256 of its secret; audited. A clinic or
    /// recipient scope that does not exist is `NotFound`.
    pub async fn insert_token(
        &self,
        new: NewToken,
        secret_sha256: &[u8; 32],
    ) -> Result<TokenRecord, StoreError> {
        let id = new_id();
        let now = UnixMs::now();
        let mut tx = self.begin_write().await?;
        let (clinic, recipient) = match &new.scope {
            TokenScope::Admin => (None, None),
            TokenScope::Clinic(c) => (Some(c.as_str()), None),
            TokenScope::Recipient(r) => (None, Some(r.as_str())),
        };
        if let Some(c) = clinic {
            let found: Option<i64> = db::query_scalar("SELECT 1 FROM clinics WHERE id = ?")
                .bind(c)
                .fetch_optional(&mut *tx)
                .await?;
            found.ok_or_else(|| StoreError::not_found("clinic", c))?;
        }
        if let Some(r) = recipient {
            super::recipients::require_recipient(&mut tx, r).await?;
        }
        db::query(
            "INSERT INTO tokens (id, secret_sha256, role, clinic_id, recipient_id, label, \
             created_at, created_by, expires_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(&secret_sha256[..])
        .bind(new.scope.role().as_str())
        .bind(clinic)
        .bind(recipient)
        .bind(&new.label)
        .bind(now.0)
        .bind(&new.created_by)
        .bind(new.expires_at.map(|e| e.0))
        .execute(&mut *tx)
        .await
        .map_err(map_constraint)?;
        audit(
            &mut tx,
            &new.created_by,
            "create_token",
            &format!("tokens/{id}"),
            &format!("role={} label={}", new.scope.role().as_str(), new.label),
        )
        .await?;
        tx.commit().await?;
        Ok(TokenRecord {
            id,
            scope: new.scope,
            label: new.label,
            created_at: now,
            created_by: new.created_by,
            expires_at: new.expires_at,
            revoked_at: None,
        })
    }

    /// The token whose secret hashes to `secret_sha256`, valid or not.
    pub(crate) async fn find_token(
        &self,
        secret_sha256: &[u8; 32],
    ) -> Result<Option<TokenRecord>, StoreError> {
        let row = db::query(concat!(
            "SELECT ",
            token_columns!(),
            " FROM tokens WHERE secret_sha256 = ?"
        ))
        .bind(&secret_sha256[..])
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| token_from_row(&r).map(|(_, t)| t)).transpose()
    }

    /// Revokes a token, audited. Idempotent: revoking a revoked token keeps
    /// the first time and writes no second audit event (nothing happened).
    pub(crate) async fn revoke_token(
        &self,
        id: &str,
        actor: &str,
    ) -> Result<TokenRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        let revoked =
            db::query("UPDATE tokens SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL")
                .bind(UnixMs::now().0)
                .bind(id)
                .execute(&mut *tx)
                .await?
                .rows_affected();
        if revoked == 1 {
            audit(&mut tx, actor, "revoke_token", &format!("tokens/{id}"), "").await?;
        }
        let row = db::query(concat!(
            "SELECT ",
            token_columns!(),
            " FROM tokens WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or_else(|| StoreError::not_found("token", id))?;
        tx.commit().await?;
        Ok(token_from_row(&row)?.1)
    }

    pub(crate) async fn list_tokens(
        &self,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<TokenRecord>, StoreError> {
        let page_size = clamp_page_size(page_size);
        let after = parse_token::<1>(page_token)?.map_or(0, |[seq]| seq);
        let rows = db::query(concat!(
            "SELECT ",
            token_columns!(),
            " FROM tokens WHERE seq > ? ORDER BY seq LIMIT ?"
        ))
        .bind(after)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&self.pool)
        .await?;
        let items = rows
            .iter()
            .map(token_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let page = into_page(items, page_size, |(seq, _)| vec![*seq]);
        Ok(Page {
            items: page.items.into_iter().map(|(_, t)| t).collect(),
            next_page_token: page.next_page_token,
        })
    }

    /// The audit trail, oldest first.
    pub(crate) async fn list_audit_events(
        &self,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<AuditEvent>, StoreError> {
        let page_size = clamp_page_size(page_size);
        let after = parse_token::<1>(page_token)?.map_or(0, |[seq]| seq);
        let rows = db::query(
            "SELECT seq, at, actor, action, target, detail FROM audit_events \
             WHERE seq > ? ORDER BY seq LIMIT ?",
        )
        .bind(after)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&self.pool)
        .await?;
        let items = rows
            .iter()
            .map(|r| {
                Ok((
                    r.try_get::<i64, _>("seq")?,
                    AuditEvent {
                        at: UnixMs(r.try_get("at")?),
                        actor: r.try_get("actor")?,
                        action: r.try_get("action")?,
                        target: r.try_get("target")?,
                        detail: r.try_get("detail")?,
                    },
                ))
            })
            .collect::<Result<Vec<_>, sqlx::Error>>()?;
        let page = into_page(items, page_size, |(seq, _)| vec![*seq]);
        Ok(Page {
            items: page.items.into_iter().map(|(_, e)| e).collect(),
            next_page_token: page.next_page_token,
        })
    }

    /// Deletes a recipient with its sessions, frames, jobs, calibrations,
    /// activations and device tokens in one transaction; audited in it.
    pub(crate) async fn delete_recipient(&self, id: &str, actor: &str) -> Result<(), StoreError> {
        let mut tx = self.begin_write().await?;
        super::recipients::require_recipient(&mut tx, id).await?;
        // The active-version reference points into calibrations, which the
        // cascade is about to remove: clear it first.
        db::query("UPDATE recipients SET active_version = NULL WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        db::query("DELETE FROM jobs WHERE recipient_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        db::query("DELETE FROM recipients WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        audit(
            &mut tx,
            actor,
            "delete_recipient",
            &format!("recipients/{id}"),
            "",
        )
        .await?;
        super::touch(&mut tx, id).await?;
        tx.commit().await?;
        Ok(())
    }
}
