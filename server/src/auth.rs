//! Authentication: bearer tokens checked by one tower layer in front of
//! every service (health checking excepted). The layer only establishes
//! *who* calls and puts a [`Principal`] into the request; *what* they may
//! reach is decided per RPC in `api::access`, where the resource is known.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use rand::RngCore;
use sha2::{Digest, Sha256};
use tonic::Status;
use tower::{Layer, Service};
use tracing::debug;

use crate::store::{Store, StoreError, TokenScope, UnixMs};

/// Every secret starts with this, so a leaked one is recognisable in logs
/// and secret scanners.
pub const SECRET_PREFIX: &str = "tcal_";

/// Who is calling, established from a valid token.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Principal {
    /// For audit records: `token:{id}` (or `local` without authentication).
    pub actor: String,
    pub scope: TokenScope,
}

impl Principal {
    /// The caller when the server runs with `--insecure-local`.
    pub fn local() -> Principal {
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

/// How requests are authenticated.
#[derive(Clone, Debug)]
pub enum AuthMode {
    /// Every call needs a valid bearer token.
    Tokens(Store),
    /// No authentication: every caller is [`Principal::local`]. Only for a
    /// server bound to loopback (`--insecure-local`).
    InsecureLocal,
}

impl AuthMode {
    /// The principal for an `authorization` header value, or the status
    /// that refuses the call.
    pub async fn authenticate(&self, header: Option<&[u8]>) -> Result<Principal, Status> {
        let store = match self {
            AuthMode::InsecureLocal => return Ok(Principal::local()),
            AuthMode::Tokens(store) => store,
        };
        let header = header.ok_or_else(|| Status::unauthenticated("no bearer token"))?;
        let value = std::str::from_utf8(header)
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .ok_or_else(|| Status::unauthenticated("authorization: expected \"Bearer <token>\""))?;
        let token = store
            .find_token(&hash_secret(value))
            .await
            .map_err(|e: StoreError| {
                tracing::error!(error = %e, "token lookup failed");
                Status::unavailable("cannot check the token right now")
            })?
            .ok_or_else(|| Status::unauthenticated("unknown token"))?;
        let now = UnixMs::now();
        if token.revoked_at.is_some() {
            return Err(Status::unauthenticated("token revoked"));
        }
        if !token.is_valid_at(now) {
            return Err(Status::unauthenticated("token expired"));
        }
        debug!(token = %token.id, role = token.scope.role().as_str(), "authenticated");
        Ok(Principal {
            actor: format!("token:{}", token.id),
            scope: token.scope,
        })
    }
}

/// Health checks stay open so load balancers and probes need no secret.
fn is_exempt(path: &str) -> bool {
    path.starts_with("/grpc.health.v1.Health/")
}

/// The tower layer that authenticates every request.
#[derive(Clone, Debug)]
pub struct AuthLayer {
    mode: Arc<AuthMode>,
}

impl AuthLayer {
    pub fn new(mode: AuthMode) -> Self {
        AuthLayer {
            mode: Arc::new(mode),
        }
    }
}

impl<S> Layer<S> for AuthLayer {
    type Service = Authenticated<S>;
    fn layer(&self, inner: S) -> Self::Service {
        Authenticated {
            inner,
            mode: self.mode.clone(),
        }
    }
}

#[derive(Clone, Debug)]
pub struct Authenticated<S> {
    inner: S,
    mode: Arc<AuthMode>,
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B, R> Service<http::Request<B>> for Authenticated<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>> + Clone + Send + 'static,
    S::Future: Send,
    B: Send + 'static,
    R: Default + Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        // The clone that was driven to readiness serves this call.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let mode = self.mode.clone();
        Box::pin(async move {
            if is_exempt(req.uri().path()) {
                return inner.call(req).await;
            }
            let header = req
                .headers()
                .get(http::header::AUTHORIZATION)
                .map(|v| v.as_bytes().to_vec());
            match mode.authenticate(header.as_deref()).await {
                Ok(principal) => {
                    req.extensions_mut().insert(principal);
                    inner.call(req).await
                }
                Err(status) => Ok(status.into_http()),
            }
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

    #[tokio::test]
    async fn insecure_local_admits_everyone_as_local() {
        let p = AuthMode::InsecureLocal.authenticate(None).await.unwrap();
        assert_eq!(p, Principal::local());
    }
}
