//! The Fuse stream: a bad frame is flagged and the stream goes on, a
//! dropout is not an error, a recorded stream becomes a wear session,
//! oversized batches and bad openings end it with the reason.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;
use trunkcal_server::store::Backend;

use crate::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fuse_flags_bad_frames_keeps_streaming_and_records_wear() {
    fuse_end_to_end(Backend::Sqlite).await;
}

/// The representative path on PostgreSQL (upload → calibrate → activate →
/// Fuse with a recording read back), the same code as on SQLite; the rest
/// of the e2e suite runs on SQLite only, to keep CI short.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fuse_flags_bad_frames_keeps_streaming_and_records_wear_on_postgres() {
    fuse_end_to_end(Backend::Postgres).await;
}

async fn fuse_end_to_end(backend: Backend) {
    let server = TestServer::setup().backend(backend).start().await;
    assert_eq!(server.backend(), backend);
    let mut c = server.clients().await;
    let sim = recipient_sim(7);
    let r = create_recipient(&mut c, "SCI-008", sim.mocap.sensors()).await;
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let job = start_calibration(&mut c, &r.name, mocap_spec(&s.name)).await;
    let job = wait_for_job(&mut c, &job.name).await;
    activate(&mut c, &job.calibration, "t").await;

    let mut frames = fuse_frames(&sim.mocap, 0..200);
    frames[10].accel.truncate(5);
    frames[20].t = f64::NAN;
    frames[30].t = frames[29].t - 0.5;
    frames[50].accel[2] = f64::INFINITY;
    // A sensor dropout (NaN reading) is not an error: the others carry on.
    for v in &mut frames[40].accel[0..3] {
        *v = f64::NAN;
    }
    let sent_t: Vec<f64> = frames.iter().map(|f| f.t).collect();
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        record: true,
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let out = run_fuse(&mut c, fuse_requests(open.clone(), frames, 64))
        .await
        .unwrap();
    assert!(out.end.is_none(), "{:?}", out.end);
    assert_eq!(
        out.frames.len(),
        200,
        "one response frame per request frame"
    );
    assert!(
        out.frames[10].error.contains("accel"),
        "{:?}",
        out.frames[10]
    );
    assert!(
        out.frames[20].error.starts_with("t:"),
        "{:?}",
        out.frames[20]
    );
    assert!(
        out.frames[30].error.contains("back in time"),
        "{:?}",
        out.frames[30]
    );
    for i in [10, 20, 30, 50] {
        assert!(!out.frames[i].has_estimate);
    }
    assert!(
        out.frames[50].error.contains("accel[2]"),
        "{:?}",
        out.frames[50]
    );
    assert!(out.frames[40].error.is_empty() && out.frames[40].has_estimate);
    assert_eq!(
        out.frames[40].sensors_used.len(),
        sim.mocap.sensor_count() - 1
    );
    assert!(
        !out.frames[40]
            .sensors_used
            .contains(&sim.mocap.sensors()[0])
    );
    let good = out.frames.iter().filter(|f| f.error.is_empty()).count();
    assert_eq!(good, 196);
    // Responses come back in order, each echoing its frame's t (NaN included).
    for (f, sent) in out.frames.iter().zip(&sent_t) {
        assert_eq!(f.t.to_bits(), sent.to_bits());
    }

    // The recorded stream is a wear session of the good frames.
    let rec = out.recorded.expect("record: true stores the stream");
    let wear = c
        .sessions
        .get_session(pb::GetSessionRequest { name: rec.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(wear.kind, pb::SessionKind::Wear as i32);
    assert_eq!(wear.stats.unwrap().frames as usize, good);
    let back = read_frames(&mut c, &rec).await;
    assert!(
        back[40 - 3].accel[0].is_nan(),
        "the dropout is stored as a dropout"
    );
    assert_eq!(back[0].accel, fuse_frames(&sim.mocap, 0..1)[0].accel);

    // Limits: an oversized batch ends the stream with RESOURCE_EXHAUSTED.
    let big = fuse_frames(&sim.mocap, 0..10_001);
    let out = run_fuse(
        &mut c,
        fuse_requests(
            pb::FuseOpen {
                record: false,
                ..open.clone()
            },
            big,
            10_001,
        ),
    )
    .await
    .unwrap();
    let end = out.end.expect("refused");
    assert_eq!(end.code(), Code::ResourceExhausted, "{end:?}");
    assert!(end.message().contains("max_fuse_batch"));

    // Opening twice and opening without a recipient are argument errors.
    let twice = vec![
        pb::FuseRequest {
            msg: Some(pb::fuse_request::Msg::Open(open.clone())),
        },
        pb::FuseRequest {
            msg: Some(pb::fuse_request::Msg::Open(open.clone())),
        },
    ];
    let end = run_fuse(&mut c, twice).await.unwrap().end.expect("refused");
    assert_invalid(&end, "open");
    let e = run_fuse(
        &mut c,
        fuse_requests(
            pb::FuseOpen {
                recipient: String::new(),
                ..open.clone()
            },
            vec![],
            1,
        ),
    )
    .await
    .unwrap_err();
    assert_invalid(&e, "open.recipient");
    let e = run_fuse(
        &mut c,
        fuse_requests(pb::FuseOpen { version: 7, ..open }, vec![], 1),
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    server.stop().await;
}
