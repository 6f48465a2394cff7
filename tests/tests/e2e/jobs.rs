//! Jobs: a queued job is cancelled at once, a running fit soon after (its
//! pending cancellation visible on the job meanwhile), and neither makes a
//! version.

use std::time::Duration;

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

use crate::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_and_running_jobs_can_be_cancelled() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(Config {
        workers: 1,
        ..Config::for_database(dir.path().join("t.db"))
    })
    .await;
    let mut c = server.clients().await;
    let sim = recipient_sim(8);
    let r = create_recipient(&mut c, "SCI-009", sim.mocap.sensors()).await;
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    // The paper's solver with many starts keeps the only worker busy.
    let slow = pb::CalibrationSpec {
        solver: pb::Solver::Paper as i32,
        starts: 10_000,
        ..mocap_spec(&s.name)
    };
    let running = start_calibration(&mut c, &r.name, slow.clone()).await;
    let queued = start_calibration(&mut c, &r.name, slow).await;
    let before = wait_until(Duration::from_secs(30), "the first job runs", async || {
        let j = get_job(&mut c, &running.name).await;
        if j.state == pb::JobState::Running as i32 {
            Ok(j)
        } else {
            Err(j)
        }
    })
    .await;
    assert!(!before.cancel_requested, "nobody cancelled it: {before:?}");
    let q = c
        .jobs
        .cancel_job(pb::CancelJobRequest {
            name: queued.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        q.state,
        pb::JobState::Cancelled as i32,
        "a queued job is cancelled at once"
    );
    assert!(q.done);
    assert!(q.cancel_requested, "{q:?}");
    // A running fit is only flagged; a plain GetJob shows the pending
    // cancellation (or the job already cancelled, if its worker was quick),
    // and a watch opened before the cancel gets it as an update.
    let mut watch = c
        .jobs
        .watch_job(pb::WatchJobRequest {
            name: running.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let first = watch.message().await.unwrap().expect("the job now");
    assert!(!first.cancel_requested, "{first:?}");
    let flagged = c
        .jobs
        .cancel_job(pb::CancelJobRequest {
            name: running.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(flagged.state, pb::JobState::Running as i32, "{flagged:?}");
    assert!(flagged.cancel_requested && !flagged.done, "{flagged:?}");
    let seen = get_job(&mut c, &running.name).await;
    assert!(seen.cancel_requested, "{seen:?}");
    assert!(
        [pb::JobState::Running as i32, pb::JobState::Cancelled as i32].contains(&seen.state),
        "{seen:?}"
    );
    // Progress updates sent before the cancel may come first.
    let update = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            let j = watch.message().await.unwrap().expect("updates until done");
            if j.cancel_requested {
                break j;
            }
            assert!(!j.done, "the watch ended without the flag: {j:?}");
        }
    })
    .await
    .expect("WatchJob sends the flag");
    assert!(
        [pb::JobState::Running as i32, pb::JobState::Cancelled as i32].contains(&update.state),
        "{update:?}"
    );
    let done = tokio::time::timeout(Duration::from_secs(30), wait_for_job(&mut c, &running.name))
        .await
        .expect("a running fit stops soon after cancel");
    assert_eq!(done.state, pb::JobState::Cancelled as i32, "{done:?}");
    assert!(done.cancel_requested, "{done:?}");
    assert!(done.calibration.is_empty());
    let e = c
        .jobs
        .cancel_job(pb::CancelJobRequest {
            name: running.name.clone(),
        })
        .await;
    if let Err(e) = e {
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    }
    let list = list_calibrations(&mut c, &r.name).await;
    assert!(list.is_empty(), "a cancelled job makes no version");
    server.stop().await;
}
