//! Durable background fits. The `jobs` table is the queue; workers claim a
//! job with a lease, run the engine on a blocking thread, renew the lease
//! with each progress report, and write the calibration version and the job
//! result in one transaction (`Store::complete_job`), guarded by the lease,
//! so a job never produces two versions. At start every job a dead process
//! left `running` goes back to the queue.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::{Notify, broadcast, mpsc};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::{Instrument, info, info_span, warn};

use crate::store::{JobRecord, NewCalibration, Store, StoreError};
use trunkcal_engine::calibration::{
    Calibration, CalibrationOptions, DEFAULT_HOLD_SECONDS, FitControl, Method, calibrate_with,
    evaluate, merge_rotations,
};
use trunkcal_engine::fit::Solver;
use trunkcal_engine::session::{Session, TrialSet};

/// What a calibration job fits, as stored in `jobs.spec_json`. Validated by
/// the api layer before it is queued.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    pub training_session: String,
    pub training_trials: Option<String>,
    pub test_session: Option<String>,
    pub test_trials: Option<String>,
    pub method: Method,
    pub solver: Solver,
    pub hold_seconds: f64,
    /// Set for a version derived from another without a new fit
    /// (DriftService.ReweightCalibration); the other fields are then copied
    /// from the source version's spec.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reweight: Option<Reweight>,
    /// Set for a version merged from two without a new rotation fit
    /// (DriftService.RefitMovedSensors); the other fields are then copied
    /// from the candidate version's spec (its training session refits the
    /// fusion).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merge: Option<RotationMerge>,
}

/// A version with `sensors`' rotations from `candidate_version` and every
/// other rotation, and the fusion, from `base_version`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RotationMerge {
    pub base_version: i64,
    pub candidate_version: i64,
    pub sensors: Vec<String>,
}

/// A version re-weighted from `from_version` without the `exclude` sensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reweight {
    pub from_version: i64,
    pub exclude: Vec<String>,
}

impl JobSpec {
    pub fn options(&self, created_at: String) -> Result<CalibrationOptions, String> {
        let trials = match &self.training_trials {
            Some(t) => Some(TrialSet::parse(t).map_err(|e| format!("training_trials: {e}"))?),
            None => None,
        };
        Ok(CalibrationOptions {
            method: self.method,
            solver: self.solver,
            trials,
            hold_seconds: if self.hold_seconds > 0.0 {
                self.hold_seconds
            } else {
                DEFAULT_HOLD_SECONDS
            },
            created_at,
            ..CalibrationOptions::default()
        })
    }
}

/// Wakes idle workers and tells watchers that a job changed.
#[derive(Debug, Clone)]
pub struct JobEvents {
    wake: Arc<Notify>,
    changed: broadcast::Sender<String>,
}

impl Default for JobEvents {
    fn default() -> Self {
        JobEvents {
            wake: Arc::new(Notify::new()),
            changed: broadcast::channel(1024).0,
        }
    }
}

impl JobEvents {
    /// A job was queued: wake a worker.
    pub fn queued(&self, job_id: &str) {
        self.wake.notify_one();
        self.changed(job_id);
    }

    pub fn changed(&self, job_id: &str) {
        let _ = self.changed.send(job_id.to_string());
    }

    pub fn subscribe(&self) -> broadcast::Receiver<String> {
        self.changed.subscribe()
    }
}

/// Settings of the worker pool.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    pub workers: usize,
    pub lease: Duration,
    /// Idle workers poll this often even without a wake-up.
    pub poll: Duration,
}

/// Starts `config.workers` workers on `tracker`; they stop when `shutdown`
/// is cancelled, abandoning (not finishing) a running fit: its lease lapses
/// and the next start requeues it.
pub fn spawn_workers(
    store: Store,
    events: JobEvents,
    config: WorkerConfig,
    shutdown: CancellationToken,
    tracker: &TaskTracker,
) {
    let instance = uuid::Uuid::new_v4().simple().to_string();
    for i in 0..config.workers.max(1) {
        let owner = format!("{instance}-{i}");
        let (store, events, config, shutdown) = (
            store.clone(),
            events.clone(),
            config.clone(),
            shutdown.clone(),
        );
        tracker.spawn(async move { worker_loop(store, events, config, owner, shutdown).await });
    }
}

async fn worker_loop(
    store: Store,
    events: JobEvents,
    config: WorkerConfig,
    owner: String,
    shutdown: CancellationToken,
) {
    loop {
        if shutdown.is_cancelled() {
            return;
        }
        match run_once(&store, &events, &config, &owner, &shutdown).await {
            Ok(true) => continue,
            Ok(false) => {}
            Err(e) => warn!(error = %e, "job queue error"),
        }
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = events.wake.notified() => {}
            _ = tokio::time::sleep(config.poll) => {}
        }
    }
}

/// Claims and runs at most one job; `Ok(false)` when the queue was empty.
pub async fn run_once(
    store: &Store,
    events: &JobEvents,
    config: &WorkerConfig,
    owner: &str,
    shutdown: &CancellationToken,
) -> Result<bool, StoreError> {
    store
        .requeue_expired_leases(crate::store::UnixMs::now())
        .await?;
    let Some(job) = store.claim_next_job(owner, config.lease).await? else {
        return Ok(false);
    };
    let span = info_span!("job", job_id = %job.id, recipient_id = %job.recipient_id, attempt = job.attempts);
    events.changed(&job.id);
    async {
        info!("claimed");
        let outcome = run_job(store, events, config, owner, &job, shutdown).await;
        let result = match outcome {
            Outcome::Done(new) => store.complete_job(&job.id, owner, new).await.map(|c| {
                info!(version = c.version, "succeeded");
            }),
            Outcome::Failed(msg) => {
                info!(error = %msg, "failed");
                store.fail_job(&job.id, owner, &msg).await.map(|_| ())
            }
            Outcome::Cancelled => {
                info!("cancelled");
                store.finish_cancelled(&job.id, owner).await.map(|_| ())
            }
            Outcome::Abandoned => {
                info!("abandoned at shutdown; it will be requeued");
                Ok(())
            }
        };
        events.changed(&job.id);
        match result {
            Err(StoreError::LeaseLost { .. }) => {
                warn!("lease lost: another worker owns this job now");
                Ok(true)
            }
            other => other.map(|_| true),
        }
    }
    .instrument(span)
    .await
}

enum Outcome {
    Done(NewCalibration),
    Failed(String),
    Cancelled,
    Abandoned,
}

/// Progress from the blocking fit to the async side.
struct ChannelControl {
    progress: mpsc::UnboundedSender<(f64, String)>,
    cancel: Arc<AtomicBool>,
}

impl FitControl for ChannelControl {
    fn progress(&self, fraction: f64, stage: &str) {
        let _ = self.progress.send((fraction, stage.to_string()));
    }
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

async fn run_job(
    store: &Store,
    events: &JobEvents,
    config: &WorkerConfig,
    owner: &str,
    job: &JobRecord,
    shutdown: &CancellationToken,
) -> Outcome {
    let spec: JobSpec = match serde_json::from_str(&job.spec_json) {
        Ok(s) => s,
        Err(e) => return Outcome::Failed(format!("job spec is unreadable: {e}")),
    };
    let created_at = humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string();
    if let Some(m) = &spec.merge {
        return run_merge(store, job, &spec, m, created_at).await;
    }
    if let Some(rw) = &spec.reweight {
        return run_reweight(store, job, &spec, rw, created_at).await;
    }
    let opts = match spec.options(created_at) {
        Ok(o) => o,
        Err(e) => return Outcome::Failed(e),
    };
    let test_trials = match parse_test_trials(&spec) {
        Ok(t) => t,
        Err(e) => return Outcome::Failed(e),
    };
    let train = match load_training_session(store, &spec).await {
        Ok(s) => s,
        Err(e) => return Outcome::Failed(e),
    };
    let test = match load_test_session(store, &spec).await {
        Ok(t) => t,
        Err(e) => return Outcome::Failed(e),
    };

    let cancel = Arc::new(AtomicBool::new(false));
    let (tx, mut rx) = mpsc::unbounded_channel();
    let control = ChannelControl {
        progress: tx,
        cancel: cancel.clone(),
    };
    let span = tracing::Span::current();
    let fit = tokio::task::spawn_blocking(move || {
        let _guard = span.enter();
        let cal = calibrate_with(&train, &opts, &control)?;
        let test_metrics = match &test {
            Some(t) => Some(evaluate(&cal, t, test_trials.as_ref())?),
            None => None,
        };
        Ok::<_, trunkcal_engine::calibration::CalibrationError>((cal, test_metrics))
    });
    tokio::pin!(fit);
    let mut heartbeat = tokio::time::interval(config.lease / 3);
    let mut last = (0.0, "starting".to_string());
    let result = loop {
        tokio::select! {
            r = &mut fit => break r,
            Some(p) = rx.recv() => last = p,
            _ = heartbeat.tick() => {}
            _ = shutdown.cancelled() => {
                cancel.store(true, Ordering::Relaxed);
                let _ = (&mut fit).await;
                return Outcome::Abandoned;
            }
        }
        // Every wake-up renews the lease and reads a pending cancellation.
        while let Ok(p) = rx.try_recv() {
            last = p;
        }
        match store.report_progress(&job.id, owner, last.0, &last.1).await {
            Ok(ack) => {
                if ack.cancel_requested {
                    cancel.store(true, Ordering::Relaxed);
                }
                events.changed(&job.id);
            }
            Err(StoreError::LeaseLost { .. }) => {
                cancel.store(true, Ordering::Relaxed);
                let _ = (&mut fit).await;
                return Outcome::Abandoned;
            }
            Err(e) => warn!(error = %e, "progress report failed"),
        }
    };
    match result {
        Err(join) => Outcome::Failed(format!("the fit crashed: {join}")),
        Ok(Err(trunkcal_engine::calibration::CalibrationError::Cancelled)) => {
            if shutdown.is_cancelled() {
                Outcome::Abandoned
            } else {
                Outcome::Cancelled
            }
        }
        Ok(Err(e)) => Outcome::Failed(e.to_string()),
        Ok(Ok((cal, test_metrics))) => {
            match new_calibration(job, &spec, &cal, test_metrics.as_ref()) {
                Ok(n) => Outcome::Done(n),
                Err(e) => Outcome::Failed(e),
            }
        }
    }
}

/// A re-weighted version: the source document without the excluded sensors
/// (fusion refitted on its stored training statistics), scored on the test
/// session when the source had one. Cheap, so it needs no progress or lease
/// renewal; it runs as a job so it is durable and exactly-once like a fit.
async fn run_reweight(
    store: &Store,
    job: &JobRecord,
    spec: &JobSpec,
    rw: &Reweight,
    created_at: String,
) -> Outcome {
    let document = match load_document(store, job, rw.from_version).await {
        Ok(d) => d,
        Err(e) => return Outcome::Failed(e),
    };
    let (exclude, from) = (rw.exclude.clone(), rw.from_version);
    run_derived(store, job, spec, "re-weighting", move || {
        let mut cal = document
            .without_sensors(&exclude)
            .map_err(|e| format!("re-weighting version {from}: {e}"))?;
        cal.created_at = created_at;
        Ok(cal)
    })
    .await
}

async fn load_document(
    store: &Store,
    job: &JobRecord,
    version: i64,
) -> Result<Calibration, String> {
    let record = store
        .get_calibration(&job.recipient_id, version)
        .await
        .map_err(|e| format!("version {version}: {e}"))?;
    serde_json::from_str(&record.document_json)
        .map_err(|e| format!("version {version} document: {e}"))
}

/// A merged version ([`merge_rotations`]): the candidate's rotations for
/// the moved sensors, the base's rotations and fusion for the rest; scored
/// on the candidate's training session and its test session when it has
/// one. No fit at all: like a re-weighting it needs no progress or lease
/// renewal.
async fn run_merge(
    store: &Store,
    job: &JobRecord,
    spec: &JobSpec,
    m: &RotationMerge,
    created_at: String,
) -> Outcome {
    let base = match load_document(store, job, m.base_version).await {
        Ok(d) => d,
        Err(e) => return Outcome::Failed(e),
    };
    let candidate = match load_document(store, job, m.candidate_version).await {
        Ok(d) => d,
        Err(e) => return Outcome::Failed(e),
    };
    let opts = match spec.options(created_at) {
        Ok(o) => o,
        Err(e) => return Outcome::Failed(e),
    };
    let train = match load_training_session(store, spec).await {
        Ok(s) => s,
        Err(e) => return Outcome::Failed(e),
    };
    let sensors = m.sensors.clone();
    run_derived(store, job, spec, "merge", move || {
        merge_rotations(&base, &candidate, &sensors, &train, &opts)
            .map_err(|e| format!("merging rotations: {e}"))
    })
    .await
}

/// A version derived from stored ones without a fit (re-weighting, merge):
/// `derive` runs off the async threads, the result is scored on the spec's
/// test session when it has one, and becomes the job's outcome.
async fn run_derived(
    store: &Store,
    job: &JobRecord,
    spec: &JobSpec,
    what: &str,
    derive: impl FnOnce() -> Result<Calibration, String> + Send + 'static,
) -> Outcome {
    let test = match load_test_session(store, spec).await {
        Ok(t) => t,
        Err(e) => return Outcome::Failed(e),
    };
    let test_trials = match parse_test_trials(spec) {
        Ok(t) => t,
        Err(e) => return Outcome::Failed(e),
    };
    let span = tracing::Span::current();
    let made = tokio::task::spawn_blocking(move || {
        let _guard = span.enter();
        let cal = derive()?;
        let test_metrics = match &test {
            Some(t) => Some(evaluate(&cal, t, test_trials.as_ref()).map_err(|e| e.to_string())?),
            None => None,
        };
        Ok::<_, String>((cal, test_metrics))
    })
    .await;
    match made {
        Err(join) => Outcome::Failed(format!("the {what} crashed: {join}")),
        Ok(Err(e)) => Outcome::Failed(e),
        Ok(Ok((cal, test_metrics))) => {
            match new_calibration(job, spec, &cal, test_metrics.as_ref()) {
                Ok(n) => Outcome::Done(n),
                Err(e) => Outcome::Failed(e),
            }
        }
    }
}

async fn load_training_session(store: &Store, spec: &JobSpec) -> Result<Session, String> {
    store
        .load_session(&spec.training_session)
        .await
        .map_err(|e| format!("training_session {}: {e}", spec.training_session))
}

async fn load_test_session(store: &Store, spec: &JobSpec) -> Result<Option<Session>, String> {
    match &spec.test_session {
        Some(id) => store
            .load_session(id)
            .await
            .map(Some)
            .map_err(|e| format!("test_session {id}: {e}")),
        None => Ok(None),
    }
}

fn parse_test_trials(spec: &JobSpec) -> Result<Option<TrialSet>, String> {
    spec.test_trials
        .as_deref()
        .map(TrialSet::parse)
        .transpose()
        .map_err(|e| format!("test_trials: {e}"))
}

fn new_calibration(
    job: &JobRecord,
    spec: &JobSpec,
    cal: &Calibration,
    test: Option<&trunkcal_engine::calibration::Evaluation>,
) -> Result<NewCalibration, String> {
    Ok(NewCalibration {
        recipient_id: job.recipient_id.clone(),
        job_id: job.id.clone(),
        spec_json: json(spec)?,
        document_json: json(cal)?,
        default_fusion: cal.fusions.default.name().to_string(),
        training_metrics_json: json(&cal.training_metrics)?,
        test_metrics_json: test.map(json).transpose()?,
        warnings_json: json(&cal.warnings)?,
    })
}

fn json<T: Serialize>(v: &T) -> Result<String, String> {
    serde_json::to_string(v).map_err(|e| format!("serialising the calibration: {e}"))
}
