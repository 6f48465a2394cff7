//! Sessions end to end: what is acknowledged survives a restart bit for
//! bit; a bad upload is refused naming the field and leaves nothing, even
//! when the client dies mid-stream.

use nalgebra::Vector3;
use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

use crate::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn everything_acknowledged_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let sim = recipient_sim(4);
    let (r, session, calibration) = {
        let server = TestServer::start(&db).await;
        let mut c = server.clients().await;
        let r = create_recipient(&mut c, "SCI-004", sim.mocap.sensors()).await;
        let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
            .await
            .unwrap();
        let job = start_calibration(&mut c, &r.name, mocap_spec(&s.name)).await;
        let job = wait_for_job(&mut c, &job.name).await;
        server.stop().await;
        (r, s, job.calibration)
    };
    let server = TestServer::start(&db).await;
    let mut c = server.clients().await;
    let r2 = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: r.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r2, r);
    assert_frames_stored(&mut c, &session.name, &sim.mocap).await;
    let cal = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest { name: calibration })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cal.version, 1);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_are_refused_with_the_field_named_and_leave_nothing() {
    let dir = tempfile::tempdir().unwrap();
    // One upload at a time, so that a probe can tell when the server holds one.
    let server = TestServer::start_with(Config {
        max_uploads_per_token: 1,
        ..Config::for_database(dir.path().join("t.db"))
    })
    .await;
    let mut c = server.clients().await;
    let sim = recipient_sim(5);
    let session = &sim.goniometer;
    let r = create_recipient(&mut c, "SCI-005", session.sensors()).await;
    let h = || header(&r.name, pb::SessionKind::Goniometer, session);
    let uploader = c.clone();
    let send = |msgs: Vec<pb::UploadSessionRequest>| {
        let mut c = uploader.clone();
        async move { c.sessions.upload_session(tokio_stream::iter(msgs)).await }
    };

    let mut frames = frames_pb(session);
    frames[7].accel.pop();
    let e = send(upload_messages(h(), frames, 100)).await.unwrap_err();
    assert_invalid(&e, "frames[7].accel");

    let mut frames = frames_pb(session);
    frames[3].t = f64::NAN;
    let e = send(upload_messages(h(), frames, 100)).await.unwrap_err();
    assert_invalid(&e, "frames[3].t");

    let mut frames = frames_pb(session);
    frames[5].t = frames[4].t - 1.0;
    let e = send(upload_messages(h(), frames, 100)).await.unwrap_err();
    assert_invalid(&e, "frames[5].t");

    let mut frames = frames_pb(session);
    frames[2].label = "slouch".into();
    let e = send(upload_messages(h(), frames, 100)).await.unwrap_err();
    assert_invalid(&e, "frames[2].label");

    let mut frames = frames_pb(session);
    frames[9].ref_pitch = Some(f64::INFINITY);
    let e = send(upload_messages(h(), frames, 100)).await.unwrap_err();
    assert_invalid(&e, "frames[9].ref_pitch");

    let mut frames = frames_pb(session);
    frames[11].accel[4] = 40.0;
    let e = send(upload_messages(h(), frames, 100)).await.unwrap_err();
    assert_invalid(&e, "frames[11].accel[4]");
    assert!(e.message().contains("16 g"), "{e:?}");

    let mut wrong = h();
    wrong.sensors.reverse();
    let e = send(upload_messages(wrong, frames_pb(session), 100))
        .await
        .unwrap_err();
    assert_invalid(&e, "header.sensors");

    let mut wrong = h();
    wrong.sample_rate_hz = 0.0;
    let e = send(upload_messages(wrong, frames_pb(session), 100))
        .await
        .unwrap_err();
    assert_invalid(&e, "header.sample_rate_hz");

    let mut wrong = h();
    wrong.kind = pb::SessionKind::Unspecified as i32;
    let e = send(upload_messages(wrong, frames_pb(session), 100))
        .await
        .unwrap_err();
    assert_invalid(&e, "header.kind");

    let e = send(upload_messages(h(), vec![], 100)).await.unwrap_err();
    assert_invalid(&e, "chunk");

    // Without the explicit end message nothing is committed: a client cut
    // off mid-upload can look exactly like a clean end of stream.
    let mut msgs = upload_messages(h(), frames_pb(session), 100);
    msgs.pop();
    let e = send(msgs).await.unwrap_err();
    assert_eq!(e.code(), Code::Aborted, "{e:?}");
    assert!(e.message().contains("nothing was stored"), "{e:?}");
    let mut msgs = upload_messages(h(), frames_pb(session), 100);
    msgs.remove(2);
    let e = send(msgs).await.unwrap_err();
    assert_invalid(&e, "end.frame_count");
    let mut msgs = upload_messages(h(), frames_pb(session), 100);
    let end = msgs.pop().unwrap();
    msgs.insert(2, end);
    let e = send(msgs).await.unwrap_err();
    assert_invalid(&e, "end");

    let mut msgs = upload_messages(h(), frames_pb(session), 100);
    msgs.remove(0);
    let e = send(msgs).await.unwrap_err();
    assert_invalid(&e, "header");

    let mut unknown = h();
    unknown.parent = "recipients/doesnotexist".into();
    let e = send(upload_messages(unknown, frames_pb(session), 100))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");

    let mut garbage = h();
    garbage.parent = "patients/7".into();
    let e = send(upload_messages(garbage, frames_pb(session), 100))
        .await
        .unwrap_err();
    assert_invalid(&e, "header.parent");

    // A client that dies mid-upload: the stream breaks, nothing is stored.
    // It dies once the server is reading it (it holds its upload slot), and
    // the listing waits until the server has let go of it.
    let first: Vec<_> = upload_messages(h(), frames_pb(session), 100)
        .into_iter()
        .take(4)
        .collect();
    let dying = hold_upload(&c, &first, None).await;
    dying.task.abort();
    let _ = dying.task.await;
    drop(dying.tx);
    wait_for_upload_slot(&c, &h(), None).await;

    let listed = c
        .sessions
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        listed.sessions.is_empty(),
        "nothing half-written: {listed:?}"
    );

    // And the good upload still works afterwards.
    let ok = send(upload_messages(h(), frames_pb(session), 100))
        .await
        .unwrap();
    assert_eq!(
        ok.into_inner().stats.unwrap().frames as usize,
        session.len()
    );
    server.stop().await;
}

#[test]
fn readings_vector_type_is_the_engines() {
    // Keeps the harness honest: frames_pb writes x, y, z per sensor in order.
    let s = Session::new(
        vec!["a".into(), "b".into()],
        vec![trunkcal_engine::session::RawFrame {
            t: 0.0,
            trial: 0,
            label: None,
            ref_pitch: None,
            ref_roll: None,
            readings: vec![Vector3::new(1.0, 2.0, 3.0), Vector3::new(4.0, 5.0, 6.0)],
        }],
    )
    .unwrap();
    assert_eq!(frames_pb(&s)[0].accel, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
}
