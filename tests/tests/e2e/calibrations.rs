//! A recipient's calibrations end to end: a lab (mocap) fit as a job, the
//! same numbers as the engine, evaluation, activation, fusing with it, a
//! clinic (goniometer) version, rollback (its reason in every answer that
//! shows the activation) and pinning.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::calibration::{Calibration, CalibrationOptions, calibrate, evaluate};
use trunkcal_engine::fusion::StreamState;
use trunkcal_engine::session::TrialSet;
use trunkcal_proto::v1 as pb;

use crate::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lab_and_clinic_calibrations_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
    let mut c = server.clients().await;
    let sim = recipient_sim(3);
    let r = create_recipient(&mut c, "SCI-003", sim.mocap.sensors()).await;
    assert!(r.name.starts_with("recipients/"));
    assert_eq!(r.active_calibration_version, 0);

    // Upload: stats describe what was sent; frames come back bit for bit.
    let mocap = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let stats = mocap.stats.unwrap();
    assert_eq!(stats.frames as usize, sim.mocap.len());
    assert_eq!(stats.trials, 10);
    assert!(stats.reference_frames > 0 && stats.reference_coverage > 0.9);
    assert_eq!(mocap.sensors, sim.mocap.sensors());
    let got = c
        .sessions
        .get_session(pb::GetSessionRequest {
            name: mocap.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got, mocap);
    assert_frames_stored(&mut c, &mocap.name, &sim.mocap).await;

    // A mocap calibration as a job: trials 0-4 train, 5-9 test.
    let job = start_calibration(&mut c, &r.name, mocap_spec(&mocap.name)).await;
    assert!(job.name.starts_with("jobs/"));
    assert!(!job.done);
    let job = wait_for_job(&mut c, &job.name).await;
    assert_eq!(job.state, pb::JobState::Succeeded as i32, "{job:?}");
    assert_eq!(job.calibration, format!("{}/calibrations/1", r.name));
    assert_eq!(job.progress, 1.0);
    let v1 = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest {
            name: job.calibration.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(v1.version, 1);
    assert_eq!(v1.job, job.name);
    assert!(!v1.active);
    let test = v1.test_metrics.clone().expect("a test set was given");
    assert!(test.samples > 0);
    assert_eq!(test.fusions.len(), 3);

    // The service computes exactly what the engine computes on the same data.
    let doc: Calibration = serde_json::from_str(&v1.document_json).unwrap();
    let local = calibrate(
        &sim.mocap,
        &CalibrationOptions {
            trials: Some(TrialSet::parse("0-4").unwrap()),
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    let test_trials = TrialSet::parse("5-9").unwrap();
    let local_test = evaluate(&local, &sim.mocap, Some(&test_trials)).unwrap();
    for (k, m) in &local_test.fusion {
        let (p, rr) = metric(&test, kind_pb(*k));
        assert!(
            (p - m.pitch.rmse_deg).abs() < 1e-9,
            "{k:?} pitch {p} vs {}",
            m.pitch.rmse_deg
        );
        assert!((rr - m.roll.rmse_deg).abs() < 1e-9, "{k:?} roll");
    }
    assert_eq!(doc.fusions.default, local.fusions.default);

    // EvaluateCalibration on the stored session gives the job's test metrics.
    let eval = c
        .calibrations
        .evaluate_calibration(pb::EvaluateCalibrationRequest {
            name: v1.name.clone(),
            session: mocap.name.clone(),
            trials: "5-9".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .metrics
        .unwrap();
    assert_eq!(eval, test);

    // Fuse needs an active calibration.
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        all_fusions: true,
        ..Default::default()
    };
    let refused = run_fuse(&mut c, fuse_requests(open.clone(), vec![], 1)).await;
    let status = match refused {
        Err(s) => s,
        Ok(o) => o.end.expect("stream must fail"),
    };
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    assert!(
        status.message().contains("no active calibration"),
        "{status:?}"
    );

    let activated = activate(&mut c, &v1.name, "lab-engineer").await;
    assert!(activated.active);
    assert_eq!(activated.activations.len(), 1);
    assert_eq!(activated.activations[0].actor, "lab-engineer");

    // Fuse the test trials: every frame, in order, equal to the engine's own
    // fusion of the same document.
    let rows: Vec<usize> = (0..sim.mocap.len())
        .filter(|&i| sim.mocap.trial(i) >= 5)
        .collect();
    let frames = fuse_frames(&sim.mocap, rows.iter().copied());
    let out = run_fuse(&mut c, fuse_requests(open.clone(), frames, 997))
        .await
        .unwrap();
    assert!(out.end.is_none(), "{:?}", out.end);
    let opened = out.opened.expect("opened first");
    assert_eq!(opened.version, 1);
    assert_eq!(opened.fusion, kind_pb(doc.fusions.default) as i32);
    assert_eq!(out.frames.len(), rows.len());
    let fuser = doc.fuser().unwrap();
    let mut state = StreamState::default();
    for (f, &i) in out.frames.iter().zip(&rows) {
        let want = fuser.fuse(sim.mocap.t(i), sim.mocap.frame_readings(i), &mut state);
        let e = want.estimate(fuser.default_kind()).unwrap();
        assert!(f.error.is_empty());
        assert!(f.has_estimate);
        assert_eq!(f.t, sim.mocap.t(i));
        assert_eq!(f.version, 1);
        assert_eq!(
            (f.pitch_deg, f.roll_deg),
            (e.pitch.0, e.roll.0),
            "frame {i}"
        );
        assert_eq!(f.sensors_used, sim.mocap.sensors());
        assert_eq!(f.all.len(), 3);
    }

    // A clinic goniometer calibration is version 2; rollback is re-activating 1.
    let gonio = upload(
        &mut c,
        &r.name,
        pb::SessionKind::Goniometer,
        &sim.goniometer,
    )
    .await
    .unwrap();
    let job2 = start_calibration(
        &mut c,
        &r.name,
        pb::CalibrationSpec {
            training_session: gonio.name.clone(),
            method: pb::CalibrationMethod::Goniometer as i32,
            ..Default::default()
        },
    )
    .await;
    let job2 = wait_for_job(&mut c, &job2.name).await;
    assert_eq!(job2.state, pb::JobState::Succeeded as i32, "{job2:?}");
    assert_eq!(job2.calibration, format!("{}/calibrations/2", r.name));
    activate(&mut c, &job2.calibration, "clinician").await;
    // The rollback says why; every answer that shows an activation of v1
    // carries the reason with it (and none for the first, given none).
    let why = "v2 worse on the test trials";
    let rolled_back = c
        .calibrations
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: v1.name.clone(),
            actor: "clinician-rollback".into(),
            reason: why.into(),
            ..Default::default()
        })
        .await
        .expect("v1 activated again")
        .into_inner();
    let got = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest {
            name: v1.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let list = list_calibrations(&mut c, &r.name).await;
    let versions: Vec<i64> = list.iter().map(|c| c.version).collect();
    assert_eq!(versions, [2, 1], "newest first");
    assert!(list[1].active && !list[0].active);
    let want = [("lab-engineer", ""), ("clinician-rollback", why)];
    for (answer, cal) in [
        ("ActivateCalibration", &rolled_back),
        ("GetCalibration", &got),
        ("ListCalibrations", &list[1]),
    ] {
        let seen: Vec<(&str, &str)> = cal
            .activations
            .iter()
            .map(|a| (a.actor.as_str(), a.reason.as_str()))
            .collect();
        assert_eq!(seen, want, "{answer}");
    }
    let history = c
        .drift
        .list_calibration_history(pb::ListCalibrationHistoryRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let v1_entry = history.entries.iter().find(|e| e.version == 1).unwrap();
    let seen: Vec<(&str, &str)> = v1_entry
        .active_periods
        .iter()
        .map(|p| (p.actor.as_str(), p.reason.as_str()))
        .collect();
    assert_eq!(seen, want, "ListCalibrationHistory");
    let r_now = c
        .recipients
        .get_recipient(pb::GetRecipientRequest {
            name: r.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r_now.active_calibration_version, 1);

    // Pinning version 2 fuses with it although 1 is active.
    let pinned = run_fuse(
        &mut c,
        fuse_requests(
            pb::FuseOpen { version: 2, ..open },
            fuse_frames(&sim.mocap, 0..10),
            10,
        ),
    )
    .await
    .unwrap();
    assert_eq!(pinned.opened.unwrap().version, 2);
    assert!(
        pinned
            .frames
            .iter()
            .all(|f| f.version == 2 && f.has_estimate)
    );

    assert_eq!(list_jobs(&mut c, &r.name).await.len(), 2);

    crate::own_prior::goniometer_versions_lean_on_the_mocap_one(
        &mut c,
        &r.name,
        &sim,
        &v1,
        &job2.calibration,
        &gonio.name,
    )
    .await;
    server.stop().await;
}
