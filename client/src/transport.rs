//! How the client reaches the server: the channel (plaintext `http://` or
//! TLS `https://`, optionally trusting a given CA), and the bearer token
//! attached to every request.
//!
//! [`connect_channel`] opens a [`Channel`] by [`ConnectOptions`];
//! `BearerAuth` is the interceptor that [`crate::Client`] puts on each of its
//! service stubs. A token's text never appears in `Debug` output or in an
//! error message.

use std::error::Error as StdError;
use std::fmt;
use std::net::IpAddr;
use std::path::Path;
use std::time::Duration;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, ServerName};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use crate::error::{ClientError, Result, error_chain};

/// The default connect timeout.
const DEFAULT_CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

// ---------------------------------------------------------------------------
// Bearer tokens

/// A bearer token, sent as `authorization: Bearer <token>` on every request.
/// `Debug` shows `Token(<redacted>)`; no error message ever contains it.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(String);

impl Token {
    pub fn new(token: impl Into<String>) -> Token {
        Token(token.into())
    }

    /// Checks that the token can travel as gRPC metadata: non-empty visible
    /// ASCII (RFC 6750 tokens are a subset). Errors say where the offending
    /// character is, never what the token is.
    pub fn validate(&self) -> Result<()> {
        if self.0.is_empty() {
            return Err(ClientError::Options("the bearer token is empty".into()));
        }
        if let Some((i, c)) = self
            .0
            .chars()
            .enumerate()
            .find(|(_, c)| !c.is_ascii_graphic())
        {
            let what = if c.is_ascii() {
                "a space or control character"
            } else {
                "not ASCII"
            };
            return Err(ClientError::Options(format!(
                "the bearer token cannot be sent as gRPC metadata: character {} of {} is {what} \
                 (a token is visible ASCII)",
                i + 1,
                self.0.chars().count()
            )));
        }
        Ok(())
    }

    /// `Bearer <token>` as a sensitive metadata value.
    fn header_value(&self) -> Result<MetadataValue<Ascii>> {
        self.validate()?;
        let mut v = MetadataValue::try_from(format!("Bearer {}", self.0)).map_err(|_| {
            ClientError::Options("the bearer token cannot be sent as gRPC metadata".into())
        })?;
        v.set_sensitive(true);
        Ok(v)
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(<redacted>)")
    }
}

impl From<String> for Token {
    fn from(s: String) -> Token {
        Token(s)
    }
}

impl From<&str> for Token {
    fn from(s: &str) -> Token {
        Token(s.to_string())
    }
}

/// The interceptor that adds `authorization: Bearer <token>` to every
/// request (nothing without a token).
#[derive(Clone)]
pub(crate) struct BearerAuth {
    value: Option<MetadataValue<Ascii>>,
}

impl BearerAuth {
    /// Validates the token (see [`Token::validate`]).
    pub(crate) fn new(token: Option<&Token>) -> Result<BearerAuth> {
        Ok(BearerAuth {
            value: token.map(Token::header_value).transpose()?,
        })
    }

    pub(crate) fn has_token(&self) -> bool {
        self.value.is_some()
    }
}

impl fmt::Debug for BearerAuth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("BearerAuth")
            .field("token", &self.value.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

impl Interceptor for BearerAuth {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.value {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

// ---------------------------------------------------------------------------
// Trusted CA certificates

/// PEM certificates to trust for `https://` servers instead of the system's
/// roots: a private CA, or the server's own self-signed certificate.
/// Checked when made, so that a bad file is reported by name before any
/// connection is tried.
#[derive(Clone)]
pub struct TrustedCa {
    source: String,
    pem: Vec<u8>,
    count: usize,
}

impl TrustedCa {
    /// Reads a PEM file of one or more certificates.
    pub fn from_file(path: &Path) -> Result<TrustedCa> {
        let pem = std::fs::read(path).map_err(|e| {
            ClientError::Options(format!(
                "cannot read the CA certificate file {}: {e}",
                path.display()
            ))
        })?;
        Self::from_pem(path.display().to_string(), pem)
    }

    /// PEM text of one or more certificates; `source` names it in errors.
    pub fn from_pem(source: impl Into<String>, pem: impl Into<Vec<u8>>) -> Result<TrustedCa> {
        let source = source.into();
        let pem = pem.into();
        let bad =
            |msg: String| ClientError::Options(format!("CA certificate file {source}: {msg}"));
        let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&pem)
            .collect::<Result<_, _>>()
            .map_err(|e| bad(format!("not valid PEM ({e})")))?;
        if certs.is_empty() {
            return Err(bad(
                "no PEM certificate in it (expected a -----BEGIN CERTIFICATE----- block)".into(),
            ));
        }
        for (i, der) in certs.iter().enumerate() {
            rustls::RootCertStore::empty()
                .add(der.clone())
                .map_err(|e| bad(format!("certificate {} is not usable: {e}", i + 1)))?;
        }
        Ok(TrustedCa {
            source,
            count: certs.len(),
            pem,
        })
    }

    /// Where the certificates came from (the file name).
    fn source(&self) -> &str {
        &self.source
    }

    /// How many certificates the file holds.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
}

impl fmt::Debug for TrustedCa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TrustedCa")
            .field("source", &self.source)
            .field("certificates", &self.count)
            .finish()
    }
}

// ---------------------------------------------------------------------------
// Connecting

/// How [`connect_channel`] (and [`crate::Client::connect_with`]) connect.
#[derive(Clone, Debug)]
pub struct ConnectOptions {
    /// How long to wait for the server (TCP, then TLS and HTTP/2 within
    /// twice this).
    pub timeout: Duration,
    /// Sent as `authorization: Bearer …` on every request.
    pub token: Option<Token>,
    /// For `https://`: trust these instead of the system's roots.
    pub ca: Option<TrustedCa>,
    /// For `https://`: the name the server's certificate must carry, when it
    /// is not the URL's host (e.g. the URL has an IP address).
    pub tls_domain: Option<String>,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            timeout: DEFAULT_CONNECT_TIMEOUT,
            token: None,
            ca: None,
            tls_domain: None,
        }
    }
}

impl ConnectOptions {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    pub fn token(mut self, token: impl Into<Token>) -> Self {
        self.token = Some(token.into());
        self
    }

    pub fn ca(mut self, ca: TrustedCa) -> Self {
        self.ca = Some(ca);
        self
    }

    pub fn tls_domain(mut self, domain: impl Into<String>) -> Self {
        self.tls_domain = Some(domain.into());
        self
    }
}

/// Whether `url` asks for TLS.
pub fn is_https(url: &str) -> bool {
    url.get(..8)
        .is_some_and(|s| s.eq_ignore_ascii_case("https://"))
}

/// Whether the server at a plaintext `url` answers the opening of an HTTP/2
/// connection with a TLS record (content type 21, an alert, version 3.x):
/// an `http://` URL pointed at a TLS port. Over plaintext HTTP/2 connects
/// lazily and the first call then fails with a bare transport error, so a
/// caller that wants to say what is wrong asks this. `false` whenever it
/// cannot tell (no answer within `timeout`, a refused connection).
pub async fn answers_tls(url: &str, timeout: Duration) -> bool {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let Ok(uri) = url.parse::<tonic::transport::Uri>() else {
        return false;
    };
    let Some(host) = uri.host() else {
        return false;
    };
    let host = host
        .trim_start_matches('[')
        .trim_end_matches(']')
        .to_string();
    let port = uri.port_u16().unwrap_or(80);
    let probe = async move {
        let mut s = tokio::net::TcpStream::connect((host.as_str(), port))
            .await
            .ok()?;
        s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
            .await
            .ok()?;
        let mut head = [0u8; 2];
        s.read_exact(&mut head).await.ok()?;
        Some(head == [0x15, 0x03])
    };
    matches!(tokio::time::timeout(timeout, probe).await, Ok(Some(true)))
}

/// Whether `url`'s host is this machine (`localhost`, 127.0.0.0/8, `::1`) or
/// a Unix socket: where a plaintext connection does not cross a network.
pub fn is_local_url(url: &str) -> bool {
    if url.starts_with("unix:") {
        return true;
    }
    let Ok(uri) = url.parse::<tonic::codegen::http::Uri>() else {
        return false;
    };
    match uri.host() {
        None => false,
        Some(h) if h.eq_ignore_ascii_case("localhost") => true,
        Some(h) => h
            .trim_start_matches('[')
            .trim_end_matches(']')
            .parse::<IpAddr>()
            .is_ok_and(|ip| ip.is_loopback()),
    }
}

/// The endpoint for `url` with TLS set up for `https://` (the given CA, or
/// the system's roots). Does not connect.
fn endpoint(url: &str, opts: &ConnectOptions) -> Result<Endpoint> {
    let bad_url = |message: String| ClientError::BadUrl {
        url: url.to_string(),
        message,
    };
    let endpoint = Endpoint::from_shared(url.to_string()).map_err(|e| bad_url(e.to_string()))?;
    if !url.starts_with("unix:") {
        match endpoint.uri().scheme_str() {
            Some(s) if s.eq_ignore_ascii_case("http") || s.eq_ignore_ascii_case("https") => {}
            _ => {
                return Err(bad_url(
                    "expected http://HOST:PORT or https://HOST:PORT".into(),
                ));
            }
        }
    }
    if !is_https(url) {
        if let Some(ca) = &opts.ca {
            return Err(ClientError::Options(format!(
                "a CA certificate ({}) is given but {url} is not an https:// URL",
                ca.source()
            )));
        }
        if opts.tls_domain.is_some() {
            return Err(ClientError::Options(format!(
                "a TLS domain is given but {url} is not an https:// URL"
            )));
        }
        return Ok(endpoint);
    }
    let mut tls = ClientTlsConfig::new();
    tls = match &opts.ca {
        Some(ca) => tls.ca_certificate(Certificate::from_pem(&ca.pem)),
        None => tls.with_native_roots(),
    };
    if let Some(d) = &opts.tls_domain {
        if ServerName::try_from(d.as_str()).is_err() {
            return Err(ClientError::Options(format!(
                "TLS domain {d:?} is not a DNS name or an IP address"
            )));
        }
        tls = tls.domain_name(d.clone());
    }
    endpoint.tls_config(tls).map_err(|e| {
        let chain = error_chain(&e);
        let hint = if chain.contains("native") {
            " (no trusted root certificates on this system: give the server's CA certificate)"
        } else {
            ""
        };
        ClientError::Options(format!("TLS setup for {url} failed: {chain}{hint}"))
    })
}

/// Connects eagerly (an unreachable server or a refused TLS handshake fails
/// here) within `opts.timeout` for TCP and twice that in all.
pub async fn connect_channel(url: &str, opts: &ConnectOptions) -> Result<Channel> {
    let endpoint = endpoint(url, opts)?
        .connect_timeout(opts.timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(30))
        .keep_alive_while_idle(true);
    // The endpoint's connect timeout covers TCP; this also bounds a
    // stalled TLS or HTTP/2 handshake.
    match tokio::time::timeout(opts.timeout * 2, endpoint.connect()).await {
        Ok(Ok(c)) => Ok(c),
        Ok(Err(cause)) => Err(connect_error(url, cause)),
        Err(_) => Err(ClientError::Timeout {
            url: url.to_string(),
            timeout: opts.timeout,
        }),
    }
}

/// A TLS failure as [`ClientError::Tls`] with a hint; anything else as
/// [`ClientError::Connect`].
fn connect_error(url: &str, cause: tonic::transport::Error) -> ClientError {
    let Some(message) = tls_failure(&cause) else {
        return ClientError::Connect {
            url: url.to_string(),
            cause,
        };
    };
    ClientError::Tls {
        url: url.to_string(),
        message,
        cause,
    }
}

/// What went wrong in a TLS handshake, with what to do about it, if the
/// error is one.
fn tls_failure(cause: &tonic::transport::Error) -> Option<String> {
    use rustls::{CertificateError, Error as TlsError};
    let mut src: Option<&(dyn StdError + 'static)> = Some(cause);
    while let Some(e) = src {
        let found = e.downcast_ref::<TlsError>().or_else(|| {
            e.downcast_ref::<std::io::Error>()
                .and_then(|io| io.get_ref())
                .and_then(|inner| inner.downcast_ref::<TlsError>())
        });
        if let Some(tls) = found {
            let hint = match tls {
                TlsError::InvalidCertificate(CertificateError::UnknownIssuer)
                | TlsError::InvalidCertificate(CertificateError::BadSignature) => {
                    " (the server's certificate is not signed by a trusted CA: give its CA or \
                     self-signed certificate with --ca FILE)"
                }
                TlsError::InvalidCertificate(
                    CertificateError::NotValidForName
                    | CertificateError::NotValidForNameContext { .. },
                ) => {
                    " (the certificate does not name the host in the URL: connect by the name it \
                     carries, or set it with --tls-domain)"
                }
                TlsError::InvalidMessage(_) | TlsError::InappropriateMessage { .. } => {
                    " (is the server serving TLS? use http:// for a plaintext server)"
                }
                _ => "",
            };
            return Some(format!("{tls}{hint}"));
        }
        // tonic's own TLS errors are private types; their text is enough.
        let text = e.to_string();
        if text.contains("HTTP/2 was not negotiated") {
            return Some(format!(
                "{text} (the server did not offer HTTP/2 over TLS: is it a gRPC server?)"
            ));
        }
        src = e.source();
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_never_show_and_must_be_visible_ascii() {
        let t = Token::new("tcal_s3cret");
        assert_eq!(format!("{t:?}"), "Token(<redacted>)");
        t.validate().unwrap();
        let auth = BearerAuth::new(Some(&t)).unwrap();
        assert!(!format!("{auth:?}").contains("s3cret"));

        for bad in ["", "a b", "tab\there", "new\nline", "caf\u{e9}"] {
            let e = Token::new(bad).validate().unwrap_err().to_string();
            assert!(e.contains("bearer token"), "{e}");
            assert!(bad.is_empty() || !e.contains(bad), "{e}");
        }
        let e = Token::new("ab\u{e9}").validate().unwrap_err().to_string();
        assert!(e.contains("character 3 of 3 is not ASCII"), "{e}");
    }

    #[test]
    fn the_interceptor_adds_the_header() {
        let mut auth = BearerAuth::new(Some(&Token::new("abc"))).unwrap();
        let req = auth.call(tonic::Request::new(())).unwrap();
        let v = req.metadata().get("authorization").unwrap();
        assert_eq!(v.to_str().unwrap(), "Bearer abc");
        assert!(v.is_sensitive());
        assert!(!format!("{:?}", req.metadata()).contains("abc"));

        let mut none = BearerAuth::new(None).unwrap();
        let req = none.call(tonic::Request::new(())).unwrap();
        assert!(req.metadata().get("authorization").is_none());
    }

    #[test]
    fn urls_are_classified() {
        assert!(is_https("https://a:1"));
        assert!(is_https("HTTPS://a:1"));
        assert!(!is_https("http://a:1"));
        assert!(is_local_url("http://127.0.0.1:50051"));
        assert!(is_local_url("http://127.1.2.3:1"));
        assert!(is_local_url("http://localhost:1"));
        assert!(is_local_url("http://[::1]:1"));
        assert!(!is_local_url("http://10.0.0.1:1"));
        assert!(!is_local_url("http://example.com:1"));
    }

    #[test]
    fn tls_options_need_https() {
        let e = endpoint("http://127.0.0.1:1", &ConnectOptions::new().tls_domain("x"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an https:// URL"), "{e}");
        let e = endpoint("ftp://127.0.0.1:1", &ConnectOptions::new())
            .unwrap_err()
            .to_string();
        assert!(e.contains("invalid server URL"), "{e}");
        let e = endpoint(
            "https://127.0.0.1:1",
            &ConnectOptions::new().tls_domain("not a name"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("not a DNS name"), "{e}");
    }

    #[test]
    fn bad_ca_files_are_named() {
        let e = TrustedCa::from_file(Path::new("/nonexistent/ca.pem"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/ca.pem"), "{e}");
        let e = TrustedCa::from_pem("ca.pem", "hello")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ca.pem") && e.contains("no PEM certificate"),
            "{e}"
        );
        let e = TrustedCa::from_pem(
            "ca.pem",
            "-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("ca.pem") && e.contains("certificate 1"), "{e}");
        let e = TrustedCa::from_pem(
            "ca.pem",
            "-----BEGIN CERTIFICATE-----\n!!!!\n-----END CERTIFICATE-----\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("ca.pem"), "{e}");
    }
}
