//! Authentication: who is calling. A bearer token's secret is hashed and
//! looked up (`AuthMode::authenticate`); the tower layer in front of every
//! service (`api::auth_layer`) puts the resulting `Principal` into the
//! request. *What* a principal may reach is decided per RPC in
//! `api::access`, where the resource is known.

use rand::RngCore;
use sha2::{Digest, Sha256};
use tracing::debug;

use crate::store::{Store, StoreError, TokenScope, UnixMs};

/// Every secret starts with this, so a leaked one is recognisable in logs
/// and secret scanners.
const SECRET_PREFIX: &str = "tcal_";

/// Who is calling, established from a valid token.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Principal {
    /// For audit records: `token:{id}` (or `local` without authentication).
    pub(crate) actor: String,
    pub(crate) scope: TokenScope,
}

impl Principal {
    /// The caller when the server runs with `--insecure-local`.
    pub(crate) fn local() -> Principal {
        Principal {
            actor: "local".into(),
            scope: TokenScope::Admin,
        }
    }
}

/// A fresh secret: 256 random bits from the OS-seeded CSPRNG, hex-encoded.
pub fn generate_secret() -> String {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    let mut s = String::with_capacity(SECRET_PREFIX.len() + 64);
    s.push_str(SECRET_PREFIX);
    for b in bytes {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// What the database keeps instead of the secret. A plain SHA-256 is enough:
/// the secret has 256 bits of entropy, there is nothing to guess.
pub fn hash_secret(secret: &str) -> [u8; 32] {
    Sha256::digest(secret.as_bytes()).into()
}

/// The token of an `authorization: Bearer <token>` value. The scheme is
/// case-insensitive (RFC 7235 §2.1), so `bearer` and `BEARER` work too.
fn bearer_token(header: &[u8]) -> Option<&str> {
    let (scheme, token) = std::str::from_utf8(header).ok()?.split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

/// Why a call is refused before it reaches a service.
#[derive(Debug, thiserror::Error)]
pub(crate) enum AuthError {
    #[error("no bearer token")]
    Missing,
    #[error("authorization: expected \"Bearer <token>\"")]
    Malformed,
    #[error("unknown token")]
    Unknown,
    #[error("token revoked")]
    Revoked,
    #[error("token expired")]
    Expired,
    /// The token could not be looked up (the database failed): say so
    /// rather than call a valid token unknown.
    #[error("cannot check the token right now")]
    Lookup(#[source] StoreError),
}

/// How requests are authenticated.
#[derive(Clone, Debug)]
pub(crate) enum AuthMode {
    /// Every call needs a valid bearer token.
    Tokens(Store),
    /// No authentication: every caller is [`Principal::local`]. Only for a
    /// server bound to loopback (`--insecure-local`).
    InsecureLocal,
}

impl AuthMode {
    /// The principal for an `authorization` header value, or why the call
    /// is refused.
    pub(crate) async fn authenticate(&self, header: Option<&[u8]>) -> Result<Principal, AuthError> {
        let store = match self {
            AuthMode::InsecureLocal => return Ok(Principal::local()),
            AuthMode::Tokens(store) => store,
        };
        let header = header.ok_or(AuthError::Missing)?;
        let value = bearer_token(header).ok_or(AuthError::Malformed)?;
        let token = store
            .find_token(&hash_secret(value))
            .await
            .map_err(AuthError::Lookup)?
            .ok_or(AuthError::Unknown)?;
        let now = UnixMs::now();
        if token.revoked_at.is_some() {
            return Err(AuthError::Revoked);
        }
        if !token.is_valid_at(now) {
            return Err(AuthError::Expired);
        }
        debug!(token = %token.id, role = token.scope.role().as_str(), "authenticated");
        Ok(Principal {
            actor: format!("token:{}", token.id),
            scope: token.scope,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_are_long_random_and_prefixed() {
        let a = generate_secret();
        let b = generate_secret();
        assert_ne!(a, b);
        assert!(a.starts_with(SECRET_PREFIX));
        assert_eq!(a.len(), SECRET_PREFIX.len() + 64, "256 bits, hex");
        assert!(
            a[SECRET_PREFIX.len()..]
                .bytes()
                .all(|c| c.is_ascii_hexdigit())
        );
        assert_ne!(hash_secret(&a), hash_secret(&b));
        assert_eq!(hash_secret(&a), hash_secret(&a));
    }

    #[test]
    fn the_stored_hash_is_sha256_of_the_secret() {
        // FIPS 180-2, appendix B.1: SHA-256("abc").
        let hex: String = hash_secret("abc")
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(
            hex,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn the_bearer_scheme_is_matched_case_insensitively() {
        for ok in ["Bearer t1", "bearer t1", "BEARER t1", "bEaReR   t1 "] {
            assert_eq!(bearer_token(ok.as_bytes()), Some("t1"), "{ok}");
        }
        for bad in [
            "Basic t1",
            "Bearer",
            "Bearer ",
            "Bearert1",
            "Bearer\tt1",
            "t1",
        ] {
            assert_eq!(bearer_token(bad.as_bytes()), None, "{bad:?}");
        }
        assert_eq!(bearer_token(&[0xff, b' ', b'x']), None);
    }

    #[tokio::test]
    async fn insecure_local_admits_everyone_as_local() {
        let p = AuthMode::InsecureLocal.authenticate(None).await.unwrap();
        assert_eq!(p, Principal::local());
    }
}
