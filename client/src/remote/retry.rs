//! Retrying mutating calls without duplicating them (Google AIP-155). Each
//! logical request gets one fresh `request_id` (a UUID v4); every attempt
//! sends the same id, so the server acts at most once and answers a retry
//! with the first attempt's result, even when that attempt's reply was lost.
//!
//! Only calls that carry an id are retried, and only on UNAVAILABLE: what
//! tonic reports when the connection failed or broke (the request may or
//! may not have arrived) and what the server answers when it is overloaded
//! or shutting down. Other codes are answers and are returned at once.

use std::future::Future;
use std::time::Duration;

use crate::error::{ClientError, Result};

/// How a [`crate::Client`] retries the calls that carry a request id:
/// `max_attempts` in all, waiting a random time in `[d/2, d]` before
/// retry `n`, where `d = initial_backoff × 2^(n-1)` capped at
/// `max_backoff` (exponential backoff with jitter, so clients that failed
/// together do not retry together).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Attempts in all, the first included; 1 never retries.
    pub max_attempts: u32,
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    /// 5 attempts, 250 ms doubling up to 8 s: about 4 s of waiting at most
    /// before the last attempt.
    fn default() -> Self {
        RetryPolicy {
            max_attempts: 5,
            initial_backoff: Duration::from_millis(250),
            max_backoff: Duration::from_secs(8),
        }
    }
}

impl RetryPolicy {
    /// One attempt, no retry.
    pub fn never() -> RetryPolicy {
        RetryPolicy {
            max_attempts: 1,
            ..RetryPolicy::default()
        }
    }

    /// The longest wait before retry `n` (1-based).
    pub fn max_delay(&self, n: u32) -> Duration {
        let doubling = 2u32.saturating_pow(n.saturating_sub(1));
        self.initial_backoff
            .saturating_mul(doubling)
            .min(self.max_backoff)
    }

    /// How long to wait before attempt `attempt + 1` after `attempt` failed
    /// with `e`; `None`: give up and return `e`.
    pub(crate) fn retry_after(&self, attempt: u32, e: &ClientError) -> Option<Duration> {
        if attempt >= self.max_attempts || !retryable(e) {
            return None;
        }
        let d = self.max_delay(attempt);
        Some(rand::random_range(d / 2..=d))
    }

    /// Runs `attempt` until it succeeds, fails for good or the attempts run
    /// out. `attempt` must send the same request id every time.
    pub(crate) async fn run<T, Fut>(&self, mut attempt: impl FnMut() -> Fut) -> Result<T>
    where
        Fut: Future<Output = Result<T>>,
    {
        let mut n = 1;
        loop {
            match attempt().await {
                Err(e) => match self.retry_after(n, &e) {
                    Some(wait) => {
                        tokio::time::sleep(wait).await;
                        n += 1;
                    }
                    None => return Err(e),
                },
                ok => return ok,
            }
        }
    }
}

/// Whether a call that failed with `e` may be sent again (with its id).
pub(crate) fn retryable(e: &ClientError) -> bool {
    e.code() == Some(tonic::Code::Unavailable)
}

/// A fresh request id for one logical request.
pub fn new_request_id() -> String {
    uuid::Uuid::new_v4().to_string()
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicU32, Ordering};

    use super::*;

    fn fast(max_attempts: u32) -> RetryPolicy {
        RetryPolicy {
            max_attempts,
            initial_backoff: Duration::from_millis(1),
            max_backoff: Duration::from_millis(2),
        }
    }

    #[test]
    fn the_backoff_doubles_up_to_its_cap_with_jitter_below_it() {
        let p = RetryPolicy::default();
        let want = [250, 500, 1000, 2000, 4000, 8000, 8000];
        for (n, ms) in (1..).zip(want) {
            assert_eq!(p.max_delay(n), Duration::from_millis(ms), "retry {n}");
        }
        assert_eq!(p.max_delay(1000), p.max_backoff);
        let e: ClientError = tonic::Status::unavailable("down").into();
        for _ in 0..100 {
            let d = p.retry_after(3, &e).unwrap();
            assert!(
                d >= Duration::from_millis(500) && d <= Duration::from_secs(1),
                "{d:?}"
            );
        }
    }

    #[test]
    fn only_unavailable_is_retried_and_never_past_the_last_attempt() {
        let p = fast(3);
        let down: ClientError = tonic::Status::unavailable("down").into();
        assert!(p.retry_after(1, &down).is_some());
        assert!(p.retry_after(3, &down).is_none());
        for code in [
            tonic::Code::InvalidArgument,
            tonic::Code::AlreadyExists,
            tonic::Code::Internal,
            tonic::Code::DeadlineExceeded,
        ] {
            let e: ClientError = tonic::Status::new(code, "x").into();
            assert!(p.retry_after(1, &e).is_none(), "{code:?}");
        }
        assert!(RetryPolicy::never().retry_after(1, &down).is_none());
    }

    #[tokio::test]
    async fn run_stops_at_success_or_after_max_attempts() {
        let calls = AtomicU32::new(0);
        let r: Result<u32> = fast(4)
            .run(|| async {
                let n = calls.fetch_add(1, Ordering::SeqCst) + 1;
                if n < 3 {
                    Err(tonic::Status::unavailable("down").into())
                } else {
                    Ok(n)
                }
            })
            .await;
        assert_eq!(r.unwrap(), 3);
        calls.store(0, Ordering::SeqCst);
        let r: Result<u32> = fast(4)
            .run(|| async {
                calls.fetch_add(1, Ordering::SeqCst);
                Err(tonic::Status::unavailable("down").into())
            })
            .await;
        assert_eq!(r.unwrap_err().code(), Some(tonic::Code::Unavailable));
        assert_eq!(calls.load(Ordering::SeqCst), 4);
    }

    #[test]
    fn ids_are_fresh_uuids() {
        let (a, b) = (new_request_id(), new_request_id());
        assert_ne!(a, b);
        assert_eq!(uuid::Uuid::parse_str(&a).unwrap().get_version_num(), 4);
    }
}
