//! The clinic dashboard, served beside the gRPC services on the same port
//! (so TLS, keep-alive and the limits are the server's own): the page and
//! its assets, embedded in the binary ([`assets`]), and a small JSON API
//! under `/api/v1/` ([`api`]) whose every handler calls the tonic service
//! method a gRPC client would, with the caller authenticated exactly as the
//! auth layer does it. No rule about who may see or do what lives here.

mod api;
mod assets;
mod deadline;
mod json;

use std::time::Duration;

use axum::Router;

use crate::api::ApiState;
use crate::auth::AuthMode;

/// Paths the dashboard owns; the gRPC auth layer lets them through, since
/// the page itself is public and the API authenticates each call itself
/// (answering in JSON rather than in gRPC trailers).
pub(crate) fn is_dashboard_path(path: &str) -> bool {
    path == "/"
        || path == "/favicon.ico"
        || path.starts_with("/assets/")
        || path.starts_with("/recipients/")
        || path.starts_with("/api/v1/")
}

/// What the handlers share.
#[derive(Clone, Debug)]
pub(crate) struct Web {
    pub(crate) api: ApiState,
    pub(crate) auth: std::sync::Arc<AuthMode>,
}

/// The dashboard's routes: the page, its assets and the JSON API, each
/// bounded by `request_timeout` (answered in JSON, see [`deadline`]).
pub(crate) fn router(api: ApiState, auth: AuthMode, request_timeout: Duration) -> Router {
    let web = Web {
        api,
        auth: std::sync::Arc::new(auth),
    };
    assets::routes()
        .merge(api::routes(web))
        .layer(axum::middleware::from_fn_with_state(
            request_timeout,
            deadline::deadline,
        ))
}
