//! Persistence: every SQL statement of the service lives in this module.
//!
//! One SQLite file in WAL mode, opened through [`Store::open`]. Each aggregate
//! has its own file (recipients, sessions, calibrations, jobs); session frames
//! are stored as checksummed binary chunks (`frames`).
//!
//! Rules every function here follows:
//! - write transactions start with `BEGIN IMMEDIATE`, so concurrent writers
//!   queue on the busy timeout instead of failing with `SQLITE_BUSY` when a
//!   deferred transaction tries to upgrade;
//! - a multi-row change (a session and its frames, a finished job and its
//!   calibration) is one transaction, so readers see it whole or not at all;
//! - queries are runtime-checked (`sqlx::query`), there is no build-time database.

use std::collections::HashMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{ConnectOptions, Connection, Sqlite, Transaction};

mod access;
mod activation_reasons;
mod calibrations;
mod drift;
mod frames;
mod jobs;
mod keys;
mod recipients;
mod recordings;
mod requests;
mod sessions;

#[cfg(test)]
mod migration_tests;
#[cfg(test)]
pub(crate) mod tests;

pub(crate) use access::Clinic;
pub use access::{NewToken, Role, TokenRecord, TokenScope};
pub(crate) use calibrations::{CalibrationRecord, MAX_ACTIVATIONS_SHOWN, NewCalibration};
pub(crate) use drift::{
    NewWearSummary, RecalibrationRequestRecord, WearSource, WearSummaryRecord, WearWindows,
};
pub(crate) use frames::CHUNK_FRAMES;
pub(crate) use jobs::{JobRecord, JobState};
pub(crate) use recipients::{NewRecipient, Recipient};
pub(crate) use requests::RequestKey;
pub(crate) use sessions::{NewSession, SessionFollowUp, SessionKind, SessionRecord, SessionState};

/// How long a connection waits for another writer before giving up.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);
/// SQLite serialises writers anyway; a few connections let reads run beside a write.
const MAX_CONNECTIONS: u32 = 4;

/// Errors of the store. Only `api/error.rs` turns them into gRPC statuses.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{what} {id:?} not found")]
    NotFound { what: &'static str, id: String },
    /// A unique constraint refused the write: `field` is what the caller
    /// gave twice.
    #[error("{field}: {message}")]
    AlreadyExists {
        field: &'static str,
        message: String,
    },
    /// The write is not possible in the current state (a request already
    /// resolved, nothing to activate yet).
    #[error("{field}: {message}")]
    FailedPrecondition {
        field: &'static str,
        message: String,
    },
    /// An argument the store cannot use, whatever the state.
    #[error("{field}: {message}")]
    InvalidArgument {
        field: &'static str,
        message: String,
    },
    /// The caller broke a rule of the store's own interface (a bug, not a
    /// request to refuse).
    #[error("invariant broken: {0}")]
    Invariant(String),
    #[error("page_token {token:?} is not a token this listing returned")]
    InvalidPageToken { token: String },
    #[error("stored data is corrupt: {what}")]
    Corrupt { what: String },
    #[error("job {job:?} is not running under this worker's lease")]
    LeaseLost { job: String },
    /// The database could not take the call now: no connection came free
    /// in time, or another writer held the lock past the busy timeout.
    /// Nothing was written; the same call may pass later.
    #[error("database overloaded: {0}")]
    Overloaded(sqlx::Error),
    /// The database could not grow (`SQLITE_FULL`: the disk, or
    /// `--max-db-bytes`). The transaction rolled back, nothing was written;
    /// the same call passes once space is freed.
    #[error("database full: {0}")]
    Full(sqlx::Error),
    #[error("database error: {0}")]
    Database(sqlx::Error),
    #[error("migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

/// Overload (a pool timeout, `SQLITE_BUSY`/`SQLITE_LOCKED`) becomes
/// [`StoreError::Overloaded`], everything else [`StoreError::Database`].
impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> StoreError {
        if is_overload(&e) {
            StoreError::Overloaded(e)
        } else if is_full(&e) {
            StoreError::Full(e)
        } else {
            StoreError::Database(e)
        }
    }
}

/// `SQLITE_FULL` (13), in its primary or an extended code.
fn is_full(e: &sqlx::Error) -> bool {
    const SQLITE_FULL: i64 = 13;
    match e {
        sqlx::Error::Database(db) => db
            .code()
            .and_then(|c| c.parse::<i64>().ok())
            .is_some_and(|c| c & 0xff == SQLITE_FULL),
        _ => false,
    }
}

fn is_overload(e: &sqlx::Error) -> bool {
    const SQLITE_BUSY: i64 = 5;
    const SQLITE_LOCKED: i64 = 6;
    match e {
        sqlx::Error::PoolTimedOut => true,
        sqlx::Error::Database(db) => db
            .code()
            .and_then(|c| c.parse::<i64>().ok())
            // The extended code's low byte is the primary code.
            .is_some_and(|c| matches!(c & 0xff, SQLITE_BUSY | SQLITE_LOCKED)),
        _ => false,
    }
}

impl StoreError {
    fn not_found(what: &'static str, id: impl Into<String>) -> Self {
        StoreError::NotFound {
            what,
            id: id.into(),
        }
    }

    fn corrupt(what: impl Into<String>) -> Self {
        StoreError::Corrupt { what: what.into() }
    }

    /// A failure that may pass if the same call is made again later: the
    /// database was busy or locked past the busy timeout, no connection came
    /// free in time, or the file could not be reached.
    pub(crate) fn is_transient(&self) -> bool {
        match self {
            StoreError::Overloaded(_) | StoreError::Full(_) => true,
            StoreError::Database(e) => {
                is_overload(e)
                    || matches!(
                        e,
                        sqlx::Error::PoolClosed | sqlx::Error::WorkerCrashed | sqlx::Error::Io(_)
                    )
            }
            _ => false,
        }
    }
}

/// Maps a violated UNIQUE constraint to the client-facing field it protects;
/// every other error passes through as [`StoreError::Database`].
///
/// SQLite names the columns, not the constraint, in its message
/// (`UNIQUE constraint failed: recipients.external_code`), so that is what is matched.
fn map_constraint(err: sqlx::Error) -> StoreError {
    const UNIQUE_FIELDS: &[(&str, &str, &str)] = &[
        (
            // 0004: unique per clinic (an expression index, named so).
            "index 'recipients_clinic_code_key'",
            "external_code",
            "this clinic already has a recipient with this external code",
        ),
        (
            "recipient_sensors.recipient_id, recipient_sensors.name",
            "sensors",
            "sensor names must be unique within a recipient",
        ),
        (
            "clinics.display_name",
            "display_name",
            "a clinic with this name already exists",
        ),
        (
            "request_ids.caller, request_ids.request_id",
            "request_id",
            "a request with this request_id committed while this one ran",
        ),
        (
            "calibrations.job_id",
            "job_id",
            "this job has already produced a calibration",
        ),
    ];
    if let sqlx::Error::Database(db) = &err {
        if db.kind() == sqlx::error::ErrorKind::UniqueViolation {
            let msg = db.message();
            for &(columns, field, message) in UNIQUE_FIELDS {
                if msg.ends_with(columns) {
                    return StoreError::AlreadyExists {
                        field,
                        message: message.to_string(),
                    };
                }
            }
        }
    }
    err.into()
}

/// A point in time as unix milliseconds, the only time representation stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct UnixMs(pub i64);

impl UnixMs {
    pub fn now() -> UnixMs {
        let ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX));
        UnixMs(ms)
    }

    /// `self + d`, saturating.
    pub fn plus(self, d: Duration) -> UnixMs {
        UnixMs(self.0.saturating_add(duration_ms(d)))
    }
}

fn duration_ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX)
}

/// A fresh identifier: a uuid v4 as 32 lowercase hex digits.
fn new_id() -> String {
    uuid::Uuid::new_v4().simple().to_string()
}

/// One page of a listing. `next_page_token` is `None` on the last page; pass it
/// back unchanged to get the next one.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Page<T> {
    pub(crate) items: Vec<T>,
    pub(crate) next_page_token: Option<String>,
}

/// The page size used when the caller asks for 0.
const DEFAULT_PAGE_SIZE: u32 = 50;
/// Larger requests are clamped to this.
const MAX_PAGE_SIZE: u32 = 1000;

/// 0 → [`DEFAULT_PAGE_SIZE`], otherwise clamped to `1..=MAX_PAGE_SIZE`.
pub(crate) fn clamp_page_size(page_size: u32) -> u32 {
    match page_size {
        0 => DEFAULT_PAGE_SIZE,
        n => n.min(MAX_PAGE_SIZE),
    }
}

/// Parses a page token made of `N` dot-separated decimal integers (the keyset
/// position of the last row returned). An absent or empty token is the first page.
fn parse_token<const N: usize>(token: Option<&str>) -> Result<Option<[i64; N]>, StoreError> {
    let token = match token {
        None | Some("") => return Ok(None),
        Some(t) => t,
    };
    let bad = || StoreError::InvalidPageToken {
        token: token.chars().take(64).collect(),
    };
    let mut out = [0i64; N];
    let mut parts = token.split('.');
    for slot in &mut out {
        let part = parts.next().ok_or_else(bad)?;
        // Only what format_token writes: optional '-', then ASCII digits.
        let digits = part.strip_prefix('-').unwrap_or(part);
        if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
            return Err(bad());
        }
        *slot = i64::from_str(part).map_err(|_| bad())?;
    }
    if parts.next().is_some() {
        return Err(bad());
    }
    Ok(Some(out))
}

fn format_token(parts: &[i64]) -> String {
    parts
        .iter()
        .map(i64::to_string)
        .collect::<Vec<_>>()
        .join(".")
}

/// Cuts a result fetched with `LIMIT page_size + 1` down to the page, with a
/// token when the extra row shows that more follow.
fn into_page<T>(mut rows: Vec<T>, page_size: u32, key: impl Fn(&T) -> Vec<i64>) -> Page<T> {
    let page_size = page_size as usize;
    let next_page_token = if rows.len() > page_size {
        rows.truncate(page_size);
        rows.last().map(|last| format_token(&key(last)))
    } else {
        None
    };
    Page {
        items: rows,
        next_page_token,
    }
}

/// Every migration in `migrations/`, embedded at build time.
pub(crate) static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// The handle every layer shares. Cloning is cheap (the pool is reference-counted).
#[derive(Clone)]
pub struct Store {
    pool: SqlitePool,
    /// Per recipient, how many committed writes changed what a Fuse stream
    /// opens on (active version, wear evidence, the recipient itself):
    /// caches above the store compare it to know they are current.
    generations: Arc<Mutex<HashMap<String, u64>>>,
}

impl fmt::Debug for Store {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Store")
            .field("connections", &self.pool.size())
            .finish_non_exhaustive()
    }
}

impl Store {
    /// Opens (creating if missing) the database at `path` and applies pending migrations.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        Store::open_with(path, None).await
    }

    /// [`Store::open`], the database growing to at most `max_bytes` (SQLite's
    /// `max_page_count` on every connection; past it a write fails whole with
    /// [`StoreError::Full`], as on a full disk).
    pub async fn open_with(path: &Path, max_bytes: Option<u64>) -> Result<Store, StoreError> {
        // Connection options, not PRAGMAs through the pool: a PRAGMA sent through
        // the pool reaches one connection only; these apply to every connection.
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a commit that returned survives power loss (WAL + NORMAL may not).
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(BUSY_TIMEOUT);
        // Migrations run on a connection of their own, closed after: one
        // (0004) turns foreign keys off while it rebuilds a table, and that
        // setting must never reach a connection that serves requests.
        let mut conn = options.connect().await?;
        MIGRATOR.run(&mut conn).await?;
        conn.close().await?;
        let options = match max_bytes {
            // Pages of SQLite's default size, which every database here has.
            Some(bytes) => options.pragma("max_page_count", (bytes / 4096).max(1).to_string()),
            None => options,
        };
        let pool = SqlitePoolOptions::new()
            .max_connections(MAX_CONNECTIONS)
            .connect_with(options)
            .await?;
        Ok(Store {
            pool,
            generations: Arc::default(),
        })
    }

    /// The recipient's generation: read it *before* reading what it
    /// guards, and a value cached with it is current while it is unchanged.
    pub(crate) fn generation(&self, recipient_id: &str) -> u64 {
        let g = self.generations.lock().unwrap_or_else(|e| e.into_inner());
        g.get(recipient_id).copied().unwrap_or(0)
    }

    /// After a commit that changed what [`Self::generation`] guards.
    fn touch(&self, recipient_id: &str) {
        let mut g = self.generations.lock().unwrap_or_else(|e| e.into_inner());
        *g.entry(recipient_id.to_string()).or_insert(0) += 1;
    }

    /// The pool, for tests; production code goes through the methods.
    #[cfg(test)]
    pub(crate) fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// `PRAGMA integrity_check`: `"ok"` for a healthy file, else SQLite's findings.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        let lines: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&self.pool)
            .await?;
        Ok(lines.join("\n"))
    }

    /// A consistent copy of the whole database at `out` (`VACUUM INTO`: one
    /// read transaction, so it is safe while the server writes). `out` must
    /// not exist yet.
    pub async fn backup_to(&self, out: &Path) -> Result<(), StoreError> {
        let out = out.to_str().ok_or_else(|| StoreError::InvalidArgument {
            field: "out",
            message: "the backup path must be valid UTF-8".into(),
        })?;
        sqlx::query("VACUUM INTO ?")
            .bind(out)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// `PRAGMA quick_check` of a database file (a backup), opened read-only
    /// and apart from any pool: "ok", or what SQLite found wrong.
    pub async fn quick_check_file(path: &Path) -> Result<String, StoreError> {
        let mut conn = SqliteConnectOptions::new()
            .filename(path)
            .read_only(true)
            .connect()
            .await?;
        let rows: Vec<String> = sqlx::query_scalar("PRAGMA quick_check")
            .fetch_all(&mut conn)
            .await?;
        conn.close().await?;
        Ok(rows.join("; "))
    }

    /// Closes every connection (checkpointing the WAL); later calls fail.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// A write transaction holding SQLite's write lock from its first statement.
    async fn begin_write(&self) -> Result<Transaction<'static, Sqlite>, StoreError> {
        Ok(self.pool.begin_with("BEGIN IMMEDIATE").await?)
    }
}
