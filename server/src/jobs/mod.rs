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

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, broadcast};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::{Instrument, debug, error, info, info_span, warn};

use crate::store::{JobRecord, NewCalibration, Store, StoreError};
use error::JobError;
use run::{Outcome, run_job};
pub(crate) use spec::{JobSpec, LeanOn, Reweight, RotationMerge};

/// How often a worker holding a fitted version it could not store tries
/// again (at most a third of the lease, which each try renews).
const STORE_RETRY: Duration = Duration::from_secs(1);

/// Wakes idle workers and tells watchers that a job changed; holds why a
/// job of this process waits ([`JobEvents::wait_reason`]).
#[derive(Debug, Clone)]
pub(crate) struct JobEvents {
    wake: Arc<Notify>,
    changed: broadcast::Sender<String>,
    /// Job id → why its fitted version is not stored yet. In memory, not in
    /// the database: the cause is most often a database that cannot take a
    /// write (full), so the reason could not be written there either.
    waiting: Arc<Mutex<HashMap<String, String>>>,
}

impl Default for JobEvents {
    fn default() -> Self {
        JobEvents {
            wake: Arc::new(Notify::new()),
            changed: broadcast::channel(1024).0,
            waiting: Arc::default(),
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

    /// Why job `job_id`, running in this process, cannot finish yet; `None`
    /// when it is not waiting.
    pub(crate) fn wait_reason(&self, job_id: &str) -> Option<String> {
        self.waiting_map().get(job_id).cloned()
    }

    /// Sets (`Some`) or clears (`None`) the job's wait reason; watchers are
    /// told when it changed.
    fn set_waiting(&self, job_id: &str, reason: Option<String>) {
        let changed = {
            let mut map = self.waiting_map();
            match reason {
                Some(r) => map.insert(job_id.to_string(), r.clone()) != Some(r),
                None => map.remove(job_id).is_some(),
            }
        };
        if changed {
            self.changed(job_id);
        }
    }

    fn waiting_map(&self) -> std::sync::MutexGuard<'_, HashMap<String, String>> {
        // A panic while holding it cannot leave the map half-updated.
        self.waiting.lock().unwrap_or_else(|e| e.into_inner())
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
        let settled = settle(store, events, config, &job, owner, outcome, shutdown).await;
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
    events: &JobEvents,
    config: &WorkerConfig,
    job: &JobRecord,
    owner: &str,
    outcome: Result<Outcome, JobError>,
    shutdown: &CancellationToken,
) -> Result<bool, StoreError> {
    match outcome {
        Ok(Outcome::Done(new)) => {
            let held = Held {
                store,
                events,
                job_id: &job.id,
                owner,
            };
            let retry = STORE_RETRY.min(config.lease / 3);
            let result = held.store_when_possible(new, retry, shutdown).await;
            events.set_waiting(&job.id, None);
            result?;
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

/// A fitted version whose job `job_id` runs under `owner`'s lease.
struct Held<'a> {
    store: &'a Store,
    events: &'a JobEvents,
    job_id: &'a str,
    owner: &'a str,
}

impl Held<'_> {
    /// Stores `new` as the job's version. A failure that may pass (the
    /// storage full, the database busy or unreachable) does not throw the
    /// fit away: the worker keeps the version and its lease, says why it
    /// waits ([`JobEvents::wait_reason`]) and tries again every `retry`,
    /// until it is stored, the job is cancelled, the lease is lost
    /// (`LeaseLost`: another worker has it now) or the server shuts down
    /// (abandoned: the job is requeued at the next start).
    async fn store_when_possible(
        &self,
        new: NewCalibration,
        retry: Duration,
        shutdown: &CancellationToken,
    ) -> Result<(), StoreError> {
        loop {
            match self
                .store
                .complete_job(self.job_id, self.owner, new.clone())
                .await
            {
                Ok(c) => {
                    info!(version = c.version, "succeeded");
                    return Ok(());
                }
                Err(e) if e.is_transient() => self.wait(&e),
                Err(e) => return Err(e),
            }
            tokio::select! {
                _ = shutdown.cancelled() => {
                    info!("abandoned at shutdown with its version unstored; it will be requeued");
                    return Ok(());
                }
                _ = tokio::time::sleep(retry) => {}
            }
            match self.store.renew_lease(self.job_id, self.owner).await {
                Ok(ack) if ack.cancel_requested => {
                    match self.store.finish_cancelled(self.job_id, self.owner).await {
                        Ok(_) => {
                            info!("cancelled while its version waited to be stored");
                            return Ok(());
                        }
                        Err(e) if e.is_transient() => self.wait(&e),
                        Err(e) => return Err(e),
                    }
                }
                Ok(_) => {}
                Err(e @ StoreError::LeaseLost { .. }) => return Err(e),
                // The next try of the write says why, if it persists.
                Err(e) => debug!(error = %e, "lease renewal failed"),
            }
        }
    }

    /// Records why the version waits; logs it when the reason is new.
    fn wait(&self, e: &StoreError) {
        let reason = wait_reason(e);
        if self.events.wait_reason(self.job_id).as_deref() != Some(reason.as_str()) {
            warn!(error = %e, "{reason}");
        }
        self.events.set_waiting(self.job_id, Some(reason));
    }
}

/// What a client is told while a fitted version waits on `e` (a transient
/// store error), with the status code a write refused for it would carry.
fn wait_reason(e: &StoreError) -> String {
    let cause = match e {
        StoreError::Full(_) => {
            "the server's storage is full (its disk, or --max-db-bytes): RESOURCE_EXHAUSTED"
        }
        StoreError::Overloaded(_) => "the database is busy: UNAVAILABLE",
        _ => "the database cannot be reached: UNAVAILABLE",
    };
    format!(
        "the version is fitted but cannot be stored yet, because {cause}; \
         it is kept and stored as soon as that passes"
    )
}
