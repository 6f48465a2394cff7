//! Hostile input that once broke things for everyone (issue 10): every
//! free-text field refused past its documented maximum with
//! INVALID_ARGUMENT naming field and limit, before anything is written;
//! short error messages whatever was sent; recording times inside the
//! Timestamp range and not in the future; re-weighting lists deduplicated.

use std::time::{SystemTime, UNIX_EPOCH};

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;

use crate::support::*;

/// No status message this server sends is longer (`api::error`).
const MAX_STATUS_MESSAGE_BYTES: usize = 1024;

/// INVALID_ARGUMENT whose message starts with `field` and is short.
#[track_caller]
fn assert_refused<T: std::fmt::Debug>(r: Result<T, tonic::Status>, field: &str) {
    let s = r.expect_err(field);
    assert_eq!(s.code(), Code::InvalidArgument, "{field}: {s:?}");
    assert!(
        s.message().starts_with(&format!("{field}: ")),
        "{field}: {:?}",
        &s.message()[..s.message().len().min(200)]
    );
    assert!(
        s.message().len() <= MAX_STATUS_MESSAGE_BYTES,
        "{field}: a {}-byte message",
        s.message().len()
    );
}

/// As [`assert_refused`], and the message states the limit in bytes.
#[track_caller]
fn assert_too_long<T: std::fmt::Debug>(r: Result<T, tonic::Status>, field: &str, max: usize) {
    let s = r.expect_err(field);
    let limit = format!("at most {max} bytes");
    assert!(s.message().contains(&limit), "{field}: {:?}", s.message());
    assert_refused::<T>(Err(s), field);
}

fn upload_req(
    header: pb::SessionHeader,
    frames: Vec<pb::Frame>,
) -> tokio_stream::Iter<std::vec::IntoIter<pb::UploadSessionRequest>> {
    tokio_stream::iter(upload_messages(header, frames, 4096))
}

fn now_seconds() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_free_text_field_is_bounded_and_a_refused_write_leaves_nothing() {
    let server = TestServer::setup().start().await;
    let mut c = server.clients().await;
    let sim = recipient_sim(10);
    let sensors = sim.mocap.sensors().to_vec();
    let r = create_recipient(&mut c, "TXT-1", &sensors).await;
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let job = start_calibration(&mut c, &r.name, mocap_spec(&s.name)).await;
    let job = wait_for_job(&mut c, &job.name).await;
    assert_eq!(job.state, pb::JobState::Succeeded as i32, "{job:?}");
    let v1 = job.calibration.clone();

    // ActivateCalibration with a huge actor: refused, and nothing of it
    // committed (it used to commit, then fail to encode its own reply and
    // every later read of the version).
    let audit_before = c
        .admin
        .list_audit_events(pb::ListAuditEventsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .events
        .len();
    for actor in [
        "x".repeat(1 << 20),
        "a".repeat(201),
        "Dr A\nforged line".into(),
    ] {
        assert_refused(
            c.calibrations
                .activate_calibration(pb::ActivateCalibrationRequest {
                    name: v1.clone(),
                    actor,
                    ..Default::default()
                })
                .await,
            "actor",
        );
    }
    let got = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: r.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.active_calibration_version, 0, "nothing was activated");
    let cal = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest { name: v1.clone() })
        .await
        .unwrap()
        .into_inner();
    assert!(
        cal.activations.is_empty() && !cal.active,
        "{:?}",
        cal.activations
    );
    let audit_after = c
        .admin
        .list_audit_events(pb::ListAuditEventsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .events
        .len();
    assert_eq!(
        audit_after, audit_before,
        "no audit row for a refused activation"
    );
    // The longest actor allowed works.
    let ok = activate(&mut c, &v1, &"a".repeat(200)).await;
    assert_eq!(ok.activations.len(), 1);

    // CreateRecipient: each text field one byte past its limit.
    let base = pb::Recipient {
        external_code: "TXT-2".into(),
        display_name: "ok".into(),
        sensors: vec![pb::Sensor {
            name: "s1".into(),
            site: "T8".into(),
        }],
        ..Default::default()
    };
    let create = |change: &dyn Fn(&mut pb::Recipient)| {
        let mut r = base.clone();
        change(&mut r);
        pb::CreateRecipientRequest {
            recipient: Some(r),
            ..Default::default()
        }
    };
    let cases: Vec<(&str, usize, pb::CreateRecipientRequest)> = vec![
        (
            "recipient.external_code",
            200,
            create(&|r| r.external_code = "c".repeat(201)),
        ),
        (
            "recipient.display_name",
            200,
            create(&|r| r.display_name = "d".repeat(201)),
        ),
        (
            "recipient.notes",
            4096,
            create(&|r| r.notes = "n".repeat(15 << 20)),
        ),
        (
            "recipient.sensors[0].name",
            64,
            create(&|r| r.sensors[0].name = "s".repeat(100_000)),
        ),
        (
            "recipient.sensors[0].site",
            200,
            create(&|r| r.sensors[0].site = "t".repeat(201)),
        ),
    ];
    for (field, max, request) in cases {
        assert_too_long(c.recipients.create_recipient(request).await, field, max);
    }
    assert_refused(
        c.recipients
            .create_recipient(create(&|r| r.display_name = "two\nlines".into()))
            .await,
        "recipient.display_name",
    );
    let update = |field: &str, r: pb::Recipient| pb::UpdateRecipientRequest {
        recipient: Some(r),
        update_mask: Some(prost_types::FieldMask {
            paths: vec![field.into()],
        }),
    };
    assert_too_long(
        c.recipients
            .update_recipient(update(
                "notes",
                pb::Recipient {
                    name: r.name.clone(),
                    notes: "n".repeat(4097),
                    ..Default::default()
                },
            ))
            .await,
        "recipient.notes",
        4096,
    );
    assert_too_long(
        c.recipients
            .update_recipient(update(
                "display_name",
                pb::Recipient {
                    name: r.name.clone(),
                    display_name: "d".repeat(201),
                    ..Default::default()
                },
            ))
            .await,
        "recipient.display_name",
        200,
    );
    // Notes may span lines, and the longest allowed are kept whole.
    let notes = format!("line one\n{}", "n".repeat(4087));
    let kept = c
        .recipients
        .update_recipient(update(
            "notes",
            pb::Recipient {
                name: r.name.clone(),
                notes: notes.clone(),
                ..Default::default()
            },
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(kept.notes, notes);

    // UploadSession: notes, and 100 000 sensor names in the header.
    let mut h = header(&r.name, pb::SessionKind::Mocap, &sim.mocap);
    h.notes = "n".repeat(10 << 20);
    assert_too_long(
        c.sessions
            .upload_session(upload_req(h, frames_pb(&sim.mocap)))
            .await,
        "header.notes",
        4096,
    );
    let mut h = header(&r.name, pb::SessionKind::Mocap, &sim.mocap);
    h.sensors = (0..100_000).map(|i| format!("s{i}")).collect();
    assert_refused(
        c.sessions.upload_session(upload_req(h, vec![])).await,
        "header.sensors",
    );
    // A 1 MB label on a frame: a short INVALID_ARGUMENT naming the frame.
    let mut frames = frames_pb(&sim.mocap);
    frames[3].label = "l".repeat(1 << 20);
    assert_refused(
        c.sessions
            .upload_session(upload_req(
                header(&r.name, pb::SessionKind::Mocap, &sim.mocap),
                frames,
            ))
            .await,
        "frames[3].label",
    );

    // Trial selections, resource names, page tokens.
    let mut spec = mocap_spec(&s.name);
    spec.training_trials = "0,".repeat(100_000);
    assert_too_long(
        c.calibrations
            .start_calibration(pb::StartCalibrationRequest {
                parent: r.name.clone(),
                spec: Some(spec),
                ..Default::default()
            })
            .await,
        "spec.training_trials",
        256,
    );
    assert_too_long(
        c.calibrations
            .evaluate_calibration(pb::EvaluateCalibrationRequest {
                name: v1.clone(),
                session: s.name.clone(),
                trials: "9".repeat(257),
            })
            .await,
        "trials",
        256,
    );
    assert_too_long(
        c.recipients
            .get_recipient(pb::GetRecipientRequest {
                name: format!("recipients/{}", "r".repeat(1 << 20)),
            })
            .await,
        "name",
        512,
    );
    assert_refused(
        c.recipients
            .get_recipient(pb::GetRecipientRequest {
                name: format!("patients/{}", "r".repeat(400)),
            })
            .await,
        "name",
    );
    assert_refused(
        c.sessions
            .list_sessions(pb::ListSessionsRequest {
                parent: r.name.clone(),
                page_token: "p".repeat(1 << 20),
                ..Default::default()
            })
            .await,
        "page_token",
    );

    // Admin: clinic names and token labels.
    assert_too_long(
        c.admin
            .create_clinic(pb::CreateClinicRequest {
                clinic: Some(pb::Clinic {
                    display_name: "c".repeat(201),
                    ..Default::default()
                }),
            })
            .await,
        "clinic.display_name",
        200,
    );
    assert_too_long(
        c.admin
            .create_token(pb::CreateTokenRequest {
                role: pb::Role::Admin as i32,
                label: "l".repeat(1 << 20),
                ..Default::default()
            })
            .await,
        "label",
        200,
    );
    assert_refused(
        c.admin
            .create_token(pb::CreateTokenRequest {
                role: pb::Role::Admin as i32,
                label: "phone\r\nrole=admin".into(),
                ..Default::default()
            })
            .await,
        "label",
    );

    // Drift actions: reasons, resolutions, sensor lists.
    assert_too_long(
        c.drift
            .request_recalibration(pb::RequestRecalibrationRequest {
                recipient: r.name.clone(),
                reason: "r".repeat(2001),
                ..Default::default()
            })
            .await,
        "reason",
        2000,
    );
    assert_too_long(
        c.drift
            .resolve_recalibration_request(pb::ResolveRecalibrationRequestRequest {
                name: format!("{}/recalibrationRequests/abc", r.name),
                resolution: "r".repeat(2001),
                ..Default::default()
            })
            .await,
        "resolution",
        2000,
    );
    let e = c
        .drift
        .reweight_calibration(pb::ReweightCalibrationRequest {
            name: v1.clone(),
            exclude_sensors: vec![sensors[0].clone(); 100_000],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert!(e.message().contains("at most 6 items"), "{e:?}");
    assert_refused::<()>(Err(e), "exclude_sensors");
    assert_refused(
        c.drift
            .refit_moved_sensors(pb::RefitMovedSensorsRequest {
                candidate: v1.clone(),
                sensors: vec!["s".repeat(65)],
                ..Default::default()
            })
            .await,
        "sensors[0]",
    );
    // The same sensor named twice is left out once, and stored once.
    let job = c
        .drift
        .reweight_calibration(pb::ReweightCalibrationRequest {
            name: v1.clone(),
            exclude_sensors: vec![sensors[1].clone(), sensors[1].clone(), sensors[1].clone()],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let job = wait_for_job(&mut c, &job.name).await;
    assert_eq!(job.state, pb::JobState::Succeeded as i32, "{job:?}");
    let v2 = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest {
            name: job.calibration.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        v2.spec.unwrap().excluded_sensors,
        vec![sensors[1].clone()],
        "deduplicated"
    );

    // After all of it, every listing still answers, for a page of one too.
    for page_size in [0, 1] {
        c.recipients
            .list_recipients(pb::ListRecipientsRequest {
                page_size,
                ..Default::default()
            })
            .await
            .unwrap();
        c.calibrations
            .list_calibrations(pb::ListCalibrationsRequest {
                parent: r.name.clone(),
                page_size,
                ..Default::default()
            })
            .await
            .unwrap();
        c.sessions
            .list_sessions(pb::ListSessionsRequest {
                parent: r.name.clone(),
                page_size,
                ..Default::default()
            })
            .await
            .unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recording_times_must_be_valid_timestamps_and_not_in_the_future() {
    let server = TestServer::setup().start().await;
    let mut c = server.clients().await;
    let sim = recipient_sim(11);
    let r = create_recipient(&mut c, "TIME-1", sim.goniometer.sensors()).await;
    let at = |seconds: i64| {
        let mut h = header(&r.name, pb::SessionKind::Goniometer, &sim.goniometer);
        h.recorded_at = Some(prost_types::Timestamp { seconds, nanos: 0 });
        h
    };
    let now = now_seconds();
    for seconds in [
        9_000_000_000_000_000,
        -9_000_000_000_000_000,
        253_402_300_800, // 10000-01-01
        -62_135_596_801, // one second before 0001-01-01
        now + 3600,      // an hour ahead
    ] {
        let e = c
            .sessions
            .upload_session(upload_req(at(seconds), frames_pb(&sim.goniometer)))
            .await
            .unwrap_err();
        assert_invalid(&e, "header.recorded_at");
        assert!(e.message().starts_with("header.recorded_at: "), "{e:?}");
    }
    let listed = c
        .sessions
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(listed.sessions.is_empty(), "nothing stored");
    // Within the clock skew ahead, and the first day of the range, are fine.
    for seconds in [now + 60, -62_135_596_800] {
        let s = c
            .sessions
            .upload_session(upload_req(at(seconds), frames_pb(&sim.goniometer)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(s.recorded_at.unwrap().seconds, seconds);
    }
}
