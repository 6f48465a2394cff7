//! Refitting only the moved module: the rest of the active version is kept.

use std::time::SystemTime;

use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

use super::*;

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
    let server = TestServer::start_with(Config {
        max_recording_skew_seconds: REPLAY_SKEW_SECONDS,
        ..Config::for_database(dir.path().join("merge.db"))
    })
    .await;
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
    let fit = |session: &str, method: pb::CalibrationMethod, trials: &str| pb::CalibrationSpec {
        training_session: session.into(),
        training_trials: trials.into(),
        method: method as i32,
        ..Default::default()
    };
    let spec = fit(&s0.name, pb::CalibrationMethod::Mocap, "0-2");
    let job = start_calibration(&mut c, &r.name, spec).await;
    let v1 = succeeded_version(&mut c, &job.name).await;
    activate(&mut c, &v1, "lab").await;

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
    let spec = fit(&g.name, pb::CalibrationMethod::Goniometer, "");
    let job = start_calibration(&mut c, &r.name, spec).await;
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
                ..Default::default()
            },
            "base",
        ),
    ] {
        let e = c.drift.refit_moved_sensors(req).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(e.message().starts_with(field), "{field}: {e:?}");
    }

    // Take only the moved sensor from the goniometer fit (base: the active),
    // sent twice with one request id as a retry would: one job.
    let refit = pb::RefitMovedSensorsRequest {
        candidate: v2.clone(),
        base: String::new(),
        sensors: vec![moved.clone()],
        request_id: "0e9d8c7b-refit".into(),
    };
    let job = c
        .drift
        .refit_moved_sensors(refit.clone())
        .await
        .unwrap()
        .into_inner();
    let retried = c
        .drift
        .refit_moved_sensors(refit)
        .await
        .unwrap()
        .into_inner();
    assert_eq!(retried.name, job.name, "the retry replays the first job");
    let v3 = succeeded_version(&mut c, &job.name).await;
    let spec = spec_of(&mut c, &v3).await;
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
    let cmp = compare(&mut c, &v1, &v3).await;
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

    let h = history(&mut c, &r.name).await;
    let e = &h.entries[2];
    assert_eq!((e.merged_base_version, e.merged_candidate_version), (1, 2));
    assert_eq!(e.merged_sensors, vec![moved]);
    server.stop().await;
}
