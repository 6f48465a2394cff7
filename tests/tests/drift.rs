//! Longitudinal drift end to end: three months of a simulated recipient's
//! daily wear through the real server, with one module migrating slowly,
//! one jumping and the rest staying put. The monitor must flag the moving
//! ones soon after they move and never the stable ones; the advice must say
//! why; a re-weighted version must beat the stale one on the truth; a
//! goniometer session answering a recalibration request must start its
//! calibration; the review must compare it with the active version.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

/// Simulated day `d` starts `d` days after `t0`.
fn day_time(t0: SystemTime, day: u32) -> prost_types::Timestamp {
    let t = t0 + Duration::from_secs(u64::from(day) * 86_400);
    let d = t.duration_since(UNIX_EPOCH).unwrap();
    prost_types::Timestamp {
        seconds: d.as_secs() as i64,
        nanos: d.subsec_nanos() as i32,
    }
}

async fn upload_at(
    c: &mut Clients,
    recipient: &str,
    kind: pb::SessionKind,
    session: &Session,
    at: prost_types::Timestamp,
) -> pb::Session {
    let mut h = header(recipient, kind, session);
    h.recorded_at = Some(at);
    let msgs = upload_messages(h, frames_pb(session), 4096);
    c.sessions
        .upload_session(tokio_stream::iter(msgs))
        .await
        .expect("upload accepted")
        .into_inner()
}

/// Waits for a job that makes a version, checks it succeeded, and returns
/// the version's name.
async fn succeeded_version(c: &mut Clients, job: &str) -> String {
    let job = wait_for_job(c, job).await;
    assert_eq!(job.state(), pb::JobState::Succeeded, "{job:?}");
    job.calibration
}

/// Activates `version` as the lab does.
async fn activate(c: &mut Clients, version: &str) {
    c.calibrations
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: version.into(),
            actor: "lab".into(),
        })
        .await
        .unwrap();
}

async fn report(c: &mut Clients, recipient: &str) -> pb::DriftReport {
    c.drift
        .get_drift_report(pb::GetDriftReportRequest {
            recipient: recipient.into(),
            ..Default::default()
        })
        .await
        .expect("drift report")
        .into_inner()
}

fn state_of(r: &pb::DriftReport, sensor: &str) -> pb::DriftState {
    r.sensors
        .iter()
        .find(|s| s.sensor == sensor)
        .unwrap_or_else(|| panic!("{sensor} in the report: {r:?}"))
        .state()
}

/// Mean of pitch and roll RMSE of the default fusion.
fn rmse(m: &pb::Metrics) -> f64 {
    let f = m
        .fusions
        .iter()
        .find(|f| f.fusion == m.default_fusion)
        .expect("default fusion scored");
    let a = f.metrics.as_ref().unwrap();
    (a.pitch.as_ref().unwrap().rmse_deg + a.roll.as_ref().unwrap().rmse_deg) / 2.0
}

async fn evaluate(c: &mut Clients, cal: &str, session: &str) -> pb::Metrics {
    c.calibrations
        .evaluate_calibration(pb::EvaluateCalibrationRequest {
            name: cal.into(),
            session: session.into(),
            trials: String::new(),
        })
        .await
        .expect("evaluation")
        .into_inner()
        .metrics
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn months_of_wear_flag_the_moving_modules_and_only_them() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::for_database(dir.path().join("drift.db"));
    config.wear_retention_days = 0;
    let server = TestServer::start_with(config).await;
    let mut c = server.clients().await;

    let lt = LongTermConfig::default();
    let sim = LongTermSim::new(lt.clone()).expect("valid scenario");
    let slow = &sim.body.sensors[lt.migrations[0].sensor].name;
    let jump = &sim.body.sensors[lt.migrations[1].sensor].name;
    let jump_day = 45;
    let slow_start_day = 20;
    let names: Vec<String> = sim.body.sensor_names();

    let r = create_recipient(&mut c, "DRIFT1", &names).await;
    let t0 = SystemTime::now();

    // Day 0: the lab calibration, activated.
    let initial = sim.initial_session().unwrap();
    let s0 = upload_at(
        &mut c,
        &r.name,
        pb::SessionKind::Mocap,
        &initial,
        day_time(t0, 0),
    )
    .await;
    let job = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: s0.name.clone(),
                training_trials: "0-2".into(),
                test_session: s0.name.clone(),
                test_trials: "3-5".into(),
                method: pb::CalibrationMethod::Mocap as i32,
                solver: pb::Solver::Exact as i32,
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let v1 = succeeded_version(&mut c, &job.name).await;
    activate(&mut c, &v1).await;

    // Days 1..=90 of wear; the verdict after each.
    let mut first_flag: std::collections::BTreeMap<String, u32> = Default::default();
    for day in 1..=lt.days {
        let wear = sim.wear_session(day).unwrap();
        upload_at(
            &mut c,
            &r.name,
            pb::SessionKind::Wear,
            &wear,
            day_time(t0, day),
        )
        .await;
        let rep = report(&mut c, &r.name).await;
        for s in &rep.sensors {
            if s.state() == pb::DriftState::Drifted {
                first_flag.entry(s.sensor.clone()).or_insert(day);
            }
        }
    }
    let rep = report(&mut c, &r.name).await;
    eprintln!("first day each sensor was flagged: {first_flag:?}");
    assert_eq!(rep.recordings as u32, lt.days, "{rep:?}");
    // The jump is caught within 3 wear sessions of happening.
    let caught = *first_flag
        .get(jump)
        .unwrap_or_else(|| panic!("{jump} never flagged: {rep:?}"));
    assert!(
        (jump_day..=jump_day + 3).contains(&caught),
        "{jump} jumped on day {jump_day}, flagged on day {caught}"
    );
    // The slow migration is caught once it exceeds the threshold: within a
    // bounded number of days of starting (0.3°/day; threshold ≤ ~5°).
    let caught = *first_flag
        .get(slow)
        .unwrap_or_else(|| panic!("{slow} never flagged: {rep:?}"));
    assert!(
        caught > slow_start_day && caught <= slow_start_day + 35,
        "{slow} started migrating on day {slow_start_day}, flagged on day {caught}"
    );
    // The stable ones never.
    for n in &names {
        if n != slow && n != jump {
            assert!(
                !first_flag.contains_key(n),
                "{n} is stable but was flagged on day {:?}",
                first_flag[n]
            );
        }
    }
    assert_eq!(state_of(&rep, jump), pb::DriftState::Drifted);
    assert_eq!(state_of(&rep, slow), pb::DriftState::Drifted);

    // The advice names the moved modules.
    let advice = c
        .drift
        .get_recalibration_advice(pb::GetRecalibrationAdviceRequest {
            recipient: r.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(advice.recommended, "{advice:?}");
    assert!(
        advice.reason.contains(slow.as_str()) && advice.reason.contains(jump.as_str()),
        "{}",
        advice.reason
    );
    assert_ne!(advice.action(), pb::RecalibrationAction::None);
    assert!(advice.interim_reweight_possible, "{advice:?}");

    // Fuse says so when it opens.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
            recipient: r.name.clone(),
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let mut fused = c
        .fuse
        .fuse(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let opened = match fused.message().await.unwrap().unwrap().msg {
        Some(pb::fuse_response::Msg::Opened(o)) => o,
        other => panic!("expected opened, got {other:?}"),
    };
    drop(tx);
    let mut flagged = opened.drifted_sensors.clone();
    flagged.sort();
    let mut expected = vec![slow.clone(), jump.clone()];
    expected.sort();
    assert_eq!(flagged, expected, "{opened:?}");
    assert!(!opened.drift_warning.is_empty());

    // Re-weighted without the flagged sensors: better than the stale
    // version on today's truth (a mocap session on the last day).
    let job = c
        .drift
        .reweight_calibration(pb::ReweightCalibrationRequest {
            name: v1.clone(),
            exclude_sensors: expected.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let v2 = succeeded_version(&mut c, &job.name).await;
    let late = sim.mocap_session(lt.days).unwrap();
    let late = upload_at(
        &mut c,
        &r.name,
        pb::SessionKind::Mocap,
        &late,
        day_time(t0, lt.days),
    )
    .await;
    let stale = rmse(&evaluate(&mut c, &v1, &late.name).await);
    let reweighted = rmse(&evaluate(&mut c, &v2, &late.name).await);
    assert!(
        reweighted < stale,
        "re-weighted {reweighted:.2}° must beat stale {stale:.2}° on day {}",
        lt.days
    );
    let v2_cal = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest { name: v2.clone() })
        .await
        .unwrap()
        .into_inner();
    let spec = v2_cal.spec.unwrap();
    assert_eq!(spec.reweighted_from_version, 1);
    assert_eq!(spec.excluded_sensors, expected);

    // Comparison: the two versions share rotations; weights moved off the
    // excluded sensors; cross-evaluation is a number.
    let cmp = c
        .drift
        .compare_calibrations(pb::CompareCalibrationsRequest {
            a: v1.clone(),
            b: v2.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    for s in &cmp.sensors {
        if s.in_both {
            assert!(s.rotation_change_deg < 1e-6, "{s:?}");
        }
    }
    assert!(cmp.cross_evaluation.is_some(), "{cmp:?}");

    // The app asks for recalibration; a goniometer session answers it and
    // starts the job by itself.
    let q = c
        .drift
        .request_recalibration(pb::RequestRecalibrationRequest {
            recipient: r.name.clone(),
            reason: advice.reason.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(q.state(), pb::RecalibrationRequestState::Open);
    let again = c
        .drift
        .request_recalibration(pb::RequestRecalibrationRequest {
            recipient: r.name.clone(),
            reason: "twice".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(again.code(), tonic::Code::AlreadyExists, "{again:?}");
    let gonio = sim.goniometer_session(lt.days).unwrap();
    upload_at(
        &mut c,
        &r.name,
        pb::SessionKind::Goniometer,
        &gonio,
        day_time(t0, lt.days),
    )
    .await;
    let listed = c
        .drift
        .list_recalibration_requests(pb::ListRecalibrationRequestsRequest {
            parent: r.name.clone(),
            open_only: true,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.requests.len(), 1);
    let q = &listed.requests[0];
    assert!(
        !q.job.is_empty(),
        "the goniometer upload started a job: {q:?}"
    );
    let v3 = succeeded_version(&mut c, &q.job).await;

    // Before activation: the review compares it with the active version on
    // the same recent still windows.
    let review = c
        .drift
        .review_calibration(pb::ReviewCalibrationRequest { name: v3.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(review.active, v1);
    assert!(review.still_windows > 0, "{review:?}");
    assert!(
        review.candidate_consistency_deg < review.active_consistency_deg,
        "the fresh goniometer fit agrees better in still periods: {review:?}"
    );
    assert_eq!(review.verdict(), pb::ReviewVerdict::Better, "{review:?}");

    let resolved = c
        .drift
        .resolve_recalibration_request(pb::ResolveRecalibrationRequestRequest {
            name: q.name.clone(),
            resolution: "reviewed, activated".into(),
            activate: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resolved.state(), pb::RecalibrationRequestState::Resolved);
    assert_eq!(resolved.calibration, v3);

    // History: oldest first, v1's active period closed by v3's activation.
    let h = c
        .drift
        .list_calibration_history(pb::ListCalibrationHistoryRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let versions: Vec<i64> = h.entries.iter().map(|e| e.version).collect();
    assert_eq!(versions, vec![1, 2, 3]);
    assert_eq!(h.entries[0].active_periods.len(), 1);
    assert!(h.entries[0].active_periods[0].end_time.is_some());
    assert!(h.entries[2].active);
    assert!(h.entries[2].active_periods[0].end_time.is_none());
    assert_eq!(h.entries[1].reweighted_from_version, 1);

    server.stop().await;
}

/// Streams `session` through Fuse (optionally recording) and returns what
/// the stream said when it opened and the recorded session, if any.
async fn fuse_through(
    c: &mut Clients,
    recipient: &str,
    session: &Session,
    record: bool,
) -> (pb::FuseOpened, Option<String>) {
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    tx.send(pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
            recipient: recipient.into(),
            record,
            sample_rate_hz: 100.0,
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let mut inbound = c
        .fuse
        .fuse(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let frames: Vec<pb::FuseFrame> = (0..session.len())
        .map(|i| pb::FuseFrame {
            t: session.t(i),
            accel: session
                .frame_readings(i)
                .iter()
                .flat_map(|v| [v.x, v.y, v.z])
                .collect(),
        })
        .collect();
    let sender = tokio::spawn(async move {
        for chunk in frames.chunks(500) {
            tx.send(pb::FuseRequest {
                msg: Some(pb::fuse_request::Msg::Batch(pb::FuseBatch {
                    frames: chunk.to_vec(),
                })),
            })
            .await
            .unwrap();
        }
    });
    let mut opened = None;
    let mut recorded = None;
    let mut fused = 0;
    while let Some(m) = inbound.message().await.expect("stream healthy") {
        match m.msg {
            Some(pb::fuse_response::Msg::Opened(o)) => opened = Some(o),
            Some(pb::fuse_response::Msg::Batch(b)) => fused += b.frames.len(),
            Some(pb::fuse_response::Msg::RecordedSession(s)) => recorded = Some(s),
            None => {}
        }
    }
    sender.await.unwrap();
    assert_eq!(fused, session.len());
    (opened.expect("opened first"), recorded)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fuse_streams_feed_the_monitor_with_or_without_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("fuse.db")).await;
    let mut c = server.clients().await;
    let sim = LongTermSim::new(LongTermConfig::default()).unwrap();
    let r = create_recipient(&mut c, "FUSE1", &sim.body.sensor_names()).await;
    let s0 = upload(
        &mut c,
        &r.name,
        pb::SessionKind::Mocap,
        &sim.initial_session().unwrap(),
    )
    .await
    .unwrap();
    let job = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: s0.name.clone(),
                training_trials: "0-2".into(),
                method: pb::CalibrationMethod::Mocap as i32,
                solver: pb::Solver::Exact as i32,
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let v1 = succeeded_version(&mut c, &job.name).await;
    activate(&mut c, &v1).await;
    assert_eq!(report(&mut c, &r.name).await.recordings, 0);

    // Not recorded: the summary alone is kept.
    let (opened, recorded) =
        fuse_through(&mut c, &r.name, &sim.wear_session(1).unwrap(), false).await;
    assert!(opened.drifted_sensors.is_empty(), "{opened:?}");
    assert!(recorded.is_none());
    let rep = report(&mut c, &r.name).await;
    assert_eq!(rep.recordings, 1, "{rep:?}");
    assert!(rep.still_windows > 0, "{rep:?}");

    // Recorded: a wear session and its summary, committed together.
    let (_, recorded) = fuse_through(&mut c, &r.name, &sim.wear_session(2).unwrap(), true).await;
    let recorded = recorded.expect("the stream recorded a session");
    let stored = c
        .sessions
        .get_session(pb::GetSessionRequest { name: recorded })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stored.kind(), pb::SessionKind::Wear);
    let rep = report(&mut c, &r.name).await;
    assert_eq!(rep.recordings, 2, "{rep:?}");
    for s in &rep.sensors {
        assert_eq!(s.points.len(), 2, "one point per recording: {s:?}");
    }
    server.stop().await;
}

/// `session` with every reference shifted by an operator bias, degrees.
fn biased(session: &Session, pitch: f64, roll: f64) -> Session {
    let frames = (0..session.len())
        .map(|i| {
            let mut f = session.raw_frame(i);
            f.ref_pitch = f.ref_pitch.map(|p| p + pitch);
            f.ref_roll = f.ref_roll.map(|r| r + roll);
            f
        })
        .collect();
    Session::new(session.sensors().to_vec(), frames).unwrap()
}

/// Only one module moved: a home goniometer fit (whose operator leaned
/// every reference by a few degrees) is taken for that module alone, the
/// lab's rotations kept for the rest. The merged version beats the stale
/// one on a late mocap session, and its stable rotations are the lab's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refitting_only_the_moved_sensor_keeps_the_rest_of_the_active_version() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start_with(Config::for_database(dir.path().join("merge.db"))).await;
    let mut c = server.clients().await;

    let lt = LongTermConfig::default();
    let jump = lt.migrations[1];
    let sim = LongTermSim::new(LongTermConfig {
        migrations: vec![jump],
        ..lt
    })
    .expect("valid scenario");
    let moved = sim.body.sensors[jump.sensor].name.clone();
    let names = sim.body.sensor_names();
    let r = create_recipient(&mut c, "MERGE1", &names).await;
    let t0 = SystemTime::now();

    // Day 0: the lab calibration, activated.
    let s0 = upload_at(
        &mut c,
        &r.name,
        pb::SessionKind::Mocap,
        &sim.initial_session().unwrap(),
        day_time(t0, 0),
    )
    .await;
    let fit =
        |session: &str, method: pb::CalibrationMethod, trials: &str| pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: session.into(),
                training_trials: trials.into(),
                method: method as i32,
                ..Default::default()
            }),
        };
    let job = c
        .calibrations
        .start_calibration(fit(&s0.name, pb::CalibrationMethod::Mocap, "0-2"))
        .await
        .unwrap()
        .into_inner();
    let v1 = succeeded_version(&mut c, &job.name).await;
    activate(&mut c, &v1).await;

    // Day 60, after the jump: a biased home goniometer session and its fit.
    let gonio = biased(&sim.goniometer_session(60).unwrap(), 4.0, -3.0);
    let g = upload_at(
        &mut c,
        &r.name,
        pb::SessionKind::Goniometer,
        &gonio,
        day_time(t0, 60),
    )
    .await;
    let job = c
        .calibrations
        .start_calibration(fit(&g.name, pb::CalibrationMethod::Goniometer, ""))
        .await
        .unwrap()
        .into_inner();
    let v2 = succeeded_version(&mut c, &job.name).await;

    // Bad requests name the field.
    for (req, field) in [
        (
            pb::RefitMovedSensorsRequest {
                candidate: String::new(),
                ..Default::default()
            },
            "candidate",
        ),
        (
            pb::RefitMovedSensorsRequest {
                candidate: v2.clone(),
                sensors: vec!["nope".into()],
                ..Default::default()
            },
            "sensors[0]",
        ),
        (
            pb::RefitMovedSensorsRequest {
                candidate: v2.clone(),
                sensors: vec![moved.clone(), moved.clone()],
                ..Default::default()
            },
            "sensors[0]",
        ),
        (
            pb::RefitMovedSensorsRequest {
                candidate: v2.clone(),
                base: v2.clone(),
                sensors: vec![moved.clone()],
            },
            "base",
        ),
    ] {
        let e = c.drift.refit_moved_sensors(req).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(e.message().starts_with(field), "{field}: {e:?}");
    }

    // Take only the moved sensor from the goniometer fit (base: the active).
    let job = c
        .drift
        .refit_moved_sensors(pb::RefitMovedSensorsRequest {
            candidate: v2.clone(),
            base: String::new(),
            sensors: vec![moved.clone()],
        })
        .await
        .unwrap()
        .into_inner();
    let v3 = succeeded_version(&mut c, &job.name).await;
    let spec = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest { name: v3.clone() })
        .await
        .unwrap()
        .into_inner()
        .spec
        .unwrap();
    assert_eq!(
        (
            spec.merged_base_version,
            spec.merged_candidate_version,
            spec.merged_sensors.clone()
        ),
        (1, 2, vec![moved.clone()])
    );
    assert_eq!(spec.training_session, g.name);
    assert_eq!(spec.method(), pb::CalibrationMethod::Goniometer);
    assert_eq!(spec.reweighted_from_version, 0);

    // The stable rotations are the base's exactly; the moved one is new.
    let cmp = c
        .drift
        .compare_calibrations(pb::CompareCalibrationsRequest {
            a: v1.clone(),
            b: v3.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cmp.sensors.len(), names.len());
    for s in &cmp.sensors {
        assert!(s.in_both, "{s:?}");
        if s.sensor == moved {
            assert!(s.rotation_change_deg > 3.0, "{s:?}");
        } else {
            assert_eq!(s.rotation_change_deg, 0.0, "{s:?}");
        }
    }

    // Day 90's truth: better than the stale lab version.
    let late = upload_at(
        &mut c,
        &r.name,
        pb::SessionKind::Mocap,
        &sim.mocap_session(90).unwrap(),
        day_time(t0, 90),
    )
    .await;
    let stale = rmse(&evaluate(&mut c, &v1, &late.name).await);
    let candidate = rmse(&evaluate(&mut c, &v2, &late.name).await);
    let merged = rmse(&evaluate(&mut c, &v3, &late.name).await);
    eprintln!("day 90: stale {stale:.2}°, goniometer {candidate:.2}°, merged {merged:.2}°");
    assert!(
        merged < stale,
        "merged {merged:.2}° must beat stale {stale:.2}°"
    );

    let h = c
        .drift
        .list_calibration_history(pb::ListCalibrationHistoryRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let e = &h.entries[2];
    assert_eq!((e.merged_base_version, e.merged_candidate_version), (1, 2));
    assert_eq!(e.merged_sensors, vec![moved]);
    server.stop().await;
}
