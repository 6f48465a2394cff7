//! The store's one seam between its SQL and the two backends (SQLite, PostgreSQL).
//!
//! Every statement is written once, in the dialect both engines accept, with
//! SQLite's `?`/`?N` placeholders; [`Query`] keeps the bound values typed
//! ([`Value`]) and binds them when it runs on the backend at hand, rewriting
//! the placeholders to `$N` for PostgreSQL once per statement (cached).
//! [`Row::try_get`] decodes a column the same way on both.
//!
//! Where the dialects differ the store says so here or at the statement:
//! - write transactions: `BEGIN IMMEDIATE` on SQLite; on PostgreSQL a
//!   transaction-scoped advisory lock ([`WRITE_LOCK`]) taken first, see
//!   [`Pool::begin_write`];
//! - read transactions that must see one snapshot: `REPEATABLE READ` on
//!   PostgreSQL (SQLite's deferred transaction already is one);
//! - `INSERT OR IGNORE` is written `ON CONFLICT DO NOTHING` (both accept it);
//! - `a IS b` of non-NULL values is written `IS NOT DISTINCT FROM` (both);
//! - rowid keys are identity columns on PostgreSQL (`migrations/postgres/`);
//! - booleans are stored as 0/1 integers on both (a `bool` binds as BIGINT on
//!   PostgreSQL, so `flag = 1` and `CASE flag WHEN 1` read the same);
//! - `SUM()` of BIGINT is NUMERIC on PostgreSQL: cast it `AS BIGINT`;
//! - JSON paths differ (`json_extract` vs `->>`): such statements are given
//!   per backend with [`query_by_backend`];
//! - PRAGMAs, `VACUUM INTO`, `max_page_count` exist on SQLite only; those
//!   features refuse on PostgreSQL (see `Store`);
//! - a flag column is never a bare condition (`WHERE revoked`): compare it
//!   (`= 1`), since PostgreSQL's BIGINT is not a boolean.
//!
//! A store function written against sqlx and SQLite ports by name:
//! `sqlx::query`/`query_scalar` → `db::query`/`db::query_scalar` (one type
//! parameter), `SqliteConnection` → [`Conn`], `SqliteRow` → [`Row`]; its SQL
//! keeps its placeholders if it is in the common dialect above; a change of
//! schema is a new file in both `migrations/sqlite/` and `migrations/postgres/`.

use std::collections::HashMap;
use std::fmt;
use std::ops::{Deref, DerefMut};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use sqlx::pool::PoolConnection;
use sqlx::postgres::{PgPool, PgRow};
use sqlx::sqlite::{SqlitePool, SqliteRow};
use sqlx::{
    ColumnIndex, ConnectOptions, Connection, Postgres, Row as _, Sqlite, Transaction, TypeInfo,
    ValueRef,
};

/// The key of PostgreSQL's transaction-scoped advisory lock that every write
/// transaction takes first ("trunkcal" in ASCII, truncated to 8 bytes).
pub(super) const WRITE_LOCK: i64 = 0x7472_756e_6b63_616c;

/// Which engine a store runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// A connection pool of either backend.
#[derive(Clone, Debug)]
pub(super) enum Pool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

impl Pool {
    pub(super) fn backend(&self) -> Backend {
        match self {
            Pool::Sqlite(_) => Backend::Sqlite,
            Pool::Postgres(_) => Backend::Postgres,
        }
    }

    pub(super) fn size(&self) -> u32 {
        match self {
            Pool::Sqlite(p) => p.size(),
            Pool::Postgres(p) => p.size(),
        }
    }

    pub(super) async fn close(&self) {
        match self {
            Pool::Sqlite(p) => p.close().await,
            Pool::Postgres(p) => p.close().await,
        }
    }

    /// A connection of its own, outside any transaction (each statement
    /// commits by itself).
    pub(super) async fn acquire(&self) -> Result<Tx, sqlx::Error> {
        Ok(Tx(match self {
            Pool::Sqlite(p) => Conn::SqlitePooled(p.acquire().await?),
            Pool::Postgres(p) => Conn::PgPooled(pg_acquired(p, p.acquire().await).await?),
        }))
    }

    /// A read transaction that sees one snapshot throughout: SQLite's
    /// deferred transaction, PostgreSQL's REPEATABLE READ.
    pub(super) async fn begin(&self) -> Result<Tx, sqlx::Error> {
        Ok(Tx(match self {
            Pool::Sqlite(p) => Conn::SqliteTx(p.begin().await?),
            Pool::Postgres(p) => Conn::PgTx(
                pg_acquired(
                    p,
                    p.begin_with("BEGIN ISOLATION LEVEL REPEATABLE READ").await,
                )
                .await?,
            ),
        }))
    }

    /// A write transaction that holds the store's write lock from its first
    /// statement, so read-then-write code (the next version number, quotas)
    /// sees no other writer between its read and its write.
    ///
    /// SQLite: `BEGIN IMMEDIATE` (the database's one write lock). PostgreSQL:
    /// READ COMMITTED plus `pg_advisory_xact_lock(WRITE_LOCK)`, released at
    /// commit or rollback; every statement after it sees every write committed
    /// before it. The cost is SQLite's: writes of all replicas are serialised
    /// (reads are not). A per-recipient key would let writers of different
    /// recipients run together, but several writes (clinic codes, tokens,
    /// retention) span recipients, so one key is the one that is clearly right.
    pub(super) async fn begin_write(&self) -> Result<Tx, sqlx::Error> {
        match self {
            Pool::Sqlite(p) => Ok(Tx(Conn::SqliteTx(p.begin_with("BEGIN IMMEDIATE").await?))),
            Pool::Postgres(p) => {
                let mut tx = pg_acquired(p, p.begin().await).await?;
                sqlx::query("SELECT pg_advisory_xact_lock($1)")
                    .bind(WRITE_LOCK)
                    .execute(&mut *tx)
                    .await?;
                Ok(Tx(Conn::PgTx(tx)))
            }
        }
    }
}

/// How long [`pg_acquired`]'s probe waits for PostgreSQL to answer.
const PROBE_TIMEOUT: Duration = Duration::from_secs(1);

/// Tells a database that went away from a busy pool. sqlx answers
/// `PoolTimedOut` for both: no connection came free within the acquire
/// timeout, or none could be opened (the server is down and refusing, which
/// sqlx retries until the timeout). On that error one direct connection is
/// tried: if the server answers, the pool was busy (`PoolTimedOut` stays:
/// overloaded); if not, the error becomes an I/O error naming the database
/// and why it could not be reached, which the store reports as
/// [`StoreError::Unavailable`](super::StoreError::Unavailable).
async fn pg_acquired<T>(p: &PgPool, got: Result<T, sqlx::Error>) -> Result<T, sqlx::Error> {
    match got {
        Err(sqlx::Error::PoolTimedOut) => Err(probe(p).await),
        other => other,
    }
}

async fn probe(p: &PgPool) -> sqlx::Error {
    let options = p.connect_options();
    let name = format!(
        "PostgreSQL database {} at {}:{}",
        options.get_database().unwrap_or("(default)"),
        options.get_host(),
        options.get_port()
    );
    let lost = |kind, why: String| {
        sqlx::Error::Io(std::io::Error::new(
            kind,
            format!("{name} cannot be reached: {why}"),
        ))
    };
    match tokio::time::timeout(PROBE_TIMEOUT, options.connect()).await {
        Ok(Ok(conn)) => {
            conn.close().await.ok();
            sqlx::Error::PoolTimedOut
        }
        // Too many connections: the server is there, only full.
        Ok(Err(e)) if super::pg_code(&e).as_deref() == Some("53300") => sqlx::Error::PoolTimedOut,
        Ok(Err(sqlx::Error::Io(e))) => lost(e.kind(), e.to_string()),
        Ok(Err(e)) => lost(std::io::ErrorKind::NotConnected, e.to_string()),
        Err(_) => lost(
            std::io::ErrorKind::TimedOut,
            format!("no answer within {} s", PROBE_TIMEOUT.as_secs()),
        ),
    }
}

/// One connection, in a transaction or not.
#[derive(Debug)]
pub(super) enum Conn {
    SqliteTx(Transaction<'static, Sqlite>),
    SqlitePooled(PoolConnection<Sqlite>),
    PgTx(Transaction<'static, Postgres>),
    PgPooled(PoolConnection<Postgres>),
}

/// What [`Pool::begin`], [`Pool::begin_write`] and [`Pool::acquire`] return;
/// it derefs to the [`Conn`] that helpers take, and a transaction not
/// committed rolls back when dropped.
#[derive(Debug)]
pub(super) struct Tx(Conn);

impl Tx {
    /// Commits a transaction; a plain connection has nothing to commit.
    pub(super) async fn commit(self) -> Result<(), sqlx::Error> {
        match self.0 {
            Conn::SqliteTx(tx) => tx.commit().await,
            Conn::PgTx(tx) => tx.commit().await,
            Conn::SqlitePooled(_) | Conn::PgPooled(_) => Ok(()),
        }
    }
}

impl Deref for Tx {
    type Target = Conn;
    fn deref(&self) -> &Conn {
        &self.0
    }
}

impl DerefMut for Tx {
    fn deref_mut(&mut self) -> &mut Conn {
        &mut self.0
    }
}

/// Where a statement runs: the pool (a connection of its own, autocommit)
/// or a connection the caller holds.
#[derive(Debug)]
pub(super) enum Exec<'a> {
    Pool(&'a Pool),
    Conn(&'a mut Conn),
}

impl<'a> From<&'a Pool> for Exec<'a> {
    fn from(p: &'a Pool) -> Self {
        Exec::Pool(p)
    }
}

impl<'a> From<&'a mut Conn> for Exec<'a> {
    fn from(c: &'a mut Conn) -> Self {
        Exec::Conn(c)
    }
}

impl<'a> From<&'a mut Tx> for Exec<'a> {
    fn from(t: &'a mut Tx) -> Self {
        Exec::Conn(&mut t.0)
    }
}

/// A bound value, typed even when NULL (PostgreSQL types every parameter).
#[derive(Clone, Debug, PartialEq)]
pub(super) enum Value {
    Int(Option<i64>),
    Real(Option<f64>),
    Text(Option<String>),
    Blob(Option<Vec<u8>>),
    /// 0/1 on both backends (see the module notes).
    Bool(Option<bool>),
}

macro_rules! value_from {
    ($variant:ident: $($t:ty => $conv:expr),* $(,)?) => {$(
        impl From<$t> for Value {
            #[allow(clippy::redundant_closure_call)]
            fn from(v: $t) -> Value {
                Value::$variant(($conv)(v))
            }
        }
    )*};
}

value_from!(Int:
    i64 => Some,
    Option<i64> => |v| v,
    i32 => |v: i32| Some(i64::from(v)),
    u32 => |v: u32| Some(i64::from(v)),
);
value_from!(Real: f64 => Some, Option<f64> => |v| v);
value_from!(Bool: bool => Some, Option<bool> => |v| v);
value_from!(Text:
    &str => |v: &str| Some(v.to_string()),
    String => Some,
    &String => |v: &String| Some(v.clone()),
    Option<&str> => |v: Option<&str>| v.map(str::to_string),
    Option<String> => |v| v,
    &Option<String> => |v: &Option<String>| v.clone(),
    Option<&String> => |v: Option<&String>| v.cloned(),
);
value_from!(Blob:
    Vec<u8> => Some,
    &[u8] => |v: &[u8]| Some(v.to_vec()),
    &Vec<u8> => |v: &Vec<u8>| Some(v.clone()),
    Option<Vec<u8>> => |v| v,
);

/// The outcome of a statement that returns no rows.
#[derive(Clone, Copy, Debug)]
pub(super) struct Done {
    rows_affected: u64,
}

impl Done {
    pub(super) fn rows_affected(&self) -> u64 {
        self.rows_affected
    }
}

/// A statement and its bound values.
#[derive(Clone, Debug)]
#[must_use = "a query does nothing until it is executed"]
pub(super) struct Query {
    sqlite: &'static str,
    /// The same statement for PostgreSQL when the dialects differ beyond
    /// placeholders (still with `?` placeholders).
    postgres: Option<&'static str>,
    args: Vec<Value>,
}

/// A statement both backends accept (placeholders aside).
pub(super) fn query(sql: &'static str) -> Query {
    Query {
        sqlite: sql,
        postgres: None,
        args: Vec::new(),
    }
}

/// A statement written per backend, both with `?` placeholders bound in the
/// same order.
pub(super) fn query_by_backend(sqlite: &'static str, postgres: &'static str) -> Query {
    Query {
        sqlite,
        postgres: Some(postgres),
        args: Vec::new(),
    }
}

/// A statement whose rows are one column, decoded as `T`.
pub(super) fn query_scalar<T: FromDb>(sql: &'static str) -> QueryScalar<T> {
    QueryScalar {
        query: query(sql),
        _t: std::marker::PhantomData,
    }
}

macro_rules! bind_all {
    ($q:expr, $args:expr, $bool:expr) => {{
        let mut q = $q;
        for v in $args {
            q = match v {
                Value::Int(v) => q.bind(*v),
                Value::Real(v) => q.bind(*v),
                Value::Text(v) => q.bind(v.as_deref()),
                Value::Blob(v) => q.bind(v.as_deref()),
                #[allow(clippy::redundant_closure_call)]
                Value::Bool(v) => q.bind(($bool)(*v)),
            };
        }
        q
    }};
}

macro_rules! run {
    ($self:ident, $exec:expr, $method:ident, $sqlite_map:expr, $pg_map:expr) => {{
        let sqlite = || {
            bind_all!(
                sqlx::query::<Sqlite>($self.sqlite),
                &$self.args,
                |b: Option<bool>| b
            )
        };
        // Flags are 0/1 BIGINT columns on PostgreSQL (see the module notes).
        let pg = || {
            bind_all!(
                sqlx::query::<Postgres>(postgres_sql($self.postgres.unwrap_or($self.sqlite))),
                &$self.args,
                |b: Option<bool>| b.map(i64::from)
            )
        };
        match $exec.into() {
            Exec::Pool(Pool::Sqlite(p)) => sqlite().$method(p).await.map($sqlite_map),
            Exec::Pool(Pool::Postgres(p)) => {
                pg_acquired(p, pg().$method(p).await).await.map($pg_map)
            }
            Exec::Conn(Conn::SqliteTx(c)) => sqlite().$method(&mut **c).await.map($sqlite_map),
            Exec::Conn(Conn::SqlitePooled(c)) => sqlite().$method(&mut **c).await.map($sqlite_map),
            Exec::Conn(Conn::PgTx(c)) => pg().$method(&mut **c).await.map($pg_map),
            Exec::Conn(Conn::PgPooled(c)) => pg().$method(&mut **c).await.map($pg_map),
        }
    }};
}

impl Query {
    pub(super) fn bind(mut self, v: impl Into<Value>) -> Self {
        self.args.push(v.into());
        self
    }

    pub(super) async fn execute<'e>(self, e: impl Into<Exec<'e>>) -> Result<Done, sqlx::Error> {
        run!(
            self,
            e,
            execute,
            |r| Done {
                rows_affected: r.rows_affected()
            },
            |r| Done {
                rows_affected: r.rows_affected()
            }
        )
    }

    pub(super) async fn fetch_all<'e>(
        self,
        e: impl Into<Exec<'e>>,
    ) -> Result<Vec<Row>, sqlx::Error> {
        run!(
            self,
            e,
            fetch_all,
            |rows| rows.into_iter().map(Row::Sqlite).collect(),
            |rows| rows.into_iter().map(Row::Postgres).collect()
        )
    }

    pub(super) async fn fetch_optional<'e>(
        self,
        e: impl Into<Exec<'e>>,
    ) -> Result<Option<Row>, sqlx::Error> {
        run!(self, e, fetch_optional, |r| r.map(Row::Sqlite), |r| r
            .map(Row::Postgres))
    }

    pub(super) async fn fetch_one<'e>(self, e: impl Into<Exec<'e>>) -> Result<Row, sqlx::Error> {
        run!(self, e, fetch_one, Row::Sqlite, Row::Postgres)
    }
}

/// [`Query`] whose rows are decoded from their first column.
#[derive(Clone, Debug)]
#[must_use = "a query does nothing until it is executed"]
pub(super) struct QueryScalar<T> {
    query: Query,
    _t: std::marker::PhantomData<fn() -> T>,
}

impl<T: FromDb> QueryScalar<T> {
    pub(super) fn bind(mut self, v: impl Into<Value>) -> Self {
        self.query = self.query.bind(v);
        self
    }

    pub(super) async fn fetch_optional<'e>(
        self,
        e: impl Into<Exec<'e>>,
    ) -> Result<Option<T>, sqlx::Error> {
        let row = self.query.fetch_optional(e).await?;
        row.map(|r| r.try_get(0)).transpose()
    }

    pub(super) async fn fetch_one<'e>(self, e: impl Into<Exec<'e>>) -> Result<T, sqlx::Error> {
        self.query.fetch_one(e).await?.try_get(0)
    }
}

/// `sql` with SQLite's placeholders as PostgreSQL's: `?N` → `$N`, a bare `?`
/// → one past the largest number so far (SQLite's own rule); quoted text and
/// identifiers are left alone. Each statement is rewritten once.
fn postgres_sql(sql: &'static str) -> &'static str {
    static CACHE: OnceLock<Mutex<HashMap<&'static str, &'static str>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Mutex::default);
    let mut cache = cache.lock().unwrap_or_else(|e| e.into_inner());
    // The statements are the store's string literals, a fixed set: leaking
    // one rewritten copy of each is bounded.
    cache
        .entry(sql)
        .or_insert_with(|| Box::leak(rewrite_placeholders(sql).into_boxed_str()))
}

pub(super) fn rewrite_placeholders(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 8);
    let mut chars = sql.chars().peekable();
    let mut quote: Option<char> = None;
    let mut max = 0u32;
    while let Some(c) = chars.next() {
        if let Some(q) = quote {
            out.push(c);
            if c == q {
                quote = None;
            }
            continue;
        }
        match c {
            '\'' | '"' => {
                quote = Some(c);
                out.push(c);
            }
            '?' => {
                let mut digits = String::new();
                while let Some(d) = chars.peek().filter(|d| d.is_ascii_digit()) {
                    digits.push(*d);
                    chars.next();
                }
                let n = if digits.is_empty() {
                    max + 1
                } else {
                    digits.parse().unwrap_or(u32::MAX)
                };
                max = max.max(n);
                out.push('$');
                out.push_str(&n.to_string());
            }
            _ => out.push(c),
        }
    }
    out
}

/// A result row of either backend.
#[derive(Debug)]
pub(super) enum Row {
    Sqlite(SqliteRow),
    Postgres(PgRow),
}

/// A column name or position, valid on both backends' rows.
pub(super) trait Index:
    ColumnIndex<SqliteRow> + ColumnIndex<PgRow> + Copy + fmt::Debug
{
}
impl<I: ColumnIndex<SqliteRow> + ColumnIndex<PgRow> + Copy + fmt::Debug> Index for I {}

impl Row {
    /// The column `i` as `T` (the second parameter is the index type, as in
    /// sqlx's `Row::try_get`).
    pub(super) fn try_get<T: FromDb, I: Index>(&self, i: I) -> Result<T, sqlx::Error> {
        match self {
            Row::Sqlite(r) => T::sqlite(r, i),
            Row::Postgres(r) => T::postgres(r, i),
        }
    }

    /// A BLOB/BYTEA column borrowed from the row (frames are read without a copy).
    pub(super) fn try_get_bytes<I: Index>(&self, i: I) -> Result<&[u8], sqlx::Error> {
        match self {
            Row::Sqlite(r) => r.try_get(i),
            Row::Postgres(r) => r.try_get(i),
        }
    }
}

/// A Rust value a column decodes to on both backends. PostgreSQL's integer
/// widths (COUNT is BIGINT, a literal `1` INTEGER) and its booleans (a
/// comparison) decode as SQLite's do.
pub(super) trait FromDb: Sized {
    fn sqlite<I: Index>(row: &SqliteRow, i: I) -> Result<Self, sqlx::Error>;
    fn postgres<I: Index>(row: &PgRow, i: I) -> Result<Self, sqlx::Error>;
}

fn pg_type<I: Index>(row: &PgRow, i: I) -> Result<String, sqlx::Error> {
    let raw = row.try_get_raw(i)?;
    Ok(raw.type_info().name().to_string())
}

impl FromDb for i64 {
    fn sqlite<I: Index>(row: &SqliteRow, i: I) -> Result<Self, sqlx::Error> {
        row.try_get(i)
    }
    fn postgres<I: Index>(row: &PgRow, i: I) -> Result<Self, sqlx::Error> {
        match pg_type(row, i)?.as_str() {
            "INT4" => row.try_get::<i32, _>(i).map(i64::from),
            "INT2" => row.try_get::<i16, _>(i).map(i64::from),
            "BOOL" => row.try_get::<bool, _>(i).map(i64::from),
            _ => row.try_get(i),
        }
    }
}

impl FromDb for bool {
    fn sqlite<I: Index>(row: &SqliteRow, i: I) -> Result<Self, sqlx::Error> {
        row.try_get(i)
    }
    fn postgres<I: Index>(row: &PgRow, i: I) -> Result<Self, sqlx::Error> {
        match pg_type(row, i)?.as_str() {
            "BOOL" => row.try_get(i),
            _ => i64::postgres(row, i).map(|v| v != 0),
        }
    }
}

impl FromDb for f64 {
    fn sqlite<I: Index>(row: &SqliteRow, i: I) -> Result<Self, sqlx::Error> {
        row.try_get(i)
    }
    fn postgres<I: Index>(row: &PgRow, i: I) -> Result<Self, sqlx::Error> {
        match pg_type(row, i)?.as_str() {
            "FLOAT4" => row.try_get::<f32, _>(i).map(f64::from),
            _ => row.try_get(i),
        }
    }
}

macro_rules! from_db_plain {
    ($($t:ty),*) => {$(
        impl FromDb for $t {
            fn sqlite<I: Index>(row: &SqliteRow, i: I) -> Result<Self, sqlx::Error> {
                row.try_get(i)
            }
            fn postgres<I: Index>(row: &PgRow, i: I) -> Result<Self, sqlx::Error> {
                row.try_get(i)
            }
        }
    )*};
}
from_db_plain!(String, Vec<u8>);

impl<T: FromDb> FromDb for Option<T> {
    fn sqlite<I: Index>(row: &SqliteRow, i: I) -> Result<Self, sqlx::Error> {
        if row.try_get_raw(i)?.is_null() {
            Ok(None)
        } else {
            T::sqlite(row, i).map(Some)
        }
    }
    fn postgres<I: Index>(row: &PgRow, i: I) -> Result<Self, sqlx::Error> {
        if row.try_get_raw(i)?.is_null() {
            Ok(None)
        } else {
            T::postgres(row, i).map(Some)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::rewrite_placeholders;

    #[test]
    fn placeholders_follow_sqlites_numbering_outside_quotes() {
        assert_eq!(
            rewrite_placeholders("SELECT ? , ?, 'a?b' FROM t WHERE x = ?"),
            "SELECT $1 , $2, 'a?b' FROM t WHERE x = $3"
        );
        assert_eq!(
            rewrite_placeholders("WHERE seq > ? AND (?2 IS NULL OR c = ?2) LIMIT ?3"),
            "WHERE seq > $1 AND ($2 IS NULL OR c = $2) LIMIT $3"
        );
        // A bare `?` after `?3` is 4, as SQLite numbers it.
        assert_eq!(rewrite_placeholders("?3, ?, \"q?\""), "$3, $4, \"q?\"");
    }
}
