//! The only place that turns errors into gRPC statuses. Internal causes are
//! logged and leave the server as a generic message.

use tonic::Status;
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
