//! The client's bearer tokens and TLS, against small tonic servers on
//! loopback: a TLS server with a certificate made here (rcgen) serving the
//! standard health service, and a plaintext server whose only job is to
//! check `authorization` the way the trunkcal server does (UNAUTHENTICATED
//! without a token or with an unknown one, PERMISSION_DENIED for a token
//! without the right scope) and to record what it was sent.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use assert_cmd::Command;
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair, KeyUsagePurpose,
};
use tokio_stream::wrappers::TcpListenerStream;
use tokio_util::sync::CancellationToken;
use tonic::service::InterceptorLayer;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Code, Request, Status};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use trunkcal::remote::FuseOptions;
use trunkcal::transport::connect_channel;
use trunkcal::{Client, ClientError, ConnectOptions, Token, TrustedCa};

// ---------------------------------------------------------------------------
// Certificates

/// A CA and a server certificate it signed for `names`.
struct Pki {
    ca_pem: String,
    cert_pem: String,
    key_pem: String,
}

fn pki(names: &[&str]) -> Pki {
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, "trunkcal test CA");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    let cert = CertificateParams::new(names)
        .unwrap()
        .signed_by(&key, &ca)
        .unwrap();
    Pki {
        ca_pem: ca.pem(),
        cert_pem: cert.pem(),
        key_pem: key.serialize_pem(),
    }
}

/// A self-signed certificate for `names`: (cert, key).
fn self_signed(names: &[&str]) -> (String, String) {
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    let c = rcgen::generate_simple_self_signed(names).unwrap();
    (c.cert.pem(), c.signing_key.serialize_pem())
}

// ---------------------------------------------------------------------------
// Servers

/// Stops the server when dropped.
struct Stop(CancellationToken);

impl Drop for Stop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

/// A TLS server on 127.0.0.1:0 serving grpc.health.v1 (overall: SERVING).
async fn tls_health_server(cert_pem: &str, key_pem: &str) -> (SocketAddr, Stop) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (_reporter, health) = tonic_health::server::health_reporter();
    let stop = CancellationToken::new();
    let server = Server::builder()
        .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert_pem, key_pem)))
        .unwrap()
        .add_service(health)
        .serve_with_incoming_shutdown(
            TcpListenerStream::new(listener),
            stop.clone().cancelled_owned(),
        );
    tokio::spawn(async move { server.await.unwrap() });
    (addr, Stop(stop))
}

const RIGHT: &str = "tcal_right-token";
const READER: &str = "tcal_reader-token";

/// What the auth server was sent: the `authorization` value of each call.
type Seen = Arc<Mutex<Vec<Option<String>>>>;

/// A plaintext server that checks bearer tokens in front of the health
/// service and nothing else: a call that passes the check reaches no trunkcal
/// service and is answered UNIMPLEMENTED.
async fn auth_server() -> (String, Seen, Stop) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (_reporter, health) = tonic_health::server::health_reporter();
    let seen: Seen = Arc::default();
    let log = seen.clone();
    let check = move |req: Request<()>| {
        let header = req
            .metadata()
            .get("authorization")
            .map(|v| v.to_str().unwrap_or("<not ascii>").to_string());
        log.lock().unwrap().push(header.clone());
        match header.as_deref().map(|h| h.strip_prefix("Bearer ")) {
            None => Err(Status::unauthenticated("no bearer token")),
            Some(Some(RIGHT)) => Ok(req),
            Some(Some(READER)) => Err(Status::permission_denied(
                "this token may only read recipients/a",
            )),
            Some(_) => Err(Status::unauthenticated("invalid or revoked bearer token")),
        }
    };
    let stop = CancellationToken::new();
    let server = Server::builder()
        .layer(InterceptorLayer::new(check))
        .add_service(health)
        .serve_with_incoming_shutdown(
            TcpListenerStream::new(listener),
            stop.clone().cancelled_owned(),
        );
    tokio::spawn(async move { server.await.unwrap() });
    (format!("http://{addr}"), seen, Stop(stop))
}

async fn health_ok(channel: tonic::transport::Channel) {
    let resp = HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.status(), ServingStatus::Serving);
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn opts() -> ConnectOptions {
    ConnectOptions::new().timeout(Duration::from_secs(5))
}

// ---------------------------------------------------------------------------
// TLS

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_the_ca_succeeds_and_without_it_fails_clearly() {
    let pki = pki(&["localhost"]);
    let (addr, _stop) = tls_health_server(&pki.cert_pem, &pki.key_pem).await;
    let dir = tempfile::tempdir().unwrap();
    let ca_file = write(dir.path(), "ca.pem", &pki.ca_pem);
    let ca = TrustedCa::from_file(&ca_file).unwrap();
    assert_eq!(ca.len(), 1);

    // By name, trusting the CA.
    let url = format!("https://localhost:{}", addr.port());
    let channel = connect_channel(&url, &opts().ca(ca.clone())).await.unwrap();
    health_ok(channel).await;

    // By IP address, with the certificate's name given.
    let ip_url = format!("https://127.0.0.1:{}", addr.port());
    let channel = connect_channel(&ip_url, &opts().ca(ca.clone()).tls_domain("localhost"))
        .await
        .unwrap();
    health_ok(channel).await;

    // The Client's own connect goes the same way.
    let client = Client::connect_with(&url, &opts().ca(ca.clone()).token(RIGHT))
        .await
        .unwrap();
    assert!(client.has_token());
    assert!(!format!("{client:?}").contains(RIGHT));
    health_ok(client.channel().clone()).await;

    // Without the CA: the system's roots do not know it.
    let e = connect_channel(&url, &opts()).await.unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, ClientError::Tls { .. }), "{e:?}");
    assert!(
        text.starts_with(&format!("TLS handshake with {url} failed: ")),
        "{text}"
    );
    assert!(
        text.contains("UnknownIssuer") && text.contains("--ca FILE"),
        "{text}"
    );
    assert!(!text.contains('\n'), "{text}");

    // By IP address without the name: the certificate does not match.
    let e = connect_channel(&ip_url, &opts().ca(ca.clone()))
        .await
        .unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, ClientError::Tls { .. }), "{e:?}");
    assert!(text.contains("--tls-domain"), "{text}");

    // A CA that did not sign the server's certificate.
    let other = TrustedCa::from_pem("other.pem", pki_other_ca()).unwrap();
    let e = connect_channel(&url, &opts().ca(other)).await.unwrap_err();
    assert!(e.to_string().contains("--ca FILE"), "{e}");

    // Plaintext to a TLS server: whether the connect or the first call
    // fails, it fails rather than hanging.
    let plain = format!("http://localhost:{}", addr.port());
    let outcome = tokio::time::timeout(Duration::from_secs(20), async {
        match connect_channel(&plain, &opts()).await {
            Err(e) => format!("{e}"),
            Ok(ch) => HealthClient::new(ch)
                .check(HealthCheckRequest::default())
                .await
                .unwrap_err()
                .to_string(),
        }
    })
    .await
    .expect("a plaintext call to a TLS server fails in time");
    assert!(!outcome.is_empty());
}

fn pki_other_ca() -> String {
    pki(&["localhost"]).ca_pem
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_self_signed_server_certificate_can_be_trusted_directly() {
    let (cert, key) = self_signed(&["localhost"]);
    let (addr, _stop) = tls_health_server(&cert, &key).await;
    let url = format!("https://localhost:{}", addr.port());
    let ca = TrustedCa::from_pem("server.pem", cert.clone()).unwrap();
    health_ok(connect_channel(&url, &opts().ca(ca)).await.unwrap()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_port_is_told_apart_from_a_plaintext_one() {
    let (cert, key) = self_signed(&["localhost"]);
    let (addr, _stop) = tls_health_server(&cert, &key).await;
    let wait = Duration::from_secs(5);
    let tls = format!("http://localhost:{}", addr.port());
    assert!(trunkcal::transport::answers_tls(&tls, wait).await);
    let (plain, _seen, _stop2) = auth_server().await;
    assert!(!trunkcal::transport::answers_tls(&plain, wait).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_client_against_a_plaintext_server_says_so() {
    let (url, _seen, _stop) = auth_server().await;
    let url = url.replace("http://", "https://");
    let ca = TrustedCa::from_pem("ca.pem", pki(&["localhost"]).ca_pem).unwrap();
    let e = connect_channel(&url, &opts().ca(ca)).await.unwrap_err();
    assert!(matches!(e, ClientError::Tls { .. }), "{e:?}");
    assert!(e.to_string().contains("is the server serving TLS?"), "{e}");
}

#[test]
fn bad_ca_files_are_named_before_connecting() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.pem");
    let e = TrustedCa::from_file(&missing).unwrap_err().to_string();
    assert!(e.contains(&missing.display().to_string()), "{e}");

    let (_, key) = self_signed(&["localhost"]);
    let key_only = write(dir.path(), "key.pem", &key);
    let e = TrustedCa::from_file(&key_only).unwrap_err().to_string();
    assert!(
        e.contains(&key_only.display().to_string()) && e.contains("no PEM certificate"),
        "{e}"
    );

    let garbage = write(
        dir.path(),
        "garbage.pem",
        "-----BEGIN CERTIFICATE-----\nnot base64 at all\n-----END CERTIFICATE-----\n",
    );
    let e = TrustedCa::from_file(&garbage).unwrap_err().to_string();
    assert!(e.contains(&garbage.display().to_string()), "{e}");
}

// ---------------------------------------------------------------------------
// Bearer tokens through the library

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_stub_sends_the_token() {
    let (url, seen, _stop) = auth_server().await;

    let anonymous = Client::connect_with(&url, &opts()).await.unwrap();
    let e = anonymous.list_recipients().await.unwrap_err();
    assert_eq!(e.to_string(), "unauthenticated: no bearer token");
    assert_eq!(e.code(), Some(Code::Unauthenticated));

    let client = Client::connect_with(&url, &opts().token(RIGHT))
        .await
        .unwrap();
    seen.lock().unwrap().clear();
    // One call per generated stub: unary, server-streaming, bidi. Past the
    // check there is no trunkcal service here, so each is UNIMPLEMENTED.
    let calls: Vec<Result<(), ClientError>> = vec![
        client.list_recipients().await.map(drop),
        client
            .get_session("recipients/a/sessions/b")
            .await
            .map(drop),
        client.list_calibrations("a").await.map(drop),
        client.watch_job_stream("j").await.map(drop),
        client
            .open_fuse("a", &FuseOptions::default())
            .await
            .map(drop),
        client.list_clinics().await.map(drop),
    ];
    for c in calls {
        assert_eq!(c.unwrap_err().code(), Some(Code::Unimplemented));
    }
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen.len(), 6, "{seen:?}");
    for h in &seen {
        assert_eq!(h.as_deref(), Some(format!("Bearer {RIGHT}").as_str()));
    }

    // Another token on the same channel.
    let reader = client.with_token(Some(&Token::new(READER))).unwrap();
    let e = reader.list_recipients().await.unwrap_err();
    assert_eq!(
        e.to_string(),
        "permission_denied: this token may only read recipients/a"
    );
    let none = client.with_token(None).unwrap();
    assert!(!none.has_token());
    assert_eq!(
        none.list_recipients().await.unwrap_err().code(),
        Some(Code::Unauthenticated)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_that_cannot_be_metadata_fails_at_connect() {
    let (url, seen, _stop) = auth_server().await;
    for bad in ["two words", "line\nbreak", "caf\u{e9}", ""] {
        let e = Client::connect_with(&url, &opts().token(bad))
            .await
            .unwrap_err();
        assert!(matches!(e, ClientError::Options(_)), "{e:?}");
        let text = e.to_string();
        assert!(text.contains("bearer token"), "{text}");
        assert!(bad.is_empty() || !text.contains(bad), "{text}");
    }
    assert!(seen.lock().unwrap().is_empty(), "nothing was sent");
}

// ---------------------------------------------------------------------------
// Bearer tokens and TLS through the CLI

/// A server of its own runtime, for the blocking CLI tests.
struct Background {
    url: String,
    seen: Seen,
    rt: Option<tokio::runtime::Runtime>,
    stop: Option<Stop>,
}

impl Background {
    fn auth() -> Background {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let (url, seen, stop) = rt.block_on(auth_server());
        Background {
            url,
            seen,
            rt: Some(rt),
            stop: Some(stop),
        }
    }

    fn tls(pki: &Pki) -> Background {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let (addr, stop) = rt.block_on(tls_health_server(&pki.cert_pem, &pki.key_pem));
        Background {
            url: format!("https://localhost:{}", addr.port()),
            seen: Seen::default(),
            rt: Some(rt),
            stop: Some(stop),
        }
    }
}

impl Drop for Background {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(rt) = self.rt.take() {
            rt.shutdown_timeout(Duration::from_secs(5));
        }
    }
}

fn cli(url: &str) -> Command {
    let mut c = Command::cargo_bin("trunkcal").expect("binary builds");
    for v in [
        "TRUNKCAL_SERVER",
        "TRUNKCAL_TOKEN",
        "TRUNKCAL_CA",
        "TRUNKCAL_TLS_DOMAIN",
    ] {
        c.env_remove(v);
    }
    c.env("RUST_BACKTRACE", "0").args(["--server", url]);
    c
}

/// The one line of stderr of a command that must fail.
fn fails(c: &mut Command) -> String {
    let out = c.output().unwrap();
    assert!(!out.status.success(), "should fail: {out:?}");
    assert!(out.stdout.is_empty(), "{out:?}");
    let err = String::from_utf8(out.stderr).unwrap();
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err:?}");
    let line = err.trim_end().to_string();
    println!("{line}");
    line
}

#[test]
fn refused_calls_print_one_line_and_never_the_token() {
    let srv = Background::auth();

    let line = fails(cli(&srv.url).args(["recipients", "list"]));
    assert_eq!(line, "error: unauthenticated: no bearer token");

    let wrong = "tcal_wrong-secret-value";
    let line = fails(cli(&srv.url).args(["--token", wrong, "recipients", "list"]));
    assert_eq!(
        line,
        "error: unauthenticated: invalid or revoked bearer token"
    );

    let line = fails(
        cli(&srv.url)
            .env("TRUNKCAL_TOKEN", READER)
            .args(["recipients", "show", "b"]),
    );
    assert_eq!(
        line,
        "error: permission_denied: this token may only read recipients/a"
    );

    // The right token passes the check (and finds no trunkcal service here).
    let line = fails(
        cli(&srv.url)
            .env("TRUNKCAL_TOKEN", RIGHT)
            .args(["jobs", "list"]),
    );
    assert!(line.starts_with("error: unimplemented"), "{line}");
    assert_eq!(
        srv.seen.lock().unwrap().last().unwrap().as_deref(),
        Some(format!("Bearer {RIGHT}").as_str())
    );

    // --verbose shows more, but not the token.
    let out = cli(&srv.url)
        .args(["--verbose", "--token", wrong, "recipients", "list"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.starts_with("error: "), "{err}");
    assert!(!err.contains(wrong), "{err}");
    assert!(!err.contains("wrong-secret"), "{err}");

    // A token that cannot be sent: refused before connecting, unechoed.
    let bad = "secret with spaces";
    let line = fails(cli(&srv.url).args(["--token", bad, "recipients", "list"]));
    assert!(
        line.starts_with("error: --token (or TRUNKCAL_TOKEN): "),
        "{line}"
    );
    assert!(!line.contains("secret"), "{line}");

    // --help shows where the token comes from, not its value.
    let out = cli(&srv.url)
        .env("TRUNKCAL_TOKEN", wrong)
        .args(["recipients", "list", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8(out.stdout).unwrap();
    assert!(help.contains("--token"), "{help}");
    assert!(help.contains("TRUNKCAL_TOKEN"), "{help}");
    assert!(!help.contains(wrong), "{help}");
}

#[test]
fn cli_tls_flags() {
    let pki = pki(&["localhost"]);
    let srv = Background::tls(&pki);
    let dir = tempfile::tempdir().unwrap();
    let ca = write(dir.path(), "ca.pem", &pki.ca_pem);

    // Trusting the CA, the connection is made and the call reaches the
    // server (which serves health only).
    let line = fails(cli(&srv.url).args(["--ca", ca.to_str().unwrap(), "jobs", "list"]));
    assert!(line.starts_with("error: unimplemented"), "{line}");
    let line = fails(
        cli(&srv.url.replace("localhost", "127.0.0.1"))
            .env("TRUNKCAL_CA", &ca)
            .env("TRUNKCAL_TLS_DOMAIN", "localhost")
            .args(["jobs", "list"]),
    );
    assert!(line.starts_with("error: unimplemented"), "{line}");

    // Without it.
    let line = fails(cli(&srv.url).args(["jobs", "list"]));
    assert_eq!(line, unknown_issuer(&srv.url));

    // http:// against the TLS port: said so, with the URL to use.
    let plain = srv.url.replace("https://", "http://");
    let line = fails(cli(&plain).args(["jobs", "list"]));
    assert_eq!(
        line,
        format!(
            "error: {plain} serves TLS: use {} (with --ca FILE for a private or self-signed \
             certificate)",
            srv.url
        )
    );

    // A CA file that is not one, named.
    let bad = write(dir.path(), "bad.pem", "hello\n");
    let line = fails(cli(&srv.url).args(["--ca", bad.to_str().unwrap(), "jobs", "list"]));
    assert!(line.starts_with("error: --ca (or TRUNKCAL_CA): "), "{line}");
    assert!(line.contains(bad.to_str().unwrap()), "{line}");
    let missing = dir.path().join("nope.pem");
    let line = fails(cli(&srv.url).args(["--ca", missing.to_str().unwrap(), "jobs", "list"]));
    assert!(line.contains(missing.to_str().unwrap()), "{line}");

    // A self-signed server: without --ca the handshake says to give the
    // certificate itself; with it the call goes through.
    let (cert, key) = self_signed(&["localhost"]);
    let own = Background::tls(&Pki {
        ca_pem: cert.clone(),
        cert_pem: cert.clone(),
        key_pem: key,
    });
    assert_eq!(
        fails(cli(&own.url).args(["jobs", "list"])),
        unknown_issuer(&own.url)
    );
    let cert_file = write(dir.path(), "server.pem", &cert);
    let line = fails(cli(&own.url).args(["--ca", cert_file.to_str().unwrap(), "jobs", "list"]));
    assert!(line.starts_with("error: unimplemented"), "{line}");

    // --ca with a plaintext URL is a mistake, not a silent downgrade.
    let line =
        fails(cli("http://127.0.0.1:1").args(["--ca", ca.to_str().unwrap(), "jobs", "list"]));
    assert!(line.contains("not an https:// URL"), "{line}");
}

/// The CLI's line for a certificate no trusted CA signed.
fn unknown_issuer(url: &str) -> String {
    format!(
        "error: TLS handshake with {url} failed: invalid peer certificate: UnknownIssuer (the \
         server's certificate is not signed by a trusted CA: give its CA or self-signed \
         certificate with --ca FILE)"
    )
}
