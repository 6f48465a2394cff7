//! The worker's side of the queue against a real store: what becomes of a
//! job whose work failed, by the kind of failure.

use std::time::Duration;

use tokio_util::sync::CancellationToken;

use super::*;
use crate::store::JobState;
use crate::store::tests::{LEASE, open, recipient};

fn config() -> WorkerConfig {
    WorkerConfig {
        workers: 1,
        lease: LEASE,
        poll: Duration::from_secs(1),
    }
}

#[tokio::test]
async fn a_transient_failure_puts_the_job_back_in_the_queue() {
    let (_dir, store) = open().await;
    let r = recipient(&store, "A").await;
    let job = store.enqueue_job(&r.id, "{}").await.unwrap();
    let claimed = store.claim_next_job("w1", LEASE).await.unwrap().unwrap();

    // The database did not answer in time while the job loaded its session.
    let busy = JobError::store(
        "training_session s1",
        StoreError::Database(sqlx::Error::PoolTimedOut),
    );
    assert!(matches!(busy, JobError::Transient { .. }), "{busy:?}");
    let (events, shutdown) = (JobEvents::default(), CancellationToken::new());
    let finished = settle(
        &store,
        &events,
        &config(),
        &claimed,
        "w1",
        Err(busy),
        &shutdown,
    )
    .await
    .unwrap();
    assert!(!finished, "a transient failure does not finish the job");
    let j = store.get_job(&job.id).await.unwrap();
    assert_eq!(j.state, JobState::Queued);
    assert_eq!((j.error, j.lease_owner, j.finished_at), (None, None, None));

    // It is retried: the next claim takes it again, as a second attempt.
    let again = store.claim_next_job("w2", LEASE).await.unwrap().unwrap();
    assert_eq!((again.id.as_str(), again.attempts), (job.id.as_str(), 2));
}

/// Queues a job with `spec` and lets a worker run it once: the job as it
/// ended.
async fn run_one(store: &Store, recipient_id: &str, spec: &str) -> JobRecord {
    let (events, shutdown) = (JobEvents::default(), CancellationToken::new());
    let job = store.enqueue_job(recipient_id, spec).await.unwrap();
    assert!(
        run_once(store, &events, &config(), "w1", &shutdown)
            .await
            .unwrap()
    );
    store.get_job(&job.id).await.unwrap()
}

#[tokio::test]
async fn a_permanent_failure_fails_the_job_with_the_callers_message_only() {
    let (_dir, store) = open().await;
    let r = recipient(&store, "A").await;

    // A spec the worker cannot read: the job fails, the parser's words stay
    // in the log.
    let j = run_one(&store, &r.id, "{\"training_session\":7}").await;
    assert_eq!(j.state, JobState::Failed);
    assert_eq!(j.error.as_deref(), Some("job spec is unreadable"));

    // A session that is gone is bad data: the caller is told which.
    let spec = r#"{"training_session":"gone","training_trials":null,"test_session":null,"test_trials":null,"method":"goniometer","solver":{"kind":"exact"},"hold_seconds":2.5}"#;
    let j = run_one(&store, &r.id, spec).await;
    assert_eq!(j.state, JobState::Failed);
    assert_eq!(
        j.error.as_deref(),
        Some(r#"training_session gone: session "gone" not found"#)
    );
    let (events, shutdown) = (JobEvents::default(), CancellationToken::new());
    assert!(
        !run_once(&store, &events, &config(), "w1", &shutdown)
            .await
            .unwrap()
    );
}
