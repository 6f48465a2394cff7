//! The tower layer in front of every service (health checking excepted):
//! it only establishes *who* calls, with [`AuthMode::authenticate`], and puts
//! the [`Principal`](crate::auth::Principal) into the request; a refusal
//! leaves as a status without reaching any service.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tower::{Layer, Service};

use super::error::ApiError;
use crate::auth::AuthMode;

/// Health checks stay open so load balancers and probes need no secret.
/// The dashboard's page is public and its JSON API authenticates each call
/// itself, with the same [`AuthMode::authenticate`], answering in JSON.
fn is_exempt(path: &str) -> bool {
    path.starts_with("/grpc.health.v1.Health/") || crate::http::is_dashboard_path(path)
}

/// The tower layer that authenticates every request.
#[derive(Clone, Debug)]
pub(crate) struct AuthLayer {
    mode: Arc<AuthMode>,
}

impl AuthLayer {
    pub(crate) fn new(mode: AuthMode) -> Self {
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
pub(crate) struct Authenticated<S> {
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
                Err(refused) => Ok(ApiError::from(refused).into_http()),
            }
        })
    }
}
