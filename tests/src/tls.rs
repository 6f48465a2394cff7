//! A certificate the test makes itself, so a server can run with TLS on
//! loopback and a client can trust exactly it.

use std::path::{Path, PathBuf};

/// The one name the certificate is for: clients reach a TLS
/// [`TestServer`](crate::TestServer) as `https://localhost:{port}`.
pub const TLS_DOMAIN: &str = "localhost";

/// A self-signed certificate for [`TLS_DOMAIN`] and its key, as PEM files.
/// Self-signed, the certificate file is also the CA a client trusts
/// (`trunkcal --ca {cert}`).
#[derive(Debug, Clone)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl TlsFiles {
    /// Makes a fresh key and certificate and writes them to
    /// `dir/server.pem` and `dir/server.key`.
    pub fn write(dir: &Path) -> TlsFiles {
        let made = rcgen::generate_simple_self_signed(vec![TLS_DOMAIN.to_string()])
            .expect("rcgen makes a certificate");
        let files = TlsFiles {
            cert: dir.join("server.pem"),
            key: dir.join("server.key"),
        };
        std::fs::write(&files.cert, made.cert.pem()).expect("certificate written");
        std::fs::write(&files.key, made.signing_key.serialize_pem()).expect("key written");
        files
    }
}
