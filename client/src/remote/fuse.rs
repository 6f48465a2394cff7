//! FuseService: the live stream of accelerometer frames in, trunk angles
//! out.

use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use trunkcal_engine::session::Session;
use trunkcal_proto::wire::flat_readings;

use super::client::{Client, drive};
use crate::error::{ClientError, Result};
use crate::names::recipient_name;
use crate::pb;

/// Frames per Fuse batch the server accepts at most.
const MAX_FUSE_BATCH: usize = 10_000;

/// How a Fuse stream is opened.
#[derive(Clone, Debug, Default)]
pub struct FuseOptions {
    /// 0: the active calibration.
    pub version: i64,
    pub fusion: pb::Fusion,
    pub all_fusions: bool,
    pub record: bool,
    pub sample_rate_hz: f64,
}

impl Client {
    /// Opens a Fuse stream; returns once the server has answered `opened`.
    pub async fn open_fuse(&self, recipient: &str, opts: &FuseOptions) -> Result<FuseStream> {
        let (tx, rx) = mpsc::channel(4);
        let open = pb::FuseRequest {
            msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
                recipient: recipient_name(recipient),
                version: opts.version,
                fusion: opts.fusion as i32,
                all_fusions: opts.all_fusions,
                record: opts.record,
                sample_rate_hz: opts.sample_rate_hz,
            })),
        };
        tx.send(open)
            .await
            .map_err(|_| ClientError::Protocol("fuse request channel closed".into()))?;
        let mut inbound = self
            .fuse
            .clone()
            .fuse(ReceiverStream::new(rx))
            .await?
            .into_inner();
        let opened = match inbound.next().await {
            Some(Ok(pb::FuseResponse {
                msg: Some(pb::fuse_response::Msg::Opened(o)),
            })) => o,
            Some(Ok(other)) => {
                return Err(ClientError::Protocol(format!(
                    "Fuse answered {other:?} before opened"
                )));
            }
            Some(Err(s)) => return Err(s.into()),
            None => return Err(ClientError::Protocol("Fuse stream ended at once".into())),
        };
        Ok(FuseStream {
            opened,
            sender: FuseSender { tx },
            receiver: FuseReceiver { inbound },
        })
    }

    /// Fuses `frames` through one stream, pipelined: batches of `batch`
    /// frames are sent while earlier results come back. With `pace`, frame
    /// `t` is sent no earlier than `t / pace` seconds after the start (1.0 is
    /// real time). `progress(done, total)` follows the results.
    pub async fn fuse_frames(
        &self,
        recipient: &str,
        opts: &FuseOptions,
        frames: &[pb::FuseFrame],
        batch: usize,
        pace: Option<f64>,
        progress: impl FnMut(usize, usize),
    ) -> Result<FuseResult> {
        let stream = self.open_fuse(recipient, opts).await?;
        let opened = stream.opened.clone();
        let (sender, receiver) = stream.split();
        let batch = batch.clamp(1, MAX_FUSE_BATCH);
        let send = async move {
            let start = tokio::time::Instant::now();
            let t0 = frames.first().map_or(0.0, |f| f.t);
            for chunk in frames.chunks(batch) {
                if let Some(speed) = pace.filter(|s| *s > 0.0) {
                    let due = (chunk[0].t - t0).max(0.0) / speed;
                    tokio::time::sleep_until(start + Duration::from_secs_f64(due)).await;
                }
                sender.send(chunk.to_vec()).await?;
            }
            drop(sender);
            Ok::<(), ClientError>(())
        };
        let total = frames.len();
        let receive = collect_fused(receiver, total, progress);
        let (sent, received) = drive(send, receive).await;
        // The server's own status says more than a closed channel.
        let (fused, recorded_session) = received?;
        if let Some(Err(e)) = sent {
            return Err(e);
        }
        if fused.len() != total {
            return Err(ClientError::Protocol(format!(
                "Fuse returned {} frames for {total}",
                fused.len()
            )));
        }
        Ok(FuseResult {
            opened,
            frames: fused,
            recorded_session,
        })
    }
}

async fn collect_fused(
    mut receiver: FuseReceiver,
    total: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Vec<pb::FusedFrame>, Option<String>)> {
    let mut out = Vec::with_capacity(total);
    let mut recorded = None;
    while let Some(ev) = receiver.next().await? {
        match ev {
            FuseEvent::Batch(frames) => {
                out.extend(frames);
                progress(out.len(), total);
            }
            FuseEvent::Recorded(name) => recorded = Some(name),
        }
    }
    Ok((out, recorded))
}

/// What [`Client::fuse_frames`] returns.
#[derive(Clone, Debug)]
pub struct FuseResult {
    pub opened: pb::FuseOpened,
    /// One per input frame, in order.
    pub frames: Vec<pb::FusedFrame>,
    /// When recording: the stored `wear` session.
    pub recorded_session: Option<String>,
}

/// An open Fuse stream.
#[derive(Debug)]
pub struct FuseStream {
    /// The server's answer to `open`: version, fusion, sensor order.
    pub opened: pb::FuseOpened,
    sender: FuseSender,
    receiver: FuseReceiver,
}

impl FuseStream {
    /// Separate halves, so that sending and receiving can run concurrently.
    pub fn split(self) -> (FuseSender, FuseReceiver) {
        (self.sender, self.receiver)
    }
}

/// The sending half: batches of frames. Dropping it closes the client side.
#[derive(Debug, Clone)]
pub struct FuseSender {
    tx: mpsc::Sender<pb::FuseRequest>,
}

impl FuseSender {
    /// Sends one batch (at most 10 000 frames, the server's limit).
    pub async fn send(&self, frames: Vec<pb::FuseFrame>) -> Result<()> {
        if frames.len() > MAX_FUSE_BATCH {
            return Err(ClientError::Invalid(format!(
                "{} frames in one batch: at most {MAX_FUSE_BATCH}",
                frames.len()
            )));
        }
        self.tx
            .send(pb::FuseRequest {
                msg: Some(pb::fuse_request::Msg::Batch(pb::FuseBatch { frames })),
            })
            .await
            .map_err(|_| ClientError::Protocol("the Fuse stream is closed".into()))
    }
}

/// One response of a Fuse stream after `opened`.
#[derive(Clone, Debug, PartialEq)]
pub enum FuseEvent {
    /// The fused frames of one batch, in order.
    Batch(Vec<pb::FusedFrame>),
    /// The recorded session's name (last, when recording).
    Recorded(String),
}

/// The receiving half.
#[derive(Debug)]
pub struct FuseReceiver {
    inbound: tonic::Streaming<pb::FuseResponse>,
}

impl FuseReceiver {
    /// The next response; `None` once the server has closed the stream.
    pub async fn next(&mut self) -> Result<Option<FuseEvent>> {
        match self.inbound.next().await {
            None => Ok(None),
            Some(Err(s)) => Err(s.into()),
            Some(Ok(pb::FuseResponse { msg })) => match msg {
                Some(pb::fuse_response::Msg::Batch(b)) => Ok(Some(FuseEvent::Batch(b.frames))),
                Some(pb::fuse_response::Msg::RecordedSession(n)) => {
                    Ok(Some(FuseEvent::Recorded(n)))
                }
                Some(pb::fuse_response::Msg::Opened(_)) => {
                    Err(ClientError::Protocol("Fuse sent opened twice".into()))
                }
                None => Err(ClientError::Protocol("empty Fuse response".into())),
            },
        }
    }
}

/// Frames of a session as Fuse input.
pub fn fuse_frames_of(s: &Session) -> Vec<pb::FuseFrame> {
    (0..s.len())
        .map(|i| pb::FuseFrame {
            t: s.t(i),
            accel: flat_readings(s.frame_readings(i)),
        })
        .collect()
}
