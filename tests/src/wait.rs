//! Waiting on a condition instead of sleeping a guessed amount: a test
//! that needs something to have happened (a job to run, a slot to be taken,
//! a token to expire) polls the state it expects until a deadline.

use std::fmt::Debug;
use std::time::Duration;

/// How often [`wait_until`] looks again. Short: the waits are on local
/// servers, and each look is one cheap call.
const POLL: Duration = Duration::from_millis(10);

/// What a check in [`wait_until`] may answer: `true`, `Some(v)` or `Ok(v)`
/// when the condition holds; otherwise what it saw instead, which the
/// timeout's panic message repeats.
pub trait Ready {
    type Value;
    fn ready(self) -> Result<Self::Value, String>;
}

impl Ready for bool {
    type Value = ();
    fn ready(self) -> Result<(), String> {
        if self { Ok(()) } else { Err("false".into()) }
    }
}

impl<T> Ready for Option<T> {
    type Value = T;
    fn ready(self) -> Result<T, String> {
        self.ok_or_else(|| "None".into())
    }
}

impl<T, E: Debug> Ready for Result<T, E> {
    type Value = T;
    fn ready(self) -> Result<T, String> {
        self.map_err(|e| format!("{e:?}"))
    }
}

/// Runs `check` until it is ready and returns its value; panics, naming
/// `what` and the last thing `check` saw, if `within` passes first. The
/// check always runs at least once, and once more at the deadline.
///
/// ```no_run
/// # async fn f(mut c: trunkcal_e2e::Clients, name: String) {
/// use std::time::Duration;
/// use trunkcal_e2e::{get_job, wait_until};
/// use trunkcal_proto::v1 as pb;
/// let running = wait_until(Duration::from_secs(30), "the job runs", async || {
///     let j = get_job(&mut c, &name).await;
///     if j.state() == pb::JobState::Running { Ok(j) } else { Err(j) }
/// })
/// .await;
/// # }
/// ```
pub async fn wait_until<R: Ready>(
    within: Duration,
    what: &str,
    mut check: impl AsyncFnMut() -> R,
) -> R::Value {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        let last = match check().await.ready() {
            Ok(v) => return v,
            Err(seen) => seen,
        };
        let now = tokio::time::Instant::now();
        if now >= deadline {
            panic!("waited {within:?} until {what}; last saw: {last}");
        }
        tokio::time::sleep(POLL.min(deadline - now)).await;
    }
}
