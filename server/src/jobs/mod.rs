//! Durable background fits. The `jobs` table is the queue; workers claim a
//! job with a lease, run it ([`run`]: the engine on a blocking thread,
//! renewing the lease with each progress report), and write the calibration
//! version and the job result in one transaction (`Store::complete_job`),
//! guarded by the lease, so a job never produces two versions. A job whose
//! work failed for a reason that may pass ([`JobError::Transient`]: a busy
//! or unreachable database) goes back to the queue instead of failing. At
//! start every job a dead process left `running` goes back to the queue.

mod error;
mod run;
mod spec;
#[cfg(test)]
mod tests;

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{Notify, broadcast};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::{Instrument, error, info, info_span, warn};

use crate::store::{JobRecord, Store, StoreError};
use error::JobError;
use run::{Outcome, run_job};
pub(crate) use spec::{JobSpec, Reweight, RotationMerge};

/// Wakes idle workers and tells watchers that a job changed.
#[derive(Debug, Clone)]
pub(crate) struct JobEvents {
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
    pub(crate) fn queued(&self, job_id: &str) {
        self.wake.notify_one();
        self.changed(job_id);
    }

    pub(crate) fn changed(&self, job_id: &str) {
        let _ = self.changed.send(job_id.to_string());
    }

    pub(crate) fn subscribe(&self) -> broadcast::Receiver<String> {
        self.changed.subscribe()
    }
}

/// Settings of the worker pool.
#[derive(Debug, Clone)]
pub(crate) struct WorkerConfig {
    pub(crate) workers: usize,
    pub(crate) lease: Duration,
    /// Idle workers poll this often even without a wake-up.
    pub(crate) poll: Duration,
}

/// Starts `config.workers` workers on `tracker`; they stop when `shutdown`
/// is cancelled, abandoning (not finishing) a running fit: its lease lapses
/// and the next start requeues it.
pub(crate) fn spawn_workers(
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

/// Claims and runs at most one job; `Ok(false)` when the queue was empty or
/// the job went back to it to be retried (either way: wait before the next
/// claim).
pub(crate) async fn run_once(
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
        let settled = settle(store, &job, owner, outcome).await;
        events.changed(&job.id);
        match settled {
            Err(StoreError::LeaseLost { .. }) => {
                warn!("lease lost: another worker owns this job now");
                Ok(true)
            }
            other => other,
        }
    }
    .instrument(span)
    .await
}

/// Writes what became of a job: its version, its failure, its cancellation,
/// or (a transient failure) its return to the queue. `Ok(false)` for the
/// last: the job will be tried again.
async fn settle(
    store: &Store,
    job: &JobRecord,
    owner: &str,
    outcome: Result<Outcome, JobError>,
) -> Result<bool, StoreError> {
    match outcome {
        Ok(Outcome::Done(new)) => {
            let c = store.complete_job(&job.id, owner, new).await?;
            info!(version = c.version, "succeeded");
        }
        Ok(Outcome::Cancelled) => {
            info!("cancelled");
            store.finish_cancelled(&job.id, owner).await?;
        }
        Ok(Outcome::Abandoned) => info!("abandoned at shutdown; it will be requeued"),
        Err(e @ JobError::Transient { .. }) => {
            warn!(error = %e, "transient failure: the job goes back to the queue");
            store.release_job(&job.id, owner).await?;
            return Ok(false);
        }
        Err(JobError::Failed(message)) => {
            info!(error = %message, "failed");
            store.fail_job(&job.id, owner, &message).await?;
        }
        Err(JobError::Internal { message, detail }) => {
            error!(error = %detail, "failed: {message}");
            store.fail_job(&job.id, owner, &message).await?;
        }
    }
    Ok(true)
}
