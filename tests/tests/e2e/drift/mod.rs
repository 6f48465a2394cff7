//! Longitudinal drift end to end. [`monitor`]: three months of a simulated
//! recipient's daily wear through the real server, with one module
//! migrating slowly, one jumping and the rest staying put; the monitor must
//! flag the moving ones soon after they move and never the stable ones; the
//! advice must say why; a re-weighted version must beat the stale one on the
//! truth; a goniometer session answering a recalibration request must start
//! its calibration; the review must compare it with the active version; Fuse
//! streams feed the monitor too. [`merge`]: refitting only the moved module.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_proto::v1 as pb;

mod merge;
mod monitor;

/// The simulated months start now and lie ahead (the monitor reads only
/// wear recorded after the version it judges, made today), so these servers
/// accept recording times up to 200 days ahead instead of 5 minutes.
const REPLAY_SKEW_SECONDS: u64 = 200 * 86_400;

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

/// The lab's exact fit on trials 0-2 of `session` (scored on 3-5 when
/// `scored`), activated; the version's name.
async fn lab_version(c: &mut Clients, recipient: &str, session: &str, scored: bool) -> String {
    let test = |s: &str| if scored { s.to_string() } else { String::new() };
    let spec = pb::CalibrationSpec {
        training_session: session.into(),
        training_trials: "0-2".into(),
        test_session: test(session),
        test_trials: test("3-5"),
        method: pb::CalibrationMethod::Mocap as i32,
        solver: pb::Solver::Exact as i32,
        ..Default::default()
    };
    let job = start_calibration(c, recipient, spec).await;
    let v1 = succeeded_version(c, &job.name).await;
    activate(c, &v1, "lab").await;
    v1
}

/// The spec a version was made from.
async fn spec_of(c: &mut Clients, version: &str) -> pb::CalibrationSpec {
    c.calibrations
        .get_calibration(pb::GetCalibrationRequest {
            name: version.into(),
        })
        .await
        .expect("version found")
        .into_inner()
        .spec
        .expect("a version has its spec")
}

async fn compare(c: &mut Clients, a: &str, b: &str) -> pb::CalibrationComparison {
    c.drift
        .compare_calibrations(pb::CompareCalibrationsRequest {
            a: a.into(),
            b: b.into(),
        })
        .await
        .expect("comparison")
        .into_inner()
}

async fn history(c: &mut Clients, recipient: &str) -> pb::ListCalibrationHistoryResponse {
    c.drift
        .list_calibration_history(pb::ListCalibrationHistoryRequest {
            parent: recipient.into(),
            ..Default::default()
        })
        .await
        .expect("history")
        .into_inner()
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
