//! Page tokens a caller can neither read nor forge. The store pages by a
//! keyset position (sequence numbers, global across clinics); handed out
//! as such, a clinic could count the other clinics' recipients and jobs.
//! So the api layer seals the position with ChaCha20-Poly1305 (ring's
//! AEAD) under a key kept in the database (`server_keys`, made on first
//! start, so tokens survive a restart), with the listing's identity (RPC,
//! scope, filters) as associated data: a token from another listing, or
//! another clinic's, or a tampered one, fails to open and is
//! INVALID_ARGUMENT naming `page_token`.
//!
//! Nonces are 96 random bits per token; the bound for random nonces under
//! one key (2^32 tokens for a collision chance of 2^-32) is far beyond any
//! clinic's listings, and a collision would reveal only positions.

use std::fmt;
use std::sync::Arc;

use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use ring::aead::{Aad, CHACHA20_POLY1305, LessSafeKey, NONCE_LEN, Nonce, UnboundKey};
use ring::rand::{SecureRandom, SystemRandom};

use super::error::{ApiError, echo, internal, invalid};
use super::text_limits::PAGE_TOKEN;

/// Seals and opens page tokens under the server's key.
#[derive(Clone)]
pub(crate) struct PageTokens {
    key: Arc<LessSafeKey>,
    rng: SystemRandom,
}

impl fmt::Debug for PageTokens {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PageTokens").finish_non_exhaustive()
    }
}

impl PageTokens {
    /// Under `secret`, the 256-bit key the store keeps.
    pub(crate) fn new(secret: &[u8; 32]) -> PageTokens {
        let key = UnboundKey::new(&CHACHA20_POLY1305, secret)
            .expect("a 32-byte key is a ChaCha20-Poly1305 key");
        PageTokens {
            key: Arc::new(LessSafeKey::new(key)),
            rng: SystemRandom::new(),
        }
    }

    /// The store's position from a caller's `page_token` for `list`;
    /// `None` for the first page (an empty token).
    pub(crate) fn open(&self, list: &str, token: &str) -> Result<Option<String>, ApiError> {
        if token.is_empty() {
            return Ok(None);
        }
        PAGE_TOKEN.check("page_token", token)?;
        let bad = || {
            invalid(
                "page_token",
                format!(
                    "{} is not a token this listing returned (a token works only with the \
                     listing, filters and caller it came from)",
                    echo(token)
                ),
            )
        };
        let mut bytes = URL_SAFE_NO_PAD.decode(token).map_err(|_| bad())?;
        if bytes.len() < NONCE_LEN + CHACHA20_POLY1305.tag_len() {
            return Err(bad());
        }
        let (nonce, sealed) = bytes.split_at_mut(NONCE_LEN);
        let nonce = Nonce::try_assume_unique_for_key(nonce).map_err(|_| bad())?;
        let plain = self
            .key
            .open_in_place(nonce, Aad::from(list.as_bytes()), sealed)
            .map_err(|_| bad())?;
        String::from_utf8(plain.to_vec())
            .map(Some)
            .map_err(|_| bad())
    }

    /// The caller's token for the store's `position` in `list`; empty on
    /// the last page.
    pub(crate) fn seal(&self, list: &str, position: Option<String>) -> Result<String, ApiError> {
        let Some(position) = position else {
            return Ok(String::new());
        };
        let mut nonce = [0u8; NONCE_LEN];
        self.rng
            .fill(&mut nonce)
            .map_err(|_| internal("page token", "the system random source failed"))?;
        let mut sealed = position.into_bytes();
        self.key
            .seal_in_place_append_tag(
                Nonce::assume_unique_for_key(nonce),
                Aad::from(list.as_bytes()),
                &mut sealed,
            )
            .map_err(|_| internal("page token", "sealing failed"))?;
        let mut out = nonce.to_vec();
        out.extend_from_slice(&sealed);
        Ok(URL_SAFE_NO_PAD.encode(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field_of(e: ApiError) -> String {
        match e {
            ApiError::InvalidArgument { field, .. } => field,
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn a_token_opens_only_for_its_listing_and_reveals_nothing() {
        let t = PageTokens::new(&[7; 32]);
        let token = t.seal("recipients|clinic=a", Some("41".into())).unwrap();
        assert!(!token.contains("41"), "{token}");
        assert_eq!(
            t.open("recipients|clinic=a", &token).unwrap().as_deref(),
            Some("41")
        );
        // The same position twice gives two different tokens.
        assert_ne!(
            token,
            t.seal("recipients|clinic=a", Some("41".into())).unwrap()
        );
        for list in ["recipients|clinic=b", "jobs|*", ""] {
            assert_eq!(field_of(t.open(list, &token).unwrap_err()), "page_token");
        }
        // Another server's key, a flipped character, a cut token, garbage.
        let other = PageTokens::new(&[8; 32]);
        assert!(other.open("recipients|clinic=a", &token).is_err());
        let mut flipped = token.clone().into_bytes();
        flipped[20] = if flipped[20] == b'A' { b'B' } else { b'A' };
        let flipped = String::from_utf8(flipped).unwrap();
        for bad in [
            flipped.as_str(),
            &token[..token.len() - 2],
            "41",
            "!!",
            "AAAA",
        ] {
            let e = t.open("recipients|clinic=a", bad).unwrap_err();
            assert_eq!(field_of(e), "page_token", "{bad}");
        }
        assert_eq!(t.open("x", "").unwrap(), None);
        assert_eq!(t.seal("x", None).unwrap(), "");
    }
}
