//! The worker's side of the queue against a real store: what becomes of a
//! job whose work failed, by the kind of failure; a retried goniometer job
//! leans on the version fixed when it was queued.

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

/// A goniometer job whose first attempt died (its lease lapsed) is retried
/// leaning on the motion-capture version fixed when it was queued (the
/// spec's `lean_on`), not on the newer one activated in between: the retry
/// fits exactly what the first attempt would have.
#[tokio::test]
async fn a_retried_goniometer_job_leans_on_the_version_fixed_when_it_was_queued() {
    use trunkcal_engine::calibration::{
        Calibration, CalibrationOptions, Method, OwnPrior, calibrate,
    };
    use trunkcal_engine::fit::Solver;
    use trunkcal_engine::session::TrialSet;
    use trunkcal_engine::simulate::{SimConfig, simulate};

    use crate::store::{NewSession, SessionKind, UnixMs};

    let (_dir, store) = open().await;
    let r = recipient(&store, "A").await;
    let sim = simulate(&SimConfig {
        seed: 3,
        sensors: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let mut ids = Vec::new();
    for (kind, session) in [
        (SessionKind::Mocap, &sim.mocap),
        (SessionKind::Goniometer, &sim.goniometer),
    ] {
        let new = NewSession {
            recipient_id: r.id.clone(),
            kind,
            sample_rate_hz: 100.0,
            recorded_at: UnixMs::now(),
            notes: String::new(),
        };
        ids.push(store.insert_session(new, session).await.unwrap().id);
    }
    let spec = |method, trials: Option<&str>, lean_on| {
        serde_json::to_string(&JobSpec {
            training_session: ids[usize::from(method == Method::Goniometer)].clone(),
            training_trials: trials.map(|t| TrialSet::parse(t).unwrap()),
            test_session: None,
            test_trials: None,
            method,
            solver: Solver::Exact,
            hold_seconds: 0.0,
            reweight: None,
            merge: None,
            lean_on,
        })
        .unwrap()
    };
    let document = |c: &crate::store::CalibrationRecord| -> Calibration {
        serde_json::from_str(&c.document_json).unwrap()
    };
    let v1 = run_one(&store, &r.id, &spec(Method::Mocap, Some("0-4"), None)).await;
    assert_eq!(v1.calibration_version, Some(1), "{v1:?}");

    // Queued while v1 is the newest motion-capture version (as the API
    // writes it), then claimed by a worker that dies.
    let fixed = Some(LeanOn::Newest { version: 1 });
    let gonio = store
        .enqueue_job(&r.id, &spec(Method::Goniometer, None, fixed.clone()))
        .await
        .unwrap();
    let first = store.claim_next_job("dead", LEASE).await.unwrap().unwrap();
    assert_eq!((first.id.as_str(), first.attempts), (gonio.id.as_str(), 1));

    // Meanwhile a newer motion-capture version is made and activated.
    let v2 = run_one(&store, &r.id, &spec(Method::Mocap, Some("5-9"), None)).await;
    assert_eq!(v2.calibration_version, Some(2), "{v2:?}");
    store.activate_calibration(&r.id, 2, "lab").await.unwrap();

    // The lease lapses; the next worker requeues and retries the job.
    store.lapse_lease(&gonio.id).await;
    let (events, shutdown) = (JobEvents::default(), CancellationToken::new());
    assert!(
        run_once(&store, &events, &config(), "w2", &shutdown)
            .await
            .unwrap()
    );
    let retried = store.get_job(&gonio.id).await.unwrap();
    assert_eq!(retried.state, JobState::Succeeded, "{retried:?}");
    assert_eq!(retried.attempts, 2);
    let v3 = store.get_calibration(&r.id, 3).await.unwrap();
    let stored: JobSpec = serde_json::from_str(&v3.spec_json).unwrap();
    assert_eq!(stored.lean_on, fixed);

    // Its fit is the engine's with v1's prior, and not the one v2 would give.
    let with_prior = |earlier: &Calibration| {
        let prior = OwnPrior::from_calibration(earlier, sim.goniometer.sensors()).unwrap();
        let opts = CalibrationOptions {
            method: Method::Goniometer,
            own_prior: Some(prior),
            ..CalibrationOptions::default()
        };
        calibrate(&sim.goniometer, &opts).unwrap()
    };
    let (doc1, doc2) = (
        document(&store.get_calibration(&r.id, 1).await.unwrap()),
        document(&store.get_calibration(&r.id, 2).await.unwrap()),
    );
    let got = document(&v3);
    let on_v1 = with_prior(&doc1);
    assert_eq!(
        (&got.fusions, &got.own_prior),
        (&on_v1.fusions, &on_v1.own_prior)
    );
    assert_ne!(
        got.fusions,
        with_prior(&doc2).fusions,
        "v1 and v2 lead to one fit"
    );
}
