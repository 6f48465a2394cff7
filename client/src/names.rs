//! Resource names as people type them: a bare id or a full name, resolved
//! against a recipient where the kind needs one. Parsing a name the server
//! sent is `trunkcal_proto::wire`'s (typed names); these helpers only build
//! the string a request carries.

use crate::error::{ClientError, Result};

/// `x` or `recipients/x` → `recipients/x`.
pub fn recipient_name(id_or_name: &str) -> String {
    prefixed("recipients/", id_or_name)
}

/// A session name, or a session id of `recipient`.
pub fn session_name(name: &str, recipient: Option<&str>) -> Result<String> {
    child_name(
        name,
        recipient,
        "sessions",
        "session name (recipients/ID/sessions/ID)",
    )
}

/// A calibration name, or a version number of `recipient`.
pub fn calibration_name(name: &str, recipient: Option<&str>) -> Result<String> {
    child_name(
        name,
        recipient,
        "calibrations",
        "calibration name (recipients/ID/calibrations/VERSION)",
    )
}

/// `x` or `jobs/x` → `jobs/x`.
pub fn job_name(id_or_name: &str) -> String {
    prefixed("jobs/", id_or_name)
}

/// `id_or_name`, with `prefix` in front unless it starts with it.
fn prefixed(prefix: &str, id_or_name: &str) -> String {
    if id_or_name.starts_with(prefix) {
        id_or_name.to_string()
    } else {
        format!("{prefix}{id_or_name}")
    }
}

/// `name` if it is a full name (it has a `/`), else `name` as an id in
/// `recipient`'s `collection`; `full` says what a full name looks like.
fn child_name(name: &str, recipient: Option<&str>, collection: &str, full: &str) -> Result<String> {
    if name.contains('/') {
        return Ok(name.to_string());
    }
    match recipient {
        Some(r) => Ok(format!("{}/{collection}/{name}", recipient_name(r))),
        None => Err(ClientError::Invalid(format!(
            "{name:?}: give the full {full} or --recipient"
        ))),
    }
}

/// The recipient part of a `recipients/{r}/…` name.
pub fn parent_recipient(name: &str) -> Option<String> {
    let mut parts = name.split('/');
    match (parts.next(), parts.next()) {
        (Some("recipients"), Some(id)) if !id.is_empty() => Some(format!("recipients/{id}")),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_resolve() {
        assert_eq!(recipient_name("ab"), "recipients/ab");
        assert_eq!(recipient_name("recipients/ab"), "recipients/ab");
        assert_eq!(
            session_name("s1", Some("ab")).unwrap(),
            "recipients/ab/sessions/s1"
        );
        assert!(session_name("s1", None).is_err());
        assert_eq!(
            calibration_name("3", Some("recipients/ab")).unwrap(),
            "recipients/ab/calibrations/3"
        );
        assert_eq!(job_name("j"), "jobs/j");
        assert_eq!(
            parent_recipient("recipients/ab/sessions/x").as_deref(),
            Some("recipients/ab")
        );
        assert_eq!(parent_recipient("jobs/x"), None);
    }
}
