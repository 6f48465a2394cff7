//! The calibration service end to end: a real server on an ephemeral port, a
//! real SQLite file, the generated gRPC clients over TCP.

use std::time::Duration;

use nalgebra::Vector3;
use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::calibration::{Calibration, CalibrationOptions, calibrate, evaluate};
use trunkcal_engine::fusion::{FusionKind, StreamState};
use trunkcal_engine::session::{Session, TrialSet};
use trunkcal_engine::simulate::{SimConfig, SimulatedRecipient, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

fn recipient_sim(seed: u64) -> SimulatedRecipient {
    simulate(&SimConfig {
        seed,
        ..SimConfig::default()
    })
    .expect("simulation is valid")
}

fn mocap_spec(session: &str) -> pb::CalibrationSpec {
    pb::CalibrationSpec {
        training_session: session.into(),
        training_trials: "0-4".into(),
        test_session: session.into(),
        test_trials: "5-9".into(),
        method: pb::CalibrationMethod::Mocap as i32,
        solver: pb::Solver::Exact as i32,
        ..Default::default()
    }
}

async fn start_calibration(c: &mut Clients, recipient: &str, spec: pb::CalibrationSpec) -> pb::Job {
    c.calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: recipient.into(),
            spec: Some(spec),
        })
        .await
        .expect("calibration accepted")
        .into_inner()
}

async fn read_frames(c: &mut Clients, session: &str) -> Vec<pb::Frame> {
    let mut stream = c
        .sessions
        .read_session_frames(pb::ReadSessionFramesRequest {
            name: session.into(),
            chunk_frames: 777,
        })
        .await
        .expect("read starts")
        .into_inner();
    let mut out = Vec::new();
    while let Some(m) = stream.message().await.expect("read stream healthy") {
        out.extend(m.frames);
    }
    out
}

fn assert_frames_identical(a: &[pb::Frame], b: &[pb::Frame]) {
    assert_eq!(a.len(), b.len(), "frame count");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let opt_bits = |v: Option<f64>| v.map(f64::to_bits);
        assert!(same_bits(x.t, y.t), "frame {i} t");
        assert_eq!(x.trial, y.trial, "frame {i} trial");
        assert_eq!(x.label, y.label, "frame {i} label");
        assert_eq!(
            opt_bits(x.ref_pitch),
            opt_bits(y.ref_pitch),
            "frame {i} ref_pitch"
        );
        assert_eq!(
            opt_bits(x.ref_roll),
            opt_bits(y.ref_roll),
            "frame {i} ref_roll"
        );
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.accel), bits(&y.accel), "frame {i} accel");
    }
}

fn fuse_requests(
    open: pb::FuseOpen,
    frames: Vec<pb::FuseFrame>,
    batch: usize,
) -> Vec<pb::FuseRequest> {
    use pb::fuse_request::Msg;
    let mut msgs = vec![pb::FuseRequest {
        msg: Some(Msg::Open(open)),
    }];
    for b in frames.chunks(batch) {
        msgs.push(pb::FuseRequest {
            msg: Some(Msg::Batch(pb::FuseBatch { frames: b.to_vec() })),
        });
    }
    msgs
}

fn fuse_frames(session: &Session, rows: impl Iterator<Item = usize>) -> Vec<pb::FuseFrame> {
    rows.map(|i| pb::FuseFrame {
        t: session.t(i),
        accel: session
            .frame_readings(i)
            .iter()
            .flat_map(|v| [v.x, v.y, v.z])
            .collect(),
    })
    .collect()
}

/// Everything a Fuse stream sent: the opening, the fused frames in order,
/// the recorded session if any, and the closing status.
#[derive(Debug, Default)]
struct FuseOutcome {
    opened: Option<pb::FuseOpened>,
    frames: Vec<pb::FusedFrame>,
    recorded: Option<String>,
    end: Option<tonic::Status>,
}

async fn run_fuse(
    c: &mut Clients,
    msgs: Vec<pb::FuseRequest>,
) -> Result<FuseOutcome, tonic::Status> {
    use pb::fuse_response::Msg;
    let mut stream = c.fuse.fuse(tokio_stream::iter(msgs)).await?.into_inner();
    let mut out = FuseOutcome::default();
    loop {
        match stream.message().await {
            Ok(Some(m)) => match m.msg {
                Some(Msg::Opened(o)) => out.opened = Some(o),
                Some(Msg::Batch(b)) => out.frames.extend(b.frames),
                Some(Msg::RecordedSession(s)) => out.recorded = Some(s),
                None => panic!("empty response"),
            },
            Ok(None) => break,
            Err(s) => {
                out.end = Some(s);
                break;
            }
        }
    }
    Ok(out)
}

fn metric(m: &pb::Metrics, fusion: pb::Fusion) -> (f64, f64) {
    let f = m
        .fusions
        .iter()
        .find(|f| f.fusion == fusion as i32)
        .unwrap_or_else(|| panic!("{fusion:?} metrics present"));
    let a = f.metrics.as_ref().expect("axis metrics");
    (
        a.pitch.as_ref().expect("pitch").rmse_deg,
        a.roll.as_ref().expect("roll").rmse_deg,
    )
}

fn kind_pb(k: FusionKind) -> pb::Fusion {
    match k {
        FusionKind::Weighted => pb::Fusion::Weighted,
        FusionKind::Townsend => pb::Fusion::Townsend,
        FusionKind::Gain => pb::Fusion::Gain,
    }
}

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
    assert_frames_identical(
        &read_frames(&mut c, &mocap.name).await,
        &frames_pb(&sim.mocap),
    );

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

    let activated = c
        .calibrations
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: v1.name.clone(),
            actor: "lab-engineer".into(),
        })
        .await
        .unwrap()
        .into_inner();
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
    for (name, actor) in [
        (&job2.calibration, "clinician"),
        (&v1.name, "clinician-rollback"),
    ] {
        c.calibrations
            .activate_calibration(pb::ActivateCalibrationRequest {
                name: name.clone(),
                actor: actor.into(),
            })
            .await
            .unwrap();
    }
    let list = c
        .calibrations
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let versions: Vec<i64> = list.calibrations.iter().map(|c| c.version).collect();
    assert_eq!(versions, [2, 1], "newest first");
    assert!(list.calibrations[1].active && !list.calibrations[0].active);
    let actors: Vec<&str> = list.calibrations[1]
        .activations
        .iter()
        .map(|a| a.actor.as_str())
        .collect();
    assert_eq!(actors, ["lab-engineer", "clinician-rollback"]);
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

    let jobs = c
        .jobs
        .list_jobs(pb::ListJobsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(jobs.jobs.len(), 2);
    server.stop().await;
}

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
    assert_frames_identical(
        &read_frames(&mut c, &session.name).await,
        &frames_pb(&sim.mocap),
    );
    let cal = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest { name: calibration })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cal.version, 1);
    server.stop().await;
}

fn assert_invalid(status: &tonic::Status, field: &str) {
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains(field),
        "message {:?} should name {field}",
        status.message()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_are_refused_with_the_field_named_and_leave_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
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
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut up = c.clone();
    let task = tokio::spawn(async move {
        up.sessions
            .upload_session(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
    });
    for m in upload_messages(h(), frames_pb(session), 100)
        .into_iter()
        .take(4)
    {
        tx.send(m).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    task.abort();
    let _ = task.await;
    tokio::time::sleep(Duration::from_millis(300)).await;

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
        })
        .await
        .unwrap_err();
    assert_invalid(&e, "spec.training_trials");
    assert!(e.message().contains("not identifiable"), "{e:?}");

    // A job that fails keeps the engine's reason, and makes no version.
    let job = start_calibration(
        &mut c,
        &r.name,
        pb::CalibrationSpec {
            test_trials: "40-44".into(),
            ..mocap_spec(&s.name)
        },
    )
    .await;
    let job = wait_for_job(&mut c, &job.name).await;
    assert_eq!(job.state, pb::JobState::Failed as i32, "{job:?}");
    assert!(job.error.contains("40"), "{job:?}");
    assert!(job.calibration.is_empty());
    let list = c
        .calibrations
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(list.calibrations.is_empty());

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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fuse_flags_bad_frames_keeps_streaming_and_records_wear() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
    let mut c = server.clients().await;
    let sim = recipient_sim(7);
    let r = create_recipient(&mut c, "SCI-008", sim.mocap.sensors()).await;
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap)
        .await
        .unwrap();
    let job = start_calibration(&mut c, &r.name, mocap_spec(&s.name)).await;
    let job = wait_for_job(&mut c, &job.name).await;
    c.calibrations
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: job.calibration,
            actor: "t".into(),
        })
        .await
        .unwrap();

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
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        let j = c
            .jobs
            .get_job(pb::GetJobRequest {
                name: running.name.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if j.state == pb::JobState::Running as i32 {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "job never started: {j:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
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
    c.jobs
        .cancel_job(pb::CancelJobRequest {
            name: running.name.clone(),
        })
        .await
        .unwrap();
    let done = tokio::time::timeout(Duration::from_secs(30), wait_for_job(&mut c, &running.name))
        .await
        .expect("a running fit stops soon after cancel");
    assert_eq!(done.state, pb::JobState::Cancelled as i32, "{done:?}");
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
    let list = c
        .calibrations
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        list.calibrations.is_empty(),
        "a cancelled job makes no version"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection_answer() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
    let ch = server.channel().await;
    let mut health = HealthClient::new(ch.clone());
    for service in ["", "trunkcal.v1.FuseService", "trunkcal.v1.SessionService"] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{service}");
    }
    let mut refl = ServerReflectionClient::new(ch);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = refl
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let msg = resp.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected reflection answer {msg:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for want in [
        "trunkcal.v1.RecipientService",
        "trunkcal.v1.SessionService",
        "trunkcal.v1.CalibrationService",
        "trunkcal.v1.JobService",
        "trunkcal.v1.FuseService",
        "grpc.health.v1.Health",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} in {names:?}");
    }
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
