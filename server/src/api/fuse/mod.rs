//! FuseService: a recipient's live stream of readings in, trunk pitch and
//! roll out, with the drift monitor listening (and, on request, the stream
//! recorded as a wear session, in chunks as it streams: [`recording`]).

mod recording;

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::Stream;
use nalgebra::Vector3;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::{Instrument, info, info_span, instrument, warn};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::fuse_request::Msg;
use trunkcal_proto::v1::fuse_service_server::FuseService;

use super::access::authorize;
use super::access::{Action, caller};
use super::convert::{fusion, fusion_pb, parse_recipient};
use super::decode::fuse_readings;
use super::error::{ApiError, invalid, oversize};
use super::quota::Reservation;
use super::{ApiState, CompiledCalibration, FuseOpening};
use crate::monitor::{self, StreamMonitor};
use recording::Recording;
use trunkcal_engine::fusion::{FusionKind, MAX_SENSORS, StreamState};
use trunkcal_engine::session::RawFrame;

#[derive(Debug, Clone)]
pub(crate) struct FuseStreamService {
    state: ApiState,
}

impl FuseStreamService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }
}

type FuseStream = Pin<Box<dyn Stream<Item = Result<pb::FuseResponse, Status>> + Send>>;

/// One open Fuse stream.
struct StreamFuser {
    compiled: Arc<CompiledCalibration>,
    kind: FusionKind,
    all: bool,
    sensors: Vec<String>,
    state: StreamState,
    last_t: f64,
    record: Option<Recording>,
    /// The recording's hold on `--max-staged-bytes`.
    staged: Reservation,
    /// Still-window summaries for the drift monitor, kept whether or not
    /// the stream records.
    monitor: StreamMonitor,
    /// What of `monitor` is committed so far.
    checkpoint: Checkpoint,
}

/// The last commit of a stream's still-window summary.
struct Checkpoint {
    /// The summary's row, once the first checkpoint wrote it.
    id: Option<String>,
    windows: usize,
    stream_s: f64,
    at: Instant,
}

impl Checkpoint {
    fn new() -> Self {
        Checkpoint {
            id: None,
            windows: 0,
            stream_s: 0.0,
            at: Instant::now(),
        }
    }
}

/// Still windows kept per stream (a 2 s window each: hours of stillness).
const MAX_STREAM_WINDOWS: usize = 20_000;

impl StreamFuser {
    /// A checkpoint is due when a window closed since the last one and
    /// `every` has passed in stream time or in wall time: a stream sent
    /// faster than real time (a replay) is checkpointed by its own clock,
    /// a slow one by the server's.
    fn checkpoint_due(&self, every: Duration) -> bool {
        let c = &self.checkpoint;
        let stream_s = self.monitor.stream_seconds().unwrap_or(0.0);
        self.monitor.window_count() > c.windows
            && (stream_s - c.stream_s >= every.as_secs_f64() || c.at.elapsed() >= every)
    }

    /// Stores the recording's whole chunks, so memory holds at most a chunk
    /// and a batch (`all`: everything, at the end).
    async fn store_chunks(
        &mut self,
        state: &ApiState,
        recipient_id: &str,
        all: bool,
    ) -> Result<(), ApiError> {
        match &mut self.record {
            Some(rec) => {
                rec.flush(state, recipient_id, &self.sensors, &mut self.staged, all)
                    .await
            }
            None => Ok(()),
        }
    }

    /// Renews the recording's lease, if the stream records.
    async fn renew_recording(&self, state: &ApiState) -> Result<(), ApiError> {
        match &self.record {
            Some(rec) => rec.renew(state).await,
            None => Ok(()),
        }
    }

    /// Commits the summary so far. A failure (a full disk, say) is logged
    /// and the stream goes on: fusion must not stop because evidence could
    /// not be kept, and the next checkpoint tries again.
    async fn checkpoint(&mut self, state: &ApiState, recipient_id: &str) {
        let session = self
            .record
            .as_ref()
            .and_then(|r| r.session_id())
            .map(str::to_string);
        let Some(summary) = self.monitor.snapshot(recipient_id, session) else {
            return;
        };
        let c = &mut self.checkpoint;
        match state
            .store
            .checkpoint_wear_summary(c.id.as_deref(), &summary)
            .await
        {
            Ok(id) => {
                c.id = Some(id);
                c.windows = summary.windows.window_count as usize;
                c.stream_s = self.monitor.stream_seconds().unwrap_or(0.0);
                c.at = Instant::now();
            }
            Err(e) => warn!(error = %e, "checkpointing the stream's still-window summary failed"),
        }
    }

    fn frame(&mut self, f: &pb::FuseFrame) -> pb::FusedFrame {
        let n = self.sensors.len();
        let mut out = pb::FusedFrame {
            t: f.t,
            version: self.compiled.version,
            ..Default::default()
        };
        let readings = match fuse_readings(f, n, self.last_t) {
            Ok(r) => r,
            Err(e) => {
                out.error = e;
                return out;
            }
        };
        self.last_t = f.t;
        let readings = &readings[..n];
        let mut present = [None; MAX_SENSORS];
        for (slot, v) in present.iter_mut().zip(readings) {
            *slot = v.iter().all(|x| x.is_finite()).then_some(*v);
        }
        self.monitor.push(f.t, &present[..n]);
        let fused = self.compiled.fuser.fuse(f.t, readings, &mut self.state);
        out.sensors_used = fused
            .used
            .indices()
            .filter(|&k| k < n)
            .map(|k| self.sensors[k].clone())
            .collect();
        if let Some(e) = fused.estimate(self.kind) {
            out.has_estimate = true;
            out.pitch_deg = e.pitch.0;
            out.roll_deg = e.roll.0;
        }
        if self.all {
            out.all = FusionKind::ALL
                .iter()
                .filter_map(|&k| {
                    fused.estimate(k).map(|e| pb::FusionEstimate {
                        fusion: fusion_pb(k) as i32,
                        pitch_deg: e.pitch.0,
                        roll_deg: e.roll.0,
                    })
                })
                .collect();
        }
        // Room was checked and reserved for the whole batch (`make_room`).
        if let Some(rec) = &mut self.record {
            // A reading that is not three finite numbers is stored as a
            // dropout, the session format's only way to say "missing".
            let clean = readings
                .iter()
                .map(|v| {
                    if v.iter().all(|x| x.is_finite()) {
                        *v
                    } else {
                        Vector3::repeat(f64::NAN)
                    }
                })
                .collect();
            rec.push(RawFrame {
                t: f.t,
                trial: 0,
                label: None,
                ref_pitch: None,
                ref_roll: None,
                readings: clean,
            });
        }
        out
    }

    /// Before a batch of `frames` is fused: room for it in the recording
    /// (`--max-recorded-frames`, and the server-wide `--max-staged-bytes`),
    /// or the refusal that ends the stream; the batch is then neither fused
    /// nor recorded, and what was recorded before it is stored.
    fn make_room(&mut self, state: &ApiState, frames: usize) -> Result<(), ApiError> {
        let Some(rec) = &self.record else {
            return Ok(());
        };
        let after = if rec.is_empty() {
            "this batch was neither fused nor recorded, and nothing was recorded before it"
        } else {
            "this batch was neither fused nor recorded; the recording so far is stored (the \
             recorded_session message names it): open a new stream to record more"
        };
        let max = state.limits.max_recorded_frames;
        if frames > max - rec.len().min(max) {
            return Err(ApiError::ResourceExhausted(format!(
                "max_recorded_frames: a Fuse stream records at most {max} frames; {after}"
            )));
        }
        state.stage_frames(&mut self.staged, frames, self.sensors.len(), after)
    }
}

#[tonic::async_trait]
impl FuseService for FuseStreamService {
    type FuseStream = FuseStream;

    #[instrument(skip_all, fields(rpc = "Fuse", recipient_id))]
    async fn fuse(
        &self,
        req: Request<Streaming<pb::FuseRequest>>,
    ) -> Result<Response<Self::FuseStream>, Status> {
        let p = caller(&req)?;
        let mut inbound = req.into_inner();
        let open = match inbound.message().await? {
            Some(pb::FuseRequest {
                msg: Some(Msg::Open(o)),
            }) => o,
            _ => return Err(invalid("open", "the first message must open the stream").into()),
        };
        let recipient_id = parse_recipient("open.recipient", &open.recipient)?;
        tracing::Span::current().record("recipient_id", recipient_id.as_str());
        // The active version's opening is cached: a burst of opens (phones
        // reconnecting) must not queue on the database. On a miss, one open
        // per recipient reads it while the others wait for the cache.
        let mut cached = None;
        let mut _loading = None;
        if open.version == 0 {
            cached = self.state.cached_opening(&recipient_id).await;
            if cached.is_none() {
                _loading = Some(self.state.opening_gate(&recipient_id).lock_owned().await);
                cached = self.state.cached_opening(&recipient_id).await;
            }
        }
        // Access first (outside its scope a recipient does not exist), then
        // the stream limits, then the calibration.
        let (opening, slot) = match cached {
            Some(o) => {
                authorize(&p, &o.recipient, Action::Fuse)?;
                (o, self.state.open_stream(&p.actor)?)
            }
            None => {
                // Read before what it guards (the store's rule).
                let generation = self.state.store.generation(&recipient_id).await?;
                let recipient = self
                    .state
                    .recipient_for(&p, &recipient_id, Action::Fuse)
                    .await?;
                let slot = self.state.open_stream(&p.actor)?;
                let opening = self
                    .load_opening(generation, recipient, open.version)
                    .await?;
                if open.version == 0 {
                    self.state.cache_opening(opening.clone());
                }
                (opening, slot)
            }
        };
        let FuseOpening {
            recipient,
            record,
            compiled,
            drifted,
            ..
        } = &*opening;
        let drifted = drifted.clone();
        let kind = match fusion("open.fusion", open.fusion)? {
            None => compiled.fuser.default_kind(),
            Some(k) if compiled.fuser.has(k) => k,
            Some(k) => {
                return Err(invalid(
                    "open.fusion",
                    format!(
                        "calibration version {} has no {} fusion",
                        record.version,
                        k.name()
                    ),
                )
                .into());
            }
        };
        if open.record && !(open.sample_rate_hz.is_finite() && open.sample_rate_hz > 0.0) {
            return Err(invalid(
                "open.sample_rate_hz",
                "required (positive) when record is set",
            )
            .into());
        }
        let sensors: Vec<String> = recipient.sensors.iter().map(|s| s.name.clone()).collect();
        let mut fuser = StreamFuser {
            compiled: compiled.clone(),
            kind,
            all: open.all_fusions,
            sensors: sensors.clone(),
            state: StreamState::default(),
            last_t: f64::NEG_INFINITY,
            record: open.record.then(|| Recording::new(open.sample_rate_hz)),
            staged: self.state.stage(&p.actor),
            monitor: StreamMonitor::new(sensors.clone(), MAX_STREAM_WINDOWS),
            checkpoint: Checkpoint::new(),
        };
        let version = record.version;
        let (tx, rx) = mpsc::channel(32);
        let opened = pb::FuseResponse {
            msg: Some(pb::fuse_response::Msg::Opened(pb::FuseOpened {
                version: record.version,
                fusion: fusion_pb(kind) as i32,
                sensors,
                drift_warning: if drifted.is_empty() {
                    String::new()
                } else {
                    format!(
                        "the drift monitor flagged {} as moved since version {}: the angles may \
                         be off; recalibrate, or use a version re-weighted without {}",
                        drifted.join(", "),
                        version,
                        if drifted.len() == 1 { "it" } else { "them" }
                    )
                },
                drifted_sensors: drifted,
            })),
        };
        let state = self.state.clone();
        let actor = p.actor.clone();
        let span = info_span!("fuse_stream", recipient_id = %recipient_id, version);
        tokio::spawn(
            async move {
                let _slot = slot;
                info!("stream opened");
                if tx.send(Ok(opened)).await.is_err() {
                    return;
                }
                let mut frames = 0usize;
                // The recording's heartbeat: its lease lasts while this
                // stream does (issue 15: a dead replica's lapses).
                let mut heartbeat = tokio::time::interval(state.limits.recording_lease / 3);
                heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                let ending: Option<Status> = loop {
                    let msg = tokio::select! {
                        m = inbound.message() => m,
                        _ = heartbeat.tick(), if fuser.record.is_some() => {
                            match fuser.renew_recording(&state).await {
                                Ok(()) => continue,
                                Err(e) => {
                                    // Another replica interrupted it: what
                                    // is stored stays, the rest is dropped.
                                    fuser.record = None;
                                    break Some(e.into());
                                }
                            }
                        }
                        _ = state.shutdown.cancelled() => break Some(ApiError::shutting_down().into()),
                    };
                    match msg {
                        Ok(Some(pb::FuseRequest { msg: Some(Msg::Batch(b)) })) => {
                            if b.frames.len() > state.limits.max_fuse_batch {
                                break Some(ApiError::ResourceExhausted(format!(
                                    "max_fuse_batch: at most {} frames per batch",
                                    state.limits.max_fuse_batch
                                )).into());
                            }
                            if let Err(e) = state
                                .fuse_frames(&actor, b.frames.len())
                                .and_then(|()| fuser.make_room(&state, b.frames.len()))
                            {
                                break Some(e.into());
                            }
                            frames += b.frames.len();
                            let out: Vec<pb::FusedFrame> = b.frames.iter().map(|f| fuser.frame(f)).collect();
                            if let Err(e) = fuser.store_chunks(&state, &recipient_id, false).await {
                                break Some(e.into());
                            }
                            // Before the reply: a client that has a batch's
                            // reply knows the checkpoints due by then are in.
                            if fuser.checkpoint_due(state.limits.wear_checkpoint) {
                                fuser.checkpoint(&state, &recipient_id).await;
                            }
                            let resp = pb::FuseResponse {
                                msg: Some(pb::fuse_response::Msg::Batch(pb::FusedBatch { frames: out })),
                            };
                            if tx.send(Ok(resp)).await.is_err() {
                                break None;
                            }
                        }
                        Ok(Some(pb::FuseRequest { msg: Some(Msg::Open(_)) })) => {
                            break Some(invalid("open", "the stream is already open").into());
                        }
                        Ok(Some(pb::FuseRequest { msg: None })) => break Some(invalid("msg", "empty message").into()),
                        Ok(None) => break None,
                        Err(status) => {
                            if let Some(s) = oversize(&status, state.limits.max_message_bytes) {
                                break Some(s);
                            }
                            info!(%status, "client stream ended with an error");
                            break None;
                        }
                    }
                };
                let summary = std::mem::replace(&mut fuser.monitor, StreamMonitor::new(Vec::new(), 0))
                    .finish(&recipient_id, None);
                match fuser.record.take().filter(|r| !r.is_empty()) {
                    Some(rec) => {
                        let recording = rec.session_id().map(str::to_string);
                        let windows = summary.map(|s| s.windows);
                        let replaces = fuser.checkpoint.id.take();
                        let stored = rec
                            .finish(&state, &recipient_id, &fuser.sensors, &mut fuser.staged, windows, replaces.as_deref())
                            .await;
                        match stored {
                            Ok(Some(name)) => {
                                let _ = tx
                                    .send(Ok(pb::FuseResponse {
                                        msg: Some(pb::fuse_response::Msg::RecordedSession(name)),
                                    }))
                                    .await;
                            }
                            Ok(None) => {}
                            Err(e) => {
                                // Not left `recording` until the next start:
                                // what was stored is all there will be.
                                if let Some(id) = recording {
                                    match state.store.interrupt_recording(&id).await {
                                        Ok(()) => warn!(session_id = %id, error = %e, "the recording could not be stored whole; its stored chunks are kept as interrupted"),
                                        Err(e) => warn!(session_id = %id, error = %e, "marking the recording interrupted failed; the next start does"),
                                    }
                                }
                                let _ = tx.send(Err(e.into())).await;
                                return;
                            }
                        }
                    }
                    None => {
                        let existing = fuser.checkpoint.id.as_deref();
                        if let Some(summary) = summary.filter(|s| existing.is_some() || s.windows.window_count > 0) {
                            if let Err(e) = state.store.checkpoint_wear_summary(existing, &summary).await {
                                warn!(error = %e, "storing the stream's still-window summary failed");
                            }
                        }
                    }
                }
                info!(frames, "stream closed");
                if let Some(status) = ending {
                    let _ = tx.send(Err(status)).await;
                }
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

impl FuseStreamService {
    /// Reads what opening a stream on `version` (0: the active one) of
    /// `recipient` needs, at the store's `generation` of it (read before).
    async fn load_opening(
        &self,
        generation: u64,
        recipient: crate::store::Recipient,
        version: i64,
    ) -> Result<Arc<FuseOpening>, ApiError> {
        let id = recipient.id.clone();
        let record = self
            .state
            .version_or_active("open.version", &id, version, || {
                format!(
                    "recipients/{id} has no active calibration: run StartCalibration, then \
                     ActivateCalibration"
                )
            })
            .await?;
        let compiled = self
            .state
            .compiled(&id, record.version, &record.document_json)?;
        // Which sensors the monitor flagged for this version; none when
        // there is too little evidence.
        let drifted = monitor::drift_report(&self.state.store, &record, None)
            .await?
            .drifted();
        Ok(Arc::new(FuseOpening {
            generation,
            recipient,
            record,
            compiled,
            drifted,
        }))
    }
}
