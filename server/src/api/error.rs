//! The only place that turns errors into gRPC statuses. Every layer below
//! has its own error type; the api layer converts them into [`ApiError`]
//! (what went wrong, for the caller), and [`From<ApiError> for Status`]
//! picks the code. Internal causes are logged and leave the server as a
//! generic message.

use tonic::{Code, Status};
use tracing::error;

use crate::auth::AuthError;
use crate::monitor::MonitorError;
use crate::store::StoreError;
use trunkcal_engine::calibration::OwnPriorError;
use trunkcal_engine::session::SessionError;

/// An RPC's refusal or failure, by what the caller can do about it. Each
/// variant is one gRPC code; the message is the status message.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ApiError {
    /// A request field is malformed or out of range.
    #[error("{field}: {message}")]
    InvalidArgument { field: String, message: String },
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    AlreadyExists(String),
    /// Valid, but not in the current state (no active calibration yet, a
    /// request already resolved).
    #[error("{0}")]
    FailedPrecondition(String),
    #[error("{0}")]
    PermissionDenied(String),
    #[error("{0}")]
    Unauthenticated(String),
    /// A limit is reached; the message names it.
    #[error("{0}")]
    ResourceExhausted(String),
    #[error("{0}")]
    Aborted(String),
    /// Overload or shutdown: the call may be retried (the message says so).
    #[error("{0}")]
    Unavailable(String),
    /// The call took longer than the limit the message names.
    #[error("{0}")]
    DeadlineExceeded(String),
    /// Stored data failed its checksum or decoding.
    #[error("stored data failed verification: {0}")]
    DataLoss(String),
    /// A fault of the server: `cause` is logged, `message` is all the
    /// caller learns.
    #[error("{message}")]
    Internal { message: String, cause: String },
}

/// How many characters of a caller's value an error message repeats.
pub(crate) const ECHO_CHARS: usize = 80;

/// The longest status message this server sends, in bytes. grpc-core
/// clients drop a status whose metadata passes 16 KB and report
/// RESOURCE_EXHAUSTED instead of the real code; one KB is far below that.
pub(crate) const MAX_STATUS_MESSAGE_BYTES: usize = 1024;

/// A caller's value as an error message repeats it: quoted, and cut to
/// [`ECHO_CHARS`] characters with an ellipsis and the full length, so a
/// 1 MB label gives a one-line message. Every message that echoes input
/// goes through this (or [`echo_list`]).
pub(crate) fn echo(value: &str) -> String {
    let mut chars = value.chars();
    let head: String = chars.by_ref().take(ECHO_CHARS).collect();
    if chars.next().is_none() {
        format!("{head:?}")
    } else {
        format!("{head:?}… ({} bytes)", value.len())
    }
}

/// A list of the caller's values, as [`echo`] cuts one: at most a few
/// items, and the count.
pub(crate) fn echo_list<S: AsRef<str>>(values: &[S]) -> String {
    const ITEMS: usize = 4;
    let shown: Vec<String> = values
        .iter()
        .take(ITEMS)
        .map(|v| echo(v.as_ref()))
        .collect();
    if values.len() > ITEMS {
        format!("[{}, … ({} in all)]", shown.join(", "), values.len())
    } else {
        format!("[{}]", shown.join(", "))
    }
}

/// The backstop behind [`echo`]: a message longer than
/// [`MAX_STATUS_MESSAGE_BYTES`] (a lower layer's error that repeats its
/// input) keeps its start and its end, where the reason usually is.
fn bounded_message(m: String) -> String {
    if m.len() <= MAX_STATUS_MESSAGE_BYTES {
        return m;
    }
    let keep = MAX_STATUS_MESSAGE_BYTES / 2 - 8;
    let mut head_end = keep;
    while !m.is_char_boundary(head_end) {
        head_end -= 1;
    }
    let mut tail_start = m.len() - keep;
    while !m.is_char_boundary(tail_start) {
        tail_start += 1;
    }
    format!("{} … {}", &m[..head_end], &m[tail_start..])
}

/// `INVALID_ARGUMENT` naming the field.
pub(crate) fn invalid(field: &str, message: impl std::fmt::Display) -> ApiError {
    ApiError::InvalidArgument {
        field: field.to_string(),
        message: message.to_string(),
    }
}

/// The calibration `name`, given in `field`, cannot be the prior of a
/// goniometer fit (`CalibrationSpec.lean_on_calibration`): every reason is
/// the state of that version, so `FAILED_PRECONDITION` naming both.
pub(crate) fn own_prior_refused(field: &str, name: &str, e: OwnPriorError) -> ApiError {
    ApiError::FailedPrecondition(format!("{field}: {name} cannot be leaned on: {e}"))
}

/// A server fault while doing `context`; `e` goes to the log only.
pub(crate) fn internal(context: &str, e: impl std::fmt::Display) -> ApiError {
    ApiError::Internal {
        message: format!("internal error: {context}"),
        cause: e.to_string(),
    }
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Status {
        let code = match &e {
            ApiError::InvalidArgument { .. } => Code::InvalidArgument,
            ApiError::NotFound(_) => Code::NotFound,
            ApiError::AlreadyExists(_) => Code::AlreadyExists,
            ApiError::FailedPrecondition(_) => Code::FailedPrecondition,
            ApiError::PermissionDenied(_) => Code::PermissionDenied,
            ApiError::Unauthenticated(_) => Code::Unauthenticated,
            ApiError::ResourceExhausted(_) => Code::ResourceExhausted,
            ApiError::Aborted(_) => Code::Aborted,
            ApiError::Unavailable(_) => Code::Unavailable,
            ApiError::DeadlineExceeded(_) => Code::DeadlineExceeded,
            ApiError::DataLoss(what) => {
                error!(%what, "stored data failed verification");
                Code::DataLoss
            }
            ApiError::Internal { message, cause } => {
                error!(error = %cause, "{message}");
                Code::Internal
            }
        };
        Status::new(code, bounded_message(e.to_string()))
    }
}

/// The dashboard's JSON API answers with the very status a gRPC call gets;
/// this maps it to HTTP (google.rpc's published mapping, `code.proto`) and
/// names the code in the body, so the page can tell a refused action
/// (`FAILED_PRECONDITION`, 400) from bad input (`INVALID_ARGUMENT`, 400).
pub(crate) fn http_status(s: &Status) -> (http::StatusCode, &'static str) {
    use http::StatusCode as H;
    match s.code() {
        Code::Ok => (H::OK, "OK"),
        Code::Cancelled => (H::from_u16(499).unwrap_or(H::BAD_REQUEST), "CANCELLED"),
        Code::Unknown => (H::INTERNAL_SERVER_ERROR, "UNKNOWN"),
        Code::InvalidArgument => (H::BAD_REQUEST, "INVALID_ARGUMENT"),
        Code::DeadlineExceeded => (H::GATEWAY_TIMEOUT, "DEADLINE_EXCEEDED"),
        Code::NotFound => (H::NOT_FOUND, "NOT_FOUND"),
        Code::AlreadyExists => (H::CONFLICT, "ALREADY_EXISTS"),
        Code::PermissionDenied => (H::FORBIDDEN, "PERMISSION_DENIED"),
        Code::ResourceExhausted => (H::TOO_MANY_REQUESTS, "RESOURCE_EXHAUSTED"),
        Code::FailedPrecondition => (H::BAD_REQUEST, "FAILED_PRECONDITION"),
        Code::Aborted => (H::CONFLICT, "ABORTED"),
        Code::OutOfRange => (H::BAD_REQUEST, "OUT_OF_RANGE"),
        Code::Unimplemented => (H::NOT_IMPLEMENTED, "UNIMPLEMENTED"),
        Code::Internal => (H::INTERNAL_SERVER_ERROR, "INTERNAL"),
        Code::Unavailable => (H::SERVICE_UNAVAILABLE, "UNAVAILABLE"),
        Code::DataLoss => (H::INTERNAL_SERVER_ERROR, "DATA_LOSS"),
        Code::Unauthenticated => (H::UNAUTHORIZED, "UNAUTHENTICATED"),
    }
}

impl ApiError {
    /// A stream the server's shutdown ends.
    pub(crate) fn shutting_down() -> ApiError {
        ApiError::Unavailable("server shutting down".into())
    }

    /// The status as an HTTP response, for a tower layer that refuses a
    /// request before any service sees it.
    pub(crate) fn into_http<B: Default>(self) -> http::Response<B> {
        Status::from(self).into_http()
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        match e {
            StoreError::NotFound { what, id } => {
                ApiError::NotFound(format!("{what} {id} not found"))
            }
            StoreError::AlreadyExists { field, message } => {
                ApiError::AlreadyExists(format!("{field}: {message}"))
            }
            StoreError::FailedPrecondition { field, message } => {
                ApiError::FailedPrecondition(format!("{field}: {message}"))
            }
            StoreError::InvalidArgument { field, message } => invalid(field, message),
            StoreError::InvalidPageToken { token } => invalid(
                "page_token",
                format!("{} is not a token this server issued", echo(&token)),
            ),
            StoreError::Corrupt { what } => ApiError::DataLoss(what),
            StoreError::LeaseLost { job } => {
                ApiError::Aborted(format!("job {job} is owned by another worker"))
            }
            StoreError::Overloaded(cause) => {
                tracing::warn!(error = %cause, "database overloaded");
                ApiError::Unavailable(
                    "the server is overloaded (its database is busy); nothing was changed: \
                     retry with backoff"
                        .into(),
                )
            }
            StoreError::Unavailable(cause) => {
                tracing::warn!(error = %cause, "database unreachable");
                // The cause names the database (see store::db::probe), never
                // its password; a connection cut mid-call says only that.
                ApiError::Unavailable(format!(
                    "the server's database is unreachable ({}); nothing was changed: retry \
                     with backoff",
                    unreachable_cause(&cause)
                ))
            }
            StoreError::Full(cause) => {
                tracing::error!(error = %cause, "database full");
                ApiError::ResourceExhausted(
                    "the server's storage is full (its disk, or --max-db-bytes): nothing was \
                     written; reads and Fuse go on, and the same call passes once space is freed"
                        .into(),
                )
            }
            other @ (StoreError::Invariant(_)
            | StoreError::Database(_)
            | StoreError::Migrate(_)) => ApiError::Internal {
                message: "internal database error".into(),
                cause: other.to_string(),
            },
        }
    }
}

/// What a client is told of a lost database: the probe's own words (they
/// name the database), else the kind of failure.
fn unreachable_cause(e: &sqlx::Error) -> String {
    match e {
        sqlx::Error::Io(io) => io.to_string(),
        sqlx::Error::PoolClosed => "the connection pool is closed".into(),
        _ => "the connection to it was lost".into(),
    }
}

impl From<MonitorError> for ApiError {
    fn from(e: MonitorError) -> ApiError {
        match e {
            MonitorError::Store(e) => e.into(),
            MonitorError::Corrupt(what) => internal("drift evidence", what),
            MonitorError::Drift(e) => ApiError::FailedPrecondition(format!("drift analysis: {e}")),
        }
    }
}

/// A session that fails validation as a whole, as the field of the upload
/// (`UploadSessionRequest`) it concerns.
impl From<SessionError> for ApiError {
    fn from(e: SessionError) -> ApiError {
        let field = match &e {
            SessionError::NoSensors
            | SessionError::BadSensorName(_)
            | SessionError::DuplicateSensor(_) => "header.sensors".to_string(),
            SessionError::Empty => "chunk".to_string(),
            SessionError::TimeNotFinite { frame, .. }
            | SessionError::TimeBackwards { frame, .. } => format!("frames[{frame}].t"),
            SessionError::ReferenceNotFinite { frame, field, .. } => {
                format!("frames[{frame}].{field}")
            }
            SessionError::WrongSensorCount { frame, .. }
            | SessionError::PartialReading { frame, .. } => format!("frames[{frame}].accel"),
            SessionError::UnknownLabel(_) => "label".to_string(),
        };
        invalid(&field, e)
    }
}

impl From<AuthError> for ApiError {
    fn from(e: AuthError) -> ApiError {
        if let AuthError::Lookup(cause) = &e {
            error!(error = %cause, "token lookup failed");
            return ApiError::Unavailable(e.to_string());
        }
        ApiError::Unauthenticated(e.to_string())
    }
}

// Handlers return `Status` (the generated traits want it); these let them
// use `?` on the lower layers' results directly.

impl From<StoreError> for Status {
    fn from(e: StoreError) -> Status {
        ApiError::from(e).into()
    }
}

impl From<MonitorError> for Status {
    fn from(e: MonitorError) -> Status {
        ApiError::from(e).into()
    }
}

/// tonic refuses a message over `max_decoding_message_size` (or a response
/// over `max_encoding_message_size`) with `OUT_OF_RANGE` in its own words;
/// past a limit this service says `RESOURCE_EXHAUSTED` and names it.
pub(crate) fn oversize(s: &Status, max_message_bytes: usize) -> Option<Status> {
    if s.code() != Code::OutOfRange {
        return None;
    }
    let m = s.message();
    let which = if m.starts_with("Error, decoded message length too large") {
        "a request message"
    } else if m.starts_with("Error, encoded message length too large") {
        "a response message"
    } else {
        return None;
    };
    let found = m
        .split("found ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .unwrap_or("?");
    Some(
        ApiError::ResourceExhausted(format!(
            "max_message_bytes: {which} of {found} bytes is over the limit of \
             {max_message_bytes} bytes"
        ))
        .into(),
    )
}

/// [`oversize`] for a status a response carries in its headers (a refused
/// request never reaches the handler, so this is where it is renamed).
pub(crate) fn name_message_size_limit<B>(
    mut res: http::Response<B>,
    max_message_bytes: usize,
) -> http::Response<B> {
    let renamed =
        Status::from_header_map(res.headers()).and_then(|s| oversize(&s, max_message_bytes));
    if let Some(s) = renamed {
        let h = res.headers_mut();
        for name in [
            Status::GRPC_STATUS,
            Status::GRPC_MESSAGE,
            Status::GRPC_STATUS_DETAILS,
        ] {
            h.remove(name);
        }
        if let Err(e) = s.add_header(h) {
            error!(error = %e, "renaming a message size status");
        }
    }
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tonics_size_refusals_become_resource_exhausted_naming_the_limit() {
        let tonic = Status::out_of_range(
            "Error, decoded message length too large: found 65563 bytes, the limit is: 65536 bytes",
        );
        let s = oversize(&tonic, 65536).unwrap();
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert_eq!(
            s.message(),
            "max_message_bytes: a request message of 65563 bytes is over the limit of 65536 bytes"
        );
        assert!(oversize(&Status::out_of_range("page 9 of 3"), 1).is_none());
        let res = name_message_size_limit(tonic.into_http::<()>(), 65536);
        let back = Status::from_header_map(res.headers()).unwrap();
        assert_eq!((back.code(), back.message()), (s.code(), s.message()));
    }

    #[test]
    fn store_errors_keep_their_codes_and_messages() {
        let cases = [
            (
                StoreError::NotFound {
                    what: "session",
                    id: "s1".into(),
                },
                Code::NotFound,
                "session s1 not found",
            ),
            (
                StoreError::AlreadyExists {
                    field: "external_code",
                    message: "taken".into(),
                },
                Code::AlreadyExists,
                "external_code: taken",
            ),
            (
                StoreError::FailedPrecondition {
                    field: "name",
                    message: "the request is already resolved".into(),
                },
                Code::FailedPrecondition,
                "name: the request is already resolved",
            ),
            (
                StoreError::InvalidArgument {
                    field: "out",
                    message: "not UTF-8".into(),
                },
                Code::InvalidArgument,
                "out: not UTF-8",
            ),
            (
                StoreError::Invariant("secret detail".into()),
                Code::Internal,
                "internal database error",
            ),
            (
                StoreError::from(sqlx::Error::PoolTimedOut),
                Code::Unavailable,
                "the server is overloaded (its database is busy); nothing was changed: retry \
                 with backoff",
            ),
            (
                StoreError::from(sqlx::Error::Io(std::io::Error::new(
                    std::io::ErrorKind::ConnectionRefused,
                    "PostgreSQL database tc at db:5432 cannot be reached: refused",
                ))),
                Code::Unavailable,
                "the server's database is unreachable (PostgreSQL database tc at db:5432 cannot \
                 be reached: refused); nothing was changed: retry with backoff",
            ),
            (
                StoreError::from(sqlx::Error::PoolClosed),
                Code::Unavailable,
                "the server's database is unreachable (the connection pool is closed); nothing \
                 was changed: retry with backoff",
            ),
            (
                StoreError::Database(sqlx::Error::Protocol("secret detail".into())),
                Code::Internal,
                "internal database error",
            ),
            (
                StoreError::LeaseLost { job: "j".into() },
                Code::Aborted,
                "job j is owned by another worker",
            ),
            (
                StoreError::Corrupt {
                    what: "chunk 3".into(),
                },
                Code::DataLoss,
                "stored data failed verification: chunk 3",
            ),
        ];
        for (e, code, message) in cases {
            let s = Status::from(e);
            assert_eq!((s.code(), s.message()), (code, message));
        }
    }

    #[test]
    fn echoed_values_are_cut_and_every_message_is_bounded() {
        assert_eq!(echo("s1"), "\"s1\"");
        let long = "é".repeat(1_000_000);
        let e = echo(&long);
        assert!(e.chars().count() < ECHO_CHARS + 30, "{e}");
        assert!(e.ends_with("… (2000000 bytes)"), "{e}");
        let names: Vec<String> = (0..100_000).map(|i| format!("s{i}")).collect();
        let l = echo_list(&names);
        assert!(l.len() < 100 && l.ends_with("… (100000 in all)]"), "{l}");
        // A lower layer's message that repeats a megabyte keeps its ends.
        let s = Status::from(invalid(
            "frames[3].label",
            format!("unknown label {long:?} (expected upright, …)"),
        ));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(
            s.message().len() <= MAX_STATUS_MESSAGE_BYTES,
            "{}",
            s.message().len()
        );
        assert!(s.message().starts_with("frames[3].label: unknown label"));
        assert!(s.message().ends_with("(expected upright, …)"));
    }

    #[test]
    fn internal_causes_stay_in_the_log() {
        let s = Status::from(internal("job spec", "key must be a string at line 1"));
        assert_eq!(s.code(), Code::Internal);
        assert_eq!(s.message(), "internal error: job spec");
    }

    /// The invariant the layering rests on: no module but this one builds a
    /// status or names a code (a `Status` type in a signature is fine).
    #[test]
    fn statuses_are_built_only_here() {
        fn rust_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
            for entry in std::fs::read_dir(dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    rust_files(&path, out);
                } else if path.extension().is_some_and(|e| e == "rs") {
                    out.push(path);
                }
            }
        }
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let this = src.join("api").join("error.rs");
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        assert!(files.len() > 10, "{files:?}");
        let mut found = Vec::new();
        for path in files.iter().filter(|p| **p != this) {
            let text = std::fs::read_to_string(path).unwrap();
            for (n, line) in text.lines().enumerate() {
                for needle in ["Status::", "Code::"] {
                    // A whole word: `ExitCode::` is another type.
                    let hit = line.match_indices(needle).any(|(i, _)| {
                        !line[..i]
                            .chars()
                            .next_back()
                            .is_some_and(|c| c.is_alphanumeric() || c == '_')
                    });
                    if hit {
                        found.push(format!("{}:{}: {line}", path.display(), n + 1));
                    }
                }
            }
        }
        assert!(found.is_empty(), "{}", found.join("\n"));
    }
}
