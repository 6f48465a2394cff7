//! Client-chosen request ids (Google AIP-155): a mutating RPC that carries a
//! `request_id` records it, with what it made, in the same transaction as
//! the change itself. A retry finds the row and gets the first result back;
//! a crash between the commit and the reply cannot make the retry act twice,
//! because the row and the change commit (or vanish) together.

use std::time::Duration;

use super::db::{self, Conn};

use super::{Store, StoreError, UnixMs};

/// How long a request id is honoured: a retry later than this acts again.
/// Rows this old are deleted by the next keyed write.
pub(crate) const RETENTION: Duration = Duration::from_secs(30 * 24 * 3600);

/// One caller's request id for one request. The api layer builds it (the
/// caller, the id as given, the RPC and a hash of the rest of the request).
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct RequestKey {
    /// The authenticated principal: ids are scoped to it.
    pub(crate) caller: String,
    pub(crate) request_id: String,
    pub(crate) rpc: &'static str,
    /// Hex SHA-256 of the RPC and the request without its id.
    pub(crate) request_hash: String,
}

/// What a recorded request id answered.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct RecordedRequest {
    pub(crate) rpc: String,
    pub(crate) request_hash: String,
    /// The resource name the first call returned.
    pub(crate) resource: String,
    pub(crate) created_at: UnixMs,
}

fn cutoff(now: UnixMs) -> i64 {
    now.0.saturating_sub(super::duration_ms(RETENTION))
}

/// Records `key` as having made `resource`, inside the caller's write
/// transaction; `None` records nothing. Also drops expired rows (including
/// an expired row of the same key, which would otherwise block this one). A
/// live row with the same key is `AlreadyExists { field: "request_id" }`:
/// a concurrent request with the same id committed first, and the whole
/// transaction must roll back.
pub(super) async fn record(
    conn: &mut Conn,
    key: Option<&RequestKey>,
    resource: &str,
) -> Result<(), StoreError> {
    let Some(key) = key else {
        return Ok(());
    };
    let now = UnixMs::now();
    db::query("DELETE FROM request_ids WHERE created_at < ?")
        .bind(cutoff(now))
        .execute(&mut *conn)
        .await?;
    db::query(
        "INSERT INTO request_ids (caller, request_id, rpc, request_hash, resource, created_at) \
         VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(&key.caller)
    .bind(&key.request_id)
    .bind(key.rpc)
    .bind(&key.request_hash)
    .bind(resource)
    .bind(now.0)
    .execute(&mut *conn)
    .await
    .map_err(super::map_constraint)?;
    Ok(())
}

impl Store {
    /// What `key`'s caller did with `key`'s request id within the retention,
    /// if anything (whatever the request was: the caller compares hashes).
    pub(crate) async fn recorded_request(
        &self,
        key: &RequestKey,
    ) -> Result<Option<RecordedRequest>, StoreError> {
        let row = db::query(
            "SELECT rpc, request_hash, resource, created_at FROM request_ids \
             WHERE caller = ? AND request_id = ? AND created_at >= ?",
        )
        .bind(&key.caller)
        .bind(&key.request_id)
        .bind(cutoff(UnixMs::now()))
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| {
            Ok(RecordedRequest {
                rpc: r.try_get("rpc")?,
                request_hash: r.try_get("request_hash")?,
                resource: r.try_get("resource")?,
                created_at: UnixMs(r.try_get("created_at")?),
            })
        })
        .transpose()
        .map_err(StoreError::Database)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::NewRecipient;
    use crate::store::tests::{open, recipient};

    fn key(caller: &str, id: &str, hash: &str) -> RequestKey {
        RequestKey {
            caller: caller.into(),
            request_id: id.into(),
            rpc: "CreateRecipient",
            request_hash: hash.into(),
        }
    }

    fn new(code: &str) -> NewRecipient {
        NewRecipient {
            clinic_id: None,
            external_code: code.into(),
            display_name: String::new(),
            sensors: vec![("s1".into(), String::new())],
            notes: String::new(),
        }
    }

    async fn jobs(store: &Store) -> i64 {
        db::query_scalar("SELECT COUNT(*) FROM jobs")
            .fetch_one(store.db())
            .await
            .unwrap()
    }

    /// The crash between commit and reply: whatever committed the write
    /// committed its id, so a retry after a restart finds it.
    #[tokio::test]
    async fn the_id_commits_with_the_write_and_survives_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.sqlite");
        let store = Store::open(&path).await.unwrap();
        let k = key("token:a", "id-1", "h1");
        let made = store
            .insert_recipient_keyed(new("A1"), Some(&k))
            .await
            .unwrap();
        store.close().await;
        let store = Store::open(&path).await.unwrap();
        let rec = store.recorded_request(&k).await.unwrap().unwrap();
        assert_eq!(rec.resource, format!("recipients/{}", made.id));
        assert_eq!(
            (rec.rpc.as_str(), rec.request_hash.as_str()),
            ("CreateRecipient", "h1")
        );
    }

    #[tokio::test]
    async fn a_refused_write_records_no_id() {
        let (_dir, store) = open().await;
        recipient(&store, "A1").await;
        let k = key("token:a", "id-1", "h1");
        let e = store
            .insert_recipient_keyed(new("A1"), Some(&k))
            .await
            .unwrap_err();
        assert!(
            matches!(
                e,
                StoreError::AlreadyExists {
                    field: "external_code",
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(store.recorded_request(&k).await.unwrap(), None);
    }

    /// Two calls with one id that both passed the lookup: the second one's
    /// transaction rolls back whole (no second job).
    #[tokio::test]
    async fn a_second_write_with_a_live_id_rolls_back() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let k = key("token:a", "id-1", "h1");
        let first = store
            .enqueue_job_keyed(&r.id, "{}", Some(&k))
            .await
            .unwrap();
        let e = store
            .enqueue_job_keyed(&r.id, "{}", Some(&k))
            .await
            .unwrap_err();
        assert!(
            matches!(
                e,
                StoreError::AlreadyExists {
                    field: "request_id",
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(jobs(&store).await, 1);
        let rec = store.recorded_request(&k).await.unwrap().unwrap();
        assert_eq!(rec.resource, format!("jobs/{}", first.id));
    }

    #[tokio::test]
    async fn ids_belong_to_their_caller() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let (a, b) = (key("token:a", "same", "h"), key("token:b", "same", "h"));
        let ja = store
            .enqueue_job_keyed(&r.id, "{}", Some(&a))
            .await
            .unwrap();
        assert_eq!(store.recorded_request(&b).await.unwrap(), None);
        let jb = store
            .enqueue_job_keyed(&r.id, "{}", Some(&b))
            .await
            .unwrap();
        assert_ne!(ja.id, jb.id);
        assert_eq!(jobs(&store).await, 2);
    }

    #[tokio::test]
    async fn ids_past_the_retention_are_forgotten_and_purged() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let k = key("token:a", "old", "h");
        let old = UnixMs::now().0 - super::super::duration_ms(RETENTION) - 1000;
        db::query(
            "INSERT INTO request_ids (caller, request_id, rpc, request_hash, resource, \
             created_at) VALUES (?, ?, 'CreateRecipient', 'h', 'jobs/x', ?)",
        )
        .bind(&k.caller)
        .bind(&k.request_id)
        .bind(old)
        .execute(store.db())
        .await
        .unwrap();
        assert_eq!(store.recorded_request(&k).await.unwrap(), None);
        // The expired row does not block the id's next use.
        let job = store
            .enqueue_job_keyed(&r.id, "{}", Some(&k))
            .await
            .unwrap();
        let rec = store.recorded_request(&k).await.unwrap().unwrap();
        assert_eq!(rec.resource, format!("jobs/{}", job.id));
        let rows: i64 = db::query_scalar("SELECT COUNT(*) FROM request_ids")
            .fetch_one(store.db())
            .await
            .unwrap();
        assert_eq!(rows, 1);
    }
}
