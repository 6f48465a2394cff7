//! Authorisation: what the authenticated [`Principal`] may do to a
//! recipient's data. Every RPC that touches a recipient goes through
//! [`ApiState::recipient_for`], so the rule lives in one place.
//!
//! Outside its scope a caller gets `NOT_FOUND`, exactly as for an id that
//! does not exist, so a clinician cannot learn which recipients another
//! clinic has. Inside its scope, an action its role may not take is
//! `PERMISSION_DENIED`.

use tonic::Request;

use super::ApiState;
use super::error::ApiError;
use crate::auth::{AuthError, Principal};
use crate::store::{Recipient, SessionKind, TokenScope};

/// What a call does to a recipient's data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Action {
    Read,
    /// Change metadata, start or cancel fits, activate versions.
    Write,
    Upload(SessionKind),
    Fuse,
    /// Read one calibration version; `active` says whether it is the served one.
    ReadCalibration {
        active: bool,
    },
    /// Ask for recalibration advice or request a recalibration (the phone app).
    Recalibration,
    Delete,
}

/// The caller the auth layer established. Without one (a service used
/// without the layer) nothing is allowed.
pub(crate) fn caller<T>(req: &Request<T>) -> Result<Principal, ApiError> {
    req.extensions()
        .get::<Principal>()
        .cloned()
        .ok_or_else(|| AuthError::Missing.into())
}

/// The actor recorded for an action: the token, with the free-text name
/// the caller gave (e.g. the clinician's name) in parentheses. Without
/// authentication (`--insecure-local`) the given name alone, or `local`.
pub(crate) fn actor_label(p: &Principal, given: &str) -> String {
    let given = given.trim();
    match (p.actor.as_str(), given.is_empty()) {
        ("local", true) => "local".into(),
        ("local", false) => given.into(),
        (actor, true) => actor.into(),
        (actor, false) => format!("{actor} ({given})"),
    }
}

pub(crate) fn require_admin(p: &Principal) -> Result<(), ApiError> {
    match p.scope {
        TokenScope::Admin => Ok(()),
        _ => Err(ApiError::PermissionDenied(
            "this call needs an admin token".into(),
        )),
    }
}

fn hidden(r: &Recipient) -> ApiError {
    ApiError::NotFound(format!("recipient {} not found", r.id))
}

/// May `p` do `action` to recipient `r`?
pub(crate) fn authorize(p: &Principal, r: &Recipient, action: Action) -> Result<(), ApiError> {
    match &p.scope {
        TokenScope::Admin => Ok(()),
        TokenScope::Clinic(c) => {
            if r.clinic_id.as_deref() != Some(c.as_str()) {
                return Err(hidden(r));
            }
            if action == Action::Delete {
                return Err(ApiError::PermissionDenied(
                    "only an admin may delete a recipient".into(),
                ));
            }
            Ok(())
        }
        TokenScope::Recipient(id) => {
            if id != &r.id {
                return Err(hidden(r));
            }
            match action {
                Action::Upload(SessionKind::Wear | SessionKind::Goniometer)
                | Action::Fuse
                | Action::ReadCalibration { active: true }
                | Action::Recalibration => Ok(()),
                _ => Err(ApiError::PermissionDenied(
                    "a device token may only upload wear and goniometer sessions, open Fuse \
                     streams, read the active calibration of its recipient and ask for \
                     recalibration"
                        .into(),
                )),
            }
        }
    }
}

impl ApiState {
    /// Loads recipient `id` and checks that `p` may do `action` to it.
    pub(crate) async fn recipient_for(
        &self,
        p: &Principal,
        id: &str,
        action: Action,
    ) -> Result<Recipient, ApiError> {
        let r = self.store.get_recipient(id).await?;
        authorize(p, &r, action)?;
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::UnixMs;

    fn recipient(id: &str, clinic: Option<&str>) -> Recipient {
        Recipient {
            id: id.into(),
            external_code: id.into(),
            display_name: id.into(),
            sensors: vec![],
            notes: String::new(),
            created_at: UnixMs(0),
            updated_at: UnixMs(0),
            active_version: None,
            clinic_id: clinic.map(str::to_string),
        }
    }

    fn principal(scope: TokenScope) -> Principal {
        Principal {
            actor: "t".into(),
            scope,
        }
    }

    const ALL: [Action; 10] = [
        Action::Read,
        Action::Write,
        Action::Upload(SessionKind::Mocap),
        Action::Upload(SessionKind::Goniometer),
        Action::Upload(SessionKind::Wear),
        Action::Fuse,
        Action::ReadCalibration { active: true },
        Action::ReadCalibration { active: false },
        Action::Recalibration,
        Action::Delete,
    ];

    #[test]
    fn admins_may_do_everything() {
        let p = principal(TokenScope::Admin);
        for a in ALL {
            assert!(authorize(&p, &recipient("r", None), a).is_ok());
            assert!(authorize(&p, &recipient("r", Some("c")), a).is_ok());
        }
    }

    #[test]
    fn clinicians_see_only_their_clinic_and_never_delete() {
        let p = principal(TokenScope::Clinic("c1".into()));
        for a in ALL {
            let other = authorize(&p, &recipient("r", Some("c2")), a).unwrap_err();
            assert!(matches!(other, ApiError::NotFound(_)), "{a:?}");
            let none = authorize(&p, &recipient("r", None), a).unwrap_err();
            assert!(matches!(none, ApiError::NotFound(_)), "{a:?}");
            let own = authorize(&p, &recipient("r", Some("c1")), a);
            if a == Action::Delete {
                assert!(matches!(own, Err(ApiError::PermissionDenied(_))));
            } else {
                assert!(own.is_ok(), "{a:?}");
            }
        }
    }

    #[test]
    fn devices_reach_only_their_recipient_and_only_the_device_actions() {
        let p = principal(TokenScope::Recipient("r1".into()));
        let allowed = [
            Action::Upload(SessionKind::Goniometer),
            Action::Upload(SessionKind::Wear),
            Action::Fuse,
            Action::ReadCalibration { active: true },
            Action::Recalibration,
        ];
        for a in ALL {
            let other = authorize(&p, &recipient("r2", Some("c")), a).unwrap_err();
            assert!(matches!(other, ApiError::NotFound(_)), "{a:?}");
            let own = authorize(&p, &recipient("r1", Some("c")), a);
            if allowed.contains(&a) {
                assert!(own.is_ok(), "{a:?}");
            } else {
                assert!(matches!(own, Err(ApiError::PermissionDenied(_))), "{a:?}");
            }
        }
    }
}
