//! Configurable limits end to end: sensors per recipient, message size,
//! upload rate and uploads in progress per token. Past each: a
//! `RESOURCE_EXHAUSTED` naming it, nothing stored, and the server goes on.

use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;
use trunkcal_server::service::Server;

use crate::support::{assert_exhausted, hold_upload};

fn recipient_with(code: &str, sensors: usize) -> pb::CreateRecipientRequest {
    pb::CreateRecipientRequest {
        recipient: Some(pb::Recipient {
            external_code: code.into(),
            sensors: (0..sensors)
                .map(|i| pb::Sensor {
                    name: format!("s{i}"),
                    site: "trunk".into(),
                })
                .collect(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

pub(crate) async fn session_count(c: &mut Clients, recipient: &str, token: Option<&str>) -> usize {
    c.sessions
        .list_sessions(req(
            pb::ListSessionsRequest {
                parent: recipient.into(),
                ..Default::default()
            },
            token,
        ))
        .await
        .unwrap()
        .into_inner()
        .sessions
        .len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sensors_per_recipient_is_a_configured_limit_of_at_most_16() {
    let dir = tempfile::tempdir().unwrap();
    for bad in [0, 17] {
        let e = Server::build(Config {
            max_sensors_per_recipient: bad,
            ..Config::for_database(dir.path().join("bad.db"))
        })
        .await
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("--max-sensors-per-recipient") && e.contains("1 to 16"),
            "{e}"
        );
    }

    let server = TestServer::start_with(Config {
        max_sensors_per_recipient: 3,
        ..Config::for_database(dir.path().join("limits.db"))
    })
    .await;
    let mut c = server.clients().await;
    c.recipients
        .create_recipient(recipient_with("THREE", 3))
        .await
        .expect("three sensors are allowed");
    let e = c
        .recipients
        .create_recipient(recipient_with("FOUR", 4))
        .await
        .unwrap_err();
    assert_exhausted(&e, "max_sensors_per_recipient");
    assert!(e.message().contains("at most 3"), "{e:?}");
    let listed = c
        .recipients
        .list_recipients(pb::ListRecipientsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .recipients;
    assert_eq!(listed.len(), 1, "the refused recipient was not created");
    server.stop().await;

    // The default is the engine's 16.
    let server = TestServer::start(&dir.path().join("default.db")).await;
    let mut c = server.clients().await;
    c.recipients
        .create_recipient(recipient_with("SIXTEEN", 16))
        .await
        .expect("16 sensors by default");
    let e = c
        .recipients
        .create_recipient(recipient_with("SEVENTEEN", 17))
        .await
        .unwrap_err();
    assert_exhausted(&e, "max_sensors_per_recipient");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversize_message_is_refused_by_every_service_and_the_server_stays_up() {
    const MAX: usize = 64 * 1024;
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(Config {
        max_message_bytes: MAX,
        ..Config::for_database(dir.path().join("size.db"))
    })
    .await;
    let mut c = server.clients().await;
    let big = "x".repeat(MAX + 1);
    let sim = simulate(&SimConfig::default()).unwrap();
    let r = create_recipient(&mut c, "SIZE-1", sim.goniometer.sensors()).await;

    let mut refused = Vec::new();
    refused.push(
        c.recipients
            .create_recipient(pb::CreateRecipientRequest {
                recipient: Some(pb::Recipient {
                    notes: big.clone(),
                    ..recipient_with("BIG", 1).recipient.unwrap()
                }),
                ..Default::default()
            })
            .await
            .map(|_| ()),
    );
    refused.push(
        c.admin
            .create_clinic(pb::CreateClinicRequest {
                clinic: Some(pb::Clinic {
                    display_name: big.clone(),
                    ..Default::default()
                }),
            })
            .await
            .map(|_| ()),
    );
    refused.push(
        c.jobs
            .get_job(pb::GetJobRequest { name: big.clone() })
            .await
            .map(|_| ()),
    );
    refused.push(
        c.calibrations
            .get_calibration(pb::GetCalibrationRequest { name: big.clone() })
            .await
            .map(|_| ()),
    );
    // One chunk of 2000 frames (about 330 kB) is one message over the limit.
    let frames = frames_pb(&sim.goniometer);
    let head = header(&r.name, pb::SessionKind::Goniometer, &sim.goniometer);
    refused.push(
        c.sessions
            .upload_session(tokio_stream::iter(upload_messages(
                head.clone(),
                frames.clone(),
                2000,
            )))
            .await
            .map(|_| ()),
    );
    let fuse = c
        .fuse
        .fuse(tokio_stream::iter(vec![pb::FuseRequest {
            msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
                recipient: big.clone(),
                ..Default::default()
            })),
        }]))
        .await;
    refused.push(match fuse {
        Ok(resp) => resp.into_inner().message().await.map(|_| ()),
        Err(e) => Err(e),
    });
    assert_eq!(refused.len(), 6, "one call per service");
    for r in refused {
        let e = r.expect_err("an oversize message is refused");
        assert_exhausted(&e, "max_message_bytes");
    }

    // Still up: the same session in chunks under the limit is stored.
    let stored = c
        .sessions
        .upload_session(tokio_stream::iter(upload_messages(head, frames, 200)))
        .await
        .expect("chunks under the limit upload")
        .into_inner();
    assert_eq!(stored.stats.unwrap().frames, sim.goniometer.len() as i64);
    assert_eq!(session_count(&mut c, &r.name, None).await, 1);

    // A Fuse batch over the limit, once the stream is open, ends the
    // stream with the limit named (not silently).
    let mocap = c
        .sessions
        .upload_session(tokio_stream::iter(upload_messages(
            header(&r.name, pb::SessionKind::Mocap, &sim.mocap),
            frames_pb(&sim.mocap),
            200,
        )))
        .await
        .unwrap()
        .into_inner();
    let job = start_calibration(
        &mut c,
        &r.name,
        pb::CalibrationSpec {
            training_session: mocap.name,
            training_trials: "0-4".into(),
            method: pb::CalibrationMethod::Mocap as i32,
            ..Default::default()
        },
    )
    .await;
    let done = wait_for_job(&mut c, &job.name).await;
    activate(&mut c, &done.calibration, "").await;
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        ..Default::default()
    };
    let (tx, mut out) = open_fuse(&mut c.fuse, open, None, 4).await.unwrap();
    assert!(out.message().await.unwrap().is_some(), "opened");
    tx.send(fuse_batch(fuse_frames(&sim.mocap, 0..1000)))
        .await
        .unwrap();
    let e = loop {
        match out.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the stream ended without saying why"),
            Err(e) => break e,
        }
    };
    assert_exhausted(&e, "max_message_bytes");
    server.stop().await;
}

/// The first `n` frames of `s` as an upload for `recipient`, in chunks of 100.
fn upload_of(recipient: &str, s: &Session, n: usize) -> Vec<pb::UploadSessionRequest> {
    let mut frames = frames_pb(s);
    frames.truncate(n);
    upload_messages(header(recipient, pb::SessionKind::Mocap, s), frames, 100)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_rate_and_uploads_in_progress_are_limited_per_token() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("rate.db");
    let admin = bootstrap_admin(&db).await;
    let server = TestServer::start_with(Config {
        insecure_local: false,
        max_upload_frames_per_minute: 1000,
        max_uploads_per_token: 1,
        ..Config::for_database(db.clone())
    })
    .await;
    let mut c = server.clients().await;
    let other = c
        .admin
        .create_token(req(
            pb::CreateTokenRequest {
                role: pb::Role::Admin as i32,
                label: "second".into(),
                ..Default::default()
            },
            Some(&admin),
        ))
        .await
        .unwrap()
        .into_inner()
        .secret;
    let sim = simulate(&SimConfig::default()).unwrap();
    let s = &sim.mocap;
    let r = c
        .recipients
        .create_recipient(req(
            pb::CreateRecipientRequest {
                recipient: Some(pb::Recipient {
                    external_code: "RATE-1".into(),
                    sensors: s
                        .sensors()
                        .iter()
                        .map(|n| pb::Sensor {
                            name: n.clone(),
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
        .name;
    let upload = |c: &mut Clients, token: &str, n: usize| {
        let mut sessions = c.sessions.clone();
        let msgs = upload_of(&r, s, n);
        let token = token.to_string();
        async move {
            sessions
                .upload_session(req(tokio_stream::iter(msgs), Some(&token)))
                .await
        }
    };

    // 800 of the minute's 1000 frames, then 800 more: refused part way, and
    // nothing of the second upload is stored.
    upload(&mut c, &admin, 800).await.expect("within the rate");
    let e = upload(&mut c, &admin, 800).await.unwrap_err();
    assert_exhausted(&e, "max_upload_frames_per_minute");
    assert!(e.message().contains("nothing of it was stored"), "{e:?}");
    assert_eq!(session_count(&mut c, &r, Some(&admin)).await, 1);

    // The other token has its own bucket, and its own upload slot: while
    // one of its uploads is open, a second is refused (the probe in
    // hold_upload: a header and an empty commit, merely invalid until the
    // server has taken the held upload's slot).
    let mut rest = upload_of(&r, s, 100).into_iter();
    let first = [rest.next().unwrap()]; // the header
    let held = hold_upload(&c, &first, Some(&other)).await;
    for m in rest {
        held.tx.send(m).await.unwrap();
    }
    drop(held.tx);
    held.task.await.unwrap().expect("the held upload commits");
    upload(&mut c, &other, 800)
        .await
        .expect("the other token's rate is its own; its slot is free again");
    assert_eq!(session_count(&mut c, &r, Some(&admin)).await, 3);
    server.stop().await;
}
