//! The harness itself, as the CLI's blocking tests use it: a server with
//! tokens and TLS on a runtime of its own, reached over TLS trusting the
//! certificate the harness made, with tokens minted on its database.

use tonic::Code;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;

use crate::support::code;

#[test]
fn a_blocking_server_with_tokens_and_tls_answers_each_minted_role() {
    let srv = TestServer::setup().auth().tls().blocking();
    assert!(
        srv.url().starts_with(&format!("https://{TLS_DOMAIN}:")),
        "{}",
        srv.url()
    );
    let ca = srv.ca_file().expect("a TLS server has a certificate");
    assert!(
        std::fs::read_to_string(ca)
            .unwrap()
            .contains("BEGIN CERTIFICATE")
    );
    assert!(srv.db().exists());

    let admin = srv.admin_token();
    srv.block_on(async {
        let mut c = srv.server().clients().await;
        let lister = c.recipients.clone();
        let list = |token: Option<&str>| {
            let mut recipients = lister.clone();
            let r = req(pb::ListRecipientsRequest::default(), token);
            async move { code(recipients.list_recipients(r).await) }
        };
        assert_eq!(list(None).await, Code::Unauthenticated);
        assert_eq!(list(Some(&admin)).await, Code::Ok);

        let clinic = c
            .admin
            .create_clinic(req(
                pb::CreateClinicRequest {
                    clinic: Some(pb::Clinic {
                        display_name: "Harness".into(),
                        ..Default::default()
                    }),
                },
                Some(&admin),
            ))
            .await
            .unwrap()
            .into_inner();
        let recipient = c
            .recipients
            .create_recipient(req(
                pb::CreateRecipientRequest {
                    recipient: Some(pb::Recipient {
                        external_code: "H-1".into(),
                        clinic: clinic.name.clone(),
                        sensors: vec![pb::Sensor {
                            name: "s1".into(),
                            site: "trunk".into(),
                        }],
                        ..Default::default()
                    }),
                    ..Default::default()
                },
                Some(&admin),
            ))
            .await
            .unwrap()
            .into_inner();

        // Each role as the server sees it: a clinician lists its clinic,
        // a device may not list at all.
        let clinician = srv
            .server()
            .mint_token(TokenFor::Clinician(&clinic.name))
            .await;
        assert_eq!(list(Some(&clinician)).await, Code::Ok);
        let device = srv
            .server()
            .mint_token(TokenFor::Device(&recipient.name))
            .await;
        assert_eq!(list(Some(&device)).await, Code::PermissionDenied);
        let own = c
            .recipients
            .get_recipient(req(
                pb::GetRecipientRequest {
                    name: recipient.name.clone(),
                },
                Some(&device),
            ))
            .await;
        assert_eq!(
            code(own),
            Code::PermissionDenied,
            "a device reads no recipient"
        );
    });
}
