//! The calibration job queue: the `jobs` table itself.
//!
//! Life cycle: `queued` → (claim) `running` → `succeeded` | `failed` | `cancelled`.
//! A running job carries a lease (`lease_owner`, `lease_expires_at`); every
//! write a worker makes afterwards is conditional on still holding it, so a
//! worker whose job was requeued (and maybe claimed by another) cannot write
//! a result. A lease that merely expired, with nobody having requeued the job,
//! still belongs to its owner: expiry matters only to `requeue_expired_leases`.

use std::time::Duration;

use super::db::{self, Conn, Row};

use super::calibrations::{CalibrationRecord, NewCalibration, insert_calibration};
use super::recipients::require_recipient;
use super::requests::{self, RequestKey};
use super::{
    Backend, Page, Store, StoreError, UnixMs, clamp_page_size, duration_ms, into_page, new_id,
    parse_token,
};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub(crate) const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    pub(crate) fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub(crate) fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|k| k.as_str() == s)
    }

    /// Succeeded, failed or cancelled: the job will not change again.
    pub(crate) fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct JobRecord {
    pub(crate) id: String,
    pub(crate) recipient_id: String,
    pub(crate) state: JobState,
    pub(crate) spec_json: String,
    /// 0..=1.
    pub(crate) progress: f64,
    pub(crate) stage: String,
    pub(crate) error: Option<String>,
    /// Set when the job succeeded.
    pub(crate) calibration_version: Option<i64>,
    /// How many times the job was claimed (a requeued job is claimed again).
    pub(crate) attempts: i64,
    /// Set exactly while running.
    pub(crate) lease_owner: Option<String>,
    pub(crate) lease_expires_at: Option<UnixMs>,
    pub(crate) cancel_requested: bool,
    pub(crate) created_at: UnixMs,
    /// First claim.
    pub(crate) started_at: Option<UnixMs>,
    pub(crate) finished_at: Option<UnixMs>,
}

/// What a worker learns when it reports progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ProgressAck {
    /// A client asked to cancel: stop and call [`Store::finish_cancelled`].
    pub(crate) cancel_requested: bool,
}

/// What releasing a running job sets: back to the queue, or `cancelled`
/// when a cancel was requested meanwhile (`?1` is now).
macro_rules! release_set {
    () => {
        "state = CASE cancel_requested WHEN 1 THEN 'cancelled' ELSE 'queued' END, \
         stage = CASE cancel_requested WHEN 1 THEN 'cancelled' ELSE 'queued' END, \
         finished_at = CASE cancel_requested WHEN 1 THEN ?1 ELSE NULL END, \
         progress = 0, lease_owner = NULL, lease_expires_at = NULL, lease_ms = NULL "
    };
}

macro_rules! job_columns {
    () => {
        "seq, id, recipient_id, state, spec_json, progress, stage, error, calibration_version, \
         attempts, lease_owner, lease_expires_at, cancel_requested, created_at, started_at, \
         finished_at"
    };
}

fn job_from_row(row: &Row) -> Result<(i64, JobRecord), StoreError> {
    let id: String = row.try_get("id")?;
    let state: String = row.try_get("state")?;
    let state = JobState::parse(&state)
        .ok_or_else(|| StoreError::corrupt(format!("job {id}: unknown state {state:?}")))?;
    let ms = |column: &str| -> Result<Option<UnixMs>, sqlx::Error> {
        Ok(row.try_get::<Option<i64>, _>(column)?.map(UnixMs))
    };
    Ok((
        row.try_get("seq")?,
        JobRecord {
            recipient_id: row.try_get("recipient_id")?,
            state,
            spec_json: row.try_get("spec_json")?,
            progress: row.try_get("progress")?,
            stage: row.try_get("stage")?,
            error: row.try_get("error")?,
            calibration_version: row.try_get("calibration_version")?,
            attempts: row.try_get("attempts")?,
            lease_owner: row.try_get("lease_owner")?,
            lease_expires_at: ms("lease_expires_at")?,
            cancel_requested: row.try_get("cancel_requested")?,
            created_at: UnixMs(row.try_get("created_at")?),
            started_at: ms("started_at")?,
            finished_at: ms("finished_at")?,
            id,
        },
    ))
}

fn job(row: Option<Row>) -> Result<Option<JobRecord>, StoreError> {
    row.as_ref()
        .map(job_from_row)
        .transpose()
        .map(|o| o.map(|(_, j)| j))
}

impl Store {
    /// Adds a job at the back of the queue. `NotFound` for an unknown
    /// recipient. `key` (a request id) is recorded in the same transaction.
    pub(crate) async fn enqueue_job_keyed(
        &self,
        recipient_id: &str,
        spec_json: &str,
        key: Option<&RequestKey>,
    ) -> Result<JobRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let job = enqueue_in(&mut tx, recipient_id, spec_json).await?;
        requests::record(&mut tx, key, &format!("jobs/{}", job.id)).await?;
        tx.commit().await?;
        Ok(job)
    }

    /// Takes the oldest queued job for `owner` with a lease of `lease`, or
    /// `None` if the queue is empty. One `UPDATE … RETURNING`: two workers can
    /// never claim the same job.
    pub(crate) async fn claim_next_job(
        &self,
        owner: &str,
        lease: Duration,
    ) -> Result<Option<JobRecord>, StoreError> {
        let now = UnixMs::now();
        macro_rules! claim {
            ($lock:literal) => {
                concat!(
                    "UPDATE jobs SET state = 'running', lease_owner = ?1, lease_expires_at = ?2, \
                     lease_ms = ?3, attempts = attempts + 1, started_at = COALESCE(started_at, ?4), \
                     stage = 'started' \
                     WHERE id = (SELECT id FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1",
                    $lock,
                    ") RETURNING ",
                    job_columns!()
                )
            };
        }
        let claim = db::query_by_backend(claim!(""), claim!(" FOR UPDATE SKIP LOCKED"))
            .bind(owner)
            .bind(now.plus(lease).0)
            .bind(duration_ms(lease))
            .bind(now.0);
        let row = match self.backend() {
            Backend::Sqlite => {
                let mut tx = self.begin_write().await?;
                let row = claim.fetch_optional(&mut *tx).await?;
                tx.commit().await?;
                row
            }
            // Row locks, not the store's write lock: the workers of every
            // replica claim at once, each skipping the job another is taking,
            // and a claim never queues behind an upload.
            Backend::Postgres => claim.fetch_optional(&self.pool).await?,
        };
        job(row)
    }

    /// Records progress (clamped to 0..=1; NaN counts as 0) and renews the lease
    /// by the length it was claimed with. `LeaseLost` unless the job is running
    /// under `owner`.
    pub(crate) async fn report_progress(
        &self,
        job_id: &str,
        owner: &str,
        progress: f64,
        stage: &str,
    ) -> Result<ProgressAck, StoreError> {
        let progress = if progress.is_nan() {
            0.0
        } else {
            progress.clamp(0.0, 1.0)
        };
        self.renew(job_id, owner, Some((progress, stage))).await
    }

    /// Renews the lease as [`Store::report_progress`] does, progress and
    /// stage unchanged. The row keeps its size, so on SQLite this passes on
    /// a database at its `max_page_count`: a worker holding a fitted version
    /// it cannot store keeps its lease meanwhile.
    pub(crate) async fn renew_lease(
        &self,
        job_id: &str,
        owner: &str,
    ) -> Result<ProgressAck, StoreError> {
        self.renew(job_id, owner, None).await
    }

    async fn renew(
        &self,
        job_id: &str,
        owner: &str,
        progress: Option<(f64, &str)>,
    ) -> Result<ProgressAck, StoreError> {
        let mut tx = self.begin_write().await?;
        let cancel_requested: Option<bool> = db::query_scalar(
            "UPDATE jobs SET progress = COALESCE(?, progress), stage = COALESCE(?, stage), \
             lease_expires_at = ? + lease_ms \
             WHERE id = ? AND state = 'running' AND lease_owner = ? \
             RETURNING cancel_requested",
        )
        .bind(progress.map(|p| p.0))
        .bind(progress.map(|p| p.1))
        .bind(UnixMs::now().0)
        .bind(job_id)
        .bind(owner)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        match cancel_requested {
            Some(cancel_requested) => Ok(ProgressAck { cancel_requested }),
            None => Err(StoreError::LeaseLost {
                job: job_id.to_string(),
            }),
        }
    }

    /// Finishes a job with its calibration, in one transaction: the lease is
    /// checked, the recipient's next version inserted and the job marked
    /// succeeded, or nothing is written (`LeaseLost`). The calibration must
    /// name this job and its recipient (`Invariant` otherwise). A cancel
    /// requested meanwhile is overtaken: the work is done, the result is kept.
    pub(crate) async fn complete_job(
        &self,
        job_id: &str,
        owner: &str,
        calibration: NewCalibration,
    ) -> Result<CalibrationRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        let recipient_id: Option<String> = db::query_scalar(
            "SELECT recipient_id FROM jobs WHERE id = ? AND state = 'running' AND lease_owner = ?",
        )
        .bind(job_id)
        .bind(owner)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(recipient_id) = recipient_id else {
            return Err(StoreError::LeaseLost {
                job: job_id.to_string(),
            });
        };
        if calibration.job_id != job_id {
            return Err(StoreError::Invariant(format!(
                "the calibration names job {:?}, not {job_id:?}",
                calibration.job_id
            )));
        }
        if calibration.recipient_id != recipient_id {
            return Err(StoreError::Invariant(format!(
                "job {job_id:?} belongs to recipient {recipient_id:?}, not {:?}",
                calibration.recipient_id
            )));
        }
        let record = insert_calibration(&mut tx, &calibration).await?;
        db::query(
            "UPDATE jobs SET state = 'succeeded', calibration_version = ?, progress = 1, \
             stage = 'succeeded', finished_at = ?, lease_owner = NULL, \
             lease_expires_at = NULL, lease_ms = NULL WHERE id = ?",
        )
        .bind(record.version)
        .bind(UnixMs::now().0)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(record)
    }

    /// Ends a running job as failed with `error` (say what failed and why).
    pub(crate) async fn fail_job(
        &self,
        job_id: &str,
        owner: &str,
        error: &str,
    ) -> Result<JobRecord, StoreError> {
        self.finish_leased(job_id, owner, JobState::Failed, Some(error))
            .await
    }

    /// Ends a running job as cancelled (the worker stopped on a cancel request).
    pub(crate) async fn finish_cancelled(
        &self,
        job_id: &str,
        owner: &str,
    ) -> Result<JobRecord, StoreError> {
        self.finish_leased(job_id, owner, JobState::Cancelled, None)
            .await
    }

    async fn finish_leased(
        &self,
        job_id: &str,
        owner: &str,
        state: JobState,
        error: Option<&str>,
    ) -> Result<JobRecord, StoreError> {
        let update = db::query(concat!(
            "UPDATE jobs SET state = ?1, stage = ?1, error = ?2, finished_at = ?3, \
             lease_owner = NULL, lease_expires_at = NULL, lease_ms = NULL \
             WHERE id = ?4 AND state = 'running' AND lease_owner = ?5 RETURNING ",
            job_columns!()
        ))
        .bind(state.as_str())
        .bind(error)
        .bind(UnixMs::now().0)
        .bind(job_id)
        .bind(owner);
        self.update_leased(job_id, update).await
    }

    /// Gives a running job back to the queue (its work failed for a reason
    /// that may pass, such as a busy database): it is claimed again later,
    /// or cancelled if a cancel was requested meanwhile. `LeaseLost` unless
    /// it is running under `owner`.
    pub(crate) async fn release_job(
        &self,
        job_id: &str,
        owner: &str,
    ) -> Result<JobRecord, StoreError> {
        let update = db::query(concat!(
            "UPDATE jobs SET ",
            release_set!(),
            "WHERE id = ?2 AND state = 'running' AND lease_owner = ?3 RETURNING ",
            job_columns!()
        ))
        .bind(UnixMs::now().0)
        .bind(job_id)
        .bind(owner);
        self.update_leased(job_id, update).await
    }

    /// Runs `update`, an `UPDATE … RETURNING` of job `job_id` conditional on
    /// its lease, in a write transaction: the job as it is afterwards, or
    /// `LeaseLost` when the condition matched nothing.
    async fn update_leased(
        &self,
        job_id: &str,
        update: db::Query,
    ) -> Result<JobRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        let row = update.fetch_optional(&mut *tx).await?;
        tx.commit().await?;
        job(row)?.ok_or_else(|| StoreError::LeaseLost {
            job: job_id.to_string(),
        })
    }

    /// A client's cancel: a queued job is cancelled at once; a running one gets
    /// `cancel_requested`, which its worker sees at its next progress report; a
    /// finished job is returned unchanged.
    pub(crate) async fn cancel_job(
        &self,
        job_id: &str,
        actor: &str,
    ) -> Result<JobRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        let row = db::query(concat!(
            "UPDATE jobs SET \
               state = CASE state WHEN 'queued' THEN 'cancelled' ELSE state END, \
               stage = CASE state WHEN 'queued' THEN 'cancelled' ELSE stage END, \
               finished_at = CASE state WHEN 'queued' THEN ?1 ELSE finished_at END, \
               cancel_requested = CASE WHEN state IN ('queued', 'running') THEN 1 \
                                  ELSE cancel_requested END \
             WHERE id = ?2 RETURNING ",
            job_columns!()
        ))
        .bind(UnixMs::now().0)
        .bind(job_id)
        .fetch_optional(&mut *tx)
        .await?;
        let record = job(row)?.ok_or_else(|| StoreError::not_found("job", job_id))?;
        super::access::audit(&mut tx, actor, "cancel_job", &format!("jobs/{job_id}"), "").await?;
        tx.commit().await?;
        Ok(record)
    }

    /// Releases every lease that expired before `now` (its worker is presumed
    /// dead): the job goes back to `queued`, or to `cancelled` if a cancel was
    /// requested meanwhile. Returns how many jobs were released.
    pub(crate) async fn requeue_expired_leases(&self, now: UnixMs) -> Result<u64, StoreError> {
        self.release_leases(Some(now)).await
    }

    /// At server start, before any worker runs: on SQLite every `running`
    /// job belongs to the previous, dead process and is released as by
    /// [`Store::requeue_expired_leases`]. On PostgreSQL the queue is shared
    /// by replicas and a running job may be another live replica's: only
    /// lapsed leases are released (the rest lapse, or finish, in their
    /// time). Returns how many.
    pub(crate) async fn requeue_running_jobs(&self) -> Result<u64, StoreError> {
        match self.backend() {
            Backend::Sqlite => self.release_leases(None).await,
            Backend::Postgres => self.release_leases(Some(UnixMs::now())).await,
        }
    }

    async fn release_leases(&self, expired_before: Option<UnixMs>) -> Result<u64, StoreError> {
        let mut tx = self.begin_write().await?;
        let released = db::query(concat!(
            "UPDATE jobs SET ",
            release_set!(),
            "WHERE state = 'running' AND (?2 IS NULL OR lease_expires_at < ?2)"
        ))
        .bind(UnixMs::now().0)
        .bind(expired_before.map(|t| t.0))
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(released)
    }

    pub(crate) async fn get_job(&self, id: &str) -> Result<JobRecord, StoreError> {
        let row = db::query(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        job(row)?.ok_or_else(|| StoreError::not_found("job", id))
    }

    /// Jobs newest first, all of them or one recipient's (no check that the
    /// recipient exists: an unknown one simply has no jobs).
    pub(crate) async fn list_jobs(
        &self,
        recipient_id: Option<&str>,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<JobRecord>, StoreError> {
        let page_size = clamp_page_size(page_size);
        let before = parse_token::<1>(page_token)?.map_or(i64::MAX, |[seq]| seq);
        let rows = db::query(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE (?1 IS NULL OR recipient_id = ?1) AND seq < ?2 \
             ORDER BY seq DESC LIMIT ?3"
        ))
        .bind(recipient_id)
        .bind(before)
        .bind(i64::from(page_size) + 1)
        .fetch_all(&self.pool)
        .await?;
        let items = rows
            .iter()
            .map(job_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let page = into_page(items, page_size, |(seq, _)| vec![*seq]);
        Ok(Page {
            items: page.items.into_iter().map(|(_, j)| j).collect(),
            next_page_token: page.next_page_token,
        })
    }
}

/// Queues a job inside the caller's write transaction.
pub(super) async fn enqueue_in(
    conn: &mut Conn,
    recipient_id: &str,
    spec_json: &str,
) -> Result<JobRecord, StoreError> {
    let row = db::query(concat!(
        "INSERT INTO jobs (id, recipient_id, state, spec_json, stage, created_at) \
         VALUES (?, ?, 'queued', ?, 'queued', ?) RETURNING ",
        job_columns!()
    ))
    .bind(new_id())
    .bind(recipient_id)
    .bind(spec_json)
    .bind(UnixMs::now().0)
    .fetch_one(&mut *conn)
    .await?;
    Ok(job_from_row(&row)?.1)
}
