//! Drift monitoring: still-window summaries of everyday wear, and
//! recalibration requests.
//!
//! Summaries are what drift analysis over months reads; a wear session's
//! summary is written in the same transaction as the session, so one never
//! exists without the other's having committed. Raw wear sessions are
//! optional and pruned by retention; their summaries stay.

use super::db::{self, Conn, Row};

use super::calibrations::activate_in;
use super::jobs::JobState;
use super::recipients::require_recipient;
use super::requests::{self, RequestKey};
use super::{
    Page, Store, StoreError, UnixMs, clamp_page_size, into_page, map_constraint, new_id,
    parse_token,
};

/// Where a wear summary's frames came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum WearSource {
    /// An uploaded `wear` session.
    Upload,
    /// A Fuse stream, summarised as its frames arrived.
    Fuse,
}

impl WearSource {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            WearSource::Upload => "upload",
            WearSource::Fuse => "fuse",
        }
    }

    fn parse(s: &str) -> Option<WearSource> {
        match s {
            "upload" => Some(WearSource::Upload),
            "fuse" => Some(WearSource::Fuse),
            _ => None,
        }
    }
}

/// The still windows of one wear recording, already serialised by the caller
/// (the store does not interpret them).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct WearWindows {
    pub(crate) sensors: Vec<String>,
    pub(crate) started_at: UnixMs,
    pub(crate) ended_at: UnixMs,
    pub(crate) frame_count: u64,
    pub(crate) window_count: u64,
    pub(crate) windows_json: String,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct NewWearSummary {
    pub(crate) recipient_id: String,
    pub(crate) source: WearSource,
    /// The stored session, when the recording was kept.
    pub(crate) session_id: Option<String>,
    pub(crate) windows: WearWindows,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct WearSummaryRecord {
    pub(crate) id: String,
    pub(crate) recipient_id: String,
    pub(crate) source: WearSource,
    pub(crate) session_id: Option<String>,
    pub(crate) windows: WearWindows,
    pub(crate) created_at: UnixMs,
}

fn summary_from_row(row: &Row) -> Result<WearSummaryRecord, StoreError> {
    let id: String = row.try_get("id")?;
    let source: String = row.try_get("source")?;
    let source = WearSource::parse(&source)
        .ok_or_else(|| StoreError::corrupt(format!("wear summary {id}: source {source:?}")))?;
    let sensors_json: String = row.try_get("sensors_json")?;
    let sensors = serde_json::from_str(&sensors_json)
        .map_err(|e| StoreError::corrupt(format!("wear summary {id}: sensors_json: {e}")))?;
    let count = |c: &str| -> Result<u64, StoreError> {
        let v: i64 = row.try_get(c)?;
        u64::try_from(v).map_err(|_| StoreError::corrupt(format!("wear summary {id}: {c} {v}")))
    };
    Ok(WearSummaryRecord {
        recipient_id: row.try_get("recipient_id")?,
        source,
        session_id: row.try_get("session_id")?,
        windows: WearWindows {
            sensors,
            started_at: UnixMs(row.try_get("started_at")?),
            ended_at: UnixMs(row.try_get("ended_at")?),
            frame_count: count("frame_count")?,
            window_count: count("window_count")?,
            windows_json: row.try_get("windows_json")?,
        },
        created_at: UnixMs(row.try_get("created_at")?),
        id,
    })
}

/// Inserts a summary inside the caller's write transaction.
pub(super) async fn insert_summary(
    conn: &mut Conn,
    new: &NewWearSummary,
) -> Result<String, StoreError> {
    let id = new_id();
    let w = &new.windows;
    let sensors_json = serde_json::to_string(&w.sensors)
        .map_err(|e| StoreError::corrupt(format!("sensor names: {e}")))?;
    db::query(
        "INSERT INTO wear_summaries (id, recipient_id, source, session_id, sensors_json, \
         started_at, ended_at, frame_count, window_count, windows_json, created_at) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&id)
    .bind(&new.recipient_id)
    .bind(new.source.as_str())
    .bind(&new.session_id)
    .bind(sensors_json)
    .bind(w.started_at.0)
    .bind(w.ended_at.0)
    .bind(w.frame_count as i64)
    .bind(w.window_count as i64)
    .bind(&w.windows_json)
    .bind(UnixMs::now().0)
    .execute(&mut *conn)
    .await
    .map_err(map_constraint)?;
    Ok(id)
}

/// A recalibration request as stored; the state clients see also depends
/// on its job (see [`RecalibrationRequestRecord::job_state`]).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RecalibrationRequestRecord {
    pub(crate) id: String,
    pub(crate) recipient_id: String,
    pub(crate) reason: String,
    pub(crate) requested_by: String,
    pub(crate) created_at: UnixMs,
    pub(crate) session_id: Option<String>,
    pub(crate) job_id: Option<String>,
    pub(crate) resolved_at: Option<UnixMs>,
    pub(crate) resolved_by: Option<String>,
    pub(crate) resolution: Option<String>,
    /// The job's state, version and error, read with the request.
    pub(crate) job_state: Option<JobState>,
    pub(crate) job_version: Option<i64>,
    pub(crate) job_error: Option<String>,
}

macro_rules! request_select {
    () => {
        "SELECT q.seq, q.id, q.recipient_id, q.reason, q.requested_by, q.created_at, \
         q.session_id, q.job_id, q.resolved_at, q.resolved_by, q.resolution, \
         j.state AS job_state, j.calibration_version AS job_version, j.error AS job_error \
         FROM recalibration_requests q LEFT JOIN jobs j ON j.id = q.job_id "
    };
}

fn request_from_row(row: &Row) -> Result<(i64, RecalibrationRequestRecord), StoreError> {
    let id: String = row.try_get("id")?;
    let job_state: Option<String> = row.try_get("job_state")?;
    let job_state = job_state
        .map(|s| {
            JobState::parse(&s)
                .ok_or_else(|| StoreError::corrupt(format!("request {id}: job state {s:?}")))
        })
        .transpose()?;
    Ok((
        row.try_get("seq")?,
        RecalibrationRequestRecord {
            recipient_id: row.try_get("recipient_id")?,
            reason: row.try_get("reason")?,
            requested_by: row.try_get("requested_by")?,
            created_at: UnixMs(row.try_get("created_at")?),
            session_id: row.try_get("session_id")?,
            job_id: row.try_get("job_id")?,
            resolved_at: row.try_get::<Option<i64>, _>("resolved_at")?.map(UnixMs),
            resolved_by: row.try_get("resolved_by")?,
            resolution: row.try_get("resolution")?,
            job_state,
            job_version: row.try_get("job_version")?,
            job_error: row.try_get("job_error")?,
            id,
        },
    ))
}

async fn fetch_request(
    conn: &mut Conn,
    id: &str,
) -> Result<RecalibrationRequestRecord, StoreError> {
    let row = db::query(concat!(request_select!(), "WHERE q.id = ?"))
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?
        .ok_or_else(|| StoreError::not_found("recalibration request", id))?;
    Ok(request_from_row(&row)?.1)
}

/// The unresolved request of a recipient that no session has answered yet.
pub(super) async fn unanswered_request(
    conn: &mut Conn,
    recipient_id: &str,
) -> Result<Option<String>, StoreError> {
    Ok(db::query_scalar(
        "SELECT id FROM recalibration_requests \
         WHERE recipient_id = ? AND resolved_at IS NULL AND session_id IS NULL",
    )
    .bind(recipient_id)
    .fetch_optional(&mut *conn)
    .await?)
}

/// Links an unanswered request to the session and job that answer it.
pub(super) async fn answer_request(
    conn: &mut Conn,
    request_id: &str,
    session_id: &str,
    job_id: &str,
) -> Result<(), StoreError> {
    db::query("UPDATE recalibration_requests SET session_id = ?, job_id = ? WHERE id = ?")
        .bind(session_id)
        .bind(job_id)
        .bind(request_id)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

impl Store {
    /// Stores the summary of a wear recording that has no stored session (a
    /// Fuse stream that did not record). Uploaded sessions get theirs in
    /// [`Store::insert_session_with`].
    pub(crate) async fn insert_wear_summary(
        &self,
        new: &NewWearSummary,
    ) -> Result<String, StoreError> {
        let mut tx = self.begin_write().await?;
        require_recipient(&mut tx, &new.recipient_id).await?;
        let id = insert_summary(&mut tx, new).await?;
        super::touch(&mut tx, &new.recipient_id).await?;
        tx.commit().await?;
        Ok(id)
    }

    /// A checkpoint of a Fuse stream's summary while the stream goes on:
    /// the first inserts a row (returning its id), the next ones rewrite that
    /// row (`existing`) with everything summarised so far, so a crash loses
    /// only what came after the last checkpoint and the stream stays one
    /// recording to the monitor.
    pub(crate) async fn checkpoint_wear_summary(
        &self,
        existing: Option<&str>,
        new: &NewWearSummary,
    ) -> Result<String, StoreError> {
        let Some(id) = existing else {
            return self.insert_wear_summary(new).await;
        };
        let w = &new.windows;
        let mut tx = self.begin_write().await?;
        let updated = db::query(
            "UPDATE wear_summaries SET session_id = ?, ended_at = ?, frame_count = ?, \
             window_count = ?, windows_json = ? WHERE id = ? AND recipient_id = ?",
        )
        .bind(&new.session_id)
        .bind(w.ended_at.0)
        .bind(w.frame_count as i64)
        .bind(w.window_count as i64)
        .bind(&w.windows_json)
        .bind(id)
        .bind(&new.recipient_id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if updated == 0 {
            // The recipient was deleted while it streamed (the cascade took
            // the row): say so rather than write evidence for no one.
            return Err(StoreError::not_found("wear summary", id));
        }
        super::touch(&mut tx, &new.recipient_id).await?;
        tx.commit().await?;
        Ok(id.to_string())
    }

    /// A recipient's wear summaries that started in `[since, until)`, oldest
    /// first, at most `limit` (the newest ones when there are more).
    pub(crate) async fn list_wear_summaries(
        &self,
        recipient_id: &str,
        since: Option<UnixMs>,
        until: Option<UnixMs>,
        limit: u32,
    ) -> Result<Vec<WearSummaryRecord>, StoreError> {
        let mut tx = self.pool.begin().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let rows = db::query(
            "SELECT * FROM (SELECT seq, id, recipient_id, source, session_id, sensors_json, \
             started_at, ended_at, frame_count, window_count, windows_json, created_at \
             FROM wear_summaries WHERE recipient_id = ?1 \
             AND (?2 IS NULL OR started_at >= ?2) AND (?3 IS NULL OR started_at < ?3) \
             ORDER BY started_at DESC, seq DESC LIMIT ?4) AS newest ORDER BY started_at, seq",
        )
        .bind(recipient_id)
        .bind(since.map(|t| t.0))
        .bind(until.map(|t| t.0))
        .bind(i64::from(limit))
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
        rows.iter().map(summary_from_row).collect()
    }

    /// Retention of raw wear: deletes `wear` sessions recorded before
    /// `cutoff` (their summaries stay, unlinked). Returns how many went.
    pub(crate) async fn prune_wear_sessions(&self, cutoff: UnixMs) -> Result<u64, StoreError> {
        // Old raw wear, except a session that trained or tests a calibration:
        // that is evidence for the version and stays.
        // The JSON path is the one dialect difference (see db.rs). Under the
        // write lock, so two replicas pruning at once prune one after the other.
        macro_rules! doomed {
            (sqlite) => {
                doomed!(
                    "json_extract(c.spec_json, '$.training_session')",
                    "json_extract(c.spec_json, '$.test_session')"
                )
            };
            (postgres) => {
                doomed!(
                    "(c.spec_json::jsonb ->> 'training_session')",
                    "(c.spec_json::jsonb ->> 'test_session')"
                )
            };
            ($training:expr, $test:expr) => {
                concat!(
                    "SELECT id FROM sessions s WHERE s.kind = 'wear' AND s.recorded_at < ?1 \
                     AND NOT EXISTS (SELECT 1 FROM calibrations c WHERE ",
                    $training,
                    " = s.id OR ",
                    $test,
                    " = s.id)"
                )
            };
        }
        let mut tx = self.begin_write().await?;
        db::query_by_backend(
            concat!(
                "UPDATE wear_summaries SET session_id = NULL WHERE session_id IN (",
                doomed!(sqlite),
                ")"
            ),
            concat!(
                "UPDATE wear_summaries SET session_id = NULL WHERE session_id IN (",
                doomed!(postgres),
                ")"
            ),
        )
        .bind(cutoff.0)
        .execute(&mut *tx)
        .await?;
        let gone = db::query_by_backend(
            concat!("DELETE FROM sessions WHERE id IN (", doomed!(sqlite), ")"),
            concat!("DELETE FROM sessions WHERE id IN (", doomed!(postgres), ")"),
        )
        .bind(cutoff.0)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(gone)
    }

    /// Opens a recalibration request. `AlreadyExists` on `recipient` when
    /// one is already open (at most one open request per recipient). `key`
    /// (a request id) is recorded in the same transaction.
    pub(crate) async fn insert_recalibration_request_keyed(
        &self,
        recipient_id: &str,
        reason: &str,
        requested_by: &str,
        key: Option<&RequestKey>,
    ) -> Result<RecalibrationRequestRecord, StoreError> {
        let id = new_id();
        let mut tx = self.begin_write().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let open: Option<String> = db::query_scalar(
            "SELECT id FROM recalibration_requests WHERE recipient_id = ? AND resolved_at IS NULL",
        )
        .bind(recipient_id)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(open) = open {
            return Err(StoreError::AlreadyExists {
                field: "recipient",
                message: format!(
                    "recalibration request {open} is still open for this recipient; resolve it first"
                ),
            });
        }
        db::query(
            "INSERT INTO recalibration_requests (id, recipient_id, reason, requested_by, \
             created_at) VALUES (?, ?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(recipient_id)
        .bind(reason)
        .bind(requested_by)
        .bind(UnixMs::now().0)
        .execute(&mut *tx)
        .await?;
        let name = format!("recipients/{recipient_id}/recalibrationRequests/{id}");
        requests::record(&mut tx, key, &name).await?;
        let r = fetch_request(&mut tx, &id).await?;
        tx.commit().await?;
        Ok(r)
    }

    pub(crate) async fn get_recalibration_request(
        &self,
        id: &str,
    ) -> Result<RecalibrationRequestRecord, StoreError> {
        let mut conn = self.pool.acquire().await?;
        fetch_request(&mut conn, id).await
    }

    /// The recipient's unresolved request, if any.
    pub(crate) async fn open_recalibration_request(
        &self,
        recipient_id: &str,
    ) -> Result<Option<RecalibrationRequestRecord>, StoreError> {
        let mut conn = self.pool.acquire().await?;
        let row = db::query(concat!(
            request_select!(),
            "WHERE q.recipient_id = ? AND q.resolved_at IS NULL"
        ))
        .bind(recipient_id)
        .fetch_optional(&mut *conn)
        .await?;
        row.as_ref()
            .map(|r| request_from_row(r).map(|(_, q)| q))
            .transpose()
    }

    /// Requests newest first: of one recipient, of one clinic's recipients,
    /// or (both `None`) of everyone.
    pub(crate) async fn list_recalibration_requests(
        &self,
        recipient_id: Option<&str>,
        clinic_id: Option<&str>,
        open_only: bool,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<RecalibrationRequestRecord>, StoreError> {
        let page_size = clamp_page_size(page_size);
        let before = parse_token::<1>(page_token)?.map_or(i64::MAX, |[s]| s);
        let mut conn = self.pool.acquire().await?;
        if let Some(r) = recipient_id {
            require_recipient(&mut conn, r).await?;
        }
        let rows = db::query(concat!(
            request_select!(),
            "JOIN recipients r ON r.id = q.recipient_id \
             WHERE q.seq < ?1 AND (?2 IS NULL OR q.recipient_id = ?2) \
             AND (?3 IS NULL OR r.clinic_id = ?3) AND (?4 = 0 OR q.resolved_at IS NULL) \
             ORDER BY q.seq DESC LIMIT ?5"
        ))
        .bind(before)
        .bind(recipient_id)
        .bind(clinic_id)
        .bind(open_only)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&mut *conn)
        .await?;
        let items = rows
            .iter()
            .map(request_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let page = into_page(items, page_size, |(seq, _)| vec![*seq]);
        Ok(Page {
            items: page.items.into_iter().map(|(_, q)| q).collect(),
            next_page_token: page.next_page_token,
        })
    }

    /// Closes a request, recording who and what; with `activate`, also makes
    /// the version its job produced the served one, in the same transaction.
    /// `FailedPrecondition` when already resolved or when there is no
    /// version to activate. `key` (a request id) is recorded in the same
    /// transaction.
    pub(crate) async fn resolve_recalibration_request_keyed(
        &self,
        id: &str,
        actor: &str,
        resolution: &str,
        activate: bool,
        key: Option<&RequestKey>,
    ) -> Result<RecalibrationRequestRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        let q = fetch_request(&mut tx, id).await?;
        if q.resolved_at.is_some() {
            return Err(StoreError::FailedPrecondition {
                field: "name",
                message: "the request is already resolved".into(),
            });
        }
        if activate {
            let Some(version) = q.job_version else {
                return Err(StoreError::FailedPrecondition {
                    field: "activate",
                    message: "the request has not produced a calibration version to activate"
                        .into(),
                });
            };
            activate_in(&mut tx, &q.recipient_id, version, actor).await?;
        }
        db::query(
            "UPDATE recalibration_requests SET resolved_at = ?, resolved_by = ?, resolution = ? \
             WHERE id = ?",
        )
        .bind(UnixMs::now().0)
        .bind(actor)
        .bind(resolution)
        .bind(id)
        .execute(&mut *tx)
        .await?;
        let name = format!("recipients/{}/recalibrationRequests/{id}", q.recipient_id);
        super::access::audit(
            &mut tx,
            actor,
            "resolve_recalibration_request",
            &name,
            resolution,
        )
        .await?;
        requests::record(&mut tx, key, &name).await?;
        let q = fetch_request(&mut tx, id).await?;
        if activate {
            super::touch(&mut tx, &q.recipient_id).await?;
        }
        tx.commit().await?;
        Ok(q)
    }
}
