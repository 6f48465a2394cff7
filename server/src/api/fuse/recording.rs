//! A `record: true` stream's recording, stored in chunks as it streams: at
//! most a chunk and a batch of frames are held in memory however long the
//! stream runs, and a crash keeps every chunk that committed (the session
//! then reads `interrupted`). `--max-recorded-frames` bounds what is stored.

use tracing::info;
use trunkcal_engine::session::{RawFrame, Session};

use super::super::ApiState;
use super::super::convert::session_name;
use super::super::decode::staged_frame_bytes;
use super::super::error::{ApiError, internal};
use super::super::quota::Reservation;
use crate::store::{
    CHUNK_FRAMES, NewSession, RecordingLease, SessionFollowUp, SessionKind, SessionState, UnixMs,
    WearWindows,
};

#[derive(Debug)]
pub(super) struct Recording {
    /// Frames not stored yet: fewer than a chunk, plus the batch in hand.
    buffer: Vec<RawFrame>,
    /// The session, once the first chunk made it.
    session: Option<String>,
    chunks: i64,
    stored: usize,
    first_t: Option<f64>,
    sample_rate_hz: f64,
}

impl Recording {
    pub(super) fn new(sample_rate_hz: f64) -> Self {
        Recording {
            buffer: Vec::new(),
            session: None,
            chunks: 0,
            stored: 0,
            first_t: None,
            sample_rate_hz,
        }
    }

    /// Frames recorded, stored or not.
    pub(super) fn len(&self) -> usize {
        self.stored + self.buffer.len()
    }

    pub(super) fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The session's id, once its first chunk is stored.
    pub(super) fn session_id(&self) -> Option<&str> {
        self.session.as_deref()
    }

    /// A frame already checked (and charged to the stream's reservation).
    pub(super) fn push(&mut self, frame: RawFrame) {
        self.first_t.get_or_insert(frame.t);
        self.buffer.push(frame);
    }

    /// Stores every whole chunk held (with `all`, the rest too), each in a
    /// transaction of its own, and gives their bytes back to `staged`.
    pub(super) async fn flush(
        &mut self,
        state: &ApiState,
        recipient_id: &str,
        sensors: &[String],
        staged: &mut Reservation,
        all: bool,
    ) -> Result<(), ApiError> {
        while self.buffer.len() >= CHUNK_FRAMES || (all && !self.buffer.is_empty()) {
            let n = self.buffer.len().min(CHUNK_FRAMES);
            let frames: Vec<RawFrame> = self.buffer.drain(..n).collect();
            // Every frame was checked as it arrived: a refusal here is a
            // fault of this server.
            let chunk =
                Session::new(sensors.to_vec(), frames).map_err(|e| internal("recording", e))?;
            // The stored frames span from the first to this chunk's last.
            let duration_s = chunk.t(chunk.len() - 1) - self.first_t.unwrap_or(0.0);
            match &self.session {
                None => {
                    let (rec, _) = state
                        .store
                        .insert_session_with(
                            NewSession {
                                recipient_id: recipient_id.to_string(),
                                kind: SessionKind::Wear,
                                sample_rate_hz: self.sample_rate_hz,
                                recorded_at: UnixMs::now(),
                                notes: "recorded by a Fuse stream".into(),
                            },
                            &chunk,
                            SessionFollowUp {
                                state: SessionState::Recording,
                                lease: Some(RecordingLease {
                                    owner: state.instance.to_string(),
                                    length: state.limits.recording_lease,
                                }),
                                ..Default::default()
                            },
                        )
                        .await?;
                    info!(session_id = %rec.id, "recording started");
                    self.session = Some(rec.id);
                }
                Some(id) => {
                    state
                        .store
                        .append_recording(id, self.chunks, &chunk, duration_s)
                        .await?;
                }
            }
            self.chunks += 1;
            self.stored += n;
            staged.shrink((n as u64).saturating_mul(staged_frame_bytes(sensors.len())));
        }
        Ok(())
    }

    /// Renews the recording's lease (a heartbeat while the stream is open).
    /// `Err` when another replica has interrupted it meanwhile (this
    /// replica lost the database for longer than the lease): the stream
    /// ends with that reason. A database that cannot be reached now is only
    /// logged; the next heartbeat tries again.
    pub(super) async fn renew(&self, state: &ApiState) -> Result<(), ApiError> {
        let Some(id) = &self.session else {
            return Ok(());
        };
        let until = UnixMs::now().plus(state.limits.recording_lease);
        match state
            .store
            .renew_recording(id, &state.instance, until)
            .await
        {
            Ok(true) => Ok(()),
            Ok(false) => Err(ApiError::Aborted(format!(
                "record: the recording {id} was marked interrupted (its lease lapsed while \
                 this server could not reach its database); its stored chunks are kept: \
                 open a new stream to record on"
            ))),
            Err(e) => {
                tracing::warn!(session_id = %id, error = %e, "renewing the recording's lease failed");
                Ok(())
            }
        }
    }

    /// Stores what is left and ends the recording (`complete`, with the
    /// stream's summary replacing its checkpoint `replaces`); returns the
    /// session's name, or `None` if nothing was recorded.
    pub(super) async fn finish(
        mut self,
        state: &ApiState,
        recipient_id: &str,
        sensors: &[String],
        staged: &mut Reservation,
        windows: Option<WearWindows>,
        replaces: Option<&str>,
    ) -> Result<Option<String>, ApiError> {
        self.flush(state, recipient_id, sensors, staged, true)
            .await?;
        let Some(id) = &self.session else {
            return Ok(None);
        };
        state
            .store
            .finish_recording(id, recipient_id, windows, replaces)
            .await?;
        info!(session_id = %id, frames = self.stored, chunks = self.chunks, "recording stored");
        Ok(Some(session_name(recipient_id, id)))
    }
}
