//! Migration 0004 on a database 0001–0003 made: every row kept (no cascade
//! while `recipients` is rebuilt), foreign keys enforced again after it,
//! external codes unique per clinic, and the server key made once.

use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection};

use super::{MIGRATOR, NewRecipient, Store, StoreError};

fn recipient(clinic: Option<&str>, code: &str) -> NewRecipient {
    NewRecipient {
        external_code: code.into(),
        display_name: code.into(),
        sensors: vec![("s1".into(), "T8".into())],
        notes: String::new(),
        clinic_id: clinic.map(str::to_string),
    }
}

#[tokio::test]
async fn migration_0004_keeps_every_row_and_scopes_codes_to_clinics() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.db");
    let mut conn = SqliteConnectOptions::new()
        .filename(&path)
        .create_if_missing(true)
        .foreign_keys(true)
        .connect()
        .await
        .unwrap();
    MIGRATOR.run_to(3, &mut conn).await.unwrap();
    for sql in [
        "INSERT INTO clinics (id, display_name, created_at) VALUES ('c1', 'One', 1), ('c2', 'Two', 1)",
        "INSERT INTO recipients (seq, id, external_code, display_name, notes, created_at, updated_at, clinic_id) \
         VALUES (7, 'r1', 'X-1', 'R one', 'kept', 1, 2, 'c1'), (9, 'r2', 'Y-1', 'R two', '', 1, 1, NULL)",
        "INSERT INTO recipient_sensors (recipient_id, position, name, site) VALUES ('r1', 0, 's1', 'T8')",
        "INSERT INTO sessions (id, recipient_id, kind, sample_rate_hz, sensors_json, recorded_at, created_at, \
         frame_count, trial_count, duration_s, reference_frames) \
         VALUES ('sess1', 'r1', 'wear', 100, '[\"s1\"]', 1, 1, 1, 1, 0.0, 0)",
        "INSERT INTO tokens (id, secret_sha256, role, recipient_id, created_at, created_by) \
         VALUES ('t1', x'00', 'device', 'r1', 1, 'test')",
    ] {
        sqlx::query(sql).execute(&mut conn).await.unwrap();
    }
    conn.close().await.unwrap();

    let store = Store::open(&path).await.unwrap();
    let r1 = store.get_recipient("r1").await.unwrap();
    assert_eq!(
        (
            r1.external_code.as_str(),
            r1.notes.as_str(),
            r1.clinic_id.as_deref()
        ),
        ("X-1", "kept", Some("c1"))
    );
    assert_eq!(r1.sensors.len(), 1);
    let pool = store.pool().clone();
    let count = |sql: &'static str| {
        let pool = pool.clone();
        async move {
            sqlx::query_scalar::<_, i64>(sql)
                .fetch_one(&pool)
                .await
                .unwrap()
        }
    };
    assert_eq!(count("SELECT count(*) FROM sessions").await, 1);
    assert_eq!(count("SELECT count(*) FROM tokens").await, 1);
    assert_eq!(
        count("SELECT max(seq) FROM recipients").await,
        9,
        "seq kept"
    );
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    let dangling: Vec<(String,)> = sqlx::query_as("PRAGMA foreign_key_check")
        .fetch_all(store.pool())
        .await
        .unwrap_or_default();
    assert!(dangling.is_empty());

    // Codes are per clinic; clinic-less recipients share one namespace.
    store
        .insert_recipient(recipient(Some("c2"), "X-1"))
        .await
        .unwrap();
    for taken in [recipient(Some("c1"), "X-1"), recipient(None, "Y-1")] {
        match store.insert_recipient(taken).await {
            Err(StoreError::AlreadyExists { field, .. }) => assert_eq!(field, "external_code"),
            other => panic!("expected AlreadyExists, got {other:?}"),
        }
    }

    // Foreign keys are on again on every serving connection: a delete
    // cascades, a dangling child is refused.
    let mut conns = Vec::new();
    for _ in 0..4 {
        let mut c = store.pool().acquire().await.unwrap();
        let on: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
            .fetch_one(&mut *c)
            .await
            .unwrap();
        assert_eq!(on, 1);
        conns.push(c);
    }
    drop(conns);
    sqlx::query("DELETE FROM recipients WHERE id = 'r1'")
        .execute(store.pool())
        .await
        .unwrap();
    assert_eq!(count("SELECT count(*) FROM sessions").await, 0);
    assert_eq!(count("SELECT count(*) FROM tokens").await, 0);
    let orphan = sqlx::query(
        "INSERT INTO recipient_sensors (recipient_id, position, name, site) VALUES ('nobody', 0, 's', '')",
    )
    .execute(store.pool())
    .await;
    assert!(orphan.is_err());

    // The page-token key is made once and kept.
    let key = store.page_token_key().await.unwrap();
    assert_eq!(store.page_token_key().await.unwrap(), key);
    store.close().await;
    let store = Store::open(&path).await.unwrap();
    assert_eq!(store.page_token_key().await.unwrap(), key);
    assert_ne!(key, [0u8; 32]);
}
