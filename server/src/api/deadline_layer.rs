//! The tower layer that bounds how long a call may take, by its kind: a
//! unary (or server-streaming) call must answer within
//! `--request-timeout-seconds`; an upload may take as long as it keeps
//! sending (its handler bounds the wait for each message with
//! `--upload-idle-seconds`), and a Fuse stream answers at once and then
//! lives as long as the client streams.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tower::{Layer, Service};

use super::error::ApiError;

/// Calls whose response waits on the client's stream, bounded by progress
/// rather than total time.
fn is_client_streaming(path: &str) -> bool {
    matches!(
        path,
        "/trunkcal.v1.SessionService/UploadSession" | "/trunkcal.v1.FuseService/Fuse"
    )
}

/// See the module documentation.
#[derive(Clone, Copy, Debug)]
pub(crate) struct DeadlineLayer {
    request_timeout: Duration,
}

impl DeadlineLayer {
    pub(crate) fn new(request_timeout: Duration) -> Self {
        DeadlineLayer { request_timeout }
    }
}

impl<S> Layer<S> for DeadlineLayer {
    type Service = Deadline<S>;
    fn layer(&self, inner: S) -> Self::Service {
        Deadline {
            inner,
            request_timeout: self.request_timeout,
        }
    }
}

#[derive(Clone, Debug)]
pub(crate) struct Deadline<S> {
    inner: S,
    request_timeout: Duration,
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B, R> Service<http::Request<B>> for Deadline<S>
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

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        // The clone that was driven to readiness serves this call.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let limit = self.request_timeout;
        Box::pin(async move {
            // The dashboard bounds its own routes, answering in JSON.
            let path = req.uri().path();
            if is_client_streaming(path) || crate::http::is_dashboard_path(path) {
                return inner.call(req).await;
            }
            match tokio::time::timeout(limit, inner.call(req)).await {
                Ok(res) => res,
                Err(_) => Ok(ApiError::DeadlineExceeded(format!(
                    "request_timeout_seconds: the call did not finish within {} s, the \
                     server's limit for a call",
                    limit.as_secs()
                ))
                .into_http()),
            }
        })
    }
}
