//! SessionService: uploading recorded sessions and reading them back.

use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use trunkcal_engine::session::{RawFrame, Session};
use trunkcal_proto::wire::{self, frame_pb};

use super::client::{Client, all_pages, drive};
use super::retry::new_request_id;
use crate::csv::SessionFile;
use crate::error::{ClientError, Result};
use crate::names::recipient_name;
use crate::pb;

/// Frames per uploaded chunk.
pub const UPLOAD_CHUNK_FRAMES: usize = 4096;

/// Options of [`Client::upload_session`].
#[derive(Clone, Debug)]
pub struct UploadOptions {
    pub notes: String,
    /// `None`: estimated from the frame times.
    pub sample_rate_hz: Option<f64>,
    /// `None`: the server's now.
    pub recorded_at: Option<prost_types::Timestamp>,
    pub chunk_frames: usize,
    /// The upload's request id; `None`: a fresh one. An app that keeps a
    /// recording to send after a restart can keep its id with it, so an
    /// upload that was stored before the restart is not stored twice.
    pub request_id: Option<String>,
}

impl Default for UploadOptions {
    fn default() -> Self {
        UploadOptions {
            notes: String::new(),
            sample_rate_hz: None,
            recorded_at: None,
            chunk_frames: UPLOAD_CHUNK_FRAMES,
            request_id: None,
        }
    }
}

/// What [`Client::upload_session`] accepts: a session, or a file read with
/// [`crate::csv::read_session_path`].
pub trait AsSession {
    fn as_session(&self) -> &Session;
}

impl AsSession for Session {
    fn as_session(&self) -> &Session {
        self
    }
}

impl AsSession for SessionFile {
    fn as_session(&self) -> &Session {
        &self.session
    }
}

/// A frame read back from the server.
fn raw_frame(index: usize, f: &pb::Frame, sensors: usize) -> Result<RawFrame> {
    wire::raw_frame(index, f, sensors).map_err(|e| ClientError::Protocol(e.to_string()))
}

/// The session with its sensors in `order` (every sensor exactly once).
/// Values are moved, never recomputed, so they stay bit-identical.
pub fn reorder_sensors(session: &Session, order: &[String]) -> Result<Session> {
    if session.sensors() == order {
        return Ok(session.clone());
    }
    let mut sorted_have: Vec<&String> = session.sensors().iter().collect();
    let mut sorted_want: Vec<&String> = order.iter().collect();
    sorted_have.sort();
    sorted_want.sort();
    if sorted_have != sorted_want {
        return Err(ClientError::Invalid(format!(
            "the file's sensors {:?} are not the recipient's sensors {:?}",
            session.sensors(),
            order
        )));
    }
    let perm: Vec<usize> = order
        .iter()
        .map(|n| {
            session
                .sensors()
                .iter()
                .position(|s| s == n)
                .expect("same set")
        })
        .collect();
    let frames = (0..session.len())
        .map(|i| {
            let mut f = session.raw_frame(i);
            f.readings = perm.iter().map(|&k| f.readings[k]).collect();
            f
        })
        .collect();
    Session::new(order.to_vec(), frames).map_err(|source| ClientError::Session {
        context: "reordered session".into(),
        source,
    })
}

/// The sample rate a session was recorded at: the reciprocal of the median
/// positive time step, rounded to a whole number of hertz when within 0.1%.
pub fn estimate_sample_rate(s: &Session) -> Option<f64> {
    let mut dt: Vec<f64> = s
        .times()
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .collect();
    if dt.is_empty() {
        return None;
    }
    let mid = dt.len() / 2;
    let (_, m, _) = dt.select_nth_unstable_by(mid, f64::total_cmp);
    let hz = 1.0 / *m;
    let rounded = hz.round();
    Some(
        if rounded > 0.0 && ((hz - rounded) / rounded).abs() < 1e-3 {
            rounded
        } else {
            hz
        },
    )
}

impl Client {
    /// Streams a session to the server: a header, then chunks of
    /// `opts.chunk_frames` frames. The session's sensors must be the
    /// recipient's (in any order: they are put in the recipient's order).
    /// `progress(sent, total)` is called after each chunk is handed to the
    /// transport.
    ///
    /// The upload carries a request id: on UNAVAILABLE the whole stream is
    /// sent again with the same id (as the client's [`crate::remote::RetryPolicy`]
    /// says), and the server stores the session once.
    pub async fn upload_session(
        &self,
        recipient: &str,
        kind: pb::SessionKind,
        session: &impl AsSession,
        opts: &UploadOptions,
        progress: impl FnMut(usize, usize),
    ) -> Result<pb::Session> {
        let parent = recipient_name(recipient);
        let r = self.get_recipient(&parent).await?;
        let order: Vec<String> = r.sensors.iter().map(|s| s.name.clone()).collect();
        let given = session.as_session();
        let reordered;
        let session = if given.sensors() == order.as_slice() {
            given
        } else {
            reordered = reorder_sensors(given, &order)?;
            &reordered
        };
        let sample_rate_hz = match opts.sample_rate_hz {
            Some(hz) => hz,
            None => estimate_sample_rate(session).ok_or_else(|| {
                ClientError::Invalid(
                    "cannot tell the sample rate from the frame times: give it".into(),
                )
            })?,
        };
        let chunk = opts.chunk_frames.clamp(1, 100_000);
        let header = pb::UploadSessionRequest {
            part: Some(pb::upload_session_request::Part::Header(
                pb::SessionHeader {
                    parent,
                    kind: kind as i32,
                    sample_rate_hz,
                    sensors: order,
                    recorded_at: opts.recorded_at,
                    notes: opts.notes.clone(),
                    request_id: opts.request_id.clone().unwrap_or_else(new_request_id),
                },
            )),
        };
        // Shared by the attempts, which run one after the other.
        let progress = std::sync::Mutex::new(progress);
        self.retry_policy()
            .run(|| self.upload_attempt(header.clone(), session, chunk, &progress))
            .await
    }

    /// One attempt of [`Self::upload_session`]: the header, the chunks, the end.
    async fn upload_attempt(
        &self,
        header: pb::UploadSessionRequest,
        session: &Session,
        chunk: usize,
        progress: &std::sync::Mutex<impl FnMut(usize, usize)>,
    ) -> Result<pb::Session> {
        let (tx, rx) = mpsc::channel(2);
        let total = session.len();
        let producer = async move {
            if tx.send(header).await.is_err() {
                return;
            }
            let mut start = 0;
            while start < total {
                let end = (start + chunk).min(total);
                let msg = pb::UploadSessionRequest {
                    part: Some(pb::upload_session_request::Part::Chunk(pb::FrameChunk {
                        frames: (start..end).map(|i| frame_pb(session, i)).collect(),
                    })),
                };
                if tx.send(msg).await.is_err() {
                    // The call ended early; its status says why.
                    return;
                }
                (progress.lock().unwrap_or_else(|e| e.into_inner()))(end, total);
                start = end;
            }
            // The explicit commit: without it the server stores nothing.
            let _ = tx
                .send(pb::UploadSessionRequest {
                    part: Some(pb::upload_session_request::Part::End(pb::UploadEnd {
                        frame_count: total as i64,
                    })),
                })
                .await;
        };
        let mut client = self.sessions.clone();
        let call = client.upload_session(ReceiverStream::new(rx));
        // The call's outcome decides; a producer still waiting to send when
        // the server has already answered (an early error) is dropped.
        let (_, resp) = drive(producer, call).await;
        Ok(resp?.into_inner())
    }

    pub async fn get_session(&self, name: &str) -> Result<pb::Session> {
        Ok(self
            .sessions
            .clone()
            .get_session(pb::GetSessionRequest {
                name: name.to_string(),
            })
            .await?
            .into_inner())
    }

    /// Every session of a recipient, optionally of one kind.
    pub async fn list_sessions(
        &self,
        recipient: &str,
        kind: pb::SessionKind,
    ) -> Result<Vec<pb::Session>> {
        all_pages(|page_token| {
            let mut client = self.sessions.clone();
            let req = pb::ListSessionsRequest {
                parent: recipient_name(recipient),
                page_size: 1000,
                page_token,
                kind: kind as i32,
                recorded_after: None,
                recorded_before: None,
            };
            async move {
                let resp = client.list_sessions(req).await?.into_inner();
                Ok((resp.sessions, resp.next_page_token))
            }
        })
        .await
    }

    /// The raw ReadSessionFrames stream.
    pub async fn read_session_frames(
        &self,
        name: &str,
        chunk_frames: i32,
    ) -> Result<tonic::Streaming<pb::ReadSessionFramesResponse>> {
        Ok(self
            .sessions
            .clone()
            .read_session_frames(pb::ReadSessionFramesRequest {
                name: name.to_string(),
                chunk_frames,
            })
            .await?
            .into_inner())
    }

    /// Reads a stored session back, frames bit-identical to the upload.
    pub async fn export_session(&self, name: &str) -> Result<(pb::Session, Session)> {
        self.export_session_with_progress(name, |_, _| {}).await
    }

    /// [`Client::export_session`], calling `progress(frames read, frames in
    /// the session)` after each batch.
    pub async fn export_session_with_progress(
        &self,
        name: &str,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<(pb::Session, Session)> {
        let meta = self.get_session(name).await?;
        let n = meta.sensors.len();
        let total = meta.stats.as_ref().map_or(0, |s| s.frames) as usize;
        let mut stream = self.read_session_frames(name, 4096).await?;
        let mut frames = Vec::with_capacity(total);
        while let Some(msg) = stream.next().await {
            for f in &msg?.frames {
                frames.push(raw_frame(frames.len(), f, n)?);
            }
            progress(frames.len(), total);
        }
        let session =
            Session::new(meta.sensors.clone(), frames).map_err(|source| ClientError::Session {
                context: format!("{name} as read back"),
                source,
            })?;
        Ok((meta, session))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn session(sensors: &[&str]) -> Session {
        let frames = (0..5)
            .map(|i| RawFrame {
                t: i as f64 * 0.01,
                trial: 0,
                label: None,
                ref_pitch: Some(i as f64),
                ref_roll: None,
                readings: (0..sensors.len())
                    .map(|k| Vector3::new(k as f64, 0.1 * i as f64, 1.0))
                    .collect(),
            })
            .collect();
        Session::new(sensors.iter().map(|s| s.to_string()).collect(), frames).unwrap()
    }

    #[test]
    fn frames_round_trip_bit_for_bit() {
        let s = session(&["a", "b"]);
        let back: Vec<RawFrame> = (0..s.len())
            .map(|i| raw_frame(i, &frame_pb(&s, i), 2).unwrap())
            .collect();
        assert_eq!(Session::new(s.sensors().to_vec(), back).unwrap(), s);
    }

    #[test]
    fn reorders_sensors_by_name() {
        let s = session(&["a", "b", "c"]);
        let r = reorder_sensors(&s, &["c".into(), "a".into(), "b".into()]).unwrap();
        assert_eq!(r.sensors(), ["c", "a", "b"]);
        assert_eq!(r.frame_readings(2)[0], s.frame_readings(2)[2]);
        assert_eq!(r.frame_readings(2)[1], s.frame_readings(2)[0]);
        assert!(reorder_sensors(&s, &["a".into(), "b".into()]).is_err());
    }

    #[test]
    fn sample_rate_from_times() {
        assert_eq!(estimate_sample_rate(&session(&["a"])), Some(100.0));
    }
}
