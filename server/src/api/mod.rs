//! tonic service implementations: thin. Each checks and converts its request,
//! calls the store, the engine or the job queue, and converts back; errors
//! become statuses only in [`error`].

pub(crate) mod access;
pub(crate) mod admin;
pub(crate) mod calibrations;
pub(crate) mod convert;
pub(crate) mod drift;
pub(crate) mod error;
pub(crate) mod fuse;
pub(crate) mod jobs;
pub(crate) mod recipients;
pub(crate) mod sessions;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use tokio_util::sync::CancellationToken;

use crate::engine::calibration::Calibration;
use crate::engine::fusion::Fuser;
use crate::jobs::JobEvents;
use crate::store::Store;

pub use admin::AdminsService;
pub use calibrations::CalibrationsService;
pub use drift::DriftsService;
pub use fuse::FuseStreamService;
pub use jobs::JobsService;
pub use recipients::RecipientsService;
pub use sessions::SessionsService;

/// Limits that protect the server from oversized input.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Frames per uploaded session.
    pub max_session_frames: usize,
    /// Frames kept when a Fuse stream records.
    pub max_recorded_frames: usize,
    /// Frames per Fuse batch.
    pub max_fuse_batch: usize,
    /// Open Fuse streams in total, and per token.
    pub max_fuse_streams: usize,
    pub max_fuse_streams_per_token: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_session_frames: 5_000_000,
            max_recorded_frames: 2_000_000,
            max_fuse_batch: 10_000,
            max_fuse_streams: 1024,
            max_fuse_streams_per_token: 8,
        }
    }
}

/// Compiled calibrations by (recipient id, version): versions are immutable,
/// so an entry never goes stale.
type FuserCache = HashMap<(String, i64), Arc<CompiledCalibration>>;

/// What every service shares.
#[derive(Debug, Clone)]
pub struct ApiState {
    pub store: Store,
    pub events: JobEvents,
    pub shutdown: CancellationToken,
    pub limits: Limits,
    fusers: Arc<Mutex<FuserCache>>,
    /// Open Fuse streams per actor (token).
    streams: Arc<Mutex<HashMap<String, usize>>>,
}

/// One open Fuse stream counted against the limits; dropping it frees the slot.
#[derive(Debug)]
pub(crate) struct StreamSlot {
    streams: Arc<Mutex<HashMap<String, usize>>>,
    actor: String,
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        let mut m = self.streams.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = m.get_mut(&self.actor) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.actor);
            }
        }
    }
}

/// A calibration version compiled for run-time fusion.
#[derive(Debug)]
pub(crate) struct CompiledCalibration {
    pub(crate) version: i64,
    pub(crate) document: Calibration,
    pub(crate) fuser: Fuser,
}

impl ApiState {
    pub fn new(
        store: Store,
        events: JobEvents,
        shutdown: CancellationToken,
        limits: Limits,
    ) -> Self {
        ApiState {
            store,
            events,
            shutdown,
            limits,
            fusers: Arc::default(),
            streams: Arc::default(),
        }
    }

    /// Takes a Fuse stream slot for `actor`, or says which limit is reached.
    pub(crate) fn open_stream(&self, actor: &str) -> Result<StreamSlot, tonic::Status> {
        let mut m = self.streams.lock().unwrap_or_else(|e| e.into_inner());
        let total: usize = m.values().sum();
        if total >= self.limits.max_fuse_streams {
            return Err(tonic::Status::resource_exhausted(format!(
                "max_fuse_streams: {} Fuse streams are open, the server's limit",
                self.limits.max_fuse_streams
            )));
        }
        let mine = m.entry(actor.to_string()).or_insert(0);
        if *mine >= self.limits.max_fuse_streams_per_token {
            return Err(tonic::Status::resource_exhausted(format!(
                "max_fuse_streams_per_token: this token already has {} Fuse streams open",
                self.limits.max_fuse_streams_per_token
            )));
        }
        *mine += 1;
        Ok(StreamSlot {
            streams: self.streams.clone(),
            actor: actor.to_string(),
        })
    }

    /// Compiles (or reuses) a calibration version: versions are immutable,
    /// so the cache never goes stale.
    pub(crate) fn compiled(
        &self,
        recipient: &str,
        version: i64,
        document_json: &str,
    ) -> Result<Arc<CompiledCalibration>, tonic::Status> {
        let key = (recipient.to_string(), version);
        if let Some(c) = self
            .fusers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&key)
        {
            return Ok(c.clone());
        }
        let document: Calibration = serde_json::from_str(document_json)
            .map_err(|e| error::internal("calibration document", e))?;
        let fuser = document
            .fuser()
            .map_err(|e| error::internal("calibration document", e))?;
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
