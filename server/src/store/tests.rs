//! Store tests against a real SQLite file in a temporary directory and, the
//! same tests through [`on_both_backends!`], against a fresh PostgreSQL
//! database (`trunkcal-testpg`: a throwaway cluster, or
//! `TRUNKCAL_TEST_POSTGRES_URL`).

use std::collections::HashSet;
use std::time::Duration;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tempfile::TempDir;

use super::frames::{CHUNK_FRAMES, tests::assert_bit_identical};
use super::recipients::SensorSite;
use super::sessions::SessionStats;
use super::*;
use trunkcal_engine::session::{Posture, RawFrame, Session};

pub(crate) const LEASE: Duration = Duration::from_secs(30);

pub(crate) async fn open() -> (TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("trunkcal.db")).await.unwrap();
    (dir, store)
}

/// A store on a fresh PostgreSQL database of its own (migrated).
pub(crate) async fn open_postgres() -> ((), Store) {
    let url = trunkcal_testpg::database().await;
    let store = Store::open_postgres(&url, 4).await.unwrap();
    ((), store)
}

/// Runs each test twice, as `NAME::sqlite::test` (a temporary SQLite file)
/// and `NAME::postgres::test` (a fresh PostgreSQL database): the body's
/// `open()` is the backend's.
macro_rules! on_both_backends {
    (#[tokio::test] async fn $name:ident() $body:block) => {
        mod $name {
            mod sqlite {
                #[allow(unused_imports)]
                use super::super::*;
                #[tokio::test]
                async fn test() $body
            }
            mod postgres {
                #[allow(unused_imports)]
                use super::super::*;
                use super::super::open_postgres as open;
                #[tokio::test]
                async fn test() $body
            }
        }
    };
}

pub(crate) use on_both_backends;

fn new_recipient(code: &str) -> NewRecipient {
    NewRecipient {
        clinic_id: None,
        external_code: code.to_string(),
        display_name: format!("Recipient {code}"),
        sensors: vec![
            ("s1".into(), "T1".into()),
            ("s2".into(), "L3".into()),
            ("s3".into(), "S1".into()),
        ],
        notes: String::new(),
    }
}

/// The writes without a request id, as most tests make them.
impl Store {
    pub(crate) async fn insert_recipient(
        &self,
        new: NewRecipient,
    ) -> Result<Recipient, StoreError> {
        self.insert_recipient_keyed(new, None).await
    }

    pub(crate) async fn enqueue_job(
        &self,
        recipient_id: &str,
        spec_json: &str,
    ) -> Result<JobRecord, StoreError> {
        self.enqueue_job_keyed(recipient_id, spec_json, None).await
    }

    pub(crate) async fn activate_calibration(
        &self,
        recipient_id: &str,
        version: i64,
        actor: &str,
    ) -> Result<CalibrationRecord, StoreError> {
        self.activate_calibration_with_reason(recipient_id, version, actor, "", None)
            .await
    }

    pub(crate) async fn insert_recalibration_request(
        &self,
        recipient_id: &str,
        reason: &str,
        requested_by: &str,
    ) -> Result<RecalibrationRequestRecord, StoreError> {
        self.insert_recalibration_request_keyed(recipient_id, reason, requested_by, None)
            .await
    }

    pub(crate) async fn resolve_recalibration_request(
        &self,
        id: &str,
        actor: &str,
        resolution: &str,
        activate: bool,
    ) -> Result<RecalibrationRequestRecord, StoreError> {
        self.resolve_recalibration_request_keyed(id, actor, resolution, activate, None)
            .await
    }

    /// A session without follow-ups (no wear summary, no request answered).
    pub(crate) async fn insert_session(
        &self,
        new: NewSession,
        session: &Session,
    ) -> Result<SessionRecord, StoreError> {
        let (record, _) = self
            .insert_session_with(new, session, SessionFollowUp::default())
            .await?;
        Ok(record)
    }
}

impl Store {
    /// Lets a running job's lease lapse, as a worker that died mid-fit
    /// leaves it.
    pub(crate) async fn lapse_lease(&self, job_id: &str) {
        db::query("UPDATE jobs SET lease_expires_at = 1 WHERE id = ?")
            .bind(job_id)
            .execute(self.db())
            .await
            .unwrap();
    }
}

pub(crate) async fn recipient(store: &Store, code: &str) -> Recipient {
    store.insert_recipient(new_recipient(code)).await.unwrap()
}

fn new_calibration(recipient_id: &str, job_id: &str) -> NewCalibration {
    NewCalibration {
        recipient_id: recipient_id.to_string(),
        job_id: job_id.to_string(),
        spec_json: r#"{"trials":"0-4"}"#.into(),
        document_json: r#"{"sensors":[]}"#.into(),
        default_fusion: "weighted".into(),
        training_metrics_json: "{}".into(),
        test_metrics_json: None,
        warnings_json: "[]".into(),
    }
}

/// Enqueues, claims and completes a job: one new calibration version.
pub(crate) async fn make_version(store: &Store, recipient_id: &str) -> CalibrationRecord {
    let job = store.enqueue_job(recipient_id, "{}").await.unwrap();
    let claimed = store.claim_next_job("w", LEASE).await.unwrap().unwrap();
    assert_eq!(claimed.id, job.id);
    store
        .complete_job(&job.id, "w", new_calibration(recipient_id, &job.id))
        .await
        .unwrap()
}

async fn count(store: &Store, sql: &'static str) -> i64 {
    db::query_scalar(sql).fetch_one(store.db()).await.unwrap()
}

/// A random valid session: dropouts with varied NaN payloads, -0.0, absent
/// references, every label.
fn random_session(rng: &mut ChaCha8Rng, n_sensors: usize, frames: usize) -> Session {
    let sensors = (0..n_sensors).map(|k| format!("imu-{k}")).collect();
    let mut t = 0.0;
    let frames = (0..frames)
        .map(|i| {
            t += rng.random_range(0.0..0.02);
            let readings = (0..n_sensors)
                .map(|_| {
                    if rng.random_bool(0.1) {
                        let payload = rng.random_range(0..(1u64 << 51));
                        let nan = f64::from_bits(0x7ff8_0000_0000_0000 | payload);
                        Vector3::new(nan, nan, nan)
                    } else if rng.random_bool(0.05) {
                        Vector3::new(-0.0, 0.0, -0.0)
                    } else {
                        Vector3::new(
                            rng.random_range(-1.0..1.0),
                            rng.random_range(-1.0..1.0),
                            rng.random_range(-1.0..1.0),
                        )
                    }
                })
                .collect();
            let label = match rng.random_range(0..6usize) {
                0 => None,
                k => Some(Posture::ALL[k - 1]),
            };
            RawFrame {
                t,
                trial: (i / 1000) as u32,
                label,
                ref_pitch: rng.random_bool(0.7).then(|| rng.random_range(-90.0..90.0)),
                ref_roll: rng.random_bool(0.7).then(|| rng.random_range(-90.0..90.0)),
                readings,
            }
        })
        .collect();
    Session::new(sensors, frames).unwrap()
}

fn new_session(recipient_id: &str, kind: SessionKind, recorded_at: i64) -> NewSession {
    NewSession {
        recipient_id: recipient_id.to_string(),
        kind,
        sample_rate_hz: 100.0,
        recorded_at: UnixMs(recorded_at),
        notes: "lab 2".into(),
    }
}

fn small_session() -> Session {
    random_session(&mut ChaCha8Rng::seed_from_u64(1), 2, 10)
}

// ---------------------------------------------------------------- schema

#[tokio::test]
async fn migrations_create_every_table() {
    let (_dir, store) = open().await;
    let tables: Vec<String> =
        sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
            .fetch_all(store.pool())
            .await
            .unwrap();
    for t in [
        "recipients",
        "recipient_sensors",
        "sessions",
        "session_chunks",
        "calibrations",
        "calibration_activations",
        "jobs",
        "_sqlx_migrations",
    ] {
        assert!(
            tables.iter().any(|x| x == t),
            "missing table {t}: {tables:?}"
        );
    }
    let indexes: Vec<String> =
        sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'index'")
            .fetch_all(store.pool())
            .await
            .unwrap();
    for i in ["jobs_state_seq_idx", "sessions_recipient_recorded_idx"] {
        assert!(indexes.iter().any(|x| x == i), "missing index {i}");
    }
}

#[tokio::test]
async fn reopening_runs_no_migration_twice() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let store = Store::open(&path).await.unwrap();
    let r = recipient(&store, "A1").await;
    store.close().await;
    let store = Store::open(&path).await.unwrap();
    assert_eq!(store.get_recipient(&r.id).await.unwrap(), r);
    assert_eq!(
        count(&store, "SELECT COUNT(*) FROM _sqlx_migrations").await,
        super::MIGRATOR.migrations.len() as i64
    );
}

#[tokio::test]
async fn every_pooled_connection_has_wal_foreign_keys_full_sync_and_a_wal_limit() {
    let (_dir, store) = open().await;
    // Hold several connections at once so they are distinct ones.
    let mut conns = Vec::new();
    for _ in 0..3 {
        conns.push(store.pool().acquire().await.unwrap());
    }
    for conn in &mut conns {
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(mode, "wal");
        let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(fk, 1);
        let sync: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(sync, 2, "synchronous = FULL");
        let busy: i64 = sqlx::query_scalar("PRAGMA busy_timeout")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(busy, 5000);
        let wal_limit: i64 = sqlx::query_scalar("PRAGMA journal_size_limit")
            .fetch_one(&mut **conn)
            .await
            .unwrap();
        assert_eq!(wal_limit as u64, super::WAL_SIZE_LIMIT_BYTES);
    }
    assert!(store.pool().size() >= 3);
}

#[tokio::test]
async fn integrity_check_is_ok() {
    let (_dir, store) = open().await;
    let r = recipient(&store, "A1").await;
    store
        .insert_session(new_session(&r.id, SessionKind::Mocap, 1), &small_session())
        .await
        .unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
}

on_both_backends! {
    #[tokio::test]
    async fn deleting_a_recipient_cascades_to_everything_it_owns() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let other = recipient(&store, "B2").await;
        store
            .insert_session(new_session(&r.id, SessionKind::Wear, 1), &small_session())
            .await
            .unwrap();
        let c = make_version(&store, &r.id).await;
        store
            .activate_calibration(&r.id, c.version, "me")
            .await
            .unwrap();
        make_version(&store, &other.id).await;
        store.enqueue_job(&r.id, "{}").await.unwrap();

        db::query("DELETE FROM recipients WHERE id = ?")
            .bind(&r.id)
            .execute(store.db())
            .await
            .unwrap();
        for (sql, left) in [
            ("SELECT COUNT(*) FROM recipient_sensors", 3),
            ("SELECT COUNT(*) FROM sessions", 0),
            ("SELECT COUNT(*) FROM session_chunks", 0),
            ("SELECT COUNT(*) FROM calibrations", 1),
            ("SELECT COUNT(*) FROM calibration_activations", 0),
            ("SELECT COUNT(*) FROM jobs", 1),
        ] {
            assert_eq!(count(&store, sql).await, left, "{sql}");
        }
        // PostgreSQL enforces every foreign key as it writes; SQLite is asked.
        if store.backend() == Backend::Sqlite {
            let violations = sqlx::query("PRAGMA foreign_key_check")
                .fetch_all(store.pool())
                .await
                .unwrap();
            assert!(violations.is_empty());
        }
    }
}

// ------------------------------------------------------------ recipients

on_both_backends! {
    #[tokio::test]
    async fn recipients_crud() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        assert_eq!(r.id.len(), 32);
        assert_eq!(r.active_version, None);
        assert_eq!(
            r.sensors,
            vec![
                SensorSite {
                    name: "s1".into(),
                    site: "T1".into()
                },
                SensorSite {
                    name: "s2".into(),
                    site: "L3".into()
                },
                SensorSite {
                    name: "s3".into(),
                    site: "S1".into()
                },
            ]
        );
        assert_eq!(store.get_recipient(&r.id).await.unwrap(), r);
        assert!(matches!(
            store.get_recipient("missing").await,
            Err(StoreError::NotFound {
                what: "recipient",
                ..
            })
        ));

        let u = store
            .update_recipient(&r.id, Some("left-handed".into()), None)
            .await
            .unwrap();
        assert_eq!(u.notes, "left-handed");
        assert_eq!(u.display_name, r.display_name);
        assert!(u.updated_at >= r.updated_at);
        let u = store
            .update_recipient(&r.id, None, Some("Renamed".into()))
            .await
            .unwrap();
        assert_eq!(
            (u.notes.as_str(), u.display_name.as_str()),
            ("left-handed", "Renamed")
        );
        assert_eq!(store.get_recipient(&r.id).await.unwrap(), u);
        assert_eq!(store.update_recipient(&r.id, None, None).await.unwrap(), u);
        assert!(matches!(
            store
                .update_recipient("missing", Some(String::new()), None)
                .await,
            Err(StoreError::NotFound { .. })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn duplicate_external_code_is_a_conflict_and_writes_nothing() {
        let (_dir, store) = open().await;
        recipient(&store, "A1").await;
        let err = store
            .insert_recipient(new_recipient("A1"))
            .await
            .unwrap_err();
        assert!(
            matches!(
                err,
                StoreError::AlreadyExists {
                    field: "external_code",
                    ..
                }
            ),
            "{err:?}"
        );
        assert_eq!(count(&store, "SELECT COUNT(*) FROM recipients").await, 1);
        assert_eq!(
            count(&store, "SELECT COUNT(*) FROM recipient_sensors").await,
            3
        );
    }
}

on_both_backends! {
    #[tokio::test]
    async fn duplicate_sensor_names_are_a_conflict() {
        let (_dir, store) = open().await;
        let mut new = new_recipient("A1");
        new.sensors.push(("s1".into(), "C7".into()));
        let err = store.insert_recipient(new).await.unwrap_err();
        assert!(
            matches!(
                err,
                StoreError::AlreadyExists {
                    field: "sensors",
                    ..
                }
            ),
            "{err:?}"
        );
        assert_eq!(count(&store, "SELECT COUNT(*) FROM recipients").await, 0);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn recipient_pages_return_every_row_exactly_once() {
        let (_dir, store) = open().await;
        let mut ids = Vec::new();
        for i in 0..23 {
            ids.push(recipient(&store, &format!("R{i:02}")).await.id);
        }
        let mut seen = Vec::new();
        let mut token: Option<String> = None;
        let mut pages = 0;
        loop {
            let page = store
                .list_recipients_in(None, 5, token.as_deref())
                .await
                .unwrap();
            assert!(page.items.len() <= 5);
            pages += 1;
            seen.extend(page.items.into_iter().map(|r| r.id));
            match page.next_page_token {
                Some(t) => token = Some(t),
                None => break,
            }
        }
        assert_eq!(pages, 5);
        assert_eq!(seen, ids, "creation order, no gaps, no repeats");

        // Exactly a page's worth: no empty trailing page.
        let page = store.list_recipients_in(None, 23, None).await.unwrap();
        assert_eq!(page.items.len(), 23);
        assert_eq!(page.next_page_token, None);
        // 0 means the default (50), huge is clamped, sensors are filled in.
        let page = store.list_recipients_in(None, 0, None).await.unwrap();
        assert_eq!(page.items.len(), 23);
        assert_eq!(page.items[0].sensors.len(), 3);
        assert_eq!(
            store
                .list_recipients_in(None, 1_000_000, None)
                .await
                .unwrap()
                .items
                .len(),
            23
        );
        assert_eq!(
            store
                .list_recipients_in(None, 10, Some(""))
                .await
                .unwrap()
                .items
                .len(),
            10
        );
    }
}

on_both_backends! {
    #[tokio::test]
    async fn malformed_page_tokens_are_rejected() {
        let (_dir, store) = open().await;
        recipient(&store, "A1").await;
        for bad in [
            "abc",
            "1.2",
            "+3",
            " 3",
            "3 ",
            "99999999999999999999",
            "-",
            "1e3",
        ] {
            let err = store
                .list_recipients_in(None, 10, Some(bad))
                .await
                .unwrap_err();
            assert!(
                matches!(err, StoreError::InvalidPageToken { .. }),
                "{bad:?}: {err:?}"
            );
            assert!(matches!(
                store.list_jobs(None, 10, Some(bad)).await,
                Err(StoreError::InvalidPageToken { .. })
            ));
        }
        let r = recipient(&store, "B1").await;
        assert!(matches!(
            store
                .list_sessions(&r.id, None, None, None, 10, Some("5"))
                .await,
            Err(StoreError::InvalidPageToken { .. })
        ));
    }
}

#[test]
fn page_sizes_are_clamped() {
    assert_eq!(clamp_page_size(0), 50);
    assert_eq!(clamp_page_size(1), 1);
    assert_eq!(clamp_page_size(1000), 1000);
    assert_eq!(clamp_page_size(1001), 1000);
    assert_eq!(clamp_page_size(u32::MAX), 1000);
}

// -------------------------------------------------------------- sessions

on_both_backends! {
    #[tokio::test]
    async fn session_round_trip_is_bit_exact_across_chunks() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Two full chunks and a partial one.
        let frames = 2 * CHUNK_FRAMES + 123;
        let session = random_session(&mut rng, 3, frames);
        let rec = store
            .insert_session(
                new_session(&r.id, SessionKind::Mocap, 1_700_000_000_000),
                &session,
            )
            .await
            .unwrap();
        assert_eq!(
            count(&store, "SELECT COUNT(*) FROM session_chunks").await,
            3,
            "frames are chunked, not one row per frame"
        );
        let back = store.load_session(&rec.id).await.unwrap();
        assert_bit_identical(&session, &back);
        // The fixture really exercised the edge cases.
        let dropouts = (0..frames)
            .flat_map(|i| back.frame_readings(i).to_vec())
            .filter(|v| v.x.is_nan())
            .count();
        assert!(dropouts > 100);
        assert!((0..frames).any(|i| back.ref_pitch(i).is_none()));
        assert!((0..frames).any(|i| back.frame_readings(i)[0].x.to_bits() == (-0.0f64).to_bits()));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn session_record_and_stats() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let s = |t: f64, trial: u32, refs: bool| RawFrame {
            t,
            trial,
            label: Some(Posture::Upright),
            ref_pitch: refs.then_some(1.0),
            ref_roll: Some(2.0),
            readings: vec![Vector3::new(0.0, 0.0, 1.0)],
        };
        let session = Session::new(
            vec!["a".into()],
            vec![
                s(0.5, 3, true),
                s(1.0, 3, false),
                s(2.0, 1, true),
                s(4.25, 3, true),
            ],
        )
        .unwrap();
        let rec = store
            .insert_session(new_session(&r.id, SessionKind::Goniometer, 42), &session)
            .await
            .unwrap();
        assert_eq!(
            rec.stats,
            SessionStats {
                frames: 4,
                trials: 2,
                duration_s: 3.75,
                reference_frames: 3,
            }
        );
        assert_eq!(rec.sensors, vec!["a".to_string()]);
        assert_eq!(rec.kind, SessionKind::Goniometer);
        assert_eq!(store.get_session(&rec.id).await.unwrap(), rec);
        assert!(matches!(
            store.get_session("nope").await,
            Err(StoreError::NotFound {
                what: "session",
                ..
            })
        ));
        assert!(matches!(
            store.load_session("nope").await,
            Err(StoreError::NotFound {
                what: "session",
                ..
            })
        ));
        assert!(matches!(
            store
                .insert_session(new_session("nobody", SessionKind::Mocap, 0), &session)
                .await,
            Err(StoreError::NotFound {
                what: "recipient",
                ..
            })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn flipped_byte_in_a_chunk_is_corrupt() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let session = random_session(&mut ChaCha8Rng::seed_from_u64(3), 2, CHUNK_FRAMES + 10);
        let rec = store
            .insert_session(new_session(&r.id, SessionKind::Wear, 0), &session)
            .await
            .unwrap();
        let bytes: Vec<u8> =
            db::query_scalar("SELECT bytes FROM session_chunks WHERE session_id = ? AND seq = 1")
                .bind(&rec.id)
                .fetch_one(store.db())
                .await
                .unwrap();
        let mut flipped = bytes.clone();
        flipped[37] ^= 0x01;
        db::query("UPDATE session_chunks SET bytes = ? WHERE session_id = ? AND seq = 1")
            .bind(flipped)
            .bind(&rec.id)
            .execute(store.db())
            .await
            .unwrap();
        match store.load_session(&rec.id).await {
            Err(StoreError::Corrupt { what }) => {
                assert!(what.contains(&rec.id), "{what}");
                assert!(what.contains("chunk 1"), "{what}");
                assert!(what.contains("crc32"), "{what}");
            }
            other => panic!("expected Corrupt, got {other:?}"),
        }
    }
}

on_both_backends! {
    #[tokio::test]
    async fn chunk_of_wrong_length_is_corrupt() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let rec = store
            .insert_session(new_session(&r.id, SessionKind::Wear, 0), &small_session())
            .await
            .unwrap();
        // Truncate by one byte and fix the checksum, so only the length is wrong.
        let bytes: Vec<u8> =
            db::query_scalar("SELECT bytes FROM session_chunks WHERE session_id = ?")
                .bind(&rec.id)
                .fetch_one(store.db())
                .await
                .unwrap();
        let short = bytes[..bytes.len() - 1].to_vec();
        db::query("UPDATE session_chunks SET bytes = ?, crc32 = ? WHERE session_id = ?")
            .bind(&short)
            .bind(i64::from(crc32fast::hash(&short)))
            .bind(&rec.id)
            .execute(store.db())
            .await
            .unwrap();
        match store.load_session(&rec.id).await {
            Err(StoreError::Corrupt { what }) => {
                assert!(what.contains(&rec.id) && what.contains("chunk 0"), "{what}");
                assert!(what.contains("bytes, expected"), "{what}");
            }
            other => panic!("expected Corrupt, got {other:?}"),
        }
    }
}

on_both_backends! {
    #[tokio::test]
    async fn missing_chunk_is_corrupt() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let session = random_session(&mut ChaCha8Rng::seed_from_u64(5), 1, 2 * CHUNK_FRAMES + 1);
        let rec = store
            .insert_session(new_session(&r.id, SessionKind::Wear, 0), &session)
            .await
            .unwrap();
        db::query("DELETE FROM session_chunks WHERE session_id = ? AND seq = 2")
            .bind(&rec.id)
            .execute(store.db())
            .await
            .unwrap();
        assert!(matches!(
            store.load_session(&rec.id).await,
            Err(StoreError::Corrupt { .. })
        ));
        db::query("DELETE FROM session_chunks WHERE session_id = ? AND seq = 0")
            .bind(&rec.id)
            .execute(store.db())
            .await
            .unwrap();
        assert!(matches!(
            store.load_session(&rec.id).await,
            Err(StoreError::Corrupt { .. })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn list_sessions_filters_orders_and_pages() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let other = recipient(&store, "B1").await;
        let s = small_session();
        let mut ids = Vec::new();
        // Recorded times with ties, inserted out of order.
        for (i, at) in [30, 10, 20, 20, 40, 10, 50].into_iter().enumerate() {
            let kind = if i % 2 == 0 {
                SessionKind::Mocap
            } else {
                SessionKind::Wear
            };
            let rec = store
                .insert_session(new_session(&r.id, kind, at), &s)
                .await
                .unwrap();
            ids.push((at, i, kind, rec.id));
        }
        store
            .insert_session(new_session(&other.id, SessionKind::Mocap, 35), &s)
            .await
            .unwrap();
        // Expected: recorded_at desc, then insertion desc.
        let mut expected = ids.clone();
        expected.sort_by_key(|b| std::cmp::Reverse((b.0, b.1)));
        let expected: Vec<String> = expected.into_iter().map(|e| e.3).collect();

        let mut seen = Vec::new();
        let mut token = None;
        loop {
            let page = store
                .list_sessions(&r.id, None, None, None, 2, token.as_deref())
                .await
                .unwrap();
            seen.extend(page.items.into_iter().map(|s| s.id));
            token = page.next_page_token;
            if token.is_none() {
                break;
            }
        }
        assert_eq!(seen, expected);

        let page = store
            .list_sessions(&r.id, Some(SessionKind::Wear), None, None, 0, None)
            .await
            .unwrap();
        assert_eq!(page.items.len(), 3);
        assert!(page.items.iter().all(|s| s.kind == SessionKind::Wear));

        // recorded_after inclusive, recorded_before exclusive.
        let page = store
            .list_sessions(&r.id, None, Some(UnixMs(20)), Some(UnixMs(40)), 0, None)
            .await
            .unwrap();
        let times: Vec<i64> = page.items.iter().map(|s| s.recorded_at.0).collect();
        assert_eq!(times, vec![30, 20, 20]);

        assert!(matches!(
            store
                .list_sessions("nobody", None, None, None, 0, None)
                .await,
            Err(StoreError::NotFound { .. })
        ));
    }
}

#[tokio::test]
async fn a_failed_session_insert_leaves_nothing_behind() {
    let (_dir, store) = open().await;
    let r = recipient(&store, "A1").await;
    let session = random_session(&mut ChaCha8Rng::seed_from_u64(9), 1, 3 * CHUNK_FRAMES);
    // A trigger that fails the third chunk's insert, after metadata and two chunks.
    sqlx::query(
        "CREATE TRIGGER fail_third AFTER INSERT ON session_chunks WHEN NEW.seq = 2 \
         BEGIN SELECT RAISE(ABORT, 'disk full'); END",
    )
    .execute(store.pool())
    .await
    .unwrap();
    let err = store
        .insert_session(new_session(&r.id, SessionKind::Mocap, 0), &session)
        .await
        .unwrap_err();
    assert!(matches!(err, StoreError::Database(_)), "{err:?}");
    assert_eq!(count(&store, "SELECT COUNT(*) FROM sessions").await, 0);
    assert_eq!(
        count(&store, "SELECT COUNT(*) FROM session_chunks").await,
        0
    );
}

// ---------------------------------------------------------- calibrations

on_both_backends! {
    #[tokio::test]
    async fn versions_count_per_recipient_independently() {
        let (_dir, store) = open().await;
        let a = recipient(&store, "A").await;
        let b = recipient(&store, "B").await;
        let mut versions = Vec::new();
        for rid in [&a.id, &b.id, &a.id, &a.id, &b.id] {
            versions.push((rid.clone(), make_version(&store, rid).await.version));
        }
        let of = |rid: &str| -> Vec<i64> {
            versions
                .iter()
                .filter(|(r, _)| r == rid)
                .map(|(_, v)| *v)
                .collect()
        };
        assert_eq!(of(&a.id), vec![1, 2, 3]);
        assert_eq!(of(&b.id), vec![1, 2]);

        let page = store.list_calibrations(&a.id, 2, None).await.unwrap();
        assert_eq!(
            page.items.iter().map(|c| c.version).collect::<Vec<_>>(),
            [3, 2]
        );
        let page = store
            .list_calibrations(&a.id, 2, page.next_page_token.as_deref())
            .await
            .unwrap();
        assert_eq!(
            page.items.iter().map(|c| c.version).collect::<Vec<_>>(),
            [1]
        );
        assert_eq!(page.next_page_token, None);

        let c = store.get_calibration(&b.id, 2).await.unwrap();
        assert_eq!((c.recipient_id.as_str(), c.version), (b.id.as_str(), 2));
        assert!(!c.active);
        assert!(matches!(
            store.get_calibration(&b.id, 3).await,
            Err(StoreError::NotFound {
                what: "calibration",
                ..
            })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn activation_sets_the_active_version_and_logs_it() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        make_version(&store, &r.id).await;
        make_version(&store, &r.id).await;
        assert_eq!(store.get_active_calibration(&r.id).await.unwrap(), None);

        let c = store.activate_calibration(&r.id, 1, "alice").await.unwrap();
        assert!(c.active);
        assert_eq!(c.activations.len(), 1);
        assert_eq!(c.activations[0].actor, "alice");
        store.activate_calibration(&r.id, 2, "bob").await.unwrap();
        let c = store.activate_calibration(&r.id, 1, "carol").await.unwrap();
        let actors: Vec<&str> = c.activations.iter().map(|a| a.actor.as_str()).collect();
        assert_eq!(actors, ["alice", "carol"]);
        assert!(c.activations[0].activated_at <= c.activations[1].activated_at);

        assert_eq!(
            store.get_recipient(&r.id).await.unwrap().active_version,
            Some(1)
        );
        let active = store.get_active_calibration(&r.id).await.unwrap().unwrap();
        assert_eq!(active, c);
        let v2 = store.get_calibration(&r.id, 2).await.unwrap();
        assert!(!v2.active);
        assert_eq!(v2.activations.len(), 1);
        assert_eq!(
            count(&store, "SELECT COUNT(*) FROM calibration_activations").await,
            3
        );

        let listed = store.list_calibrations(&r.id, 0, None).await.unwrap();
        let flags: Vec<(i64, bool)> = listed.items.iter().map(|c| (c.version, c.active)).collect();
        assert_eq!(flags, [(2, false), (1, true)]);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn activating_an_unknown_version_is_not_found_and_changes_nothing() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        make_version(&store, &r.id).await;
        store.activate_calibration(&r.id, 1, "alice").await.unwrap();
        let err = store
            .activate_calibration(&r.id, 7, "bob")
            .await
            .unwrap_err();
        assert!(
            matches!(
                err,
                StoreError::NotFound {
                    what: "calibration",
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(matches!(
            store.activate_calibration("nobody", 1, "bob").await,
            Err(StoreError::NotFound {
                what: "recipient",
                ..
            })
        ));
        assert_eq!(
            store.get_recipient(&r.id).await.unwrap().active_version,
            Some(1)
        );
        assert_eq!(
            count(&store, "SELECT COUNT(*) FROM calibration_activations").await,
            1
        );
        // The schema refuses a dangling active version even behind the store's back.
        let raw = db::query("UPDATE recipients SET active_version = 9 WHERE id = ?")
            .bind(&r.id)
            .execute(store.db())
            .await;
        assert!(raw.is_err());
        assert!(matches!(
            store.get_active_calibration("nobody").await,
            Err(StoreError::NotFound { .. })
        ));
    }
}

// ------------------------------------------------------------------ jobs

on_both_backends! {
    #[tokio::test]
    async fn claims_are_exclusive_and_in_order() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let job = store.enqueue_job(&r.id, r#"{"x":1}"#).await.unwrap();
        assert_eq!(job.state, JobState::Queued);
        assert_eq!(job.stage, "queued");
        assert_eq!((job.attempts, job.progress), (0, 0.0));

        let claimed = store.claim_next_job("w1", LEASE).await.unwrap().unwrap();
        assert_eq!(claimed.id, job.id);
        assert_eq!(claimed.state, JobState::Running);
        assert_eq!(claimed.lease_owner.as_deref(), Some("w1"));
        assert_eq!(claimed.attempts, 1);
        assert!(claimed.started_at.is_some());
        let expires = claimed.lease_expires_at.unwrap();
        assert!(expires.0 - claimed.started_at.unwrap().0 >= 30_000);
        assert_eq!(store.claim_next_job("w2", LEASE).await.unwrap(), None);

        // FIFO.
        let j2 = store.enqueue_job(&r.id, "{}").await.unwrap();
        let j3 = store.enqueue_job(&r.id, "{}").await.unwrap();
        assert_eq!(
            store.claim_next_job("w2", LEASE).await.unwrap().unwrap().id,
            j2.id
        );
        assert_eq!(
            store.claim_next_job("w2", LEASE).await.unwrap().unwrap().id,
            j3.id
        );
        assert!(matches!(
            store.enqueue_job("nobody", "{}").await,
            Err(StoreError::NotFound { .. })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn concurrent_claims_never_share_a_job() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        for _ in 0..20 {
            store.enqueue_job(&r.id, "{}").await.unwrap();
        }
        let mut tasks = Vec::new();
        for w in 0..6 {
            let store = store.clone();
            tasks.push(tokio::spawn(async move {
                let mut got = Vec::new();
                while let Some(j) = store.claim_next_job(&format!("w{w}"), LEASE).await.unwrap() {
                    got.push(j.id);
                }
                got
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.unwrap());
        }
        let unique: HashSet<_> = all.iter().collect();
        assert_eq!(all.len(), 20);
        assert_eq!(unique.len(), 20);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn progress_renews_the_lease_and_checks_the_owner() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let job = store.enqueue_job(&r.id, "{}").await.unwrap();
        let claimed = store.claim_next_job("w1", LEASE).await.unwrap().unwrap();
        // Pretend the lease is nearly over; a report must push it out again.
        db::query("UPDATE jobs SET lease_expires_at = 1 WHERE id = ?")
            .bind(&job.id)
            .execute(store.db())
            .await
            .unwrap();
        let ack = store
            .report_progress(&job.id, "w1", 0.25, "fitting")
            .await
            .unwrap();
        assert!(!ack.cancel_requested);
        let j = store.get_job(&job.id).await.unwrap();
        assert_eq!((j.progress, j.stage.as_str()), (0.25, "fitting"));
        assert!(j.lease_expires_at.unwrap() >= claimed.lease_expires_at.unwrap());

        store
            .report_progress(&job.id, "w1", 7.0, "x")
            .await
            .unwrap();
        assert_eq!(store.get_job(&job.id).await.unwrap().progress, 1.0);

        // A renewal alone pushes the lease out and keeps progress and stage.
        db::query("UPDATE jobs SET lease_expires_at = 1 WHERE id = ?")
            .bind(&job.id)
            .execute(store.db())
            .await
            .unwrap();
        assert!(!store.renew_lease(&job.id, "w1").await.unwrap().cancel_requested);
        let j = store.get_job(&job.id).await.unwrap();
        assert_eq!((j.progress, j.stage.as_str()), (1.0, "x"));
        assert!(j.lease_expires_at.unwrap() >= claimed.lease_expires_at.unwrap());
        assert!(matches!(
            store.renew_lease(&job.id, "w2").await,
            Err(StoreError::LeaseLost { .. })
        ));

        assert!(matches!(
            store.report_progress(&job.id, "w2", 0.5, "x").await,
            Err(StoreError::LeaseLost { .. })
        ));
        assert!(matches!(
            store.report_progress("nope", "w1", 0.5, "x").await,
            Err(StoreError::LeaseLost { .. })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn completing_with_a_wrong_owner_is_lease_lost_and_writes_nothing() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let job = store.enqueue_job(&r.id, "{}").await.unwrap();
        store.claim_next_job("w1", LEASE).await.unwrap().unwrap();
        let err = store
            .complete_job(&job.id, "w2", new_calibration(&r.id, &job.id))
            .await
            .unwrap_err();
        assert!(matches!(err, StoreError::LeaseLost { .. }), "{err:?}");
        assert_eq!(count(&store, "SELECT COUNT(*) FROM calibrations").await, 0);
        let j = store.get_job(&job.id).await.unwrap();
        assert_eq!(j.state, JobState::Running);
        assert_eq!(j.lease_owner.as_deref(), Some("w1"));

        // The calibration must describe this job.
        let err = store
            .complete_job(&job.id, "w1", new_calibration(&r.id, "other-job"))
            .await
            .unwrap_err();
        assert!(
            matches!(&err, StoreError::Invariant(m) if m.contains("job")),
            "{err:?}"
        );
        assert_eq!(count(&store, "SELECT COUNT(*) FROM calibrations").await, 0);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn completing_twice_makes_exactly_one_version() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let job = store.enqueue_job(&r.id, "{}").await.unwrap();
        store.claim_next_job("w1", LEASE).await.unwrap().unwrap();
        let c = store
            .complete_job(&job.id, "w1", new_calibration(&r.id, &job.id))
            .await
            .unwrap();
        assert_eq!(c.version, 1);
        assert_eq!(c.job_id, job.id);
        let err = store
            .complete_job(&job.id, "w1", new_calibration(&r.id, &job.id))
            .await
            .unwrap_err();
        assert!(matches!(err, StoreError::LeaseLost { .. }), "{err:?}");
        assert_eq!(count(&store, "SELECT COUNT(*) FROM calibrations").await, 1);

        let j = store.get_job(&job.id).await.unwrap();
        assert_eq!(j.state, JobState::Succeeded);
        assert_eq!(j.calibration_version, Some(1));
        assert_eq!(j.progress, 1.0);
        assert!(j.finished_at.is_some());
        assert_eq!(j.lease_owner, None);

        // Even behind the store's back, the schema refuses a second version for one job.
        let raw = db::query(
            "INSERT INTO calibrations (recipient_id, version, job_id, spec_json, document_json, \
             default_fusion, training_metrics_json, warnings_json, created_at) \
             VALUES (?, 2, ?, '', '', '', '', '', 0)",
        )
        .bind(&r.id)
        .bind(&job.id)
        .execute(store.db())
        .await
        .unwrap_err();
        assert!(matches!(
            map_constraint(raw),
            StoreError::AlreadyExists {
                field: "job_id",
                ..
            }
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn fail_and_finish_cancelled_need_the_lease() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let j1 = store.enqueue_job(&r.id, "{}").await.unwrap();
        let j2 = store.enqueue_job(&r.id, "{}").await.unwrap();
        store.claim_next_job("w", LEASE).await.unwrap().unwrap();
        store.claim_next_job("w", LEASE).await.unwrap().unwrap();

        assert!(matches!(
            store.fail_job(&j1.id, "other", "boom").await,
            Err(StoreError::LeaseLost { .. })
        ));
        let f = store
            .fail_job(&j1.id, "w", "fit: rotation undetermined (one posture only)")
            .await
            .unwrap();
        assert_eq!(f.state, JobState::Failed);
        assert_eq!(
            f.error.as_deref(),
            Some("fit: rotation undetermined (one posture only)")
        );
        assert!(f.finished_at.is_some() && f.lease_owner.is_none());
        assert!(matches!(
            store.fail_job(&j1.id, "w", "again").await,
            Err(StoreError::LeaseLost { .. })
        ));

        let c = store.finish_cancelled(&j2.id, "w").await.unwrap();
        assert_eq!(c.state, JobState::Cancelled);
        assert!(c.finished_at.is_some());
    }
}

on_both_backends! {
    #[tokio::test]
    async fn cancel_semantics_by_state() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let running = store.enqueue_job(&r.id, "{}").await.unwrap();
        store.claim_next_job("w", LEASE).await.unwrap().unwrap();
        let queued = store.enqueue_job(&r.id, "{}").await.unwrap();
        assert!(!store.get_job(&running.id).await.unwrap().cancel_requested);
        assert!(!queued.cancel_requested);

        // Queued: cancelled at once, and never claimed.
        let c = store.cancel_job(&queued.id, "tester").await.unwrap();
        assert_eq!(c.state, JobState::Cancelled);
        assert!(c.cancel_requested, "the flag stays on the finished job");
        assert!(c.finished_at.is_some());
        assert_eq!(store.claim_next_job("w2", LEASE).await.unwrap(), None);

        // Running: only flagged; the worker learns it from its next report.
        let c = store.cancel_job(&running.id, "tester").await.unwrap();
        assert_eq!(c.state, JobState::Running);
        assert!(c.cancel_requested);
        assert_eq!(c.finished_at, None);
        let ack = store
            .report_progress(&running.id, "w", 0.5, "fit")
            .await
            .unwrap();
        assert!(ack.cancel_requested);
        let done = store.finish_cancelled(&running.id, "w").await.unwrap();
        assert_eq!(done.state, JobState::Cancelled);
        assert!(done.cancel_requested);

        // Finished: unchanged.
        let before = store.get_job(&done.id).await.unwrap();
        assert_eq!(store.cancel_job(&done.id, "tester").await.unwrap(), before);
        let succeeded = make_version(&store, &r.id).await;
        let job = store.get_job(&succeeded.job_id).await.unwrap();
        let after = store.cancel_job(&job.id, "tester").await.unwrap();
        assert_eq!(after, job);
        assert_eq!(after.state, JobState::Succeeded);
        assert!(!after.cancel_requested, "a finished job is not flagged");

        // Cancelled too late: the fit stores its version first and ends
        // succeeded, still flagged, so a client can tell.
        let late = store.enqueue_job(&r.id, "{}").await.unwrap();
        store.claim_next_job("w", LEASE).await.unwrap().unwrap();
        store.cancel_job(&late.id, "tester").await.unwrap();
        store
            .complete_job(&late.id, "w", new_calibration(&r.id, &late.id))
            .await
            .unwrap();
        let late = store.get_job(&late.id).await.unwrap();
        assert_eq!(late.state, JobState::Succeeded);
        assert!(late.cancel_requested);

        assert!(matches!(
            store.cancel_job("nope", "tester").await,
            Err(StoreError::NotFound { what: "job", .. })
        ));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn requeue_running_jobs_after_a_restart() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let job = store.enqueue_job(&r.id, "{}").await.unwrap();
        let first = store
            .claim_next_job("old-process", LEASE)
            .await
            .unwrap()
            .unwrap();
        store
            .report_progress(&job.id, "old-process", 0.6, "fit")
            .await
            .unwrap();
        let waiting = store.enqueue_job(&r.id, "{}").await.unwrap();

        if store.backend() == Backend::Postgres {
            // Replicas share the queue: a live lease may be another
            // replica's, so only a lapsed one is released at start.
            assert_eq!(store.requeue_running_jobs().await.unwrap(), 0);
            let live = store.get_job(&job.id).await.unwrap();
            assert_eq!(live.state, JobState::Running);
            db::query("UPDATE jobs SET lease_expires_at = 1 WHERE id = ?")
                .bind(&job.id)
                .execute(store.db())
                .await
                .unwrap();
        }
        assert_eq!(store.requeue_running_jobs().await.unwrap(), 1);
        let j = store.get_job(&job.id).await.unwrap();
        assert_eq!(j.state, JobState::Queued);
        assert_eq!((j.lease_owner, j.lease_expires_at), (None, None));
        assert_eq!((j.progress, j.stage.as_str()), (0.0, "queued"));
        assert_eq!(
            store.get_job(&waiting.id).await.unwrap().state,
            JobState::Queued
        );

        // The dead worker can no longer write; the job keeps its place in line.
        assert!(matches!(
            store
                .report_progress(&job.id, "old-process", 0.7, "fit")
                .await,
            Err(StoreError::LeaseLost { .. })
        ));
        let again = store
            .claim_next_job("new-process", LEASE)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(again.id, job.id);
        assert_eq!(again.attempts, 2);
        assert!(!again.cancel_requested, "a retry is not a cancel");
        assert_eq!(again.started_at, first.started_at, "first start is kept");
        assert!(matches!(
            store
                .complete_job(&job.id, "old-process", new_calibration(&r.id, &job.id))
                .await,
            Err(StoreError::LeaseLost { .. })
        ));
        // The new claim's lease is live: SQLite's start releases it (the
        // claimer is the dead process), PostgreSQL's leaves it to its replica.
        let live = u64::from(store.backend() == Backend::Sqlite);
        assert_eq!(store.requeue_running_jobs().await.unwrap(), live);
        assert_eq!(store.requeue_running_jobs().await.unwrap(), 0);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn requeue_expired_leases_only_touches_expired_ones() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let short = store.enqueue_job(&r.id, "{}").await.unwrap();
        store
            .claim_next_job("w1", Duration::from_millis(10))
            .await
            .unwrap();
        let long = store.enqueue_job(&r.id, "{}").await.unwrap();
        store
            .claim_next_job("w2", Duration::from_secs(3600))
            .await
            .unwrap();
        let cancelled = store.enqueue_job(&r.id, "{}").await.unwrap();
        store
            .claim_next_job("w3", Duration::from_millis(10))
            .await
            .unwrap();
        store.cancel_job(&cancelled.id, "tester").await.unwrap();

        let now = UnixMs::now().plus(Duration::from_secs(60));
        assert_eq!(store.requeue_expired_leases(now).await.unwrap(), 2);
        assert_eq!(
            store.get_job(&short.id).await.unwrap().state,
            JobState::Queued
        );
        assert_eq!(
            store.get_job(&long.id).await.unwrap().state,
            JobState::Running
        );
        // A cancel requested before the worker died is honoured, not retried.
        let c = store.get_job(&cancelled.id).await.unwrap();
        assert_eq!(c.state, JobState::Cancelled);
        assert!(c.cancel_requested);
        assert!(c.finished_at.is_some());
    }
}

on_both_backends! {
    #[tokio::test]
    async fn a_released_job_is_queued_again_unless_cancelled_and_needs_the_lease() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A").await;
        let job = store.enqueue_job(&r.id, "{}").await.unwrap();
        store.claim_next_job("w1", LEASE).await.unwrap().unwrap();
        let err = store.release_job(&job.id, "w2").await.unwrap_err();
        assert!(matches!(err, StoreError::LeaseLost { .. }), "{err:?}");

        let back = store.release_job(&job.id, "w1").await.unwrap();
        assert_eq!(back.state, JobState::Queued);
        assert_eq!(
            (back.lease_owner, back.error, back.finished_at),
            (None, None, None)
        );
        let again = store.claim_next_job("w2", LEASE).await.unwrap().unwrap();
        assert_eq!((again.id.as_str(), again.attempts), (job.id.as_str(), 2));

        // A cancel requested while it ran is honoured, not retried.
        store.cancel_job(&job.id, "tester").await.unwrap();
        let c = store.release_job(&job.id, "w2").await.unwrap();
        assert_eq!(c.state, JobState::Cancelled);
        assert!(c.cancel_requested);
        assert!(c.finished_at.is_some());
        assert!(store.claim_next_job("w3", LEASE).await.unwrap().is_none());
    }
}

/// A cancel requested of a running job is on disk once acknowledged: a
/// server that dies before its worker sees it cancels the job at its next
/// start (flag still set), and does not run it again.
#[tokio::test]
async fn a_cancel_request_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let store = Store::open(&path).await.unwrap();
    let r = recipient(&store, "A").await;
    let job = store.enqueue_job(&r.id, "{}").await.unwrap();
    store.claim_next_job("old", LEASE).await.unwrap().unwrap();
    let flagged = store.cancel_job(&job.id, "tester").await.unwrap();
    assert_eq!(flagged.state, JobState::Running);
    assert!(flagged.cancel_requested);
    store.close().await;

    let store = Store::open(&path).await.unwrap();
    assert_eq!(store.get_job(&job.id).await.unwrap(), flagged);
    assert_eq!(store.requeue_running_jobs().await.unwrap(), 1);
    let c = store.get_job(&job.id).await.unwrap();
    assert_eq!((c.state, c.cancel_requested), (JobState::Cancelled, true));
    assert!(store.claim_next_job("new", LEASE).await.unwrap().is_none());
}

/// A real SQLITE_BUSY (another connection holds the write lock, this one
/// does not wait) is transient; a refusal of the data is not.
#[tokio::test]
async fn a_busy_database_is_a_transient_error() {
    use sqlx::ConnectOptions;
    let (dir, store) = open().await;
    let lock = store.pool().begin_with("BEGIN IMMEDIATE").await.unwrap();
    let mut impatient = SqliteConnectOptions::new()
        .filename(dir.path().join("trunkcal.db"))
        .busy_timeout(Duration::ZERO)
        .connect()
        .await
        .unwrap();
    let busy = sqlx::query("BEGIN IMMEDIATE")
        .execute(&mut impatient)
        .await
        .unwrap_err();
    let busy = StoreError::from(busy);
    assert!(busy.is_transient(), "{busy:?}");
    // Overload has its own variant, which the api layer answers UNAVAILABLE.
    assert!(matches!(busy, StoreError::Overloaded(_)), "{busy:?}");
    assert!(matches!(
        StoreError::from(sqlx::Error::PoolTimedOut),
        StoreError::Overloaded(_)
    ));
    assert!(StoreError::Database(sqlx::Error::PoolTimedOut).is_transient());
    lock.rollback().await.unwrap();

    recipient(&store, "A").await;
    let taken = store
        .insert_recipient(new_recipient("A"))
        .await
        .unwrap_err();
    assert!(!taken.is_transient(), "{taken:?}");
    assert!(!StoreError::not_found("session", "s").is_transient());
    assert!(!StoreError::Database(sqlx::Error::RowNotFound).is_transient());
}

on_both_backends! {
    #[tokio::test]
    async fn list_jobs_newest_first_and_by_recipient() {
        let (_dir, store) = open().await;
        let a = recipient(&store, "A").await;
        let b = recipient(&store, "B").await;
        let mut a_ids = Vec::new();
        for i in 0..7 {
            let rid = if i % 3 == 2 { &b.id } else { &a.id };
            let j = store.enqueue_job(rid, "{}").await.unwrap();
            if rid == &a.id {
                a_ids.push(j.id);
            }
        }
        a_ids.reverse();
        let mut seen = Vec::new();
        let mut token = None;
        loop {
            let page = store
                .list_jobs(Some(&a.id), 2, token.as_deref())
                .await
                .unwrap();
            seen.extend(page.items.into_iter().map(|j| j.id));
            token = page.next_page_token;
            if token.is_none() {
                break;
            }
        }
        assert_eq!(seen, a_ids);
        assert_eq!(store.list_jobs(None, 0, None).await.unwrap().items.len(), 7);
        assert!(
            store
                .list_jobs(Some("nobody"), 0, None)
                .await
                .unwrap()
                .items
                .is_empty()
        );
        let row = db::query("SELECT COUNT(*) AS n FROM jobs WHERE recipient_id = ?")
            .bind(&b.id)
            .fetch_one(store.db())
            .await
            .unwrap();
        assert_eq!(row.try_get::<i64, _>("n").unwrap(), 2);
    }
}

// ----------------------------------------------------------------- drift

fn windows_at(sensors: &[&str], started_at: i64, count: u64) -> WearWindows {
    WearWindows {
        sensors: sensors.iter().map(|s| s.to_string()).collect(),
        started_at: UnixMs(started_at),
        ended_at: UnixMs(started_at + 60_000),
        frame_count: 6000,
        window_count: count,
        windows_json: format!("[{}]", vec!["{}"; count as usize].join(",")),
    }
}

fn wear_follow_up(started_at: i64) -> SessionFollowUp {
    SessionFollowUp {
        wear_windows: Some((WearSource::Upload, windows_at(&["s1", "s2"], started_at, 2))),
        answer_open_request: None,
        replaces_summary: None,
        state: Default::default(),
        lease: None,
    }
}

on_both_backends! {
    #[tokio::test]
    async fn a_stream_checkpoint_rewrites_one_row_that_its_recording_replaces() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "CP1").await;
        let fuse = |count| NewWearSummary {
            recipient_id: r.id.clone(),
            source: WearSource::Fuse,
            session_id: None,
            windows: windows_at(&["s1", "s2"], 5_000, count),
        };
        let id = store.checkpoint_wear_summary(None, &fuse(2)).await.unwrap();
        let again = store
            .checkpoint_wear_summary(Some(&id), &fuse(5))
            .await
            .unwrap();
        assert_eq!(again, id, "a checkpoint rewrites the stream's row");
        let all = store
            .list_wear_summaries(&r.id, None, None, 100)
            .await
            .unwrap();
        assert_eq!(all.len(), 1, "the stream stays one recording");
        assert_eq!(all[0].windows.window_count, 5);
        assert_eq!(all[0].windows.windows_json, fuse(5).windows.windows_json);

        // The recording, stored at the stream's end, takes the checkpoint's place.
        let (session, _) = store
            .insert_session_with(
                new_session(&r.id, SessionKind::Wear, 5_000),
                &small_session(),
                SessionFollowUp {
                    wear_windows: Some((WearSource::Fuse, windows_at(&["s1", "s2"], 5_000, 6))),
                    answer_open_request: None,
                    replaces_summary: Some(id.clone()),
                    state: Default::default(),
                    lease: None,
                },
            )
            .await
            .unwrap();
        let all = store
            .list_wear_summaries(&r.id, None, None, 100)
            .await
            .unwrap();
        assert_eq!(all.len(), 1, "{all:?}");
        assert_eq!(all[0].session_id.as_deref(), Some(session.id.as_str()));
        assert_eq!(all[0].windows.window_count, 6);

        // A checkpoint whose row is gone (its recipient deleted mid-stream)
        // writes nothing.
        let gone = store.checkpoint_wear_summary(Some(&id), &fuse(7)).await;
        assert!(matches!(gone, Err(StoreError::NotFound { .. })), "{gone:?}");
    }
}

on_both_backends! {
    #[tokio::test]
    async fn a_wear_summary_commits_with_its_session_and_lists_oldest_first() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        for at in [3_000, 1_000, 2_000] {
            store
                .insert_session_with(
                    new_session(&r.id, SessionKind::Wear, at),
                    &small_session(),
                    wear_follow_up(at),
                )
                .await
                .unwrap();
        }
        // A Fuse stream that did not record: a summary without a session.
        store
            .insert_wear_summary(&NewWearSummary {
                recipient_id: r.id.clone(),
                source: WearSource::Fuse,
                session_id: None,
                windows: windows_at(&["s1", "s2"], 4_000, 1),
            })
            .await
            .unwrap();
        let all = store
            .list_wear_summaries(&r.id, None, None, 100)
            .await
            .unwrap();
        let times: Vec<i64> = all.iter().map(|w| w.windows.started_at.0).collect();
        assert_eq!(times, vec![1_000, 2_000, 3_000, 4_000]);
        assert!(all[..3].iter().all(|w| w.session_id.is_some()));
        assert_eq!(all[3].source, WearSource::Fuse);
        assert_eq!(all[3].session_id, None);
        // [since, until) and, over a limit, the newest ones (still oldest first).
        let mid = store
            .list_wear_summaries(&r.id, Some(UnixMs(2_000)), Some(UnixMs(4_000)), 100)
            .await
            .unwrap();
        assert_eq!(
            mid.iter()
                .map(|w| w.windows.started_at.0)
                .collect::<Vec<_>>(),
            vec![2_000, 3_000]
        );
        let newest = store
            .list_wear_summaries(&r.id, None, None, 2)
            .await
            .unwrap();
        assert_eq!(
            newest
                .iter()
                .map(|w| w.windows.started_at.0)
                .collect::<Vec<_>>(),
            vec![3_000, 4_000]
        );
        // A failed insert (unknown recipient) writes neither session nor summary.
        let err = store
            .insert_session_with(
                new_session("nobody", SessionKind::Wear, 9),
                &small_session(),
                wear_follow_up(9),
            )
            .await
            .unwrap_err();
        assert!(matches!(err, StoreError::NotFound { .. }), "{err}");
        assert_eq!(
            count(&store, "SELECT COUNT(*) FROM wear_summaries").await,
            4
        );
        assert_eq!(count(&store, "SELECT COUNT(*) FROM sessions").await, 3);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn retention_prunes_old_raw_wear_but_keeps_summaries_and_evidence() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let mut ids = Vec::new();
        for at in [1_000, 2_000, 5_000] {
            let (s, _) = store
                .insert_session_with(
                    new_session(&r.id, SessionKind::Wear, at),
                    &small_session(),
                    wear_follow_up(at),
                )
                .await
                .unwrap();
            ids.push(s.id);
        }
        let mocap = store
            .insert_session(
                new_session(&r.id, SessionKind::Mocap, 1_000),
                &small_session(),
            )
            .await
            .unwrap();
        // The wear session at 2 000 trained a calibration: it is evidence, kept.
        let job = store
            .enqueue_job(&r.id, &format!(r#"{{"training_session":"{}"}}"#, ids[1]))
            .await
            .unwrap();
        store.claim_next_job("w", LEASE).await.unwrap().unwrap();
        let mut cal = new_calibration(&r.id, &job.id);
        cal.spec_json = format!(r#"{{"training_session":"{}"}}"#, ids[1]);
        store.complete_job(&job.id, "w", cal).await.unwrap();

        let gone = store.prune_wear_sessions(UnixMs(3_000)).await.unwrap();
        assert_eq!(gone, 1);
        assert!(matches!(
            store.get_session(&ids[0]).await,
            Err(StoreError::NotFound { .. })
        ));
        store.get_session(&ids[1]).await.unwrap();
        store.get_session(&ids[2]).await.unwrap();
        store.get_session(&mocap.id).await.unwrap();
        let summaries = store
            .list_wear_summaries(&r.id, None, None, 100)
            .await
            .unwrap();
        assert_eq!(summaries.len(), 3, "summaries outlive their raw sessions");
        assert_eq!(summaries[0].session_id, None);
        assert_eq!(summaries[1].session_id.as_deref(), Some(ids[1].as_str()));
        assert_eq!(
            count(
                &store,
                "SELECT COUNT(*) FROM session_chunks WHERE session_id NOT IN (SELECT id FROM sessions)"
            )
            .await,
            0
        );
        if store.backend() == Backend::Sqlite {
            assert_eq!(store.integrity_check().await.unwrap(), "ok");
        }
    }
}

on_both_backends! {
    #[tokio::test]
    async fn a_recalibration_request_is_answered_by_a_goniometer_upload_and_resolved() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let q = store
            .insert_recalibration_request(&r.id, "s2 moved", "token:dev")
            .await
            .unwrap();
        assert_eq!(q.job_id, None);
        let twice = store
            .insert_recalibration_request(&r.id, "again", "token:dev")
            .await
            .unwrap_err();
        assert!(
            matches!(
                twice,
                StoreError::AlreadyExists {
                    field: "recipient",
                    ..
                }
            ),
            "{twice}"
        );
        // Nothing to activate yet.
        let early = store
            .resolve_recalibration_request(&q.id, "clin", "", true)
            .await
            .unwrap_err();
        assert!(
            matches!(
                early,
                StoreError::FailedPrecondition {
                    field: "activate",
                    ..
                }
            ),
            "{early}"
        );

        let follow = |spec: &'static str| SessionFollowUp {
            wear_windows: None,
            answer_open_request: Some(Box::new(move |id: &str| spec.replace("ID", id))),
            replaces_summary: None,
            state: Default::default(),
            lease: None,
        };
        let (s, answered) = store
            .insert_session_with(
                new_session(&r.id, SessionKind::Goniometer, 10),
                &small_session(),
                follow(r#"{"training_session":"ID"}"#),
            )
            .await
            .unwrap();
        let answered = answered.expect("the open request is answered");
        assert_eq!(answered.request_id, q.id);
        assert_eq!(
            answered.job.spec_json,
            format!(r#"{{"training_session":"{}"}}"#, s.id)
        );
        // A second goniometer session does not answer it again.
        let (_, again) = store
            .insert_session_with(
                new_session(&r.id, SessionKind::Goniometer, 11),
                &small_session(),
                follow(r#"{"x":"ID"}"#),
            )
            .await
            .unwrap();
        assert!(again.is_none());
        assert_eq!(count(&store, "SELECT COUNT(*) FROM jobs").await, 1);

        let q = store.get_recalibration_request(&q.id).await.unwrap();
        assert_eq!(q.session_id.as_deref(), Some(s.id.as_str()));
        assert_eq!(q.job_state, Some(JobState::Queued));
        store.claim_next_job("w", LEASE).await.unwrap().unwrap();
        let made = store
            .complete_job(
                &answered.job.id,
                "w",
                new_calibration(&r.id, &answered.job.id),
            )
            .await
            .unwrap();
        let open = store
            .open_recalibration_request(&r.id)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(open.job_version, Some(made.version));

        let done = store
            .resolve_recalibration_request(&q.id, "clin", "reviewed", true)
            .await
            .unwrap();
        assert_eq!(done.resolved_by.as_deref(), Some("clin"));
        assert_eq!(
            store.get_recipient(&r.id).await.unwrap().active_version,
            Some(made.version)
        );
        let again = store
            .resolve_recalibration_request(&q.id, "clin", "", false)
            .await
            .unwrap_err();
        assert!(
            matches!(again, StoreError::FailedPrecondition { .. }),
            "{again}"
        );
        assert!(
            store
                .open_recalibration_request(&r.id)
                .await
                .unwrap()
                .is_none()
        );
        // Audited; and a new request may be opened now.
        let audit = store.list_audit_events(100, None).await.unwrap();
        assert!(
            audit
                .items
                .iter()
                .any(|e| e.action == "resolve_recalibration_request" && e.actor == "clin"),
            "{audit:?}"
        );
        store
            .insert_recalibration_request(&r.id, "again later", "token:dev")
            .await
            .unwrap();
        let page = store
            .list_recalibration_requests(Some(&r.id), None, false, 10, None)
            .await
            .unwrap();
        assert_eq!(page.items.len(), 2);
        let open_only = store
            .list_recalibration_requests(None, None, true, 10, None)
            .await
            .unwrap();
        assert_eq!(open_only.items.len(), 1);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn history_lists_oldest_first_and_the_activation_timeline() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        for _ in 0..3 {
            make_version(&store, &r.id).await;
        }
        store.activate_calibration(&r.id, 1, "a").await.unwrap();
        store.activate_calibration(&r.id, 3, "b").await.unwrap();
        let page = store
            .list_calibration_history(&r.id, None, None, 2, None)
            .await
            .unwrap();
        assert_eq!(
            page.items.iter().map(|c| c.version).collect::<Vec<_>>(),
            vec![1, 2]
        );
        let rest = store
            .list_calibration_history(&r.id, None, None, 2, page.next_page_token.as_deref())
            .await
            .unwrap();
        assert_eq!(
            rest.items.iter().map(|c| c.version).collect::<Vec<_>>(),
            vec![3]
        );
        assert!(rest.next_page_token.is_none());
        let timeline = store
            .list_recipient_activations_with_reasons(&r.id)
            .await
            .unwrap();
        assert_eq!(
            timeline
                .iter()
                .map(|a| (a.version, a.activation.actor.as_str()))
                .collect::<Vec<_>>(),
            vec![(1, "a"), (3, "b")]
        );
    }
}

// ------------------------------------------------------------ recording leases

on_both_backends! {
    #[tokio::test]
    async fn a_recording_whose_lease_lapsed_is_interrupted_and_stays_so() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "REC1").await;
        let recording = |owner: &str, secs| SessionFollowUp {
            state: SessionState::Recording,
            lease: Some(RecordingLease {
                owner: owner.into(),
                length: Duration::from_secs(secs),
            }),
            ..Default::default()
        };
        let new = || new_session(&r.id, SessionKind::Wear, 1);
        // A replica that stopped renewing (a lease of 0 s), and a live one.
        let (dead, _) = store
            .insert_session_with(new(), &small_session(), recording("a", 0))
            .await
            .unwrap();
        let (live, _) = store
            .insert_session_with(new(), &small_session(), recording("b", 3600))
            .await
            .unwrap();
        let until = UnixMs::now().plus(LEASE);
        assert!(
            !store.renew_recording(&live.id, "a", until).await.unwrap(),
            "only its owner renews a lease"
        );
        assert!(store.renew_recording(&live.id, "b", until).await.unwrap());

        let now = UnixMs(UnixMs::now().0 + 1);
        assert_eq!(store.interrupt_lapsed_recordings(now).await.unwrap(), 1);
        let state = async |id: &str| store.get_session(id).await.unwrap().state;
        assert_eq!(state(&dead.id).await, SessionState::Interrupted);
        assert_eq!(state(&live.id).await, SessionState::Recording);
        assert_eq!(
            store.get_session(&dead.id).await.unwrap().stats.frames,
            small_session().len() as u64,
            "its stored chunks are kept"
        );
        // Its owner, back, cannot revive it; a second sweep finds nothing.
        assert!(!store.renew_recording(&dead.id, "a", until).await.unwrap());
        assert_eq!(store.interrupt_lapsed_recordings(now).await.unwrap(), 0);
        // An upload has no lease and is never swept.
        store
            .insert_session(new(), &small_session())
            .await
            .unwrap();
        assert_eq!(
            store
                .interrupt_lapsed_recordings(UnixMs(i64::MAX))
                .await
                .unwrap(),
            1,
            "the live recording, once far past its lease; not the upload"
        );
    }
}

on_both_backends! {
    #[tokio::test]
    async fn calibration_specs_are_every_version_of_the_recipient_newest_first() {
        let (_dir, store) = open().await;
        let r = recipient(&store, "A1").await;
        let other = recipient(&store, "B2").await;
        assert_eq!(store.calibration_specs(&r.id).await.unwrap(), vec![]);
        for n in 1..=2 {
            let job = store.enqueue_job(&r.id, "{}").await.unwrap();
            store.claim_next_job("w", LEASE).await.unwrap().unwrap();
            let mut c = new_calibration(&r.id, &job.id);
            c.spec_json = format!(r#"{{"n":{n}}}"#);
            store.complete_job(&job.id, "w", c).await.unwrap();
        }
        make_version(&store, &other.id).await;
        assert_eq!(
            store.calibration_specs(&r.id).await.unwrap(),
            vec![(2, r#"{"n":2}"#.to_string()), (1, r#"{"n":1}"#.to_string())]
        );
        assert!(matches!(
            store.calibration_specs("nobody").await,
            Err(StoreError::NotFound { what: "recipient", .. })
        ));
    }
}
