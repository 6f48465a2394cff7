//! The drift monitor on months of wear, and on Fuse streams.

use std::time::SystemTime;

use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

use super::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn months_of_wear_flag_the_moving_modules_and_only_them() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::for_database(dir.path().join("drift.db"));
    config.wear_retention_days = 0;
    config.max_recording_skew_seconds = REPLAY_SKEW_SECONDS;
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
    let v1 = lab_version(&mut c, &r.name, &s0.name, true).await;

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
        // While nothing moves, the next check recedes as quiet evidence
        // accrues: about twice the span watched, at least 14 days.
        if day == 10 || day == 16 {
            let a = advice(&mut c, &r.name).await;
            assert!(!a.recommended, "{a:?}");
            assert!(a.affected_since.is_none() && a.affected.is_empty(), "{a:?}");
            let due = secs(a.next_check_due.as_ref().unwrap());
            let expected = secs(&day_time(t0, 2 * day));
            assert!((due - expected).abs() < 3_600, "day {day}: {a:?}");
            assert!(a.next_check_reason.contains("no change"), "{a:?}");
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
    let advice = advice(&mut c, &r.name).await;
    assert!(advice.recommended, "{advice:?}");
    assert!(
        advice.reason.contains(slow.as_str()) && advice.reason.contains(jump.as_str()),
        "{}",
        advice.reason
    );
    assert_ne!(advice.action(), pb::RecalibrationAction::None);
    assert!(advice.interim_reweight_possible, "{advice:?}");
    // Since when: the slow module's last agreeing recording, after it started
    // moving's eve and before the jump; every wear session after it is
    // named, oldest first, and the check is due now.
    let since = secs(advice.affected_since.as_ref().expect("affected since"));
    assert!(
        since >= secs(&day_time(t0, slow_start_day - 1)) && since < secs(&day_time(t0, jump_day)),
        "{advice:?}"
    );
    let after: Vec<u32> = (1..=lt.days)
        .filter(|&d| secs(&day_time(t0, d)) > since)
        .collect();
    assert_eq!(advice.affected_total as usize, after.len(), "{advice:?}");
    let listed: Vec<i64> = advice
        .affected
        .iter()
        .map(|a| secs(a.time.as_ref().unwrap()))
        .collect();
    let expected: Vec<i64> = after.iter().map(|&d| secs(&day_time(t0, d))).collect();
    assert_eq!(listed, expected);
    for a in &advice.affected {
        assert_eq!(a.kind(), pb::SessionKind::Wear, "{a:?}");
        assert!(a.session.starts_with(&r.name) && !a.streamed, "{a:?}");
    }
    assert!(
        advice.next_check_reason.starts_with("due now"),
        "{advice:?}"
    );
    assert!(secs(advice.next_check_due.as_ref().unwrap()) <= secs(&day_time(t0, lt.days)));
    let s = rep.sensors.iter().find(|s| &s.sensor == jump).unwrap();
    let (agreed, onset, confirmed) = (
        secs(s.last_agreed.as_ref().unwrap()),
        secs(s.since.as_ref().unwrap()),
        secs(s.flagged.as_ref().unwrap()),
    );
    assert!(agreed < onset && onset <= confirmed, "{s:?}");
    assert!(onset >= secs(&day_time(t0, jump_day)), "{s:?}");

    // Fuse says so when it opens.
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        ..Default::default()
    };
    let (tx, mut fused) = open_fuse(&mut c.fuse, open, None, 4).await.unwrap();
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
            ..Default::default()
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
    let spec = spec_of(&mut c, &v2).await;
    assert_eq!(spec.reweighted_from_version, 1);
    assert_eq!(spec.excluded_sensors, expected);

    // Comparison: the two versions share rotations; weights moved off the
    // excluded sensors; cross-evaluation is a number.
    let cmp = compare(&mut c, &v1, &v2).await;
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
            ..Default::default()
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
            ..Default::default()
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
    // Unasked, it leaned on the newest motion-capture fit (v1: the
    // re-weighted v2 is not a fit of its own), and the two modules that
    // moved (12° and 10°) leaned on nothing.
    let used = c
        .calibrations
        .get_calibration(pb::GetCalibrationRequest { name: v3.clone() })
        .await
        .unwrap()
        .into_inner()
        .own_prior
        .expect("a goniometer version says what it leaned on");
    assert_eq!((used.calibration.as_str(), used.version), (v1.as_str(), 1));
    for moved in [slow, jump] {
        let s = used.sensors.iter().find(|s| &s.name == moved).unwrap();
        assert!(
            !s.leaned && s.rotation_change_deg.unwrap() > 3.0,
            "{moved}: {used:?}"
        );
    }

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
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resolved.state(), pb::RecalibrationRequestState::Resolved);
    assert_eq!(resolved.calibration, v3);

    // History: oldest first, v1's active period closed by v3's activation.
    let h = history(&mut c, &r.name).await;
    let versions: Vec<i64> = h.entries.iter().map(|e| e.version).collect();
    assert_eq!(versions, vec![1, 2, 3]);
    assert_eq!(h.entries[0].active_periods.len(), 1);
    assert!(h.entries[0].active_periods[0].end_time.is_some());
    assert!(h.entries[2].active);
    assert!(h.entries[2].active_periods[0].end_time.is_none());
    assert_eq!(h.entries[1].reweighted_from_version, 1);

    server.stop().await;
}

fn secs(t: &prost_types::Timestamp) -> i64 {
    t.seconds
}

async fn advice(c: &mut Clients, recipient: &str) -> pb::RecalibrationAdvice {
    c.drift
        .get_recalibration_advice(pb::GetRecalibrationAdviceRequest {
            recipient: recipient.to_string(),
        })
        .await
        .unwrap()
        .into_inner()
}

/// Streams `session` through Fuse (optionally recording) and returns what
/// the stream said when it opened and the recorded session, if any.
async fn fuse_through(
    c: &mut Clients,
    recipient: &str,
    session: &Session,
    record: bool,
) -> (pb::FuseOpened, Option<String>) {
    let open = pb::FuseOpen {
        recipient: recipient.into(),
        record,
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let (tx, mut inbound) = open_fuse(&mut c.fuse, open, None, 8).await.unwrap();
    let frames = fuse_frames(session, 0..session.len());
    let sender = tokio::spawn(async move {
        for chunk in frames.chunks(500) {
            tx.send(fuse_batch(chunk.to_vec())).await.unwrap();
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
    lab_version(&mut c, &r.name, &s0.name, false).await;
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
