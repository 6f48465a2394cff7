//! Access control end to end: bearer tokens, the three roles, and the same
//! rule for every RPC. The server runs with authentication on (not
//! `--insecure-local`); the first admin token is made on the database as
//! `trunkcal-server token create` does.

use std::time::Duration;

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

fn code<T>(r: Result<T, tonic::Status>) -> Code {
    match r {
        Ok(_) => Code::Ok,
        Err(s) => s.code(),
    }
}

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
    let db = dir.path().join("acl.db");
    let admin = bootstrap_admin(&db).await;
    let server = TestServer::start_with(Config {
        insecure_local: false,
        ..Config::for_database(db.clone())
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listing_revocation_expiry_deletion_and_the_audit_trail() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("acl.db");
    let admin = bootstrap_admin(&db).await;
    let server = TestServer::start_with(Config {
        insecure_local: false,
        max_fuse_streams_per_token: 2,
        ..Config::for_database(db.clone())
    })
    .await;
    let mut w = world(&server, admin.clone()).await;

    // A clinician lists only its own clinic's recipients.
    let listed =
        w.c.recipients
            .list_recipients(req(
                pb::ListRecipientsRequest::default(),
                Some(&w.clinician_b),
            ))
            .await
            .unwrap()
            .into_inner();
    assert_eq!(listed.recipients.len(), 1);
    assert_ne!(listed.recipients[0].name, w.recipient_a);

    // The messages say what is wrong.
    let e =
        w.c.recipients
            .list_recipients(req(pb::ListRecipientsRequest::default(), None))
            .await
            .unwrap_err();
    assert_eq!(e.message(), "no bearer token");

    // Per-token Fuse stream limit.
    let mut open_streams = Vec::new();
    let mut refused = None;
    for _ in 0..3 {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(pb::FuseRequest {
            msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
                recipient: w.recipient_a.clone(),
                ..Default::default()
            })),
        })
        .await
        .unwrap();
        match w
            .c
            .fuse
            .fuse(req(
                tokio_stream::wrappers::ReceiverStream::new(rx),
                Some(&w.device_a),
            ))
            .await
        {
            Ok(resp) => {
                let mut s = resp.into_inner();
                match s.message().await {
                    Ok(Some(_)) => open_streams.push((tx, s)),
                    Ok(None) => panic!("stream closed"),
                    Err(status) => refused = Some(status),
                }
            }
            Err(status) => refused = Some(status),
        }
    }
    let refused = refused.expect("the third stream is refused");
    assert_eq!(refused.code(), Code::ResourceExhausted);
    assert!(
        refused.message().contains("max_fuse_streams_per_token"),
        "{refused:?}"
    );
    assert_eq!(open_streams.len(), 2);
    drop(open_streams);

    // Revocation and expiry take effect on the next call.
    let made = create_token(
        &mut w.c,
        &admin,
        pb::CreateTokenRequest {
            role: pb::Role::Admin as i32,
            label: "short".into(),
            ttl_seconds: 1,
            ..Default::default()
        },
    )
    .await;
    assert!(made.secret.starts_with("tcal_") && made.secret.len() >= 69);
    w.c.admin
        .list_clinics(req(pb::ListClinicsRequest::default(), Some(&made.secret)))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(1100)).await;
    let e =
        w.c.admin
            .list_clinics(req(pb::ListClinicsRequest::default(), Some(&made.secret)))
            .await
            .unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (Code::Unauthenticated, "token expired")
    );
    let tokens =
        w.c.admin
            .list_tokens(req(pb::ListTokensRequest::default(), Some(&admin)))
            .await
            .unwrap()
            .into_inner();
    let device = tokens
        .tokens
        .iter()
        .find(|t| t.role == pb::Role::Device as i32)
        .unwrap();
    assert_eq!(device.recipient, w.recipient_a);
    w.c.admin
        .revoke_token(req(
            pb::RevokeTokenRequest {
                name: device.name.clone(),
            },
            Some(&admin),
        ))
        .await
        .unwrap();
    let e =
        w.c.calibrations
            .get_calibration(req(
                pb::GetCalibrationRequest {
                    name: w.active.clone(),
                },
                Some(&w.device_a),
            ))
            .await
            .unwrap_err();
    assert_eq!(
        (e.code(), e.message()),
        (Code::Unauthenticated, "token revoked")
    );

    // Deleting is admin-only, removes everything of the recipient at once.
    let e =
        w.c.recipients
            .delete_recipient(req(
                pb::DeleteRecipientRequest {
                    name: w.recipient_a.clone(),
                },
                Some(&w.clinician_a),
            ))
            .await
            .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    w.c.recipients
        .delete_recipient(req(
            pb::DeleteRecipientRequest {
                name: w.recipient_a.clone(),
            },
            Some(&admin),
        ))
        .await
        .unwrap();
    for e in [
        code(
            w.c.recipients
                .get_recipient(req(
                    pb::GetRecipientRequest {
                        name: w.recipient_a.clone(),
                    },
                    Some(&admin),
                ))
                .await,
        ),
        code(
            w.c.sessions
                .get_session(req(
                    pb::GetSessionRequest {
                        name: w.session_a.clone(),
                    },
                    Some(&admin),
                ))
                .await,
        ),
        code(
            w.c.jobs
                .get_job(req(
                    pb::GetJobRequest {
                        name: w.job_a.clone(),
                    },
                    Some(&admin),
                ))
                .await,
        ),
        code(
            w.c.calibrations
                .get_calibration(req(
                    pb::GetCalibrationRequest {
                        name: w.active.clone(),
                    },
                    Some(&admin),
                ))
                .await,
        ),
    ] {
        assert_eq!(e, Code::NotFound);
    }

    // The audit trail names who did each of these.
    let audit =
        w.c.admin
            .list_audit_events(req(
                pb::ListAuditEventsRequest {
                    page_size: 1000,
                    ..Default::default()
                },
                Some(&admin),
            ))
            .await
            .unwrap()
            .into_inner()
            .events;
    let actions: Vec<&str> = audit.iter().map(|e| e.action.as_str()).collect();
    for want in [
        "create_clinic",
        "create_token",
        "activate_calibration",
        "revoke_token",
        "delete_recipient",
    ] {
        assert!(actions.contains(&want), "{want} in {actions:?}");
    }
    let deletion = audit
        .iter()
        .find(|e| e.action == "delete_recipient")
        .unwrap();
    assert!(deletion.actor.starts_with("token:"), "{deletion:?}");
    assert_eq!(deletion.target, w.recipient_a);
    server.stop().await;
}
