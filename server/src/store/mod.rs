//! Persistence: every SQL statement of the service lives in this module.
//!
//! One SQLite file in WAL mode ([`Store::open`]) or one PostgreSQL database
//! shared by any number of replicas ([`Store::open_database`]); `db.rs` is the
//! seam between the SQL, written once, and the two backends. Each aggregate
//! has its own file (recipients, sessions, calibrations, jobs); session frames
//! are stored as checksummed binary chunks (`frames`).
//!
//! Rules every function here follows:
//! - write transactions start with [`db::Pool::begin_write`] (`BEGIN
//!   IMMEDIATE` on SQLite, the store's advisory lock on PostgreSQL), so
//!   concurrent writers queue instead of failing when a deferred transaction
//!   tries to upgrade, and read-then-write code sees no writer in between;
//! - a multi-row change (a session and its frames, a finished job and its
//!   calibration) is one transaction, so readers see it whole or not at all;
//! - queries are runtime-checked (`sqlx::query`), there is no build-time database.

use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::postgres::{PgConnectOptions, PgDatabaseError, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{ConnectOptions, Connection};

mod access;
mod activation_reasons;
mod calibrations;
mod db;
mod drift;
mod frames;
mod jobs;
mod keys;
mod location;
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
// For the page-size arithmetic in `api::text_limits`' tests.
#[cfg(test)]
pub(crate) use calibrations::MAX_CALIBRATION_PAGE_SIZE;
pub use db::Backend;
pub(crate) use drift::{
    NewWearSummary, RecalibrationRequestRecord, WearSource, WearSummaryRecord, WearWindows,
};
pub(crate) use frames::CHUNK_FRAMES;
pub(crate) use jobs::{JobRecord, JobState};
pub use location::{DEFAULT_PG_POOL_SIZE, Database};
pub(crate) use recipients::{NewRecipient, Recipient};
pub(crate) use requests::RequestKey;
pub(crate) use sessions::{
    NewSession, RecordingLease, SessionFollowUp, SessionKind, SessionRecord, SessionState,
};

/// How long a connection waits for another writer before giving up.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);
/// What the WAL is cut back to after a checkpoint (`PRAGMA journal_size_limit`).
pub(crate) const WAL_SIZE_LIMIT_BYTES: u64 = 64 * 1024 * 1024;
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
    /// The database cannot be reached (it is down, restarting, or the
    /// network to it is): nothing was written, or the transaction rolled
    /// back with its connection. The pool reconnects on a later call, so
    /// the same call passes once the database is back, without a restart.
    #[error("database unreachable: {0}")]
    Unavailable(sqlx::Error),
    #[error("database error: {0}")]
    Database(sqlx::Error),
    #[error("migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

/// Overload (a pool timeout, `SQLITE_BUSY`/`SQLITE_LOCKED`) becomes
/// [`StoreError::Overloaded`], a lost connection [`StoreError::Unavailable`],
/// a full disk [`StoreError::Full`], everything else [`StoreError::Database`].
impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> StoreError {
        if is_overload(&e) {
            StoreError::Overloaded(e)
        } else if is_connection_lost(&e) {
            StoreError::Unavailable(e)
        } else if is_full(&e) {
            StoreError::Full(e)
        } else {
            StoreError::Database(e)
        }
    }
}

/// PostgreSQL's SQLSTATE of `e`, when PostgreSQL raised it.
pub(super) fn pg_code(e: &sqlx::Error) -> Option<String> {
    match e {
        sqlx::Error::Database(db) => db
            .try_downcast_ref::<PgDatabaseError>()
            .map(|pg| pg.code().to_string()),
        _ => None,
    }
}

/// SQLite's result code of `e` (primary or extended), when SQLite raised it.
fn sqlite_code(e: &sqlx::Error) -> Option<i64> {
    match e {
        sqlx::Error::Database(db) if db.try_downcast_ref::<PgDatabaseError>().is_none() => {
            db.code().and_then(|c| c.parse::<i64>().ok())
        }
        _ => None,
    }
}

/// `SQLITE_FULL` (13), in its primary or an extended code; PostgreSQL's
/// `disk_full` (53100).
fn is_full(e: &sqlx::Error) -> bool {
    const SQLITE_FULL: i64 = 13;
    if let Some(code) = pg_code(e) {
        return code == "53100";
    }
    sqlite_code(e).is_some_and(|c| c & 0xff == SQLITE_FULL)
}

fn is_overload(e: &sqlx::Error) -> bool {
    const SQLITE_BUSY: i64 = 5;
    const SQLITE_LOCKED: i64 = 6;
    if matches!(e, sqlx::Error::PoolTimedOut) {
        return true;
    }
    if let Some(code) = pg_code(e) {
        // serialization_failure, deadlock_detected, lock_not_available,
        // too_many_connections: nothing was written, a retry may pass.
        return matches!(code.as_str(), "40001" | "40P01" | "55P03" | "53300");
    }
    // The extended code's low byte is the primary code.
    sqlite_code(e).is_some_and(|c| matches!(c & 0xff, SQLITE_BUSY | SQLITE_LOCKED))
}

/// The database went away (a lost connection, a server shutting down or
/// starting): the pool reconnects on the next call.
fn is_connection_lost(e: &sqlx::Error) -> bool {
    if let Some(code) = pg_code(e) {
        // connection_exception (08…), admin/crash shutdown, cannot_connect_now.
        return code.starts_with("08") || matches!(code.as_str(), "57P01" | "57P02" | "57P03");
    }
    matches!(
        e,
        sqlx::Error::PoolClosed | sqlx::Error::WorkerCrashed | sqlx::Error::Io(_)
    )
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
            StoreError::Overloaded(_) | StoreError::Full(_) | StoreError::Unavailable(_) => true,
            StoreError::Database(e) => is_overload(e) || is_connection_lost(e),
            _ => false,
        }
    }
}

/// Maps a violated UNIQUE constraint to the client-facing field it protects;
/// every other error passes through as [`StoreError::Database`].
///
/// SQLite names the columns, not the constraint, in its message
/// (`UNIQUE constraint failed: recipients.external_code`), so that is what is
/// matched there; PostgreSQL reports the constraint's name, which
/// `migrations/postgres/` gives each one for this table.
fn map_constraint(err: sqlx::Error) -> StoreError {
    /// (SQLite's message ends with, PostgreSQL's constraint, field, message)
    const UNIQUE_FIELDS: &[(&str, &str, &str, &str)] = &[
        (
            // 0004: unique per clinic (an expression index, named so).
            "index 'recipients_clinic_code_key'",
            "recipients_clinic_code_key",
            "external_code",
            "this clinic already has a recipient with this external code",
        ),
        (
            "recipient_sensors.recipient_id, recipient_sensors.name",
            "recipient_sensors_name_key",
            "sensors",
            "sensor names must be unique within a recipient",
        ),
        (
            "clinics.display_name",
            "clinics_display_name_key",
            "display_name",
            "a clinic with this name already exists",
        ),
        (
            "request_ids.caller, request_ids.request_id",
            "request_ids_pkey",
            "request_id",
            "a request with this request_id committed while this one ran",
        ),
        (
            "calibrations.job_id",
            "calibrations_job_id_key",
            "job_id",
            "this job has already produced a calibration",
        ),
    ];
    if let sqlx::Error::Database(db) = &err {
        if db.kind() == sqlx::error::ErrorKind::UniqueViolation {
            let msg = db.message();
            let constraint = db.constraint();
            for &(columns, name, field, message) in UNIQUE_FIELDS {
                if msg.ends_with(columns) || constraint == Some(name) {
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

/// Inside a write transaction that changed what [`Store::generation`] guards
/// for `recipient_id`: bumps it, committed with the change.
async fn touch(conn: &mut db::Conn, recipient_id: &str) -> Result<(), StoreError> {
    db::query("UPDATE recipients SET generation = generation + 1 WHERE id = ?")
        .bind(recipient_id)
        .execute(conn)
        .await?;
    Ok(())
}

/// Every SQLite migration (`migrations/sqlite/`), embedded at build time.
pub(crate) static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/sqlite");
/// The PostgreSQL schema (`migrations/postgres/`), embedded at build time.
pub(crate) static PG_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

/// How long a PostgreSQL call waits for a free connection (SQLite's busy
/// timeout, for the same reason): past it the call is `Overloaded`.
const PG_ACQUIRE_TIMEOUT: Duration = BUSY_TIMEOUT;

/// The handle every layer shares. Cloning is cheap (the pool is reference-counted).
#[derive(Clone)]
pub struct Store {
    pool: db::Pool,
}

impl fmt::Debug for Store {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Store")
            .field("backend", &self.pool.backend())
            .field("connections", &self.pool.size())
            .finish_non_exhaustive()
    }
}

/// What only SQLite has refuses on PostgreSQL with this error.
fn sqlite_only(what: &'static str, instead: &str) -> StoreError {
    StoreError::FailedPrecondition {
        field: what,
        message: format!("{what} exists for a SQLite database only; on PostgreSQL {instead}"),
    }
}

impl Store {
    /// Opens (creating if missing) the database at `path` and applies pending migrations.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        Store::open_with(path, None).await
    }

    /// Opens either backend and applies pending migrations. `max_bytes`
    /// (SQLite only, see [`Store::open_with`]) is refused on PostgreSQL;
    /// `pool_size` is PostgreSQL's connection count (SQLite keeps its own).
    pub async fn open_database(
        db: &Database,
        max_bytes: Option<u64>,
        pool_size: u32,
    ) -> Result<Store, StoreError> {
        match db {
            Database::Sqlite(path) => Store::open_with(path, max_bytes).await,
            Database::Postgres(_) if max_bytes.is_some() => Err(sqlite_only(
                "max_db_bytes",
                "limit the database's size with the server's own quotas or disk",
            )),
            Database::Postgres(url) => Store::open_postgres(url, pool_size).await,
        }
    }

    /// Connects to PostgreSQL at `url`, applies pending migrations (each in
    /// its own transaction; sqlx holds an advisory lock meanwhile, so
    /// replicas starting together migrate once) and keeps a pool of
    /// `pool_size` connections. A connection that breaks is replaced on a
    /// later call: a database that went away and came back needs no restart.
    pub async fn open_postgres(url: &str, pool_size: u32) -> Result<Store, StoreError> {
        let options = PgConnectOptions::from_str(url)?;
        let pool = PgPoolOptions::new()
            .max_connections(pool_size.max(1))
            .acquire_timeout(PG_ACQUIRE_TIMEOUT)
            .connect_with(options)
            .await?;
        PG_MIGRATOR.run(&pool).await?;
        Ok(Store {
            pool: db::Pool::Postgres(pool),
        })
    }

    /// Which engine this store runs on.
    pub fn backend(&self) -> Backend {
        self.pool.backend()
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
            // SQLite reuses a WAL but never shrinks it: without a limit a burst
            // (50 uploads and fits at once in the soak) left a 322 MiB WAL
            // until restart. With it the file is cut back at each checkpoint.
            .pragma("journal_size_limit", WAL_SIZE_LIMIT_BYTES.to_string())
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
            pool: db::Pool::Sqlite(pool),
        })
    }

    /// The recipient's generation: read it *before* reading what it
    /// guards, and a value cached with it is current while it is unchanged.
    /// It is a column bumped in the transaction of every write it guards
    /// ([`touch`]), so a write by any process (another replica) is seen;
    /// `u64::MAX` for a recipient that does not exist (any cache is stale).
    pub(crate) async fn generation(&self, recipient_id: &str) -> Result<u64, StoreError> {
        let g: Option<i64> = db::query_scalar("SELECT generation FROM recipients WHERE id = ?")
            .bind(recipient_id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(g.map_or(u64::MAX, |g| g.unsigned_abs()))
    }

    /// The SQLite pool, for SQLite-only tests (PRAGMAs, raw file damage).
    #[cfg(test)]
    pub(crate) fn pool(&self) -> &SqlitePool {
        match &self.pool {
            db::Pool::Sqlite(p) => p,
            db::Pool::Postgres(_) => panic!("a SQLite-only test ran on PostgreSQL"),
        }
    }

    /// The pool of either backend, for tests that run raw SQL on both.
    #[cfg(test)]
    fn db(&self) -> &db::Pool {
        &self.pool
    }

    fn sqlite_pool(&self, what: &'static str, instead: &str) -> Result<&SqlitePool, StoreError> {
        match &self.pool {
            db::Pool::Sqlite(p) => Ok(p),
            db::Pool::Postgres(_) => Err(sqlite_only(what, instead)),
        }
    }

    /// `PRAGMA integrity_check`: `"ok"` for a healthy file, else SQLite's findings.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        let pool = self.sqlite_pool("integrity_check", "PostgreSQL checks its own pages")?;
        let lines: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(pool)
            .await?;
        Ok(lines.join("\n"))
    }

    /// A consistent copy of the whole database at `out` (`VACUUM INTO`: one
    /// read transaction, so it is safe while the server writes). `out` must
    /// not exist yet.
    pub async fn backup_to(&self, out: &Path) -> Result<(), StoreError> {
        let pool = self.sqlite_pool("backup", "back up with pg_dump")?;
        let out = out.to_str().ok_or_else(|| StoreError::InvalidArgument {
            field: "out",
            message: "the backup path must be valid UTF-8".into(),
        })?;
        sqlx::query("VACUUM INTO ?").bind(out).execute(pool).await?;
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

    /// A write transaction holding the store's write lock from its first
    /// statement (see [`db::Pool::begin_write`]).
    async fn begin_write(&self) -> Result<db::Tx, StoreError> {
        Ok(self.pool.begin_write().await?)
    }
}
