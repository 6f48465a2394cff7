//! tonic service implementations: thin. Each checks and converts its request,
//! calls the store, the engine or the job queue, and converts back; errors
//! become statuses only in [`error`].

pub(crate) mod calibrations;
pub(crate) mod convert;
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

pub use calibrations::CalibrationsService;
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
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_session_frames: 5_000_000,
            max_recorded_frames: 2_000_000,
            max_fuse_batch: 10_000,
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
        }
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
