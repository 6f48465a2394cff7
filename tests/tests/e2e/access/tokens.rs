//! Tokens and recipients through their lives: a clinician's listing, the
//! per-token Fuse stream limit and frame rate, expiry and revocation on the next call,
//! deletion (admin only, everything at once), and the audit trail.

use std::time::Duration;

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

use super::{create_token, world};
use crate::support::{assert_exhausted, code, fuse_requests, run_fuse_as};
use trunkcal_engine::simulate::{SimConfig, simulate};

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
        let open = pb::FuseOpen {
            recipient: w.recipient_a.clone(),
            ..Default::default()
        };
        match open_fuse(&mut w.c.fuse, open, Some(&w.device_a), 4).await {
            Ok((tx, mut s)) => match s.message().await {
                Ok(Some(_)) => open_streams.push((tx, s)),
                Ok(None) => panic!("stream closed"),
                Err(status) => refused = Some(status),
            },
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
    // It lapses one second after it was made: refused by the time 1.1 s
    // have passed, and as soon as the server sees the clock pass its expiry.
    let e = wait_until(
        Duration::from_millis(1100),
        "the one-second token expires",
        async || {
            w.c.admin
                .list_clinics(req(pb::ListClinicsRequest::default(), Some(&made.secret)))
                .await
                .err()
        },
    )
    .await;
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

/// The Fuse frame rate is each token's own: a device that spends its minute
/// leaves its clinician's stream on the same recipient untouched.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fuse_frame_rate_is_each_tokens_own() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("rate.db");
    let admin = bootstrap_admin(&db).await;
    let server = TestServer::start_with(Config {
        insecure_local: false,
        max_fuse_frames_per_minute: 1000,
        ..Config::for_database(db.clone())
    })
    .await;
    let mut w = world(&server, admin).await;
    let sim = simulate(&SimConfig::default()).unwrap();
    let open = pb::FuseOpen {
        recipient: w.recipient_a.clone(),
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let batch = |n: usize| fuse_requests(open.clone(), fuse_frames(&sim.mocap, 0..n), n);
    let (device, clinician) = (w.device_a.clone(), w.clinician_a.clone());
    let fused = run_fuse_as(&mut w.c, batch(900), Some(&device))
        .await
        .unwrap();
    assert!(fused.end.is_none(), "{:?}", fused.end);
    assert_eq!(fused.frames.len(), 900);
    // The device's minute is spent (it refills at about 17 frames a second).
    let refused = run_fuse_as(&mut w.c, batch(900), Some(&device))
        .await
        .unwrap();
    assert!(refused.frames.is_empty());
    assert_exhausted(&refused.end.unwrap(), "max_fuse_frames_per_minute");
    // The clinician's stream on the same recipient has a minute of its own.
    let other = run_fuse_as(&mut w.c, batch(900), Some(&clinician))
        .await
        .unwrap();
    assert!(other.end.is_none(), "{:?}", other.end);
    assert_eq!(other.frames.len(), 900);
    server.stop().await;
}
