//! `--request-timeout-seconds` for the dashboard: the gRPC deadline layer
//! lets its paths through (its answer is a gRPC status in headers, which a
//! browser's `fetch` reads as an empty `200`), and this middleware bounds
//! them instead, answering a JSON `504` in the API's error shape.

use std::time::Duration;

use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::api::Failure;
use crate::api::error::ApiError;

/// The route's answer, or `504 {"error": {"code": "DEADLINE_EXCEEDED", …}}`
/// once `limit` has passed; the handler's future is dropped with it.
pub(super) async fn deadline(State(limit): State<Duration>, req: Request, next: Next) -> Response {
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(res) => res,
        Err(_) => Failure::from(ApiError::DeadlineExceeded(format!(
            "request_timeout_seconds: the request did not finish within {} s, the server's \
             limit for a call",
            limit.as_secs_f64()
        )))
        .into_response(),
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use axum::Router;
    use axum::body::Body;
    use axum::routing::get;
    use tower::ServiceExt;

    #[tokio::test]
    async fn a_request_past_the_limit_is_a_json_504_and_others_pass() {
        let app = Router::new()
            .route("/never", get(std::future::pending::<&'static str>))
            .route("/now", get(|| async { "ok" }))
            .layer(axum::middleware::from_fn_with_state(
                Duration::from_millis(50),
                super::deadline,
            ));
        let call = |path: &'static str| {
            let app = app.clone();
            async move {
                let res = app
                    .oneshot(http::Request::get(path).body(Body::empty()).unwrap())
                    .await
                    .unwrap();
                let status = res.status();
                let ct = res.headers().get(http::header::CONTENT_TYPE).cloned();
                let body = axum::body::to_bytes(res.into_body(), 1 << 16)
                    .await
                    .unwrap();
                (status, ct, String::from_utf8(body.to_vec()).unwrap())
            }
        };
        let (status, ct, body) = call("/never").await;
        assert_eq!(status, http::StatusCode::GATEWAY_TIMEOUT);
        assert_eq!(ct.unwrap(), "application/json");
        let v: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["error"]["code"], "DEADLINE_EXCEEDED");
        assert!(
            v["error"]["message"]
                .as_str()
                .unwrap()
                .starts_with("request_timeout_seconds: "),
            "{body}"
        );
        let (status, _, body) = call("/now").await;
        assert_eq!((status, body.as_str()), (http::StatusCode::OK, "ok"));
    }
}
