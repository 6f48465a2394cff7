//! Retries that do not duplicate (Google AIP-155). A mutating RPC may carry
//! a client-chosen `request_id`; the first call with it acts and records the
//! id with what it made, in the same transaction (`store::requests`). A
//! retry from the same caller with the same id and the same request gets
//! that result back instead of acting twice; the same id with another
//! request is refused. Ids are scoped to the caller (the token), so one
//! caller's id never returns another caller's result, and honoured for
//! 30 days (`store::requests::RETENTION`).
//!
//! A replay returns the resource the first call made or changed, as it is
//! now (a job may have finished since, an activated version may have been
//! activated again).

use std::future::Future;

use prost::Message;
use sha2::{Digest, Sha256};

use super::ApiState;
use super::convert::{parse_calibration, parse_job, parse_recipient, parse_request, parse_session};
use super::error::{ApiError, internal, invalid};
use crate::auth::Principal;
use crate::store::{
    CalibrationRecord, JobRecord, RecalibrationRequestRecord, Recipient, RequestKey, SessionRecord,
    StoreError,
};

/// The longest `request_id` accepted; a UUID has 36 characters.
pub(crate) const MAX_REQUEST_ID_LEN: usize = 64;

/// The request's fingerprint: the RPC's name, then each message's encoding
/// with its length in front (so two message sequences never hash alike by
/// shifting bytes between messages). The request id itself is taken out of
/// the request before it is added.
pub(crate) struct RequestHash {
    rpc: &'static str,
    hasher: Sha256,
    buf: Vec<u8>,
}

impl RequestHash {
    pub(crate) fn new(rpc: &'static str) -> RequestHash {
        let mut hasher = Sha256::new();
        hasher.update(rpc.as_bytes());
        hasher.update([0u8]);
        RequestHash {
            rpc,
            hasher,
            buf: Vec::new(),
        }
    }

    pub(crate) fn add(&mut self, m: &impl Message) {
        self.buf.clear();
        m.encode(&mut self.buf)
            .expect("a Vec grows to fit any message");
        self.hasher.update((self.buf.len() as u64).to_le_bytes());
        self.hasher.update(&self.buf);
    }

    /// The key of `p`'s request with `request_id` (the request's field
    /// `field`), or `None` for an empty id: without one, nothing is recorded
    /// and a retry acts again. INVALID_ARGUMENT for an id that is too long
    /// or has other characters than a UUID's alphabet and `_ . ~`.
    pub(crate) fn key(
        self,
        p: &Principal,
        field: &str,
        request_id: &str,
    ) -> Result<Option<RequestKey>, ApiError> {
        if request_id.is_empty() {
            return Ok(None);
        }
        check_request_id(field, request_id)?;
        let digest = self.hasher.finalize();
        Ok(Some(RequestKey {
            caller: p.actor.clone(),
            request_id: request_id.to_string(),
            rpc: self.rpc,
            request_hash: digest.iter().map(|b| format!("{b:02x}")).collect(),
        }))
    }
}

/// INVALID_ARGUMENT on `field` unless `request_id` is empty or at most
/// [`MAX_REQUEST_ID_LEN`] characters of a UUID's alphabet and `_ . ~`. The
/// value is never echoed: it can be anything the client sent.
pub(crate) fn check_request_id(field: &str, request_id: &str) -> Result<(), ApiError> {
    let allowed = |b: u8| b.is_ascii_alphanumeric() || b"-_.~".contains(&b);
    if request_id.len() > MAX_REQUEST_ID_LEN || !request_id.bytes().all(allowed) {
        return Err(invalid(
            field,
            format!(
                "at most {MAX_REQUEST_ID_LEN} characters of A-Z a-z 0-9 - _ . ~ \
                 (a UUID is recommended)"
            ),
        ));
    }
    Ok(())
}

/// The key of a one-message request `m` (its request id already taken out).
pub(crate) fn request_key(
    p: &Principal,
    rpc: &'static str,
    request_id: &str,
    m: &impl Message,
) -> Result<Option<RequestKey>, ApiError> {
    let mut h = RequestHash::new(rpc);
    h.add(m);
    h.key(p, "request_id", request_id)
}

/// What a keyed call came to.
#[derive(Debug)]
pub(crate) enum Once<T> {
    /// This call acted; what the store returned.
    Acted(T),
    /// An earlier call with the same id acted: the name of the resource it
    /// returned.
    Replayed(String),
}

impl ApiState {
    /// Runs the store write `act` (which must record `key` in its
    /// transaction) unless an earlier call with `key` already did: then
    /// the resource it made. Two calls with the same id at once: the one
    /// that commits second rolls back on the id's unique key and replays the
    /// first.
    pub(crate) async fn once<T>(
        &self,
        key: Option<&RequestKey>,
        act: impl Future<Output = Result<T, StoreError>>,
    ) -> Result<Once<T>, ApiError> {
        let Some(key) = key else {
            return Ok(Once::Acted(act.await?));
        };
        if let Some(name) = self.recorded(key).await? {
            return Ok(Once::Replayed(name));
        }
        match act.await {
            Ok(t) => Ok(Once::Acted(t)),
            Err(StoreError::AlreadyExists {
                field: "request_id",
                ..
            }) => self
                .recorded(key)
                .await?
                .map(Once::Replayed)
                .ok_or_else(|| {
                    internal(
                        "request_id",
                        "the id's unique key refused a write but no row holds it",
                    )
                }),
            Err(e) => Err(e.into()),
        }
    }

    /// The resource an earlier call with `key`'s id made; INVALID_ARGUMENT
    /// when that call was another request.
    async fn recorded(&self, key: &RequestKey) -> Result<Option<String>, ApiError> {
        let Some(r) = self.store.recorded_request(key).await? else {
            return Ok(None);
        };
        if r.rpc != key.rpc || r.request_hash != key.request_hash {
            return Err(invalid(
                "request_id",
                format!(
                    "this id was already used for another request ({} that made {}); a \
                     retry must repeat the request exactly, a new request needs a new id",
                    r.rpc, r.resource
                ),
            ));
        }
        Ok(Some(r.resource))
    }

    pub(crate) async fn replayed_recipient(&self, name: &str) -> Result<Recipient, ApiError> {
        let id = stored(parse_recipient("request_id", name))?;
        Ok(self.store.get_recipient(&id).await?)
    }

    pub(crate) async fn replayed_session(&self, name: &str) -> Result<SessionRecord, ApiError> {
        let (_, id) = stored(parse_session("request_id", name))?;
        Ok(self.store.get_session(&id).await?)
    }

    pub(crate) async fn replayed_job(&self, name: &str) -> Result<JobRecord, ApiError> {
        let id = stored(parse_job("request_id", name))?;
        Ok(self.store.get_job(&id).await?)
    }

    pub(crate) async fn replayed_calibration(
        &self,
        name: &str,
    ) -> Result<CalibrationRecord, ApiError> {
        let (r, v) = stored(parse_calibration("request_id", name))?;
        Ok(self.store.get_calibration(&r, v).await?)
    }

    pub(crate) async fn replayed_recalibration_request(
        &self,
        name: &str,
    ) -> Result<RecalibrationRequestRecord, ApiError> {
        let (_, id) = stored(parse_request("request_id", name))?;
        Ok(self.store.get_recalibration_request(&id).await?)
    }
}

/// A stored resource name that does not parse is the server's fault.
fn stored<T>(parsed: Result<T, ApiError>) -> Result<T, ApiError> {
    parsed.map_err(|e| internal("stored request_id result", e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::TokenScope;
    use trunkcal_proto::v1 as pb;

    fn caller(actor: &str) -> Principal {
        Principal {
            actor: actor.into(),
            scope: TokenScope::Admin,
        }
    }

    fn activate(actor: &str) -> pb::ActivateCalibrationRequest {
        pb::ActivateCalibrationRequest {
            name: "recipients/r/calibrations/1".into(),
            actor: actor.into(),
            ..Default::default()
        }
    }

    #[test]
    fn an_empty_id_is_no_key() {
        let k = request_key(&caller("local"), "X", "", &activate("a")).unwrap();
        assert_eq!(k, None);
    }

    #[test]
    fn ids_are_bounded_and_named_in_the_error() {
        let uuid = "3f2b8c1e-9d4a-4b7e-8f00-1c2d3e4f5a6b";
        assert!(request_key(&caller("local"), "X", uuid, &activate("a")).is_ok());
        for bad in ["a b", "é", "x\n", &"a".repeat(MAX_REQUEST_ID_LEN + 1)] {
            let e = request_key(&caller("local"), "X", bad, &activate("a")).unwrap_err();
            assert!(e.to_string().starts_with("request_id: at most 64"), "{e}");
            // Never echoed: an id can be anything the client sent.
            assert!(!e.to_string().contains(bad), "{e}");
        }
    }

    #[test]
    fn the_hash_tells_requests_and_rpcs_apart_but_not_callers() {
        let key = |actor: &str, rpc: &'static str, who: &str| {
            request_key(&caller(actor), rpc, "id-1", &activate(who))
                .unwrap()
                .unwrap()
        };
        let a = key("token:a", "ActivateCalibration", "Dr A");
        assert_eq!(a, key("token:a", "ActivateCalibration", "Dr A"));
        assert_ne!(
            a.request_hash,
            key("token:a", "ActivateCalibration", "Dr B").request_hash
        );
        assert_ne!(
            a.request_hash,
            key("token:a", "StartCalibration", "Dr A").request_hash
        );
        let b = key("token:b", "ActivateCalibration", "Dr A");
        assert_eq!(a.request_hash, b.request_hash);
        assert_ne!(a.caller, b.caller);
    }

    #[test]
    fn message_boundaries_are_part_of_the_hash() {
        let chunk = |n: usize| pb::FrameChunk {
            frames: vec![pb::Frame::default(); n],
        };
        let digest = |parts: &[usize]| {
            let mut h = RequestHash::new("UploadSession");
            for &n in parts {
                h.add(&chunk(n));
            }
            h.key(&caller("local"), "header.request_id", "id")
                .unwrap()
                .unwrap()
                .request_hash
        };
        assert_eq!(digest(&[2, 1]), digest(&[2, 1]));
        assert_ne!(digest(&[2, 1]), digest(&[1, 2]));
        assert_ne!(digest(&[3]), digest(&[1, 2]));
    }
}
