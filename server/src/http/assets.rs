//! The page and its static files, embedded at compile time (no build step,
//! nothing to install beside the binary), served with their content type,
//! an ETag (a hash of the bytes, so a browser revalidates and a new build
//! is never served stale) and headers that keep the page to itself.

use std::sync::OnceLock;

use axum::Router;
use axum::body::Body;
use axum::extract::Path;
use axum::routing::get;
use http::{HeaderMap, HeaderValue, Response, StatusCode, header};
use sha2::{Digest, Sha256};

struct Asset {
    path: &'static str,
    content_type: &'static str,
    bytes: &'static [u8],
}

const INDEX: &[u8] = include_bytes!("assets/index.html");

const ASSETS: &[Asset] = &[
    Asset {
        path: "app.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/app.js"),
    },
    Asset {
        path: "api.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/api.js"),
    },
    Asset {
        path: "ui.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/ui.js"),
    },
    Asset {
        path: "recipient.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/recipient.js"),
    },
    Asset {
        path: "compare.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/compare.js"),
    },
    Asset {
        path: "svg.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/svg.js"),
    },
    Asset {
        path: "style.css",
        content_type: "text/css; charset=utf-8",
        bytes: include_bytes!("assets/style.css"),
    },
    Asset {
        path: "vendor/uPlot.iife.min.js",
        content_type: "text/javascript; charset=utf-8",
        bytes: include_bytes!("assets/vendor/uPlot.iife.min.js"),
    },
    Asset {
        path: "vendor/uPlot.min.css",
        content_type: "text/css; charset=utf-8",
        bytes: include_bytes!("assets/vendor/uPlot.min.css"),
    },
];

/// The ETag of each asset (index last), computed once.
fn etags() -> &'static Vec<String> {
    static TAGS: OnceLock<Vec<String>> = OnceLock::new();
    TAGS.get_or_init(|| {
        ASSETS
            .iter()
            .map(|a| a.bytes)
            .chain(std::iter::once(INDEX))
            .map(|b| {
                let h = Sha256::digest(b);
                let hex: String = h[..12].iter().map(|x| format!("{x:02x}")).collect();
                format!("\"{hex}\"")
            })
            .collect()
    })
}

fn serve(
    headers: &HeaderMap,
    bytes: &'static [u8],
    content_type: &str,
    etag: &str,
) -> Response<Body> {
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag));
    let mut res = if fresh {
        let mut r = Response::new(Body::empty());
        *r.status_mut() = StatusCode::NOT_MODIFIED;
        r
    } else {
        Response::new(Body::from(bytes))
    };
    let h = res.headers_mut();
    if let Ok(v) = HeaderValue::from_str(content_type) {
        h.insert(header::CONTENT_TYPE, v);
    }
    if let Ok(v) = HeaderValue::from_str(etag) {
        h.insert(header::ETAG, v);
    }
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    secure(h);
    res
}

/// Headers on every dashboard response: no sniffing, no framing, no
/// referrer, scripts and styles only from this server (uPlot sets inline
/// styles on its elements, hence `style-src 'unsafe-inline'`; charts are
/// exported through `blob:` and `data:` URLs).
pub(super) fn secure(h: &mut HeaderMap) {
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'; \
             frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
        ),
    );
}

async fn index(headers: HeaderMap) -> Response<Body> {
    let tag = &etags()[ASSETS.len()];
    serve(&headers, INDEX, "text/html; charset=utf-8", tag)
}

async fn asset(Path(path): Path<String>, headers: HeaderMap) -> Response<Body> {
    match ASSETS.iter().position(|a| a.path == path) {
        Some(i) => serve(
            &headers,
            ASSETS[i].bytes,
            ASSETS[i].content_type,
            &etags()[i],
        ),
        None => {
            let mut r = Response::new(Body::from(format!("no asset {path}\n")));
            *r.status_mut() = StatusCode::NOT_FOUND;
            secure(r.headers_mut());
            r
        }
    }
}

async fn no_favicon() -> StatusCode {
    StatusCode::NO_CONTENT
}

pub(super) fn routes() -> Router {
    Router::new()
        .route("/", get(index))
        // The page routes in the browser; a recipient's URL loads the same page.
        .route("/recipients/{id}", get(index))
        .route("/assets/{*path}", get(asset))
        .route("/favicon.ico", get(no_favicon))
}
