//! Why a claimed job made no version, and what becomes of it: a failure
//! that may pass sends the job back to the queue; any other fails it with
//! a message for the caller, the internals going to the log only.

use std::fmt::Display;

use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub(crate) enum JobError {
    /// The database was busy or out of reach: the job is released to the
    /// queue and tried again.
    #[error("{context}: {source}")]
    Transient {
        context: String,
        #[source]
        source: StoreError,
    },
    /// The job cannot succeed as specified (a session the engine refuses,
    /// a source version gone): it fails with this message.
    #[error("{0}")]
    Failed(String),
    /// A fault of the server: the job fails with `message`; `detail` is
    /// logged, not shown.
    #[error("{message}")]
    Internal { message: String, detail: String },
}

impl JobError {
    /// A store error met while doing `context` (e.g. `training_session 5b1c`).
    pub(crate) fn store(context: impl Display, e: StoreError) -> JobError {
        if e.is_transient() {
            return JobError::Transient {
                context: context.to_string(),
                source: e,
            };
        }
        match e {
            StoreError::NotFound { .. } | StoreError::Corrupt { .. } => {
                JobError::Failed(format!("{context}: {e}"))
            }
            e => JobError::internal(format!("{context}: the database failed"), e),
        }
    }

    pub(crate) fn internal(message: impl Into<String>, detail: impl Display) -> JobError {
        JobError::Internal {
            message: message.into(),
            detail: detail.to_string(),
        }
    }

    /// An engine refusal: its reason is the job's error.
    pub(crate) fn failed(e: impl Display) -> JobError {
        JobError::Failed(e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn store_errors_are_retried_failed_or_kept_internal() {
        let busy = JobError::store(
            "training_session s1",
            StoreError::Database(sqlx::Error::PoolTimedOut),
        );
        assert!(matches!(busy, JobError::Transient { .. }), "{busy:?}");
        let gone = JobError::store(
            "training_session s1",
            StoreError::NotFound {
                what: "session",
                id: "s1".into(),
            },
        );
        assert_eq!(
            gone.to_string(),
            r#"training_session s1: session "s1" not found"#
        );
        let broken = JobError::store(
            "version 3",
            StoreError::Database(sqlx::Error::Protocol("secret detail".into())),
        );
        assert_eq!(broken.to_string(), "version 3: the database failed");
        assert!(
            matches!(&broken, JobError::Internal { detail, .. } if detail.contains("secret detail"))
        );
    }
}
