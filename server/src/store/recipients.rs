//! Recipients: the people calibrations are made for, with the sensors they wear.

use super::db::{self, Conn, Row};

use super::requests::{self, RequestKey};
use super::{
    Page, Store, StoreError, UnixMs, clamp_page_size, into_page, map_constraint, new_id,
    parse_token,
};

/// What a caller supplies to create a recipient (already validated by the api layer).
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct NewRecipient {
    /// The clinic's own identifier; unique across recipients.
    pub(crate) external_code: String,
    pub(crate) display_name: String,
    /// `(name, site)` per sensor, in declaration order.
    pub(crate) sensors: Vec<(String, String)>,
    pub(crate) notes: String,
    /// The clinic it belongs to (`None`: reachable by admins only).
    pub(crate) clinic_id: Option<String>,
}

/// A sensor and where on the body it sits.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct SensorSite {
    pub(crate) name: String,
    pub(crate) site: String,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Recipient {
    pub(crate) id: String,
    pub(crate) external_code: String,
    pub(crate) display_name: String,
    pub(crate) sensors: Vec<SensorSite>,
    pub(crate) notes: String,
    pub(crate) created_at: UnixMs,
    pub(crate) updated_at: UnixMs,
    /// The calibration version served for this recipient, if one was activated.
    pub(crate) active_version: Option<i64>,
    pub(crate) clinic_id: Option<String>,
}

/// The columns [`recipient_from_row`] reads, for `concat!` into static SQL.
macro_rules! recipient_columns {
    () => {
        "seq, id, external_code, display_name, notes, created_at, updated_at, active_version, clinic_id"
    };
}

fn recipient_from_row(row: &Row) -> Result<(i64, Recipient), sqlx::Error> {
    Ok((
        row.try_get("seq")?,
        Recipient {
            id: row.try_get("id")?,
            external_code: row.try_get("external_code")?,
            display_name: row.try_get("display_name")?,
            sensors: Vec::new(),
            notes: row.try_get("notes")?,
            created_at: UnixMs(row.try_get("created_at")?),
            updated_at: UnixMs(row.try_get("updated_at")?),
            active_version: row.try_get("active_version")?,
            clinic_id: row.try_get("clinic_id")?,
        },
    ))
}

async fn load_sensors(conn: &mut Conn, recipient_id: &str) -> Result<Vec<SensorSite>, StoreError> {
    let rows = db::query(
        "SELECT name, site FROM recipient_sensors WHERE recipient_id = ? ORDER BY position",
    )
    .bind(recipient_id)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter()
        .map(|r| {
            Ok(SensorSite {
                name: r.try_get("name")?,
                site: r.try_get("site")?,
            })
        })
        .collect()
}

/// Fetches one recipient with its sensors; composes inside a transaction.
pub(super) async fn fetch_recipient(
    conn: &mut Conn,
    id: &str,
) -> Result<Option<Recipient>, StoreError> {
    let row = db::query(concat!(
        "SELECT ",
        recipient_columns!(),
        " FROM recipients WHERE id = ?"
    ))
    .bind(id)
    .fetch_optional(&mut *conn)
    .await?;
    let Some(row) = row else { return Ok(None) };
    let (_, mut r) = recipient_from_row(&row)?;
    r.sensors = load_sensors(conn, &r.id).await?;
    Ok(Some(r))
}

/// `NotFound` unless the recipient exists (used before writing children, so the
/// caller gets a named error rather than a bare foreign-key failure).
pub(super) async fn require_recipient(conn: &mut Conn, id: &str) -> Result<(), StoreError> {
    let found: Option<i64> = db::query_scalar("SELECT 1 FROM recipients WHERE id = ?")
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    match found {
        Some(_) => Ok(()),
        None => Err(StoreError::not_found("recipient", id)),
    }
}

impl Store {
    /// Creates a recipient. A taken `external_code` is
    /// `AlreadyExists { field: "external_code" }`; repeated sensor names are
    /// `AlreadyExists { field: "sensors" }`. `key` (a request id) is
    /// recorded in the same transaction.
    pub(crate) async fn insert_recipient_keyed(
        &self,
        new: NewRecipient,
        key: Option<&RequestKey>,
    ) -> Result<Recipient, StoreError> {
        let id = new_id();
        let now = UnixMs::now();
        let mut tx = self.begin_write().await?;
        db::query(
            "INSERT INTO recipients \
             (id, external_code, display_name, notes, created_at, updated_at, clinic_id) \
             VALUES (?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(&new.external_code)
        .bind(&new.display_name)
        .bind(&new.notes)
        .bind(now.0)
        .bind(now.0)
        .bind(&new.clinic_id)
        .execute(&mut *tx)
        .await
        .map_err(map_constraint)?;
        for (position, (name, site)) in new.sensors.iter().enumerate() {
            db::query(
                "INSERT INTO recipient_sensors (recipient_id, position, name, site) \
                 VALUES (?, ?, ?, ?)",
            )
            .bind(&id)
            .bind(position as i64)
            .bind(name)
            .bind(site)
            .execute(&mut *tx)
            .await
            .map_err(map_constraint)?;
        }
        requests::record(&mut tx, key, &format!("recipients/{id}")).await?;
        tx.commit().await?;
        Ok(Recipient {
            id,
            external_code: new.external_code,
            display_name: new.display_name,
            sensors: new
                .sensors
                .into_iter()
                .map(|(name, site)| SensorSite { name, site })
                .collect(),
            notes: new.notes,
            created_at: now,
            updated_at: now,
            active_version: None,
            clinic_id: new.clinic_id,
        })
    }

    pub(crate) async fn get_recipient(&self, id: &str) -> Result<Recipient, StoreError> {
        let mut conn = self.pool.acquire().await?;
        fetch_recipient(&mut conn, id)
            .await?
            .ok_or_else(|| StoreError::not_found("recipient", id))
    }

    /// Recipients in creation order, of one clinic when `clinic_id` is
    /// given. Reads run in one transaction so a page and its sensors come
    /// from the same snapshot.
    pub(crate) async fn list_recipients_in(
        &self,
        clinic_id: Option<&str>,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<Recipient>, StoreError> {
        let page_size = clamp_page_size(page_size);
        let after = parse_token::<1>(page_token)?.map_or(0, |[seq]| seq);
        let mut tx = self.pool.begin().await?;
        let rows = db::query(concat!(
            "SELECT ",
            recipient_columns!(),
            " FROM recipients WHERE seq > ? AND (?2 IS NULL OR clinic_id = ?2) ORDER BY seq LIMIT ?3"
        ))
        .bind(after)
        .bind(clinic_id)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&mut *tx)
        .await?;
        let mut items = Vec::with_capacity(rows.len());
        for row in &rows {
            items.push(recipient_from_row(row)?);
        }
        let mut page = into_page(items, page_size, |(seq, _)| vec![*seq]);
        for (_, r) in &mut page.items {
            r.sensors = load_sensors(&mut tx, &r.id).await?;
        }
        tx.commit().await?;
        Ok(Page {
            items: page.items.into_iter().map(|(_, r)| r).collect(),
            next_page_token: page.next_page_token,
        })
    }

    /// Changes the fields given as `Some`; with neither, returns the recipient unchanged.
    pub(crate) async fn update_recipient(
        &self,
        id: &str,
        notes: Option<String>,
        display_name: Option<String>,
    ) -> Result<Recipient, StoreError> {
        if notes.is_none() && display_name.is_none() {
            return self.get_recipient(id).await;
        }
        let mut tx = self.begin_write().await?;
        let changed = db::query(
            "UPDATE recipients SET notes = COALESCE(?, notes), \
             display_name = COALESCE(?, display_name), updated_at = ? WHERE id = ?",
        )
        .bind(notes)
        .bind(display_name)
        .bind(UnixMs::now().0)
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if changed == 0 {
            return Err(StoreError::not_found("recipient", id));
        }
        let r = fetch_recipient(&mut tx, id)
            .await?
            .ok_or_else(|| StoreError::not_found("recipient", id))?;
        super::touch(&mut tx, id).await?;
        tx.commit().await?;
        Ok(r)
    }
}
