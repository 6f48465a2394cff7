//! Calibrations: immutable, numbered 1, 2, 3, … per recipient, one per
//! successful job. Which one is served is `recipients.active_version`; every
//! activation is also logged in `calibration_activations`.

use super::db::{self, Conn, Row};

use super::recipients::require_recipient;
use super::{
    Page, Store, StoreError, UnixMs, clamp_page_size, into_page, map_constraint, parse_token,
};

/// A calibration to store; the version is assigned by the store.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct NewCalibration {
    pub(crate) recipient_id: String,
    /// The job that produced it (at most one calibration per job).
    pub(crate) job_id: String,
    pub(crate) spec_json: String,
    pub(crate) document_json: String,
    pub(crate) default_fusion: String,
    pub(crate) training_metrics_json: String,
    pub(crate) test_metrics_json: Option<String>,
    pub(crate) warnings_json: String,
}

/// One activation: when a version was made the served one, and by whom.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct ActivationRecord {
    pub(crate) activated_at: UnixMs,
    pub(crate) actor: String,
    /// Why (`ActivateCalibrationRequest.reason`); empty when none was given.
    pub(crate) reason: String,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct CalibrationRecord {
    pub(crate) recipient_id: String,
    pub(crate) version: i64,
    pub(crate) job_id: String,
    pub(crate) spec_json: String,
    pub(crate) document_json: String,
    pub(crate) default_fusion: String,
    pub(crate) training_metrics_json: String,
    pub(crate) test_metrics_json: Option<String>,
    pub(crate) warnings_json: String,
    pub(crate) created_at: UnixMs,
    /// Whether this is the recipient's active version right now.
    pub(crate) active: bool,
    /// Every time this version was activated, oldest first.
    pub(crate) activations: Vec<ActivationRecord>,
}

macro_rules! calibration_select {
    () => {
        "SELECT c.recipient_id, c.version, c.job_id, c.spec_json, c.document_json, \
         c.default_fusion, c.training_metrics_json, c.test_metrics_json, c.warnings_json, \
         c.created_at, (r.active_version IS NOT DISTINCT FROM c.version) AS active \
         FROM calibrations c JOIN recipients r ON r.id = c.recipient_id "
    };
}

fn calibration_from_row(row: &Row) -> Result<CalibrationRecord, sqlx::Error> {
    Ok(CalibrationRecord {
        recipient_id: row.try_get("recipient_id")?,
        version: row.try_get("version")?,
        job_id: row.try_get("job_id")?,
        spec_json: row.try_get("spec_json")?,
        document_json: row.try_get("document_json")?,
        default_fusion: row.try_get("default_fusion")?,
        training_metrics_json: row.try_get("training_metrics_json")?,
        test_metrics_json: row.try_get("test_metrics_json")?,
        warnings_json: row.try_get("warnings_json")?,
        created_at: UnixMs(row.try_get("created_at")?),
        active: row.try_get("active")?,
        activations: Vec::new(),
    })
}

fn calibration_id(recipient_id: &str, version: i64) -> String {
    format!("{recipient_id} version {version}")
}

/// A calibration carries its whole document (59 KB for 16 sensors), so its
/// pages are smaller than other listings': 50 of the largest stay under
/// 8 MB, half the default message limit (`api::text_limits`).
pub(crate) const MAX_CALIBRATION_PAGE_SIZE: u32 = 50;

/// The activations a calibration record carries: the newest this many, so
/// a version re-activated without end cannot grow every read of it past
/// the message limit (the audit trail keeps them all). 20, not more: each
/// carries its reason, up to 2000 bytes (`api::text_limits`).
pub(crate) const MAX_ACTIVATIONS_SHOWN: i64 = 20;

async fn load_activations(conn: &mut Conn, c: &mut CalibrationRecord) -> Result<(), StoreError> {
    let rows = db::query(
        "SELECT activated_at, actor, reason FROM calibration_activations \
         WHERE recipient_id = ? AND version = ? ORDER BY seq DESC LIMIT ?",
    )
    .bind(&c.recipient_id)
    .bind(c.version)
    .bind(MAX_ACTIVATIONS_SHOWN)
    .fetch_all(&mut *conn)
    .await?;
    c.activations = rows
        .iter()
        .rev()
        .map(|r| {
            Ok(ActivationRecord {
                activated_at: UnixMs(r.try_get("activated_at")?),
                actor: r.try_get("actor")?,
                reason: r.try_get("reason")?,
            })
        })
        .collect::<Result<_, sqlx::Error>>()?;
    Ok(())
}

pub(super) async fn fetch_calibration(
    conn: &mut Conn,
    recipient_id: &str,
    version: i64,
) -> Result<Option<CalibrationRecord>, StoreError> {
    let row = db::query(concat!(
        calibration_select!(),
        "WHERE c.recipient_id = ? AND c.version = ?"
    ))
    .bind(recipient_id)
    .bind(version)
    .fetch_optional(&mut *conn)
    .await?;
    let Some(row) = row else { return Ok(None) };
    let mut c = calibration_from_row(&row)?;
    load_activations(conn, &mut c).await?;
    Ok(Some(c))
}

/// Inserts `new` as the recipient's next version. Must run inside a
/// `BEGIN IMMEDIATE` transaction: the write lock is what makes
/// `MAX(version) + 1` race-free.
pub(super) async fn insert_calibration(
    conn: &mut Conn,
    new: &NewCalibration,
) -> Result<CalibrationRecord, StoreError> {
    let version: i64 = db::query_scalar(
        "SELECT COALESCE(MAX(version), 0) + 1 FROM calibrations WHERE recipient_id = ?",
    )
    .bind(&new.recipient_id)
    .fetch_one(&mut *conn)
    .await?;
    let now = UnixMs::now();
    db::query(
        "INSERT INTO calibrations (recipient_id, version, job_id, spec_json, document_json, \
         default_fusion, training_metrics_json, test_metrics_json, warnings_json, created_at) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&new.recipient_id)
    .bind(version)
    .bind(&new.job_id)
    .bind(&new.spec_json)
    .bind(&new.document_json)
    .bind(&new.default_fusion)
    .bind(&new.training_metrics_json)
    .bind(&new.test_metrics_json)
    .bind(&new.warnings_json)
    .bind(now.0)
    .execute(&mut *conn)
    .await
    .map_err(map_constraint)?;
    fetch_calibration(conn, &new.recipient_id, version)
        .await?
        .ok_or_else(|| {
            StoreError::not_found("calibration", calibration_id(&new.recipient_id, version))
        })
}

impl Store {
    /// A recipient's calibrations, newest version first. `NotFound` for an unknown recipient.
    pub(crate) async fn list_calibrations(
        &self,
        recipient_id: &str,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<CalibrationRecord>, StoreError> {
        let page_size = clamp_page_size(page_size).min(MAX_CALIBRATION_PAGE_SIZE);
        let before = parse_token::<1>(page_token)?.map_or(i64::MAX, |[v]| v);
        let mut tx = self.pool.begin().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let rows = db::query(concat!(
            calibration_select!(),
            "WHERE c.recipient_id = ? AND c.version < ? ORDER BY c.version DESC LIMIT ?"
        ))
        .bind(recipient_id)
        .bind(before)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&mut *tx)
        .await?;
        let items = rows
            .iter()
            .map(calibration_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let mut page = into_page(items, page_size, |c| vec![c.version]);
        for c in &mut page.items {
            load_activations(&mut tx, c).await?;
        }
        tx.commit().await?;
        Ok(page)
    }

    /// A recipient's calibrations for a history view: oldest version first,
    /// `created_after` inclusive and `created_before` exclusive.
    pub(crate) async fn list_calibration_history(
        &self,
        recipient_id: &str,
        created_after: Option<UnixMs>,
        created_before: Option<UnixMs>,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<CalibrationRecord>, StoreError> {
        let page_size = clamp_page_size(page_size).min(MAX_CALIBRATION_PAGE_SIZE);
        let after_version = parse_token::<1>(page_token)?.map_or(0, |[v]| v);
        let mut tx = self.pool.begin().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let rows = db::query(concat!(
            calibration_select!(),
            "WHERE c.recipient_id = ?1 AND c.version > ?2 \
             AND (?3 IS NULL OR c.created_at >= ?3) AND (?4 IS NULL OR c.created_at < ?4) \
             ORDER BY c.version LIMIT ?5"
        ))
        .bind(recipient_id)
        .bind(after_version)
        .bind(created_after.map(|t| t.0))
        .bind(created_before.map(|t| t.0))
        .bind(i64::from(page_size) + 1)
        .fetch_all(&mut *tx)
        .await?;
        let items = rows
            .iter()
            .map(calibration_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let mut page = into_page(items, page_size, |c| vec![c.version]);
        for c in &mut page.items {
            load_activations(&mut tx, c).await?;
        }
        tx.commit().await?;
        Ok(page)
    }

    /// Every version of a recipient as (version, spec JSON), newest first:
    /// the specs say which versions are motion-capture fits of their own,
    /// so a goniometer fit's default prior reads only their documents
    /// (`api::own_prior`). `NotFound` for an unknown recipient.
    pub(crate) async fn calibration_specs(
        &self,
        recipient_id: &str,
    ) -> Result<Vec<(i64, String)>, StoreError> {
        let mut tx = self.pool.begin().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let rows = db::query(
            "SELECT version, spec_json FROM calibrations WHERE recipient_id = ? \
             ORDER BY version DESC",
        )
        .bind(recipient_id)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
        rows.iter()
            .map(|row| Ok((row.try_get("version")?, row.try_get("spec_json")?)))
            .collect::<Result<_, sqlx::Error>>()
            .map_err(StoreError::from)
    }

    pub(crate) async fn get_calibration(
        &self,
        recipient_id: &str,
        version: i64,
    ) -> Result<CalibrationRecord, StoreError> {
        let mut tx = self.pool.begin().await?;
        let c = fetch_calibration(&mut tx, recipient_id, version).await?;
        tx.commit().await?;
        c.ok_or_else(|| StoreError::not_found("calibration", calibration_id(recipient_id, version)))
    }

    /// The served calibration, `None` if none was ever activated. `NotFound`
    /// for an unknown recipient.
    pub(crate) async fn get_active_calibration(
        &self,
        recipient_id: &str,
    ) -> Result<Option<CalibrationRecord>, StoreError> {
        let mut tx = self.pool.begin().await?;
        let active: Option<Option<i64>> =
            db::query_scalar("SELECT active_version FROM recipients WHERE id = ?")
                .bind(recipient_id)
                .fetch_optional(&mut *tx)
                .await?;
        let c = match active {
            None => return Err(StoreError::not_found("recipient", recipient_id)),
            Some(None) => None,
            Some(Some(version)) => fetch_calibration(&mut tx, recipient_id, version).await?,
        };
        tx.commit().await?;
        Ok(c)
    }
}

/// The body of [`Store::activate_calibration`], for callers that activate as
/// part of a larger write transaction (`BEGIN IMMEDIATE`).
pub(super) async fn activate_in(
    conn: &mut Conn,
    recipient_id: &str,
    version: i64,
    actor: &str,
) -> Result<CalibrationRecord, StoreError> {
    let now = UnixMs::now();
    require_recipient(conn, recipient_id).await?;
    let exists: Option<i64> =
        db::query_scalar("SELECT 1 FROM calibrations WHERE recipient_id = ? AND version = ?")
            .bind(recipient_id)
            .bind(version)
            .fetch_optional(&mut *conn)
            .await?;
    if exists.is_none() {
        return Err(StoreError::not_found(
            "calibration",
            calibration_id(recipient_id, version),
        ));
    }
    db::query("UPDATE recipients SET active_version = ?, updated_at = ? WHERE id = ?")
        .bind(version)
        .bind(now.0)
        .bind(recipient_id)
        .execute(&mut *conn)
        .await?;
    db::query(
        "INSERT INTO calibration_activations (recipient_id, version, activated_at, actor) \
         VALUES (?, ?, ?, ?)",
    )
    .bind(recipient_id)
    .bind(version)
    .bind(now.0)
    .bind(actor)
    .execute(&mut *conn)
    .await?;
    super::access::audit(
        conn,
        actor,
        "activate_calibration",
        &format!("recipients/{recipient_id}/calibrations/{version}"),
        "",
    )
    .await?;
    fetch_calibration(conn, recipient_id, version)
        .await?
        .ok_or_else(|| StoreError::not_found("calibration", calibration_id(recipient_id, version)))
}
