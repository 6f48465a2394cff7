//! tonic service implementations: thin. Each checks and converts its request,
//! calls the store, the monitor, the engine or the job queue, and converts
//! back; errors become statuses only in [`error`].

pub(crate) mod access;
pub(crate) mod admin;
pub(crate) mod auth_layer;
pub(crate) mod calibrations;
pub(crate) mod convert;
pub(crate) mod deadline_layer;
pub(crate) mod decode;
pub(crate) mod drift;
pub(crate) mod error;
pub(crate) mod fuse;
pub(crate) mod idempotency;
pub(crate) mod jobs;
pub(crate) mod own_prior;
pub(crate) mod page_tokens;
pub(crate) mod quota;
pub(crate) mod recipients;
pub(crate) mod sessions;
pub(crate) mod text_limits;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::config::DEFAULT_RECORDING_SKEW_SECONDS;
use crate::jobs::JobEvents;
use crate::store::CalibrationRecord;
use crate::store::Store;
use error::{ApiError, internal, invalid};
pub(crate) use page_tokens::PageTokens;
use quota::{Budget, BudgetFull, Gauge, GaugeFull, RateLimiter, Reservation, Slot};
use trunkcal_engine::calibration::Calibration;
use trunkcal_engine::fusion::{Fuser, MAX_SENSORS};

pub(crate) use admin::AdminsService;
pub(crate) use auth_layer::AuthLayer;
pub(crate) use calibrations::CalibrationsService;
pub(crate) use deadline_layer::DeadlineLayer;
pub use decode::staged_frame_bytes;
pub(crate) use drift::DriftsService;
pub(crate) use error::name_message_size_limit;
pub(crate) use fuse::FuseStreamService;
pub(crate) use jobs::JobsService;
pub use quota::BudgetMeter;
pub(crate) use recipients::RecipientsService;
pub(crate) use sessions::SessionsService;

/// Limits that protect the server from oversized input.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Limits {
    /// Frames per uploaded session.
    pub(crate) max_session_frames: usize,
    /// Frames kept when a Fuse stream records.
    pub(crate) max_recorded_frames: usize,
    /// Frames per Fuse batch.
    pub(crate) max_fuse_batch: usize,
    /// Open Fuse streams in total, and per token.
    pub(crate) max_fuse_streams: usize,
    pub(crate) max_fuse_streams_per_token: usize,
    /// Sensors per recipient, at most [`MAX_SENSORS`].
    pub(crate) max_sensors_per_recipient: usize,
    /// Frames a token may upload per minute (token bucket).
    pub(crate) max_upload_frames_per_minute: u64,
    /// Uploads in progress per token.
    pub(crate) max_uploads_per_token: usize,
    /// Largest gRPC message either way, bytes.
    pub(crate) max_message_bytes: usize,
    /// How far ahead of the server's clock a recording time may be.
    pub(crate) max_recording_skew: Duration,
    /// Bytes of frames held for uploads and recordings, all callers.
    pub(crate) max_staged_bytes: u64,
    /// Of those, the most one caller (token) may hold.
    pub(crate) max_staged_bytes_per_token: u64,
    /// Frames a token may send through Fuse per minute (token bucket).
    pub(crate) max_fuse_frames_per_minute: u64,
    /// Longest wait for an upload's next message.
    pub(crate) upload_idle: Duration,
    /// How often a Fuse stream commits its still-window summary, in stream
    /// time or wall time, whichever comes first.
    pub(crate) wear_checkpoint: Duration,
    /// How long a recording's lease lasts without a renewal from its stream.
    pub(crate) recording_lease: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_session_frames: 5_000_000,
            max_recorded_frames: 2_000_000,
            max_fuse_batch: 10_000,
            max_fuse_streams: 1024,
            max_fuse_streams_per_token: 8,
            max_sensors_per_recipient: MAX_SENSORS,
            max_upload_frames_per_minute: 6_000_000,
            max_uploads_per_token: 4,
            max_message_bytes: 16 * 1024 * 1024,
            max_recording_skew: Duration::from_secs(DEFAULT_RECORDING_SKEW_SECONDS),
            max_staged_bytes: 2 * 1024 * 1024 * 1024,
            max_staged_bytes_per_token: 1024 * 1024 * 1024,
            max_fuse_frames_per_minute: 600_000,
            upload_idle: Duration::from_secs(60),
            wear_checkpoint: Duration::from_secs(300),
            recording_lease: Duration::from_secs(30),
        }
    }
}

/// Compiled calibrations by (recipient id, version): versions are immutable,
/// so an entry never goes stale.
type FuserCache = HashMap<(String, i64), Arc<CompiledCalibration>>;

/// What every service shares.
#[derive(Debug, Clone)]
pub(crate) struct ApiState {
    pub(crate) store: Store,
    pub(crate) events: JobEvents,
    pub(crate) shutdown: CancellationToken,
    pub(crate) limits: Limits,
    /// Seals and opens every listing's page tokens.
    pub(crate) page_tokens: PageTokens,
    /// This process among the replicas: the owner of its Fuse recordings.
    pub(crate) instance: Arc<str>,
    fusers: Arc<Mutex<FuserCache>>,
    /// Open Fuse streams per actor (token).
    streams: Gauge,
    /// Uploads in progress per actor.
    uploads: Gauge,
    /// Uploaded frames per actor.
    upload_rate: RateLimiter,
    /// Fused frames per actor.
    fuse_rate: RateLimiter,
    /// Bytes of frames held for uploads and recordings in progress.
    staged: Budget,
    /// What a Fuse stream needs at open, by recipient (see [`FuseOpening`]).
    openings: Arc<Mutex<HashMap<String, Arc<FuseOpening>>>>,
    /// Per recipient, held by the one open that reads its opening.
    opening_gates: Arc<Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>>,
}

/// What opening a Fuse stream on a recipient's active version needs: the
/// recipient (for the access check and its sensors), the active version,
/// compiled, and the sensors the drift monitor flags. Cached so a burst of
/// opens does not queue on the database; valid while the store's
/// generation of the recipient is the one it was read at (activation,
/// re-weighting, new wear evidence, edits and deletion move it).
#[derive(Debug)]
pub(crate) struct FuseOpening {
    pub(crate) generation: u64,
    pub(crate) recipient: crate::store::Recipient,
    pub(crate) record: CalibrationRecord,
    pub(crate) compiled: Arc<CompiledCalibration>,
    pub(crate) drifted: Vec<String>,
}

/// A calibration version compiled for run-time fusion.
#[derive(Debug)]
pub(crate) struct CompiledCalibration {
    pub(crate) version: i64,
    pub(crate) document: Calibration,
    pub(crate) fuser: Fuser,
}

impl ApiState {
    pub(crate) fn new(
        store: Store,
        events: JobEvents,
        shutdown: CancellationToken,
        limits: Limits,
        page_tokens: PageTokens,
    ) -> Self {
        ApiState {
            store,
            events,
            shutdown,
            limits,
            page_tokens,
            instance: uuid::Uuid::new_v4().simple().to_string().into(),
            fusers: Arc::default(),
            streams: Gauge::new(limits.max_fuse_streams_per_token, limits.max_fuse_streams),
            uploads: Gauge::new(limits.max_uploads_per_token, usize::MAX),
            upload_rate: RateLimiter::new(limits.max_upload_frames_per_minute),
            fuse_rate: RateLimiter::new(limits.max_fuse_frames_per_minute),
            staged: Budget::new(limits.max_staged_bytes, limits.max_staged_bytes_per_token),
            openings: Arc::default(),
            opening_gates: Arc::default(),
        }
    }

    /// What the staged-frames budget holds (for tests and operators).
    pub(crate) fn staged_meter(&self) -> BudgetMeter {
        self.staged.meter()
    }

    /// An empty hold on the staged-frames budget, counted against `actor`'s share.
    pub(crate) fn stage(&self, actor: &str) -> Reservation {
        self.staged.reserve(actor)
    }

    /// Charges `frames` frames of `sensors` sensors to `held`, or says that
    /// the server-wide budget or the caller's share of it is spent; `after`
    /// tells the caller what became of its data.
    pub(crate) fn stage_frames(
        &self,
        held: &mut Reservation,
        frames: usize,
        sensors: usize,
        after: &str,
    ) -> Result<(), ApiError> {
        let bytes = (frames as u64).saturating_mul(decode::staged_frame_bytes(sensors));
        let limit = self.staged.limit();
        held.grow(bytes).map_err(|full| {
            let alone = held.bytes().saturating_add(bytes);
            let per_frame = decode::staged_frame_bytes(sensors);
            let share = self.staged.per_key_limit();
            let (name, why) = match full {
                BudgetFull::PerKey(_) if alone > share => (
                    "max_staged_bytes_per_token",
                    format!(
                        "one caller holds at most {share} bytes of frames in flight; this \
                         one alone would hold {alone} bytes ({per_frame} per frame of \
                         {sensors} sensors): send fewer frames per session"
                    ),
                ),
                BudgetFull::PerKey(mine) => (
                    "max_staged_bytes_per_token",
                    format!(
                        "one caller holds at most {share} bytes of frames in flight and \
                         this caller holds {mine} now; retry when its other uploads or \
                         recordings have finished"
                    ),
                ),
                BudgetFull::Total(_) if alone > limit => (
                    "max_staged_bytes",
                    format!(
                        "the server holds at most {limit} bytes of frames in flight, all \
                         callers together; this one alone would hold {alone} bytes \
                         ({per_frame} per frame of {sensors} sensors): send fewer frames \
                         per session"
                    ),
                ),
                BudgetFull::Total(others) => (
                    "max_staged_bytes",
                    format!(
                        "the server holds at most {limit} bytes of frames in flight, all \
                         callers together, and {others} are held now; retry when other \
                         uploads have finished"
                    ),
                ),
            };
            ApiError::ResourceExhausted(format!(
                "{name}: frames of uploads and recordings in progress; {why}; {after}"
            ))
        })
    }

    /// Counts `frames` more fused frames against `actor`'s rate.
    pub(crate) fn fuse_frames(&self, actor: &str, frames: usize) -> Result<(), ApiError> {
        let per_minute = self.fuse_rate.per_minute();
        self.fuse_rate
            .take(actor, frames as u64, Instant::now())
            .map_err(|wait| {
                let retry = match wait {
                    Some(d) => format!("this batch fits in {:.1} s", d.as_secs_f64()),
                    None => "a batch this large never fits".to_string(),
                };
                ApiError::ResourceExhausted(format!(
                    "max_fuse_frames_per_minute: this token may send {per_minute} frames a                      minute through Fuse; the stream ends ({retry})"
                ))
            })
    }

    /// The cached [`FuseOpening`] of `recipient`, if the store has not
    /// changed it since (in this process or any other on the same database).
    /// When the database cannot say (it is gone), the cached opening is
    /// used as it is: a feedback controller keeps its angles through a
    /// database outage, on the version it had.
    pub(crate) async fn cached_opening(&self, recipient: &str) -> Option<Arc<FuseOpening>> {
        let now = self.store.generation(recipient).await;
        let cache = self.openings.lock().unwrap_or_else(|e| e.into_inner());
        let cached = cache.get(recipient);
        match now {
            Ok(now) => cached.filter(|o| o.generation == now).cloned(),
            Err(e) => {
                tracing::warn!(error = %e, recipient, "database unreachable: Fuse opens on the cached version");
                cached.cloned()
            }
        }
    }

    /// The gate the open that reads `recipient`'s opening holds.
    pub(crate) fn opening_gate(&self, recipient: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut gates = self.opening_gates.lock().unwrap_or_else(|e| e.into_inner());
        if gates.len() > 4096 {
            // Gates are cheap to remake: at worst two opens read at once.
            gates.retain(|_, g| Arc::strong_count(g) > 1);
        }
        gates.entry(recipient.to_string()).or_default().clone()
    }

    /// Keeps `opening` for the next streams (read at its generation).
    pub(crate) fn cache_opening(&self, opening: Arc<FuseOpening>) {
        let mut cache = self.openings.lock().unwrap_or_else(|e| e.into_inner());
        if cache.len() > 4096 {
            cache.clear();
        }
        cache.insert(opening.recipient.id.clone(), opening);
    }

    /// Takes a Fuse stream slot for `actor`, or says which limit is reached.
    pub(crate) fn open_stream(&self, actor: &str) -> Result<Slot, ApiError> {
        self.streams.take(actor).map_err(|full| {
            ApiError::ResourceExhausted(match full {
                GaugeFull::Total => format!(
                    "max_fuse_streams: {} Fuse streams are open, the server's limit",
                    self.limits.max_fuse_streams
                ),
                GaugeFull::PerKey => format!(
                    "max_fuse_streams_per_token: this token already has {} Fuse streams open",
                    self.limits.max_fuse_streams_per_token
                ),
            })
        })
    }

    /// Takes an upload slot for `actor`, or says the limit is reached.
    pub(crate) fn open_upload(&self, actor: &str) -> Result<Slot, ApiError> {
        self.uploads.take(actor).map_err(|_| {
            ApiError::ResourceExhausted(format!(
                "max_uploads_per_token: this token already has {} uploads in progress",
                self.limits.max_uploads_per_token
            ))
        })
    }

    /// Counts `frames` more uploaded frames against `actor`'s rate.
    pub(crate) fn upload_frames(&self, actor: &str, frames: usize) -> Result<(), ApiError> {
        let per_minute = self.upload_rate.per_minute();
        self.upload_rate
            .take(actor, frames as u64, Instant::now())
            .map_err(|wait| {
                let retry = match wait {
                    Some(d) => format!("the next chunk fits in {:.1} s", d.as_secs_f64()),
                    None => "a chunk this large never fits".to_string(),
                };
                ApiError::ResourceExhausted(format!(
                    "max_upload_frames_per_minute: this token may upload {per_minute} frames a \
                     minute; this upload went past it and nothing of it was stored ({retry})"
                ))
            })
    }

    /// The recipient's active version; FAILED_PRECONDITION saying `none()`
    /// when it has none.
    pub(crate) async fn active_calibration(
        &self,
        recipient: &str,
        none: impl FnOnce() -> String,
    ) -> Result<CalibrationRecord, ApiError> {
        self.store
            .get_active_calibration(recipient)
            .await?
            .ok_or_else(|| ApiError::FailedPrecondition(none()))
    }

    /// Version `version` of `recipient` (a request's `field`), or its
    /// active one for 0 (see [`Self::active_calibration`]).
    pub(crate) async fn version_or_active(
        &self,
        field: &str,
        recipient: &str,
        version: i64,
        none: impl FnOnce() -> String,
    ) -> Result<CalibrationRecord, ApiError> {
        if version < 0 {
            return Err(invalid(field, "must not be negative"));
        }
        if version > 0 {
            return Ok(self.store.get_calibration(recipient, version).await?);
        }
        self.active_calibration(recipient, none).await
    }

    /// Compiles (or reuses) a calibration version: versions are immutable,
    /// so the cache never goes stale.
    pub(crate) fn compiled(
        &self,
        recipient: &str,
        version: i64,
        document_json: &str,
    ) -> Result<Arc<CompiledCalibration>, ApiError> {
        let key = (recipient.to_string(), version);
        if let Some(c) = self
            .fusers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&key)
        {
            return Ok(c.clone());
        }
        let document: Calibration =
            serde_json::from_str(document_json).map_err(|e| internal("calibration document", e))?;
        let fuser = document
            .fuser()
            .map_err(|e| internal("calibration document", e))?;
        let compiled = Arc::new(CompiledCalibration {
            version,
            document,
            fuser,
        });
        let mut cache = self.fusers.lock().unwrap_or_else(|e| e.into_inner());
        if cache.len() > 256 {
            cache.clear();
        }
        cache.insert(key, compiled.clone());
        Ok(compiled)
    }
}
