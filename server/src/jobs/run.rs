//! What a claimed job does: a fit on a blocking thread that reports
//! progress and renews the lease, or a version derived without a fit
//! (re-weighting, rotation merge). Each ends in an [`Outcome`] or a
//! [`JobError`]; the worker ([`super::run_once`]) writes the result.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tracing::warn;

use super::error::JobError;
use super::{JobEvents, JobSpec, LeanOn, Reweight, RotationMerge, WorkerConfig};
use crate::store::{JobRecord, NewCalibration, Store, StoreError};
use trunkcal_engine::calibration::{
    Calibration, CalibrationError, Evaluation, FitControl, OwnPrior, calibrate_with, evaluate,
    merge_rotations,
};
use trunkcal_engine::session::Session;

/// How a job that did not fail ended.
pub(super) enum Outcome {
    Done(NewCalibration),
    Cancelled,
    /// Shutdown (or a lost lease) stopped it: nothing is written, the job
    /// is requeued.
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

pub(super) async fn run_job(
    store: &Store,
    events: &JobEvents,
    config: &WorkerConfig,
    owner: &str,
    job: &JobRecord,
    shutdown: &CancellationToken,
) -> Result<Outcome, JobError> {
    let spec: JobSpec = serde_json::from_str(&job.spec_json)
        .map_err(|e| JobError::internal("job spec is unreadable", e))?;
    let created_at = humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string();
    if let Some(m) = &spec.merge {
        return run_merge(store, job, &spec, m, created_at).await;
    }
    if let Some(rw) = &spec.reweight {
        return run_reweight(store, job, &spec, rw, created_at).await;
    }
    let mut opts = spec.options(created_at);
    let test_trials = spec.test_trials.clone();
    let train = load_training_session(store, &spec).await?;
    let test = load_test_session(store, &spec).await?;
    if let Some(version) = spec.lean_on.as_ref().and_then(LeanOn::version) {
        // The version was fixed and checked when the job was queued; it is
        // immutable, so this only fails if it was deleted with its recipient.
        let earlier = load_document(store, job, version).await?;
        let prior = OwnPrior::from_calibration(&earlier, train.sensors())
            .map_err(|e| JobError::Failed(format!("lean_on version {version}: {e}")))?;
        opts.own_prior = Some(prior);
    }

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
        Ok::<_, CalibrationError>((cal, test_metrics))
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
                return Ok(Outcome::Abandoned);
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
                return Ok(Outcome::Abandoned);
            }
            Err(e) => warn!(error = %e, "progress report failed"),
        }
    };
    match result.map_err(|join| JobError::internal("the fit crashed", join))? {
        Err(CalibrationError::Cancelled) => Ok(if shutdown.is_cancelled() {
            Outcome::Abandoned
        } else {
            Outcome::Cancelled
        }),
        Err(e) => Err(JobError::failed(e)),
        Ok((cal, test_metrics)) => {
            new_calibration(job, &spec, &cal, test_metrics.as_ref()).map(Outcome::Done)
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
) -> Result<Outcome, JobError> {
    let document = load_document(store, job, rw.from_version).await?;
    let (exclude, from) = (rw.exclude.clone(), rw.from_version);
    run_derived(store, job, spec, "re-weighting", move || {
        let mut cal = document
            .without_sensors(&exclude)
            .map_err(|e| JobError::Failed(format!("re-weighting version {from}: {e}")))?;
        cal.created_at = created_at;
        Ok(cal)
    })
    .await
}

async fn load_document(
    store: &Store,
    job: &JobRecord,
    version: i64,
) -> Result<Calibration, JobError> {
    let record = store
        .get_calibration(&job.recipient_id, version)
        .await
        .map_err(|e| JobError::store(format!("version {version}"), e))?;
    serde_json::from_str(&record.document_json).map_err(|e| {
        JobError::internal(
            format!("version {version}: its stored document is unreadable"),
            e,
        )
    })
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
) -> Result<Outcome, JobError> {
    let base = load_document(store, job, m.base_version).await?;
    let candidate = load_document(store, job, m.candidate_version).await?;
    let opts = spec.options(created_at);
    let train = load_training_session(store, spec).await?;
    let sensors = m.sensors.clone();
    run_derived(store, job, spec, "merge", move || {
        merge_rotations(&base, &candidate, &sensors, &train, &opts)
            .map_err(|e| JobError::Failed(format!("merging rotations: {e}")))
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
    derive: impl FnOnce() -> Result<Calibration, JobError> + Send + 'static,
) -> Result<Outcome, JobError> {
    let test = load_test_session(store, spec).await?;
    let test_trials = spec.test_trials.clone();
    let span = tracing::Span::current();
    let (cal, test_metrics) = tokio::task::spawn_blocking(move || {
        let _guard = span.enter();
        let cal = derive()?;
        let test_metrics = match &test {
            Some(t) => Some(evaluate(&cal, t, test_trials.as_ref()).map_err(JobError::failed)?),
            None => None,
        };
        Ok::<_, JobError>((cal, test_metrics))
    })
    .await
    .map_err(|join| JobError::internal(format!("the {what} crashed"), join))??;
    new_calibration(job, spec, &cal, test_metrics.as_ref()).map(Outcome::Done)
}

async fn load_training_session(store: &Store, spec: &JobSpec) -> Result<Session, JobError> {
    let id = &spec.training_session;
    store
        .load_session(id)
        .await
        .map_err(|e| JobError::store(format!("training_session {id}"), e))
}

async fn load_test_session(store: &Store, spec: &JobSpec) -> Result<Option<Session>, JobError> {
    match &spec.test_session {
        Some(id) => store
            .load_session(id)
            .await
            .map(Some)
            .map_err(|e| JobError::store(format!("test_session {id}"), e)),
        None => Ok(None),
    }
}

fn new_calibration(
    job: &JobRecord,
    spec: &JobSpec,
    cal: &Calibration,
    test: Option<&Evaluation>,
) -> Result<NewCalibration, JobError> {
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

fn json<T: Serialize>(v: &T) -> Result<String, JobError> {
    serde_json::to_string(v)
        .map_err(|e| JobError::internal("serialising the calibration failed", e))
}
