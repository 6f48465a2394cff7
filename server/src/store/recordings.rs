//! Fuse recordings stored as they stream: the session is made with its
//! first chunk in state `recording`, every further chunk is appended in a
//! transaction of its own (so a crash keeps every chunk that committed),
//! and the stream's end marks it `complete` with its wear summary. A
//! recording a crash left open is marked `interrupted`: on SQLite at the
//! next start (one process), on either backend by any replica once the
//! recording's lease lapsed (its stream renews it while open,
//! [`Store::renew_recording`]; [`Store::interrupt_lapsed_recordings`]).

use super::drift::{self, NewWearSummary, WearSource, WearWindows};
use super::frames;
use super::sessions::{SessionState, insert_chunk};
use super::{Store, StoreError, UnixMs, db};
use trunkcal_engine::session::Session;

impl Store {
    /// Appends chunk `seq` of `chunk`'s frames (at most `CHUNK_FRAMES`) to
    /// the recording `id`, now spanning `duration_s`. `FailedPrecondition`
    /// when the session is not recording any more.
    pub(crate) async fn append_recording(
        &self,
        id: &str,
        seq: i64,
        chunk: &Session,
        duration_s: f64,
    ) -> Result<(), StoreError> {
        let n = chunk.len();
        if n == 0 || n > frames::CHUNK_FRAMES {
            return Err(StoreError::Invariant(format!(
                "a recording chunk holds 1 to {} frames, not {n}",
                frames::CHUNK_FRAMES
            )));
        }
        let bytes = frames::encode_chunk(chunk, 0..n);
        let mut tx = self.begin_write().await?;
        let updated = db::query(
            "UPDATE sessions SET frame_count = frame_count + ?, duration_s = ? \
             WHERE id = ? AND state = ?",
        )
        .bind(n as i64)
        .bind(duration_s)
        .bind(id)
        .bind(SessionState::Recording.as_str())
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if updated == 0 {
            return Err(not_recording(id));
        }
        insert_chunk(&mut tx, id, seq, n as i64, &bytes).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Ends the recording `id` of `recipient_id`: `complete`, with its wear
    /// summary (replacing the stream's checkpoint `replaces`), in one
    /// transaction.
    pub(crate) async fn finish_recording(
        &self,
        id: &str,
        recipient_id: &str,
        windows: Option<WearWindows>,
        replaces: Option<&str>,
    ) -> Result<(), StoreError> {
        let mut tx = self.begin_write().await?;
        let updated = db::query("UPDATE sessions SET state = ? WHERE id = ? AND state = ?")
            .bind(SessionState::Complete.as_str())
            .bind(id)
            .bind(SessionState::Recording.as_str())
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if updated == 0 {
            return Err(not_recording(id));
        }
        if let Some(old) = replaces {
            db::query("DELETE FROM wear_summaries WHERE id = ? AND recipient_id = ?")
                .bind(old)
                .bind(recipient_id)
                .execute(&mut *tx)
                .await?;
        }
        let evidence = windows.is_some();
        if let Some(windows) = windows {
            let summary = NewWearSummary {
                recipient_id: recipient_id.to_string(),
                source: WearSource::Fuse,
                session_id: Some(id.to_string()),
                windows,
            };
            drift::insert_summary(&mut tx, &summary).await?;
        }
        if evidence {
            super::touch(&mut tx, recipient_id).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Extends the lease of recording `id`, streamed by `owner`, to `until`.
    /// `false` when it is not `owner`'s live recording any more (another
    /// replica found the lease lapsed and interrupted it, or it ended).
    pub(crate) async fn renew_recording(
        &self,
        id: &str,
        owner: &str,
        until: UnixMs,
    ) -> Result<bool, StoreError> {
        let mut tx = self.begin_write().await?;
        let renewed = db::query(
            "UPDATE sessions SET recording_lease_expires_at = ? \
             WHERE id = ? AND state = ? AND recording_owner = ?",
        )
        .bind(until.0)
        .bind(id)
        .bind(SessionState::Recording.as_str())
        .bind(owner)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(renewed > 0)
    }

    /// Marks `interrupted` every recording whose lease lapsed before `now`:
    /// its replica died (or lost the database for longer than the lease)
    /// with the stream open. Its committed chunks are kept, as after a crash
    /// on SQLite. Any replica may run it; returns how many were marked. A
    /// recording without a lease (made before migration 0010/0003) is left.
    pub async fn interrupt_lapsed_recordings(&self, now: UnixMs) -> Result<u64, StoreError> {
        let mut tx = self.begin_write().await?;
        let n = db::query(
            "UPDATE sessions SET state = ?, recording_owner = NULL, \
             recording_lease_expires_at = NULL \
             WHERE state = ? AND recording_lease_expires_at < ?",
        )
        .bind(SessionState::Interrupted.as_str())
        .bind(SessionState::Recording.as_str())
        .bind(now.0)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(n)
    }

    /// At start: on SQLite every session still `recording` belongs to a
    /// stream of a process that is gone; marks them `interrupted` and
    /// returns how many. On PostgreSQL a recording may be a live stream of
    /// another replica: only those whose lease lapsed are marked.
    pub async fn interrupt_recordings(&self) -> Result<u64, StoreError> {
        if self.backend() == super::Backend::Postgres {
            return self.interrupt_lapsed_recordings(UnixMs::now()).await;
        }
        let mut tx = self.begin_write().await?;
        let n = db::query("UPDATE sessions SET state = ? WHERE state = ?")
            .bind(SessionState::Interrupted.as_str())
            .bind(SessionState::Recording.as_str())
            .execute(&mut *tx)
            .await?
            .rows_affected();
        tx.commit().await?;
        Ok(n)
    }

    /// Marks the recording `id` `interrupted` at once: its stream ended on
    /// an error (a full disk, say) with frames it could not store, and the
    /// chunks stored before are what there is. Nothing happens when it is
    /// not recording any more.
    pub(crate) async fn interrupt_recording(&self, id: &str) -> Result<(), StoreError> {
        let mut tx = self.begin_write().await?;
        db::query("UPDATE sessions SET state = ? WHERE id = ? AND state = ?")
            .bind(SessionState::Interrupted.as_str())
            .bind(id)
            .bind(SessionState::Recording.as_str())
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }
}

fn not_recording(id: &str) -> StoreError {
    StoreError::FailedPrecondition {
        field: "session",
        message: format!("session {id} is not recording (deleted, or already ended)"),
    }
}
