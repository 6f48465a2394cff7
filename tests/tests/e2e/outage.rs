//! A replica whose PostgreSQL goes away mid-run and comes back (issue 15):
//! calls answer UNAVAILABLE naming the database, within the pool's acquire
//! timeout (no panic, no hang); an open Fuse stream keeps fusing on the
//! calibration it compiled at open (a feedback controller keeps its angles
//! through an outage, on the version it had); when the database returns on
//! the same port, the same server process serves writes and reads again and
//! a fit that was running finishes exactly once.
//!
//! The cluster is the test's own (`trunkcal_testpg::Cluster`): stopping the
//! shared one would cut every other PostgreSQL test off.

use std::time::{Duration, Instant};

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;
use trunkcal_server::store::Database;
use trunkcal_testpg::Cluster;

use crate::support::*;

/// The pool's acquire timeout (5 s) plus the probe (1 s), with room for a
/// loaded machine: past this a call would be hanging.
const ANSWER_WITHIN: Duration = Duration::from_secs(20);

/// `pg_ctl stop`/`start` block for a few seconds; off the runtime's threads.
async fn pg_ctl(cluster: &std::sync::Arc<Cluster>, start: bool) {
    let cluster = cluster.clone();
    tokio::task::spawn_blocking(move || {
        if start {
            cluster.resume()
        } else {
            cluster.stop()
        }
    })
    .await
    .expect("pg_ctl ran");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_whose_database_goes_away_answers_unavailable_and_recovers_without_restart() {
    let cluster = std::sync::Arc::new(tokio::task::spawn_blocking(Cluster::start).await.unwrap());
    let url = cluster.database().await;
    let db_name = url.rsplit('/').next().unwrap().to_string();
    let server = TestServer::setup()
        .config(|c| {
            c.db = Database::Postgres(url.clone());
            // A lease that lapses during the outage, so the fit's retry
            // path is the one taken.
            c.job_lease_seconds = 2;
        })
        .start()
        .await;
    let mut c = server.clients().await;
    let sim = recipient_sim(41);
    let sensors = sim.mocap.sensors();
    let r = create_recipient(&mut c, "DOWN-1", sensors).await;
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let first = start_calibration(&mut c, &r.name, mocap_spec(&s.name)).await;
    let first = wait_for_job(&mut c, &first.name).await;
    activate(&mut c, &first.calibration, "t").await;

    // A Fuse stream open before the outage.
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let (tx, mut inbound) = open_fuse(&mut c.fuse, open, None, 4).await.unwrap();
    let batch = |from: usize| fuse_batch(fuse_frames(&sim.mocap, from..from + 20));
    tx.send(batch(0)).await.unwrap();
    let mut fused = async || -> Vec<pb::FusedFrame> {
        loop {
            let m = inbound.message().await.expect("the stream goes on");
            match m.and_then(|m| m.msg) {
                Some(pb::fuse_response::Msg::Batch(b)) => return b.frames,
                Some(_) => continue,
                None => panic!("the stream ended"),
            }
        }
    };
    assert!(fused().await.iter().all(|f| f.has_estimate));

    // A slow fit, running when the database goes.
    let slow = pb::CalibrationSpec {
        training_trials: "0-1".into(),
        test_session: String::new(),
        test_trials: String::new(),
        solver: pb::Solver::Paper as i32,
        starts: 40,
        ..mocap_spec(&s.name)
    };
    let job = start_calibration(&mut c, &r.name, slow).await;
    wait_until(
        Duration::from_secs(60),
        "the fit is under way",
        async || {
            let j = get_job(&mut c, &job.name).await;
            let fitting = matches!(j.stage.as_str(), "rotations" | "fusion");
            if j.state() == pb::JobState::Running && fitting {
                Ok(())
            } else {
                Err(j)
            }
        },
    )
    .await;

    pg_ctl(&cluster, false).await;

    // Reads and writes: UNAVAILABLE, naming the database, in bounded time.
    let t0 = Instant::now();
    let read = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: r.name.clone(),
        })
        .await
        .expect_err("no database, no read");
    let write = c
        .recipients
        .create_recipient(recipient_request("DOWN-2", sensors))
        .await
        .expect_err("no database, no write");
    let took = t0.elapsed();
    for e in [&read, &write] {
        assert_eq!(e.code(), Code::Unavailable, "{e:?}");
        assert!(
            e.message().contains(&db_name) && e.message().contains("retry"),
            "the message names the database and says what to do: {e:?}"
        );
    }
    assert!(took < 2 * ANSWER_WITHIN, "two calls took {took:?}");

    // The open stream fuses on: it needs no database.
    tx.send(batch(20)).await.unwrap();
    let during = fused().await;
    assert_eq!(during.len(), 20);
    assert!(during.iter().all(|f| f.has_estimate), "{during:?}");

    pg_ctl(&cluster, true).await;

    // The same server process serves again: reads, then a write and its
    // read-back. Nothing of the refused write was kept.
    wait_until(ANSWER_WITHIN, "the replica reads again", async || {
        c.recipients
            .get_recipient(pb::GetRecipientRequest {
                name: r.name.clone(),
            })
            .await
    })
    .await;
    let listed = c
        .recipients
        .list_recipients(pb::ListRecipientsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .recipients;
    assert_eq!(listed.len(), 1, "the refused create left nothing");
    let made = c
        .recipients
        .create_recipient(recipient_request("DOWN-2", sensors))
        .await
        .expect("writes pass again")
        .into_inner();
    let back = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: made.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(back.external_code, "DOWN-2");

    // The fit that was running finishes, exactly once.
    let done = wait_until(Duration::from_secs(300), "the fit finishes", async || {
        let j = get_job(&mut c, &job.name).await;
        if j.done { Ok(j) } else { Err(j) }
    })
    .await;
    assert_eq!(done.state(), pb::JobState::Succeeded, "{done:?}");
    let versions = list_calibrations(&mut c, &r.name).await;
    assert_eq!(versions.len(), 2, "one version per job: {versions:?}");
    assert_eq!(versions[0].job, job.name);

    // The stream is still open and fusing.
    tx.send(batch(40)).await.unwrap();
    assert!(fused().await.iter().all(|f| f.has_estimate));
    drop(tx);
    server.stop().await;
}
