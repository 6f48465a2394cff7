//! Every RPC once as each kind of caller (none, forged, another clinic's
//! clinician, the recipient's device, its clinic's clinician, an admin),
//! each answer checked against one rule per caller.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;
use trunkcal_server::store::Database;

use super::{World, world};
use crate::support::code;

/// Every RPC once, as `token`, against recipient A's resources; the codes in order.
async fn every_rpc(w: &World, token: Option<&str>) -> Vec<(&'static str, Code)> {
    let mut c = w.c.clone();
    let sim = simulate(&SimConfig::default()).unwrap();
    let mut out = Vec::new();
    let ra = w.recipient_a.clone();
    out.push((
        "CreateRecipient",
        code(
            c.recipients
                .create_recipient(req(
                    pb::CreateRecipientRequest {
                        recipient: Some(pb::Recipient {
                            external_code: format!("NEW-{}", token.map_or("none", |t| &t[5..15])),
                            display_name: "new".into(),
                            clinic: w.clinic_a.clone(),
                            sensors: vec![pb::Sensor {
                                name: "s1".into(),
                                site: "x".into(),
                            }],
                            ..Default::default()
                        }),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "GetRecipient",
        code(
            c.recipients
                .get_recipient(req(pb::GetRecipientRequest { name: ra.clone() }, token))
                .await,
        ),
    ));
    out.push((
        "ListRecipients",
        code(
            c.recipients
                .list_recipients(req(pb::ListRecipientsRequest::default(), token))
                .await,
        ),
    ));
    out.push((
        "UpdateRecipient",
        code(
            c.recipients
                .update_recipient(req(
                    pb::UpdateRecipientRequest {
                        recipient: Some(pb::Recipient {
                            name: ra.clone(),
                            notes: "updated".into(),
                            ..Default::default()
                        }),
                        update_mask: Some(prost_types::FieldMask {
                            paths: vec!["notes".into()],
                        }),
                    },
                    token,
                ))
                .await,
        ),
    ));
    let short = sim.goniometer.clone();
    for (rpc, kind) in [
        ("UploadSession(wear)", pb::SessionKind::Wear),
        ("UploadSession(goniometer)", pb::SessionKind::Goniometer),
        ("UploadSession(mocap)", pb::SessionKind::Mocap),
    ] {
        let msgs = upload_messages(header(&ra, kind, &short), frames_pb(&short), 4096);
        out.push((
            rpc,
            code(
                c.sessions
                    .upload_session(req(tokio_stream::iter(msgs), token))
                    .await,
            ),
        ));
    }
    out.push((
        "GetSession",
        code(
            c.sessions
                .get_session(req(
                    pb::GetSessionRequest {
                        name: w.session_a.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ListSessions",
        code(
            c.sessions
                .list_sessions(req(
                    pb::ListSessionsRequest {
                        parent: ra.clone(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ReadSessionFrames",
        code(
            c.sessions
                .read_session_frames(req(
                    pb::ReadSessionFramesRequest {
                        name: w.session_a.clone(),
                        chunk_frames: 0,
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "StartCalibration",
        code(
            c.calibrations
                .start_calibration(req(
                    pb::StartCalibrationRequest {
                        parent: ra.clone(),
                        spec: Some(pb::CalibrationSpec {
                            training_session: w.session_a.clone(),
                            training_trials: "0-4".into(),
                            method: pb::CalibrationMethod::Mocap as i32,
                            ..Default::default()
                        }),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ListCalibrations",
        code(
            c.calibrations
                .list_calibrations(req(
                    pb::ListCalibrationsRequest {
                        parent: ra.clone(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "GetCalibration(active)",
        code(
            c.calibrations
                .get_calibration(req(
                    pb::GetCalibrationRequest {
                        name: w.active.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "GetCalibration(inactive)",
        code(
            c.calibrations
                .get_calibration(req(
                    pb::GetCalibrationRequest {
                        name: w.inactive.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ActivateCalibration",
        code(
            c.calibrations
                .activate_calibration(req(
                    pb::ActivateCalibrationRequest {
                        name: w.active.clone(),
                        actor: "matrix".into(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "EvaluateCalibration",
        code(
            c.calibrations
                .evaluate_calibration(req(
                    pb::EvaluateCalibrationRequest {
                        name: w.active.clone(),
                        session: w.session_a.clone(),
                        trials: "5-9".into(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "GetJob",
        code(
            c.jobs
                .get_job(req(
                    pb::GetJobRequest {
                        name: w.job_a.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ListJobs",
        code(
            c.jobs
                .list_jobs(req(
                    pb::ListJobsRequest {
                        parent: ra.clone(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "CancelJob",
        code(
            c.jobs
                .cancel_job(req(
                    pb::CancelJobRequest {
                        name: w.job_a.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "WatchJob",
        code(
            c.jobs
                .watch_job(req(
                    pb::WatchJobRequest {
                        name: w.job_a.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.extend(drift_rpcs(w, token).await);
    let open = pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
            recipient: ra.clone(),
            ..Default::default()
        })),
    };
    let fuse = match c
        .fuse
        .fuse(req(tokio_stream::iter(vec![open]), token))
        .await
    {
        Err(s) => s.code(),
        Ok(resp) => {
            let mut s = resp.into_inner();
            match s.message().await {
                Ok(Some(_)) => Code::Ok,
                Ok(None) => Code::Unknown,
                Err(e) => e.code(),
            }
        }
    };
    out.push(("Fuse", fuse));
    out.push((
        "CreateClinic",
        code(
            c.admin
                .create_clinic(req(
                    pb::CreateClinicRequest {
                        clinic: Some(pb::Clinic {
                            display_name: format!("Clinic {}", token.map_or("none", |t| &t[5..15])),
                            ..Default::default()
                        }),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ListClinics",
        code(
            c.admin
                .list_clinics(req(pb::ListClinicsRequest::default(), token))
                .await,
        ),
    ));
    out.push((
        "CreateToken",
        code(
            c.admin
                .create_token(req(
                    pb::CreateTokenRequest {
                        role: pb::Role::Admin as i32,
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ListTokens",
        code(
            c.admin
                .list_tokens(req(pb::ListTokensRequest::default(), token))
                .await,
        ),
    ));
    out.push((
        "RevokeToken",
        code(
            c.admin
                .revoke_token(req(
                    pb::RevokeTokenRequest {
                        name: "tokens/0000".into(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ListAuditEvents",
        code(
            c.admin
                .list_audit_events(req(pb::ListAuditEventsRequest::default(), token))
                .await,
        ),
    ));
    out
}

/// Requests recalibration of recipient A as the admin (fixture setup, not
/// part of the matrix).
async fn open_request(w: &World) -> String {
    let mut c = w.c.clone();
    c.drift
        .request_recalibration(req(
            pb::RequestRecalibrationRequest {
                recipient: w.recipient_a.clone(),
                reason: "fixture".into(),
                ..Default::default()
            },
            Some(&w.admin),
        ))
        .await
        .expect("the admin opens a request")
        .into_inner()
        .name
}

/// Resolves a request as the admin (fixture cleanup): at most one request
/// per recipient is open, so each case leaves none behind.
async fn close_request(w: &World, name: &str) {
    let mut c = w.c.clone();
    c.drift
        .resolve_recalibration_request(req(
            pb::ResolveRecalibrationRequestRequest {
                name: name.into(),
                resolution: "fixture".into(),
                activate: false,
                ..Default::default()
            },
            Some(&w.admin),
        ))
        .await
        .expect("the admin resolves a request");
}

/// Every DriftService RPC once, as `token`, against recipient A.
async fn drift_rpcs(w: &World, token: Option<&str>) -> Vec<(&'static str, Code)> {
    let mut c = w.c.clone();
    let ra = w.recipient_a.clone();
    let mut out = Vec::new();
    out.push((
        "ListCalibrationHistory",
        code(
            c.drift
                .list_calibration_history(req(
                    pb::ListCalibrationHistoryRequest {
                        parent: ra.clone(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "CompareCalibrations",
        code(
            c.drift
                .compare_calibrations(req(
                    pb::CompareCalibrationsRequest {
                        a: w.active.clone(),
                        b: w.inactive.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "GetDriftReport",
        code(
            c.drift
                .get_drift_report(req(
                    pb::GetDriftReportRequest {
                        recipient: ra.clone(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "ReweightCalibration",
        code(
            c.drift
                .reweight_calibration(req(
                    pb::ReweightCalibrationRequest {
                        name: w.active.clone(),
                        exclude_sensors: vec!["s1".into()],
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "RefitMovedSensors",
        code(
            c.drift
                .refit_moved_sensors(req(
                    pb::RefitMovedSensorsRequest {
                        candidate: w.inactive.clone(),
                        base: w.active.clone(),
                        sensors: vec!["s1".into()],
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    out.push((
        "GetRecalibrationAdvice",
        code(
            c.drift
                .get_recalibration_advice(req(
                    pb::GetRecalibrationAdviceRequest {
                        recipient: ra.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    let made = c
        .drift
        .request_recalibration(req(
            pb::RequestRecalibrationRequest {
                recipient: ra.clone(),
                reason: "matrix".into(),
                ..Default::default()
            },
            token,
        ))
        .await;
    if let Ok(q) = &made {
        close_request(w, &q.get_ref().name).await;
    }
    out.push(("RequestRecalibration", code(made)));
    out.push((
        "ListRecalibrationRequests",
        code(
            c.drift
                .list_recalibration_requests(req(
                    pb::ListRecalibrationRequestsRequest {
                        parent: ra.clone(),
                        ..Default::default()
                    },
                    token,
                ))
                .await,
        ),
    ));
    let q = open_request(w).await;
    let resolved = code(
        c.drift
            .resolve_recalibration_request(req(
                pb::ResolveRecalibrationRequestRequest {
                    name: q.clone(),
                    resolution: "matrix".into(),
                    activate: false,
                    ..Default::default()
                },
                token,
            ))
            .await,
    );
    if resolved != Code::Ok {
        close_request(w, &q).await;
    }
    out.push(("ResolveRecalibrationRequest", resolved));
    out.push((
        "ReviewCalibration",
        code(
            c.drift
                .review_calibration(req(
                    pb::ReviewCalibrationRequest {
                        name: w.inactive.clone(),
                    },
                    token,
                ))
                .await,
        ),
    ));
    out
}

fn expect(got: &[(&'static str, Code)], who: &str, rule: impl Fn(&str) -> Code) {
    let wrong: Vec<String> = got
        .iter()
        .filter(|(rpc, c)| *c != rule(rpc))
        .map(|(rpc, c)| format!("{rpc}: got {c:?}, want {:?}", rule(rpc)))
        .collect();
    assert!(wrong.is_empty(), "{who}:\n{}", wrong.join("\n"));
}

const ADMIN_RPCS: [&str; 6] = [
    "CreateClinic",
    "ListClinics",
    "CreateToken",
    "ListTokens",
    "RevokeToken",
    "ListAuditEvents",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_obeys_the_same_scope_rules() {
    let dir = tempfile::tempdir().unwrap();
    scope_rules_on(Database::Sqlite(dir.path().join("acl.db"))).await;
}

/// The same matrix with the store on PostgreSQL (issue 15: the access
/// rules must not depend on the backend's SQL).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_obeys_the_same_scope_rules_on_postgres() {
    scope_rules_on(postgres_database().await).await;
}

async fn scope_rules_on(db: Database) {
    let admin = bootstrap_admin_on(&db).await;
    let server = TestServer::start_with(Config {
        insecure_local: false,
        ..Config::for_database(db)
    })
    .await;
    let w = world(&server, admin).await;

    let anonymous = every_rpc(&w, None).await;
    expect(&anonymous, "no token", |_| Code::Unauthenticated);
    let forged = every_rpc(
        &w,
        Some("tcal_0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef"),
    )
    .await;
    expect(&forged, "unknown token", |_| Code::Unauthenticated);

    // Another clinic's clinician cannot even tell that recipient A exists.
    let other = every_rpc(&w, Some(&w.clinician_b)).await;
    expect(&other, "clinician of clinic B", |rpc| match rpc {
        "CreateRecipient" => Code::PermissionDenied, // into clinic A
        "ListRecipients" => Code::Ok,
        r if ADMIN_RPCS.contains(&r) => Code::PermissionDenied,
        _ => Code::NotFound,
    });

    let device = every_rpc(&w, Some(&w.device_a)).await;
    expect(&device, "device of recipient A", |rpc| match rpc {
        "UploadSession(wear)"
        | "UploadSession(goniometer)"
        | "GetCalibration(active)"
        | "Fuse"
        | "GetRecalibrationAdvice"
        | "RequestRecalibration" => Code::Ok,
        _ => Code::PermissionDenied,
    });

    let own = every_rpc(&w, Some(&w.clinician_a)).await;
    expect(&own, "clinician of clinic A", |rpc| match rpc {
        "RevokeToken" | "CreateToken" | "CreateClinic" | "ListClinics" | "ListTokens"
        | "ListAuditEvents" => Code::PermissionDenied,
        _ => Code::Ok,
    });

    let admin = w.admin.clone();
    let all = every_rpc(&w, Some(&admin)).await;
    expect(&all, "admin", |rpc| match rpc {
        "RevokeToken" => Code::NotFound, // tokens/0000 does not exist
        _ => Code::Ok,
    });

    // Health checking needs no token.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    server.stop().await;
}
