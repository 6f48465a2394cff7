//! One caller must not break the server for everyone (issue 10): frames in
//! flight stay within the server-wide `max_staged_bytes`, Fuse has a
//! per-token frame rate and a bounded recording, an upload is bounded by
//! idle time rather than total time, and a stream opens on the cached active
//! calibration without the database.

use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::simulate::SimulatedRecipient;
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;
use trunkcal_server::service::staged_frame_bytes;

use crate::limits::session_count;
use crate::support::*;

const WAIT: Duration = Duration::from_secs(30);

/// A recipient of `sim`'s sensors with an active mocap calibration
/// (version 1); returns the recipient's name and the mocap session's.
async fn calibrated(c: &mut Clients, code: &str, sim: &SimulatedRecipient) -> (String, String) {
    let r = create_recipient(c, code, sim.mocap.sensors()).await;
    let s = upload(c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let job = start_calibration(c, &r.name, mocap_spec(&s.name)).await;
    let job = wait_for_job(c, &job.name).await;
    activate(c, &job.calibration, "t").await;
    (r.name, s.name)
}

fn open(recipient: &str, record: bool) -> pb::FuseOpen {
    pb::FuseOpen {
        recipient: recipient.into(),
        record,
        sample_rate_hz: 100.0,
        ..Default::default()
    }
}

async fn frame_count(c: &mut Clients, session: &str) -> i64 {
    c.sessions
        .get_session(pb::GetSessionRequest {
            name: session.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .stats
        .expect("stats")
        .frames
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_uploads_and_recordings_stays_within_the_staged_budget() {
    let sim = recipient_sim(21);
    let per_frame = staged_frame_bytes(sim.mocap.sensors().len());
    // Room for 2 500 frames in flight, all callers together.
    let budget = 2_500 * per_frame;
    // Calibrated first with the default budget (the mocap session is larger
    // than this one), then served with the small budget.
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("flood.db");
    let first = TestServer::start(&db).await;
    let (r, _) = calibrated(&mut first.clients().await, "FLOOD-1", &sim).await;
    assert_eq!(first.staged().held(), 0, "a stored upload frees its bytes");
    first.stop().await;
    let server = TestServer::start_with(Config {
        max_staged_bytes: budget,
        // Every caller here is the one unauthenticated caller: its share is
        // the whole budget (the share itself is the quota's unit test).
        max_staged_bytes_per_token: budget,
        max_uploads_per_token: 16,
        ..Config::for_database(db)
    })
    .await;
    let mut c = server.clients().await;

    // Six uploads of 1 000 frames at once, none committing yet: two fit.
    let mut frames = frames_pb(&sim.mocap);
    frames.truncate(1000);
    let msgs = upload_messages(header(&r, pb::SessionKind::Mocap, &sim.mocap), frames, 1000);
    let (first, end) = (&msgs[..2], msgs[2].clone());
    let mut uploads = Vec::new();
    for _ in 0..6 {
        let (tx, rx) = mpsc::channel(4);
        for m in first {
            tx.send(m.clone()).await.unwrap();
        }
        let mut sessions = c.sessions.clone();
        let task =
            tokio::spawn(async move { sessions.upload_session(ReceiverStream::new(rx)).await });
        uploads.push((tx, task));
    }
    wait_until(WAIT, "four uploads are refused", async || {
        uploads.iter().filter(|(_, t)| t.is_finished()).count() == 4
    })
    .await;
    wait_until(WAIT, "two uploads are held", async || {
        server.staged().held() == 2_000 * per_frame
    })
    .await;
    let mut stored = 0;
    for (tx, task) in uploads {
        if !task.is_finished() {
            tx.send(end.clone()).await.unwrap();
        }
        drop(tx);
        match task.await.unwrap() {
            Ok(_) => stored += 1,
            Err(e) => {
                assert_exhausted(&e, "max_staged_bytes");
                assert!(e.message().contains("nothing of this upload"), "{e:?}");
            }
        }
    }
    assert_eq!(stored, 2);
    assert_eq!(server.staged().held(), 0);
    assert_eq!(
        server.staged().peak(),
        2_000 * per_frame,
        "the most held at once"
    );

    // A recording stream: the batch that would pass the budget ends it, and
    // what was recorded before it is stored.
    let batches = fuse_requests(open(&r, true), fuse_frames(&sim.mocap, 0..3000), 1000);
    let out = run_fuse(&mut c, batches).await.unwrap();
    assert_eq!(out.frames.len(), 2000);
    assert_exhausted(out.end.as_ref().unwrap(), "max_staged_bytes");
    let recorded = out.recorded.expect("the recording so far is stored");
    assert_eq!(frame_count(&mut c, &recorded).await, 2000);
    wait_until(WAIT, "the recording frees its bytes", async || {
        server.staged().held() == 0
    })
    .await;
    assert!(server.staged().peak() <= budget);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fuse_has_a_frame_rate_per_token_a_bounded_recording_and_a_stream_limit() {
    let server = TestServer::setup()
        .config(|c| {
            c.max_fuse_frames_per_minute = 1500;
            c.max_recorded_frames = 1200;
            c.max_fuse_streams = 2;
        })
        .start()
        .await;
    let mut c = server.clients().await;
    let sim = recipient_sim(22);
    let (r, _) = calibrated(&mut c, "RATE-F", &sim).await;

    // The recording holds 1 200 frames: the third batch of 500 ends it.
    let batches = fuse_requests(open(&r, true), fuse_frames(&sim.mocap, 0..1500), 500);
    let out = run_fuse(&mut c, batches).await.unwrap();
    assert_eq!(out.frames.len(), 1000);
    let end = out.end.expect("the stream ends saying why");
    assert_exhausted(&end, "max_recorded_frames");
    assert!(end.message().contains("open a new stream"), "{end:?}");
    assert_eq!(frame_count(&mut c, &out.recorded.unwrap()).await, 1000);

    // 1 500 of the minute's frames are spent (the refused batch counted):
    // a batch of 1 400 needs most of a minute to fit.
    let batches = fuse_requests(open(&r, false), fuse_frames(&sim.mocap, 0..1400), 1400);
    let out = run_fuse(&mut c, batches).await.unwrap();
    assert!(out.frames.is_empty());
    assert_exhausted(&out.end.unwrap(), "max_fuse_frames_per_minute");

    // Two streams open in total: the third is refused before it opens.
    let mut held = Vec::new();
    for _ in 0..2 {
        held.push(
            open_fuse(&mut c.fuse, open(&r, false), None, 4)
                .await
                .unwrap(),
        );
    }
    let e = open_fuse(&mut c.fuse, open(&r, false), None, 4)
        .await
        .unwrap_err();
    assert_exhausted(&e, "max_fuse_streams");
    drop(held);
    server.stop().await;
}

/// The version a new stream on `r`'s active calibration serves.
async fn opened_version(c: &mut Clients, r: &str) -> i64 {
    let out = run_fuse(c, fuse_requests(open(r, false), vec![], 1))
        .await
        .unwrap();
    assert!(out.end.is_none(), "{:?}", out.end);
    out.opened.expect("the stream opens").version
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_open_on_the_cached_active_version_which_activation_replaces() {
    let server = TestServer::setup().start().await;
    let mut c = server.clients().await;
    let sim = recipient_sim(23);
    let (r, s) = calibrated(&mut c, "CACHE-1", &sim).await;
    let job = start_calibration(&mut c, &r, mocap_spec(&s)).await;
    let v2 = wait_for_job(&mut c, &job.name).await.calibration;

    assert_eq!(opened_version(&mut c, &r).await, 1);
    activate(&mut c, &v2, "t").await;
    assert_eq!(opened_version(&mut c, &r).await, 2, "activation is seen");
    activate(&mut c, &format!("{r}/calibrations/1"), "t").await;
    assert_eq!(opened_version(&mut c, &r).await, 1, "and so is a rollback");

    // With the database gone, a stream still opens on the cached version
    // and fuses.
    server.store().close().await;
    let batches = fuse_requests(open(&r, false), fuse_frames(&sim.mocap, 0..10), 10);
    let out = run_fuse(&mut c, batches).await.unwrap();
    assert_eq!(out.opened.unwrap().version, 1);
    assert_eq!(out.frames.len(), 10);
    assert!(
        out.frames.iter().all(|f| f.has_estimate),
        "{:?}",
        out.frames
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_but_steady_upload_outlives_the_call_timeout_and_an_idle_one_is_refused() {
    let server = TestServer::setup()
        .config(|c| {
            c.request_timeout_seconds = 1;
            c.upload_idle_seconds = 1;
        })
        .start()
        .await;
    let mut c = server.clients().await;
    let sim = recipient_sim(24);
    let r = create_recipient(&mut c, "SLOW-1", sim.mocap.sensors()).await;
    let mut frames = frames_pb(&sim.mocap);
    frames.truncate(600);
    let msgs = upload_messages(
        header(&r.name, pb::SessionKind::Mocap, &sim.mocap),
        frames,
        100,
    );

    // Eight messages 250 ms apart: 1.75 s in all, past the 1 s a call may
    // take, but never 1 s without progress.
    let (tx, rx) = mpsc::channel(1);
    let mut sessions = c.sessions.clone();
    let task = tokio::spawn(async move { sessions.upload_session(ReceiverStream::new(rx)).await });
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    for m in msgs.iter().cloned() {
        tick.tick().await;
        tx.send(m).await.unwrap();
    }
    drop(tx);
    let stored = task.await.unwrap().expect("a steady upload is stored");
    assert_eq!(stored.into_inner().stats.unwrap().frames, 600);

    // A header, then silence: refused once the idle limit passes.
    let (tx, rx) = mpsc::channel(1);
    tx.send(msgs[0].clone()).await.unwrap();
    let e = c
        .sessions
        .upload_session(ReceiverStream::new(rx))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    assert!(e.message().starts_with("upload_idle_seconds: "), "{e:?}");
    assert!(e.message().contains("nothing was stored"), "{e:?}");
    drop(tx);
    assert_eq!(session_count(&mut c, &r.name, None).await, 1);
    server.stop().await;
}

/// The staged budget has a share per token: one device holding uploads open
/// cannot take the whole budget, and another caller's upload still fits.
/// Without the share the second device upload would fit and the other
/// caller's would be refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_token_cannot_take_the_whole_staged_budget() {
    let sim = recipient_sim(23);
    let per_frame = staged_frame_bytes(sim.goniometer.sensors().len());
    let server = TestServer::setup()
        .auth()
        .config(|c| {
            c.max_staged_bytes = 1_000 * per_frame;
            c.max_staged_bytes_per_token = 700 * per_frame;
        })
        .start()
        .await;
    let admin = server.admin_token().await;
    let c = server.clients().await;
    let recipient = |code: &'static str| {
        let mut c = c.clone();
        let admin = admin.clone();
        let sensors = sim.goniometer.sensors().to_vec();
        async move {
            c.recipients
                .create_recipient(req(
                    pb::CreateRecipientRequest {
                        recipient: Some(pb::Recipient {
                            external_code: code.into(),
                            sensors: sensors
                                .into_iter()
                                .map(|name| pb::Sensor {
                                    name,
                                    site: "trunk".into(),
                                })
                                .collect(),
                            ..Default::default()
                        }),
                        ..Default::default()
                    },
                    Some(&admin),
                ))
                .await
                .unwrap()
                .into_inner()
                .name
        }
    };
    let (ra, rb) = (recipient("SHARE-A").await, recipient("SHARE-B").await);
    let device = server.mint_token(TokenFor::Device(&ra)).await;
    let mut frames = frames_pb(&sim.goniometer);
    frames.truncate(500);
    assert_eq!(frames.len(), 500);
    let messages = |r: &str| {
        upload_messages(
            header(r, pb::SessionKind::Goniometer, &sim.goniometer),
            frames.clone(),
            500,
        )
    };
    // Opens an upload as `token` and sends all but its end.
    let open_upload = |r: &str, token: &str| {
        let msgs = messages(r);
        let mut sessions = c.sessions.clone();
        let token = token.to_string();
        let (tx, rx) = mpsc::channel(4);
        let task = tokio::spawn(async move {
            sessions
                .upload_session(req(ReceiverStream::new(rx), Some(&token)))
                .await
        });
        (tx, task, msgs)
    };
    let (tx1, first, msgs1) = open_upload(&ra, &device);
    for m in &msgs1[..2] {
        tx1.send(m.clone()).await.unwrap();
    }
    wait_until(WAIT, "the device's first upload is held", async || {
        server.staged().held() == 500 * per_frame
    })
    .await;
    // The device's second upload would pass its share: refused, naming it.
    let (tx2, second, msgs2) = open_upload(&ra, &device);
    for m in &msgs2[..2] {
        tx2.send(m.clone()).await.unwrap();
    }
    let refused = second.await.unwrap().unwrap_err();
    assert_exhausted(&refused, "max_staged_bytes_per_token");
    assert!(
        refused.message().contains("nothing of this upload"),
        "{refused:?}"
    );
    drop(tx2);
    // Another caller's upload still fits in what the device could not take.
    let stored = c
        .sessions
        .clone()
        .upload_session(req(tokio_stream::iter(messages(&rb)), Some(&admin)))
        .await
        .expect("another caller's upload fits");
    assert_eq!(stored.into_inner().stats.unwrap().frames, 500);
    // The device's first upload completes.
    tx1.send(msgs1[2].clone()).await.unwrap();
    drop(tx1);
    first.await.unwrap().expect("the first upload is stored");
    assert_eq!(server.staged().held(), 0);
    assert_eq!(server.staged().peak(), 1_000 * per_frame);
    server.stop().await;
}
