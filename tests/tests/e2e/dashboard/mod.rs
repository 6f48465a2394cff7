//! The clinic dashboard (issue 13): [`api`] checks every JSON endpoint's
//! statuses, scope and bad input against a real server, as the gRPC access
//! matrix does; [`browser`] drives the real page in headless Chromium
//! against a simulated 90-day recipient and a second clinic.
//!
//! Both share [`World`]: two clinics with a clinician each; in the first a
//! recipient calibrated in the lab on day 0 (version 1, active) followed by
//! `days` of simulated daily wear with two modules moving (the long-term
//! simulator's default scenario), then re-weighted without the module that
//! jumped (version 2, not active); a second recipient there with no version;
//! and one recipient in the other clinic.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::Value;
use trunkcal_e2e::*;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim};
use trunkcal_proto::v1 as pb;

mod api;
mod browser;

pub(super) struct World {
    pub(super) server: TestServer,
    pub(super) c: Clients,
    pub(super) admin: String,
    /// The first clinic's clinician, and the second's.
    pub(super) north: String,
    pub(super) south: String,
    pub(super) device: String,
    /// In the first clinic: the drifting recipient, and one without versions.
    pub(super) drifting: pb::Recipient,
    pub(super) fresh: pb::Recipient,
    /// In the second clinic.
    pub(super) southern: pb::Recipient,
    /// The sensor that jumped (flagged drifted by the end).
    pub(super) jumped: String,
    /// The open recalibration request on the drifting recipient.
    pub(super) request: String,
    /// The scenario and its day 0, for sessions added later.
    lt: LongTermConfig,
    t0: SystemTime,
}

fn at(t0: SystemTime, day: u32) -> prost_types::Timestamp {
    let d = (t0 + Duration::from_secs(u64::from(day) * 86_400))
        .duration_since(UNIX_EPOCH)
        .unwrap();
    prost_types::Timestamp {
        seconds: d.as_secs() as i64,
        nanos: d.subsec_nanos() as i32,
    }
}

async fn clinic(c: &mut Clients, admin: &str, name: &str) -> String {
    let m = pb::CreateClinicRequest {
        clinic: Some(pb::Clinic {
            display_name: name.into(),
            ..Default::default()
        }),
    };
    c.admin
        .create_clinic(req(m, Some(admin)))
        .await
        .expect("clinic created")
        .into_inner()
        .name
}

async fn recipient(
    c: &mut Clients,
    token: &str,
    code: &str,
    name: &str,
    sensors: &[String],
) -> pb::Recipient {
    let m = pb::CreateRecipientRequest {
        recipient: Some(pb::Recipient {
            external_code: code.into(),
            display_name: name.into(),
            sensors: sensors
                .iter()
                .map(|s| pb::Sensor {
                    name: s.clone(),
                    site: String::new(),
                })
                .collect(),
            ..Default::default()
        }),
        ..Default::default()
    };
    c.recipients
        .create_recipient(req(m, Some(token)))
        .await
        .expect("recipient created")
        .into_inner()
}

async fn upload_at(
    c: &mut Clients,
    token: &str,
    r: &str,
    kind: pb::SessionKind,
    s: &Session,
    when: prost_types::Timestamp,
) -> pb::Session {
    let mut h = header(r, kind, s);
    h.recorded_at = Some(when);
    let msgs = upload_messages(h, frames_pb(s), 4096);
    c.sessions
        .upload_session(req(tokio_stream::iter(msgs), Some(token)))
        .await
        .expect("upload accepted")
        .into_inner()
}

/// Waits for a job to succeed; the version it made.
async fn made(c: &mut Clients, token: &str, job: &str) -> String {
    let done = wait_until(Duration::from_secs(120), "the job finishes", async || {
        let m = pb::GetJobRequest { name: job.into() };
        let j = c
            .jobs
            .get_job(req(m, Some(token)))
            .await
            .expect("job")
            .into_inner();
        if j.done { Ok(j) } else { Err(j.state) }
    })
    .await;
    assert_eq!(done.state(), pb::JobState::Succeeded, "{done:?}");
    done.calibration
}

impl World {
    pub(super) async fn build(days: u32) -> World {
        let server = TestServer::setup()
            .auth()
            .config(|c| {
                // The simulated days lie ahead of the server's clock.
                c.max_recording_skew_seconds = 200 * 86_400;
                c.wear_retention_days = 0;
            })
            .start()
            .await;
        let mut c = server.clients().await;
        let admin = server.admin_token().await;
        let north_clinic = clinic(&mut c, &admin, "North clinic").await;
        let south_clinic = clinic(&mut c, &admin, "South clinic").await;
        let north = server.mint_token(TokenFor::Clinician(&north_clinic)).await;
        let south = server.mint_token(TokenFor::Clinician(&south_clinic)).await;

        let lt = LongTermConfig {
            days,
            ..LongTermConfig::default()
        };
        let sim = LongTermSim::new(lt.clone()).expect("valid scenario");
        let names = sim.body.sensor_names();
        let jumped = sim.body.sensors[lt.migrations[1].sensor].name.clone();
        let drifting = recipient(&mut c, &north, "N-0001", "Ana Example", &names).await;
        let fresh = recipient(&mut c, &north, "N-0002", "Ben Example", &names).await;
        let southern = recipient(&mut c, &south, "S-0001", "Cy Example", &names).await;
        let device = server.mint_token(TokenFor::Device(&drifting.name)).await;

        let t0 = SystemTime::now();
        let lab = sim.initial_session().expect("the lab session");
        let s0 = upload_at(
            &mut c,
            &north,
            &drifting.name,
            pb::SessionKind::Mocap,
            &lab,
            at(t0, 0),
        )
        .await;
        let spec = pb::CalibrationSpec {
            training_session: s0.name.clone(),
            training_trials: "0-2".into(),
            test_session: s0.name.clone(),
            test_trials: "3-5".into(),
            method: pb::CalibrationMethod::Mocap as i32,
            solver: pb::Solver::Exact as i32,
            ..Default::default()
        };
        let m = pb::StartCalibrationRequest {
            parent: drifting.name.clone(),
            spec: Some(spec),
            ..Default::default()
        };
        let job = c
            .calibrations
            .start_calibration(req(m, Some(&north)))
            .await
            .expect("fit starts");
        let v1 = made(&mut c, &north, &job.into_inner().name).await;
        let m = pb::ActivateCalibrationRequest {
            name: v1.clone(),
            actor: "lab".into(),
            ..Default::default()
        };
        c.calibrations
            .activate_calibration(req(m, Some(&north)))
            .await
            .expect("v1 activated");
        for day in 1..=days {
            let wear = sim.wear_session(day).expect("a wear day");
            upload_at(
                &mut c,
                &device,
                &drifting.name,
                pb::SessionKind::Wear,
                &wear,
                at(t0, day),
            )
            .await;
        }
        let m = pb::ReweightCalibrationRequest {
            name: v1,
            exclude_sensors: vec![jumped.clone()],
            ..Default::default()
        };
        let job = c
            .drift
            .reweight_calibration(req(m, Some(&north)))
            .await
            .expect("re-weighting starts");
        made(&mut c, &north, &job.into_inner().name).await;
        let m = pb::RequestRecalibrationRequest {
            recipient: drifting.name.clone(),
            reason: "the phone app saw the module move".into(),
            ..Default::default()
        };
        let request = c
            .drift
            .request_recalibration(req(m, Some(&device)))
            .await
            .expect("request opened")
            .into_inner()
            .name;
        World {
            server,
            c,
            admin,
            north,
            south,
            device,
            drifting,
            fresh,
            southern,
            jumped,
            request,
            lt,
            t0,
        }
    }

    /// The drifting recipient's follow-up goniometer session on the last
    /// day, fitted with `lean_on` unset (the default: the newest
    /// motion-capture version); the version it made. Upload it once the
    /// recalibration request is resolved, or the upload answers it.
    pub(super) async fn follow_up_goniometer(&mut self) -> String {
        let sim = LongTermSim::new(self.lt.clone()).expect("valid scenario");
        let day = self.lt.days;
        let gonio = sim.goniometer_session(day).expect("a goniometer day");
        let (c, north, r) = (&mut self.c, &self.north, &self.drifting.name);
        let s = upload_at(
            c,
            north,
            r,
            pb::SessionKind::Goniometer,
            &gonio,
            at(self.t0, day),
        )
        .await;
        let m = pb::StartCalibrationRequest {
            parent: r.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: s.name,
                method: pb::CalibrationMethod::Goniometer as i32,
                ..Default::default()
            }),
            ..Default::default()
        };
        let job = c
            .calibrations
            .start_calibration(req(m, Some(north)))
            .await
            .expect("the follow-up fit starts");
        made(c, north, &job.into_inner().name).await
    }

    /// The id in a resource name's last segment (`recipients/{id}` → id).
    pub(super) fn id(name: &str) -> &str {
        name.rsplit('/').next().unwrap_or(name)
    }

    /// A JSON API call with `token`.
    pub(super) async fn api(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<&Value>,
    ) -> HttpReply {
        let auth = token.map(|t| format!("Bearer {t}"));
        let mut headers = vec![];
        if let Some(a) = &auth {
            headers.push(("Authorization", a.as_str()));
        }
        let body = body.map(|b| b.to_string());
        if body.is_some() {
            headers.push(("Content-Type", "application/json"));
        }
        http(
            self.server.addr,
            method,
            path,
            &headers,
            body.as_deref().map(str::as_bytes),
        )
        .await
        .expect("the server answers HTTP")
    }

    /// The recipient as gRPC reports it.
    pub(super) async fn grpc_recipient(&mut self, name: &str) -> pb::Recipient {
        let m = pb::GetRecipientRequest { name: name.into() };
        self.c
            .recipients
            .get_recipient(req(m, Some(&self.admin)))
            .await
            .expect("recipient")
            .into_inner()
    }
}
