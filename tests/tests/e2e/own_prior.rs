//! A goniometer calibration leaning on the recipient's own motion-capture
//! version (`CalibrationSpec.lean_on`, docs/accuracy.md section 7): by
//! default, opted out, refused before queueing. Runs inside
//! `calibrations::lab_and_clinic_calibrations_end_to_end`, on its recipient
//! and its two versions, so no fit is repeated for it.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::calibration::{Calibration, CalibrationOptions, Method, OwnPrior, calibrate};
use trunkcal_engine::fusion::FusionKind;
use trunkcal_engine::simulate::SimulatedRecipient;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::calibration_spec::LeanOn;

use crate::support::*;

fn gonio_spec(session: &str, lean_on: Option<LeanOn>) -> pb::CalibrationSpec {
    pb::CalibrationSpec {
        training_session: session.into(),
        method: pb::CalibrationMethod::Goniometer as i32,
        lean_on,
        ..Default::default()
    }
}

async fn get(c: &mut Clients, name: &str) -> pb::Calibration {
    c.calibrations
        .get_calibration(pb::GetCalibrationRequest { name: name.into() })
        .await
        .expect("calibration read")
        .into_inner()
}

/// `recipient` has mocap version 1 (`v1`, trials 0-4 of `sim.mocap`) and
/// goniometer version 2 (`v2`, `gonio_session`, queued with lean_on unset).
pub(crate) async fn goniometer_versions_lean_on_the_mocap_one(
    c: &mut Clients,
    recipient: &str,
    sim: &SimulatedRecipient,
    v1: &pb::Calibration,
    v2: &str,
    gonio_session: &str,
) {
    // By default version 2 leaned on version 1, every sensor (none moved),
    // and is exactly the engine's fit with that prior.
    let v2 = get(c, v2).await;
    let used = v2.own_prior.clone().expect("a goniometer version says");
    assert_eq!(
        (
            used.calibration.as_str(),
            used.version,
            used.reason.as_str()
        ),
        (v1.name.as_str(), 1, "newest motion-capture version")
    );
    let names: Vec<&str> = used.sensors.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, sim.goniometer.sensors());
    for s in &used.sensors {
        let change = s.rotation_change_deg.expect("v1 has every sensor");
        assert!(s.leaned && change < 3.0, "{s:?}");
    }
    let spec = v2.spec.clone().unwrap();
    assert_eq!((spec.leaned_on_version, spec.lean_on), (1, None));
    let earlier: Calibration = serde_json::from_str(&v1.document_json).unwrap();
    let doc: Calibration = serde_json::from_str(&v2.document_json).unwrap();
    let gonio = |own_prior| CalibrationOptions {
        method: Method::Goniometer,
        own_prior,
        ..CalibrationOptions::default()
    };
    let prior = OwnPrior::from_calibration(&earlier, sim.goniometer.sensors()).unwrap();
    let local = calibrate(&sim.goniometer, &gonio(Some(prior))).unwrap();
    assert_eq!(doc.fusions, local.fusions);
    assert_eq!(doc.own_prior, local.own_prior);
    assert_eq!(v2.default_fusion, pb::Fusion::Gain as i32);

    // Opted out: today's fit, the paper's weighted average (eq. 8), bit for bit.
    let job = start_calibration(
        c,
        recipient,
        gonio_spec(gonio_session, Some(LeanOn::LeanOnNothing(true))),
    )
    .await;
    let job = wait_for_job(c, &job.name).await;
    assert_eq!(job.state, pb::JobState::Succeeded as i32, "{job:?}");
    let v3 = get(c, &job.calibration).await;
    let used = v3.own_prior.clone().expect("an opted-out version says so");
    assert_eq!(
        (
            used.calibration.as_str(),
            used.version,
            used.reason.as_str()
        ),
        ("", 0, "opted out")
    );
    assert!(used.sensors.is_empty());
    let spec = v3.spec.clone().unwrap();
    assert_eq!(
        (spec.leaned_on_version, spec.lean_on),
        (0, Some(LeanOn::LeanOnNothing(true)))
    );
    let doc: Calibration = serde_json::from_str(&v3.document_json).unwrap();
    let today = calibrate(&sim.goniometer, &gonio(None)).unwrap();
    assert_eq!(doc.fusions, today.fusions);
    assert_eq!(doc.sensors, today.sensors);
    assert_eq!(
        (doc.own_prior, doc.fusions.default),
        (None, FusionKind::Weighted)
    );

    // Refused before anything is queued, naming the field and the version.
    let jobs = list_jobs(c, recipient).await.len();
    let other = create_recipient(c, "SCI-OTHER", sim.goniometer.sensors()).await;
    let v = |n: i64| format!("{recipient}/calibrations/{n}");
    let named = |name: String| Some(LeanOn::LeanOnCalibration(name));
    for (spec, code, message) in [
        (
            gonio_spec(gonio_session, named(v(2))),
            Code::FailedPrecondition,
            format!(
                "spec.lean_on_calibration: {} cannot be leaned on: the earlier calibration is a \
                 goniometer calibration; only a motion-capture one shows the gain and lag a \
                 goniometer session lacks",
                v(2)
            ),
        ),
        (
            gonio_spec(gonio_session, named(v(99))),
            Code::NotFound,
            format!("spec.lean_on_calibration: {} not found", v(99)),
        ),
        (
            gonio_spec(
                gonio_session,
                named(format!("{}/calibrations/1", other.name)),
            ),
            Code::InvalidArgument,
            format!(
                "spec.lean_on_calibration: {}/calibrations/1 is not a calibration of {recipient}",
                other.name
            ),
        ),
        (
            gonio_spec(gonio_session, named("calibrations/1".into())),
            Code::InvalidArgument,
            "spec.lean_on_calibration: \"calibrations/1\" is not a calibration name \
             (recipients/{id}/calibrations/{version ≥ 1})"
                .into(),
        ),
        (
            pb::CalibrationSpec {
                lean_on: named(v(1)),
                ..mocap_spec(&sim_session(&v1.spec))
            },
            Code::InvalidArgument,
            "spec.lean_on_calibration: only a goniometer fit leans on an earlier calibration: \
             a motion-capture session shows the soft-tissue gain and lag itself"
                .into(),
        ),
    ] {
        let status = c
            .calibrations
            .start_calibration(pb::StartCalibrationRequest {
                parent: recipient.into(),
                spec: Some(spec),
                ..Default::default()
            })
            .await
            .expect_err("refused");
        assert_eq!((status.code(), status.message()), (code, message.as_str()));
    }
    assert_eq!(
        list_jobs(c, recipient).await.len(),
        jobs,
        "nothing was queued"
    );

    // A recipient with no motion-capture version: today's fit, and why.
    let session = upload(c, &other.name, pb::SessionKind::Goniometer, &sim.goniometer)
        .await
        .unwrap();
    let job = start_calibration(c, &other.name, gonio_spec(&session.name, None)).await;
    let job = wait_for_job(c, &job.name).await;
    let alone = get(c, &job.calibration).await;
    let used = alone.own_prior.expect("a goniometer version says");
    assert_eq!(used.version, 0);
    assert!(
        used.reason
            .starts_with("no motion-capture version with sensors [\"s1\""),
        "{used:?}"
    );
    let doc: Calibration = serde_json::from_str(&alone.document_json).unwrap();
    assert_eq!(doc.fusions, today.fusions);
}

/// The training session a spec names.
fn sim_session(spec: &Option<pb::CalibrationSpec>) -> String {
    spec.as_ref().unwrap().training_session.clone()
}
