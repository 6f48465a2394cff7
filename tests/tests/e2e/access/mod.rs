//! Access control end to end: bearer tokens, the three roles, and the same
//! rule for every RPC. The server runs with authentication on (not
//! `--insecure-local`); the first admin token is made on the database as
//! `trunkcal-server token create` does. [`world`] builds the fixture both
//! areas run against: [`matrix`] calls every RPC as each kind of caller,
//! [`tokens`] follows tokens and recipients through their lives, [`tenants`]
//! checks that one clinic learns nothing of another's codes or row counts.

use trunkcal_e2e::*;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;

mod matrix;
mod tenants;
mod tokens;

/// The fixture every case runs against: two clinics, a recipient in each,
/// a calibrated and activated recipient A with a second, inactive version.
struct World {
    c: Clients,
    admin: String,
    clinician_a: String,
    clinician_b: String,
    device_a: String,
    recipient_a: String,
    session_a: String,
    job_a: String,
    active: String,
    inactive: String,
    clinic_a: String,
}

async fn create_token(
    c: &mut Clients,
    admin: &str,
    r: pb::CreateTokenRequest,
) -> pb::CreateTokenResponse {
    c.admin
        .create_token(req(r, Some(admin)))
        .await
        .expect("admin creates tokens")
        .into_inner()
}

async fn world(server: &TestServer, admin: String) -> World {
    let mut c = server.clients().await;
    let a = Some(admin.as_str());
    let mut clinics = Vec::new();
    for name in ["Clinic A", "Clinic B"] {
        clinics.push(
            c.admin
                .create_clinic(req(
                    pb::CreateClinicRequest {
                        clinic: Some(pb::Clinic {
                            display_name: name.into(),
                            ..Default::default()
                        }),
                    },
                    a,
                ))
                .await
                .unwrap()
                .into_inner()
                .name,
        );
    }
    let sim = simulate(&SimConfig::default()).unwrap();
    let mut recipients = Vec::new();
    for (i, clinic) in clinics.iter().enumerate() {
        let r = c
            .recipients
            .create_recipient(req(
                pb::CreateRecipientRequest {
                    recipient: Some(pb::Recipient {
                        external_code: format!("ACC-{i}"),
                        display_name: format!("Access {i}"),
                        clinic: clinic.clone(),
                        sensors: sim
                            .mocap
                            .sensors()
                            .iter()
                            .map(|s| pb::Sensor {
                                name: s.clone(),
                                site: "trunk".into(),
                            })
                            .collect(),
                        ..Default::default()
                    }),
                    ..Default::default()
                },
                a,
            ))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(&r.clinic, clinic);
        recipients.push(r.name);
    }
    let ra = recipients[0].clone();
    let msgs = upload_messages(
        header(&ra, pb::SessionKind::Mocap, &sim.mocap),
        frames_pb(&sim.mocap),
        4096,
    );
    let s = c
        .sessions
        .upload_session(req(tokio_stream::iter(msgs), a))
        .await
        .unwrap()
        .into_inner();
    let mut versions = Vec::new();
    let mut job_a = String::new();
    for trials in ["0-4", "5-9"] {
        let job = c
            .calibrations
            .start_calibration(req(
                pb::StartCalibrationRequest {
                    parent: ra.clone(),
                    spec: Some(pb::CalibrationSpec {
                        training_session: s.name.clone(),
                        training_trials: trials.into(),
                        method: pb::CalibrationMethod::Mocap as i32,
                        ..Default::default()
                    }),
                    ..Default::default()
                },
                a,
            ))
            .await
            .unwrap()
            .into_inner();
        let mut watch = c
            .jobs
            .watch_job(req(
                pb::WatchJobRequest {
                    name: job.name.clone(),
                },
                a,
            ))
            .await
            .unwrap()
            .into_inner();
        let mut last = None;
        while let Some(j) = watch.message().await.unwrap() {
            last = Some(j);
        }
        let last = last.unwrap();
        assert_eq!(last.state, pb::JobState::Succeeded as i32, "{last:?}");
        versions.push(last.calibration.clone());
        job_a = job.name;
    }
    c.calibrations
        .activate_calibration(req(
            pb::ActivateCalibrationRequest {
                name: versions[0].clone(),
                actor: "setup".into(),
                ..Default::default()
            },
            a,
        ))
        .await
        .unwrap();
    let clinician = |clinic: &str| pb::CreateTokenRequest {
        role: pb::Role::Clinician as i32,
        clinic: clinic.into(),
        label: "clinician".into(),
        ..Default::default()
    };
    let clinician_a = create_token(&mut c, &admin, clinician(&clinics[0]))
        .await
        .secret;
    let clinician_b = create_token(&mut c, &admin, clinician(&clinics[1]))
        .await
        .secret;
    let device_a = create_token(
        &mut c,
        &admin,
        pb::CreateTokenRequest {
            role: pb::Role::Device as i32,
            recipient: ra.clone(),
            label: "phone".into(),
            ..Default::default()
        },
    )
    .await
    .secret;
    World {
        c,
        admin,
        clinician_a,
        clinician_b,
        device_a,
        recipient_a: ra,
        session_a: s.name,
        job_a,
        active: versions[0].clone(),
        inactive: versions[1].clone(),
        clinic_a: clinics[0].clone(),
    }
}
