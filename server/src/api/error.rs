//! The only place that turns errors into gRPC statuses. Internal causes are
//! logged and leave the server as a generic message.

use tonic::{Code, Status};
use tracing::error;

use crate::store::StoreError;

/// `INVALID_ARGUMENT` naming the field.
pub(crate) fn invalid(field: &str, message: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {message}"))
}

pub(crate) fn store_status(e: StoreError) -> Status {
    match e {
        StoreError::NotFound { what, id } => Status::not_found(format!("{what} {id} not found")),
        StoreError::Conflict { field, message } => {
            if field == "page_token" {
                invalid(field, message)
            } else {
                Status::already_exists(format!("{field}: {message}"))
            }
        }
        StoreError::InvalidPageToken { token } => invalid(
            "page_token",
            format!("{token:?} is not a token this server issued"),
        ),
        StoreError::Corrupt { what } => {
            error!(%what, "stored data failed verification");
            Status::data_loss(format!("stored data failed verification: {what}"))
        }
        StoreError::LeaseLost { job } => {
            Status::aborted(format!("job {job} is owned by another worker"))
        }
        other => {
            error!(error = %other, "database error");
            Status::internal("internal database error")
        }
    }
}

pub(crate) fn internal(context: &str, e: impl std::fmt::Display) -> Status {
    error!(error = %e, context, "internal error");
    Status::internal(format!("internal error: {context}"))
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
    Some(Status::resource_exhausted(format!(
        "max_message_bytes: {which} of {found} bytes is over the limit of \
         {max_message_bytes} bytes"
    )))
}

/// [`oversize`] for a status a response carries in its headers (a refused
/// request never reaches the handler, so this is where it is renamed).
pub fn name_message_size_limit<B>(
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
}
