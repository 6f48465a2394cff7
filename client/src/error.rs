//! What can go wrong talking to the server, as one error type.

use std::error::Error as StdError;
use std::time::Duration;

use trunkcal_engine::session::SessionError;

use crate::csv::CsvFileError;

/// What can go wrong talking to the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Nothing answered at the URL (the cause is kept for `--verbose`).
    #[error("server unreachable at {url}")]
    Connect {
        url: String,
        cause: tonic::transport::Error,
    },
    #[error("server unreachable at {url} (no answer within {timeout:?})")]
    Timeout { url: String, timeout: Duration },
    #[error("invalid server URL {url:?}: {message}")]
    BadUrl { url: String, message: String },
    /// The TLS handshake failed (`message` says why and what to try; the
    /// transport error is kept for `--verbose`).
    #[error("TLS handshake with {url} failed: {message}")]
    Tls {
        url: String,
        message: String,
        cause: tonic::transport::Error,
    },
    /// Connection options that cannot work: a bad token, CA file or TLS
    /// setting. Never contains the token.
    #[error("{0}")]
    Options(String),
    /// A gRPC status: `code` is its canonical name (`not_found`, …), then
    /// the server's message if it sent one.
    #[error("{code}{}", if message.is_empty() { String::new() } else { format!(": {message}") })]
    Status {
        code: &'static str,
        message: String,
        status: Box<tonic::Status>,
    },
    #[error(transparent)]
    Csv(#[from] CsvFileError),
    /// Frames (from the server or a file) that do not make a valid session.
    #[error("{context}: {source}")]
    Session {
        context: String,
        #[source]
        source: SessionError,
    },
    /// The server's reply breaks the protocol.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// A request that cannot be sent as given.
    #[error("{0}")]
    Invalid(String),
}

impl ClientError {
    /// What lies under the one-line message, for `--verbose`: the transport
    /// error's causes, or a status's details.
    pub fn detail(&self) -> Option<String> {
        match self {
            ClientError::Connect { cause, .. } | ClientError::Tls { cause, .. } => {
                Some(error_chain(cause))
            }
            ClientError::Status { status, .. } => Some(format!("{status:?}")),
            _ => None,
        }
    }

    /// The gRPC code, for a status error.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            ClientError::Status { status, .. } => Some(status.code()),
            _ => None,
        }
    }
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        ClientError::Status {
            code: code_name(s.code()),
            message: s.message().to_string(),
            status: Box::new(s),
        }
    }
}

/// The canonical snake_case name of a gRPC code (`not_found`).
fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "ok",
        Cancelled => "cancelled",
        Unknown => "unknown",
        InvalidArgument => "invalid_argument",
        DeadlineExceeded => "deadline_exceeded",
        NotFound => "not_found",
        AlreadyExists => "already_exists",
        PermissionDenied => "permission_denied",
        ResourceExhausted => "resource_exhausted",
        FailedPrecondition => "failed_precondition",
        Aborted => "aborted",
        OutOfRange => "out_of_range",
        Unimplemented => "unimplemented",
        Internal => "internal",
        Unavailable => "unavailable",
        DataLoss => "data_loss",
        Unauthenticated => "unauthenticated",
    }
}

pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// An error and its causes on one line.
pub(crate) fn error_chain(e: &(dyn StdError + 'static)) -> String {
    let mut out = e.to_string();
    let mut src = e.source();
    while let Some(s) = src {
        let text = s.to_string();
        if !out.ends_with(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        src = s.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_errors_name_their_code() {
        let e: ClientError = tonic::Status::not_found("recipient x not found").into();
        assert_eq!(e.to_string(), "not_found: recipient x not found");
        assert_eq!(e.code(), Some(tonic::Code::NotFound));
        let e: ClientError = tonic::Status::unimplemented("").into();
        assert_eq!(e.to_string(), "unimplemented");
    }
}
