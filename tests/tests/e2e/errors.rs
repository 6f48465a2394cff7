//! Every service's error codes: unknown ids, malformed names, conflicts,
//! cross-recipient references, selections a fit cannot use, a failing job,
//! forged page tokens; and pagination that returns everything once.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_proto::v1 as pb;

use crate::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_ids_bad_names_and_conflicts_get_proper_codes() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
    let mut c = server.clients().await;
    let sim = recipient_sim(6);
    let r = create_recipient(&mut c, "SCI-006", sim.mocap.sensors()).await;
    let other = create_recipient(&mut c, "SCI-007", sim.mocap.sensors()).await;

    let dup = c
        .recipients
        .create_recipient(pb::CreateRecipientRequest {
            recipient: Some(pb::Recipient {
                external_code: "SCI-006".into(),
                display_name: "again".into(),
                sensors: vec![pb::Sensor {
                    name: "s1".into(),
                    site: "T8".into(),
                }],
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(dup.code(), Code::AlreadyExists, "{dup:?}");
    assert!(dup.message().contains("external_code"), "{dup:?}");

    let e = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: "recipients/nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "name");
    let e = c
        .sessions
        .get_session(pb::GetSessionRequest {
            name: format!("{}/sessions/nope", r.name),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .jobs
        .get_job(pb::GetJobRequest {
            name: "jobs/nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest {
            name: format!("{}/calibrations/9", r.name),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .recipients
        .list_recipients(pb::ListRecipientsRequest {
            page_size: 1,
            page_token: "forged".into(),
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "page_token");

    // A session is only reachable under its own recipient.
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let id = s.name.rsplit('/').next().unwrap();
    let e = c
        .sessions
        .get_session(pb::GetSessionRequest {
            name: format!("{}/sessions/{id}", other.name),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: other.name.clone(),
            spec: Some(mocap_spec(&s.name)),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.training_session");
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                method: 0,
                ..mocap_spec(&s.name)
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.method");
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_trials: "4-x".into(),
                ..mocap_spec(&s.name)
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.training_trials");

    // A selection the fit cannot use is refused at once, naming the field.
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_trials: "40-44".into(),
                ..mocap_spec(&s.name)
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.training_trials");
    assert!(e.message().contains("40"), "{e:?}");
    // One posture only: the rotation about gravity is not identifiable.
    let upright: Vec<usize> = (0..sim.goniometer.len())
        .take_while(|&i| sim.goniometer.label(i).is_some())
        .collect();
    let one_posture = Session::new(
        sim.goniometer.sensors().to_vec(),
        upright
            .iter()
            .map(|&i| sim.goniometer.raw_frame(i))
            .collect(),
    )
    .unwrap();
    let lone = upload(&mut c, &r.name, pb::SessionKind::Goniometer, &one_posture)
        .await
        .unwrap();
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: lone.name.clone(),
                method: pb::CalibrationMethod::Goniometer as i32,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.training_trials");
    assert!(e.message().contains("not identifiable"), "{e:?}");

    // Test trials the test session lacks are refused before a job is
    // queued (they used to become a failed job); a job that fails keeping
    // its reason is `server/src/jobs/tests.rs`'s.
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                test_trials: "8-11,40".into(),
                ..mocap_spec(&s.name)
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.test_trials");
    assert_eq!(
        e.message(),
        "spec.test_trials: trials 10-11,40 not in the session, whose trials are 0-9"
    );
    // A method that does not fit the session's kind: a goniometer fit on a
    // motion-capture session would be scored on its own training error.
    let e = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                method: pb::CalibrationMethod::Goniometer as i32,
                ..mocap_spec(&s.name)
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(
        e.message(),
        "spec.method: the goniometer method does not fit spec.training_session, a mocap session: use the mocap method"
    );
    let jobs = list_jobs(&mut c, &r.name).await;
    assert!(jobs.is_empty(), "nothing was queued: {jobs:?}");
    let list = list_calibrations(&mut c, &r.name).await;
    assert!(list.is_empty());

    // Pagination returns every recipient exactly once.
    for i in 0..5 {
        create_recipient(&mut c, &format!("PAGE-{i}"), sim.mocap.sensors()).await;
    }
    let mut seen = Vec::new();
    let mut token = String::new();
    loop {
        let page = c
            .recipients
            .list_recipients(pb::ListRecipientsRequest {
                page_size: 2,
                page_token: token,
            })
            .await
            .unwrap()
            .into_inner();
        assert!(page.recipients.len() <= 2);
        seen.extend(page.recipients.into_iter().map(|r| r.external_code));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    seen.sort();
    let mut want: Vec<String> = ["SCI-006", "SCI-007"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    want.extend((0..5).map(|i| format!("PAGE-{i}")));
    want.sort();
    assert_eq!(seen, want);
    server.stop().await;
}
