//! One clinic must learn nothing about another (issue 10): external codes
//! are per clinic, so another clinic's code answers as a free one; page
//! tokens are sealed, bound to their listing and caller, and survive a
//! restart. And the smaller access rules: the `Bearer` scheme in any case,
//! a second revocation audited once.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;
use trunkcal_server::config::Config;

async fn clinic(c: &mut Clients, admin: &str, name: &str) -> String {
    c.admin
        .create_clinic(req(
            pb::CreateClinicRequest {
                clinic: Some(pb::Clinic {
                    display_name: name.into(),
                    ..Default::default()
                }),
            },
            Some(admin),
        ))
        .await
        .unwrap()
        .into_inner()
        .name
}

async fn create(c: &mut Clients, token: &str, code: &str) -> Result<pb::Recipient, tonic::Status> {
    c.recipients
        .create_recipient(req(
            pb::CreateRecipientRequest {
                recipient: Some(pb::Recipient {
                    external_code: code.into(),
                    display_name: code.into(),
                    sensors: vec![pb::Sensor {
                        name: "s1".into(),
                        site: "T8".into(),
                    }],
                    ..Default::default()
                }),
                ..Default::default()
            },
            Some(token),
        ))
        .await
        .map(|r| r.into_inner())
}

async fn list(
    c: &mut Clients,
    token: &str,
    page_token: &str,
) -> Result<pb::ListRecipientsResponse, tonic::Status> {
    c.recipients
        .list_recipients(req(
            pb::ListRecipientsRequest {
                page_size: 1,
                page_token: page_token.into(),
            },
            Some(token),
        ))
        .await
        .map(|r| r.into_inner())
}

#[track_caller]
fn assert_bad_page_token<T: std::fmt::Debug>(r: Result<T, tonic::Status>) {
    let e = r.expect_err("a foreign or tampered page token");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().starts_with("page_token: "), "{e:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clinics_cannot_probe_each_others_codes_or_count_each_others_rows() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("tenants.db");
    let admin = bootstrap_admin(&db).await;
    let config = Config {
        insecure_local: false,
        ..Config::for_database(db.clone())
    };
    let server = TestServer::start_with(config.clone()).await;
    let mut c = server.clients().await;
    let (ca, cb) = (
        clinic(&mut c, &admin, "Tenant A").await,
        clinic(&mut c, &admin, "Tenant B").await,
    );
    let a = server.mint_token(TokenFor::Clinician(&ca)).await;
    let b = server.mint_token(TokenFor::Clinician(&cb)).await;

    // Clinic B's code is, to clinic A, a free code; a clinic's own is taken.
    let theirs = create(&mut c, &b, "B-001").await.unwrap();
    let ours = create(&mut c, &a, "B-001").await.unwrap();
    assert_eq!(
        (theirs.clinic.as_str(), ours.clinic.as_str()),
        (cb.as_str(), ca.as_str())
    );
    let again = create(&mut c, &a, "B-001").await.unwrap_err();
    assert_eq!(again.code(), Code::AlreadyExists, "{again:?}");
    assert!(again.message().starts_with("external_code: "), "{again:?}");
    // Recipients without a clinic (admin only) share one namespace.
    create(&mut c, &admin, "B-001").await.unwrap();
    let e = create(&mut c, &admin, "B-001").await.unwrap_err();
    assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");

    // Page tokens: opaque, and only for the listing and clinic they came from.
    for code in ["A-002", "A-003"] {
        create(&mut c, &a, code).await.unwrap();
    }
    let first = list(&mut c, &a, "").await.unwrap();
    let token = first.next_page_token.clone();
    assert!(!token.is_empty());
    assert!(
        !token.bytes().all(|b| b.is_ascii_digit() || b == b'.'),
        "a bare sequence number: {token}"
    );
    let second = list(&mut c, &a, &token).await.unwrap();
    assert_eq!(second.recipients.len(), 1);
    assert_ne!(second.recipients[0].name, first.recipients[0].name);
    assert_bad_page_token(list(&mut c, &b, &token).await);
    assert_bad_page_token(list(&mut c, &admin, &token).await);
    let mut tampered = token.clone().into_bytes();
    let last = tampered.len() - 1;
    tampered[last] = if tampered[last] == b'A' { b'B' } else { b'A' };
    assert_bad_page_token(list(&mut c, &a, &String::from_utf8(tampered).unwrap()).await);
    for forged in ["1", "0", "-1", "999999"] {
        assert_bad_page_token(list(&mut c, &a, forged).await);
    }
    // A token of one listing is refused by another.
    let tokens_page = c
        .admin
        .list_tokens(req(
            pb::ListTokensRequest {
                page_size: 1,
                ..Default::default()
            },
            Some(&admin),
        ))
        .await
        .unwrap()
        .into_inner();
    assert!(!tokens_page.next_page_token.is_empty());
    assert_bad_page_token(
        c.admin
            .list_clinics(req(
                pb::ListClinicsRequest {
                    page_size: 1,
                    page_token: tokens_page.next_page_token.clone(),
                },
                Some(&admin),
            ))
            .await,
    );

    // `Bearer` in any case (RFC 7235); a second revocation is no new event.
    let mut lower = tonic::Request::new(pb::ListRecipientsRequest::default());
    lower
        .metadata_mut()
        .insert("authorization", format!("bearer {a}").parse().unwrap());
    let listed = c
        .recipients
        .list_recipients(lower)
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.recipients.len(), 3);
    let doomed = c
        .admin
        .create_token(req(
            pb::CreateTokenRequest {
                role: pb::Role::Clinician as i32,
                clinic: ca.clone(),
                label: "doomed".into(),
                ..Default::default()
            },
            Some(&admin),
        ))
        .await
        .unwrap()
        .into_inner()
        .token
        .unwrap();
    let mut revoked = Vec::new();
    for _ in 0..2 {
        revoked.push(
            c.admin
                .revoke_token(req(
                    pb::RevokeTokenRequest {
                        name: doomed.name.clone(),
                    },
                    Some(&admin),
                ))
                .await
                .unwrap()
                .into_inner()
                .revoke_time,
        );
    }
    assert!(revoked[0].is_some());
    assert_eq!(revoked[0], revoked[1], "the first revocation time stays");
    let events = c
        .admin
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
    let revocations = events
        .iter()
        .filter(|e| e.action == "revoke_token" && e.target == doomed.name)
        .count();
    assert_eq!(revocations, 1, "{events:?}");

    // The key lives in the database: a token outlives a restart.
    server.stop().await;
    let server = TestServer::start_with(config).await;
    let mut c = server.clients().await;
    let after = list(&mut c, &a, &token).await.unwrap();
    assert_eq!(after.recipients, second.recipients);
}
