//! Sessions: recording metadata in `sessions`, frames in checksummed chunks
//! (`session_chunks`, codec in [`super::frames`]).

use super::db::{self, Conn, Row};

use super::drift::{self, NewWearSummary, WearSource, WearWindows};
use super::frames::{self, CHUNK_FRAMES};
use super::jobs::{JobRecord, enqueue_in};
use super::recipients::require_recipient;
use super::requests::{self, RequestKey};
use super::{
    Page, Store, StoreError, UnixMs, clamp_page_size, into_page, map_constraint, new_id,
    parse_token,
};
use trunkcal_engine::session::Session;

/// The protocol a session was recorded with; stored as lowercase text.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum SessionKind {
    Mocap,
    Goniometer,
    Wear,
}

impl SessionKind {
    pub(crate) const ALL: [SessionKind; 3] = [
        SessionKind::Mocap,
        SessionKind::Goniometer,
        SessionKind::Wear,
    ];

    pub(crate) fn as_str(self) -> &'static str {
        match self {
            SessionKind::Mocap => "mocap",
            SessionKind::Goniometer => "goniometer",
            SessionKind::Wear => "wear",
        }
    }

    pub(crate) fn parse(s: &str) -> Option<SessionKind> {
        SessionKind::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

/// Whether a session's frames are all in: a Fuse recording is stored in
/// chunks as it streams (see `recordings`); every other session whole.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) enum SessionState {
    #[default]
    Complete,
    /// Its stream is open; chunks are still being appended.
    Recording,
    /// The process stopped before its stream ended: what was stored stays.
    Interrupted,
}

impl SessionState {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            SessionState::Complete => "complete",
            SessionState::Recording => "recording",
            SessionState::Interrupted => "interrupted",
        }
    }

    fn parse(s: &str) -> Option<SessionState> {
        [
            SessionState::Complete,
            SessionState::Recording,
            SessionState::Interrupted,
        ]
        .into_iter()
        .find(|k| k.as_str() == s)
    }
}

/// Metadata of a session to insert; the frames come as a validated [`Session`].
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct NewSession {
    pub(crate) recipient_id: String,
    pub(crate) kind: SessionKind,
    pub(crate) sample_rate_hz: f64,
    pub(crate) recorded_at: UnixMs,
    pub(crate) notes: String,
}

/// Who streams a recording, and how long its claim lasts without a renewal.
#[derive(Debug, Clone)]
pub(crate) struct RecordingLease {
    /// The replica's instance (its id, as in its log).
    pub(crate) owner: String,
    pub(crate) length: std::time::Duration,
}

/// What else an upload commits with its session.
#[derive(Default)]
pub(crate) struct SessionFollowUp {
    /// The session's still-window summary (wear sessions) and where it came from.
    pub(crate) wear_windows: Option<(WearSource, WearWindows)>,
    /// A checkpointed summary of the same recording (a Fuse stream's, see
    /// [`Store::checkpoint_wear_summary`]) that `wear_windows` replaces.
    pub(crate) replaces_summary: Option<String>,
    /// `Recording`: the first chunk of a Fuse recording, more to follow.
    pub(crate) state: SessionState,
    /// A recording's owner and lease (see `Store::renew_recording`).
    pub(crate) lease: Option<RecordingLease>,
    /// If the recipient has an unanswered recalibration request, queue the
    /// job whose spec this makes from the new session's id, and link both.
    #[allow(clippy::type_complexity)]
    pub(crate) answer_open_request: Option<Box<dyn FnOnce(&str) -> String + Send>>,
}

impl std::fmt::Debug for SessionFollowUp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionFollowUp")
            .field("wear_windows", &self.wear_windows)
            .field("replaces_summary", &self.replaces_summary)
            .field("state", &self.state)
            .field("lease", &self.lease)
            .field("answer_open_request", &self.answer_open_request.is_some())
            .finish()
    }
}

/// The recalibration request an upload answered, and the job it queued.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct AnsweredRequest {
    pub(crate) request_id: String,
    pub(crate) job: JobRecord,
}

/// Summary numbers computed once at insert.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct SessionStats {
    pub(crate) frames: u64,
    /// Distinct trial indices.
    pub(crate) trials: u64,
    /// Last `t` minus first `t`, seconds.
    pub(crate) duration_s: f64,
    /// Frames with both reference angles known.
    pub(crate) reference_frames: u64,
}

impl SessionStats {
    pub(crate) fn of(session: &Session) -> SessionStats {
        let n = session.len();
        SessionStats {
            frames: n as u64,
            trials: session.trials().len() as u64,
            duration_s: if n == 0 {
                0.0
            } else {
                session.t(n - 1) - session.t(0)
            },
            reference_frames: (0..n).filter(|&i| session.reference(i).is_some()).count() as u64,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct SessionRecord {
    pub(crate) id: String,
    pub(crate) recipient_id: String,
    pub(crate) kind: SessionKind,
    pub(crate) sample_rate_hz: f64,
    /// Sensor names in reading order.
    pub(crate) sensors: Vec<String>,
    pub(crate) recorded_at: UnixMs,
    pub(crate) notes: String,
    pub(crate) created_at: UnixMs,
    pub(crate) stats: SessionStats,
    pub(crate) state: SessionState,
}

macro_rules! session_columns {
    () => {
        "seq, id, recipient_id, kind, sample_rate_hz, sensors_json, recorded_at, notes, \
         created_at, frame_count, trial_count, duration_s, reference_frames, state"
    };
}

/// One encoded chunk of frames, with its CRC-32, inside the caller's write.
pub(super) async fn insert_chunk(
    conn: &mut Conn,
    session_id: &str,
    seq: i64,
    frame_count: i64,
    bytes: &[u8],
) -> Result<(), StoreError> {
    db::query(
        "INSERT INTO session_chunks (session_id, seq, frame_count, bytes, crc32) \
         VALUES (?, ?, ?, ?, ?)",
    )
    .bind(session_id)
    .bind(seq)
    .bind(frame_count)
    .bind(bytes)
    .bind(i64::from(crc32fast::hash(bytes)))
    .execute(&mut *conn)
    .await?;
    Ok(())
}

fn count(row: &Row, column: &str, id: &str) -> Result<u64, StoreError> {
    let v: i64 = row.try_get(column)?;
    u64::try_from(v).map_err(|_| StoreError::corrupt(format!("session {id}: {column} = {v}")))
}

fn session_from_row(row: &Row) -> Result<(i64, SessionRecord), StoreError> {
    let id: String = row.try_get("id")?;
    let kind: String = row.try_get("kind")?;
    let kind = SessionKind::parse(&kind)
        .ok_or_else(|| StoreError::corrupt(format!("session {id}: unknown kind {kind:?}")))?;
    let sensors_json: String = row.try_get("sensors_json")?;
    let sensors: Vec<String> = serde_json::from_str(&sensors_json)
        .map_err(|e| StoreError::corrupt(format!("session {id}: sensors_json: {e}")))?;
    let state: String = row.try_get("state")?;
    let state = SessionState::parse(&state)
        .ok_or_else(|| StoreError::corrupt(format!("session {id}: unknown state {state:?}")))?;
    let stats = SessionStats {
        frames: count(row, "frame_count", &id)?,
        trials: count(row, "trial_count", &id)?,
        duration_s: row.try_get("duration_s")?,
        reference_frames: count(row, "reference_frames", &id)?,
    };
    Ok((
        row.try_get("seq")?,
        SessionRecord {
            recipient_id: row.try_get("recipient_id")?,
            kind,
            sample_rate_hz: row.try_get("sample_rate_hz")?,
            sensors,
            recorded_at: UnixMs(row.try_get("recorded_at")?),
            notes: row.try_get("notes")?,
            created_at: UnixMs(row.try_get("created_at")?),
            stats,
            state,
            id,
        },
    ))
}

impl Store {
    /// Stores a session and all its frames in one transaction (readers see
    /// the whole session or nothing; frames are encoded before the write
    /// lock is taken) and, in the same transaction, the session's wear
    /// summary and the answer to the recipient's open recalibration request
    /// (a queued calibration job), as `follow` asks.
    pub(crate) async fn insert_session_with(
        &self,
        new: NewSession,
        session: &Session,
        follow: SessionFollowUp,
    ) -> Result<(SessionRecord, Option<AnsweredRequest>), StoreError> {
        self.insert_session_keyed(new, session, follow, None).await
    }

    /// [`Self::insert_session_with`], recording `key` with it in the same
    /// transaction.
    pub(crate) async fn insert_session_keyed(
        &self,
        new: NewSession,
        session: &Session,
        follow: SessionFollowUp,
        key: Option<&RequestKey>,
    ) -> Result<(SessionRecord, Option<AnsweredRequest>), StoreError> {
        let id = new_id();
        let now = UnixMs::now();
        let stats = SessionStats::of(session);
        let sensors = session.sensors().to_vec();
        let sensors_json = serde_json::to_string(&sensors)
            .map_err(|e| StoreError::corrupt(format!("sensor names: {e}")))?;
        let chunks: Vec<(i64, Vec<u8>)> = frames::chunk_ranges(session.len())
            .map(|range| (range.len() as i64, frames::encode_chunk(session, range)))
            .collect();

        let mut tx = self.begin_write().await?;
        require_recipient(&mut tx, &new.recipient_id).await?;
        db::query(
            "INSERT INTO sessions (id, recipient_id, kind, sample_rate_hz, sensors_json, \
             recorded_at, notes, created_at, frame_count, trial_count, duration_s, \
             reference_frames, state) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&id)
        .bind(&new.recipient_id)
        .bind(new.kind.as_str())
        .bind(new.sample_rate_hz)
        .bind(&sensors_json)
        .bind(new.recorded_at.0)
        .bind(&new.notes)
        .bind(now.0)
        .bind(stats.frames as i64)
        .bind(stats.trials as i64)
        .bind(stats.duration_s)
        .bind(stats.reference_frames as i64)
        .bind(follow.state.as_str())
        .execute(&mut *tx)
        .await
        .map_err(map_constraint)?;
        if let Some(lease) = &follow.lease {
            db::query(
                "UPDATE sessions SET recording_owner = ?, recording_lease_expires_at = ? \
                 WHERE id = ?",
            )
            .bind(&lease.owner)
            .bind(now.plus(lease.length).0)
            .bind(&id)
            .execute(&mut *tx)
            .await?;
        }
        for (seq, (frame_count, bytes)) in chunks.iter().enumerate() {
            insert_chunk(&mut tx, &id, seq as i64, *frame_count, bytes).await?;
        }
        let new_evidence = follow.wear_windows.is_some();
        if let Some(old) = &follow.replaces_summary {
            db::query("DELETE FROM wear_summaries WHERE id = ? AND recipient_id = ?")
                .bind(old)
                .bind(&new.recipient_id)
                .execute(&mut *tx)
                .await?;
        }
        if let Some((source, windows)) = follow.wear_windows {
            let summary = NewWearSummary {
                recipient_id: new.recipient_id.clone(),
                source,
                session_id: Some(id.clone()),
                windows,
            };
            drift::insert_summary(&mut tx, &summary).await?;
        }
        let mut answered = None;
        if let Some(spec_for) = follow.answer_open_request {
            if let Some(request_id) = drift::unanswered_request(&mut tx, &new.recipient_id).await? {
                let job = enqueue_in(&mut tx, &new.recipient_id, &spec_for(&id)).await?;
                drift::answer_request(&mut tx, &request_id, &id, &job.id).await?;
                answered = Some(AnsweredRequest { request_id, job });
            }
        }
        let name = format!("recipients/{}/sessions/{id}", new.recipient_id);
        requests::record(&mut tx, key, &name).await?;
        if new_evidence {
            super::touch(&mut tx, &new.recipient_id).await?;
        }
        tx.commit().await?;
        let record = SessionRecord {
            id,
            recipient_id: new.recipient_id,
            kind: new.kind,
            sample_rate_hz: new.sample_rate_hz,
            sensors,
            recorded_at: new.recorded_at,
            notes: new.notes,
            created_at: now,
            stats,
            state: follow.state,
        };
        Ok((record, answered))
    }

    pub(crate) async fn get_session(&self, id: &str) -> Result<SessionRecord, StoreError> {
        let row = db::query(concat!(
            "SELECT ",
            session_columns!(),
            " FROM sessions WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("session", id))?;
        Ok(session_from_row(&row)?.1)
    }

    /// A recipient's sessions, newest `recorded_at` first (ties: newest insert
    /// first). `recorded_after` is inclusive and `recorded_before` exclusive,
    /// so adjacent windows never share a session. `NotFound` for an unknown recipient.
    pub(crate) async fn list_sessions(
        &self,
        recipient_id: &str,
        kind: Option<SessionKind>,
        recorded_after: Option<UnixMs>,
        recorded_before: Option<UnixMs>,
        page_size: u32,
        page_token: Option<&str>,
    ) -> Result<Page<SessionRecord>, StoreError> {
        let page_size = clamp_page_size(page_size);
        // Keyset position: (recorded_at, seq) of the last session returned.
        let cursor = parse_token::<2>(page_token)?;
        let mut tx = self.pool.begin().await?;
        require_recipient(&mut tx, recipient_id).await?;
        let rows = db::query(concat!(
            "SELECT ",
            session_columns!(),
            " FROM sessions WHERE recipient_id = ?1 \
             AND (?2 IS NULL OR kind = ?2) \
             AND (?3 IS NULL OR recorded_at >= ?3) \
             AND (?4 IS NULL OR recorded_at < ?4) \
             AND (?5 IS NULL OR (recorded_at, seq) < (?5, ?6)) \
             ORDER BY recorded_at DESC, seq DESC LIMIT ?7"
        ))
        .bind(recipient_id)
        .bind(kind.map(SessionKind::as_str))
        .bind(recorded_after.map(|t| t.0))
        .bind(recorded_before.map(|t| t.0))
        .bind(cursor.map(|[at, _]| at))
        .bind(cursor.map(|[_, seq]| seq))
        .bind(i64::from(page_size) + 1)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
        let items = rows
            .iter()
            .map(session_from_row)
            .collect::<Result<Vec<_>, _>>()?;
        let page = into_page(items, page_size, |(seq, s)| vec![s.recorded_at.0, *seq]);
        Ok(Page {
            items: page.items.into_iter().map(|(_, s)| s).collect(),
            next_page_token: page.next_page_token,
        })
    }

    /// Reads a session's frames back. Every chunk's length and CRC-32 are
    /// checked, chunks must be numbered 0, 1, 2, … and add up to the stored
    /// frame count; any mismatch is `Corrupt` naming the session and chunk.
    pub(crate) async fn load_session(&self, id: &str) -> Result<Session, StoreError> {
        // One read transaction: metadata and chunks from the same snapshot.
        let mut tx = self.pool.begin().await?;
        let row = db::query(concat!(
            "SELECT ",
            session_columns!(),
            " FROM sessions WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or_else(|| StoreError::not_found("session", id))?;
        let (_, record) = session_from_row(&row)?;
        let chunks = db::query(
            "SELECT seq, frame_count, bytes, crc32 FROM session_chunks \
             WHERE session_id = ? ORDER BY seq",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;

        let n_sensors = record.sensors.len();
        let expected_frames = usize::try_from(record.stats.frames).unwrap_or(usize::MAX);
        let mut frames = Vec::with_capacity(expected_frames);
        for (index, chunk) in chunks.iter().enumerate() {
            let seq: i64 = chunk.try_get("seq")?;
            let bad = |why: String| StoreError::corrupt(format!("session {id} chunk {seq}: {why}"));
            if seq != index as i64 {
                return Err(bad(format!("expected chunk {index} (a chunk is missing)")));
            }
            let frame_count: i64 = chunk.try_get("frame_count")?;
            let frame_count = usize::try_from(frame_count)
                .ok()
                .filter(|&c| (1..=CHUNK_FRAMES).contains(&c))
                .ok_or_else(|| bad(format!("frame_count {frame_count} out of range")))?;
            let bytes: &[u8] = chunk.try_get_bytes("bytes")?;
            let stored_crc: i64 = chunk.try_get("crc32")?;
            // Length first: a truncated chunk says so rather than "bad checksum".
            let size = frames::frame_size(n_sensors);
            if bytes.len() != frame_count * size {
                return Err(bad(format!(
                    "{} bytes, expected {} ({frame_count} frames of {size})",
                    bytes.len(),
                    frame_count * size
                )));
            }
            let crc = crc32fast::hash(bytes);
            if i64::from(crc) != stored_crc {
                return Err(bad(format!(
                    "crc32 {crc:08x} does not match stored {stored_crc:08x}"
                )));
            }
            let decoded = frames::decode_chunk(bytes, n_sensors, frame_count)
                .map_err(|e| bad(e.to_string()))?;
            frames.extend(decoded);
        }
        if frames.len() != expected_frames {
            return Err(StoreError::corrupt(format!(
                "session {id}: chunks hold {} frames, metadata says {expected_frames}",
                frames.len()
            )));
        }
        Session::new(record.sensors, frames)
            .map_err(|e| StoreError::corrupt(format!("session {id}: stored frames: {e}")))
    }
}
