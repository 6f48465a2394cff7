//! Per-caller quotas: counts of things a caller has open (Fuse streams,
//! uploads in progress) and a token bucket for the upload rate. Both are
//! keyed by the caller's actor (`token:{id}`), behind a std mutex held for a
//! few instructions, and forget a caller that has nothing open or has been
//! idle long enough to refill.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Which limit [`Gauge::take`] hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum GaugeFull {
    /// All callers together.
    Total,
    /// This caller.
    PerKey,
}

/// Open things per caller, with a limit per caller and one in total.
#[derive(Debug, Clone)]
pub(crate) struct Gauge {
    per_key: usize,
    total: usize,
    open: Arc<Mutex<HashMap<String, usize>>>,
}

/// One open thing counted by a [`Gauge`]; dropping it frees the place.
#[derive(Debug)]
pub(crate) struct Slot {
    open: Arc<Mutex<HashMap<String, usize>>>,
    key: String,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Gauge {
    pub(crate) fn new(per_key: usize, total: usize) -> Self {
        Gauge {
            per_key,
            total,
            open: Arc::default(),
        }
    }

    pub(crate) fn take(&self, key: &str) -> Result<Slot, GaugeFull> {
        let mut m = lock(&self.open);
        if m.values().sum::<usize>() >= self.total {
            return Err(GaugeFull::Total);
        }
        if m.get(key).copied().unwrap_or(0) >= self.per_key {
            return Err(GaugeFull::PerKey);
        }
        *m.entry(key.to_string()).or_insert(0) += 1;
        Ok(Slot {
            open: self.open.clone(),
            key: key.to_string(),
        })
    }

    #[cfg(test)]
    fn keys(&self) -> usize {
        lock(&self.open).len()
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        let mut m = lock(&self.open);
        if let Some(n) = m.get_mut(&self.key) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.key);
            }
        }
    }
}

/// A token bucket per caller: it holds `per_minute` units and refills at
/// `per_minute` a minute, so a caller may burst a minute's worth and then
/// keeps to the rate.
#[derive(Debug, Clone)]
pub(crate) struct RateLimiter {
    per_minute: u64,
    buckets: Arc<Mutex<HashMap<String, Bucket>>>,
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    level: f64,
    at: Instant,
}

/// Above this many callers, buckets that have refilled (the same as no
/// bucket) are dropped on the next take.
const SWEEP_ABOVE: usize = 64;

impl RateLimiter {
    pub(crate) fn new(per_minute: u64) -> Self {
        RateLimiter {
            per_minute,
            buckets: Arc::default(),
        }
    }

    pub(crate) fn per_minute(&self) -> u64 {
        self.per_minute
    }

    fn refilled(&self, b: Bucket, now: Instant) -> f64 {
        let cap = self.per_minute as f64;
        let elapsed = now.saturating_duration_since(b.at).as_secs_f64();
        (b.level + elapsed * cap / 60.0).min(cap)
    }

    /// Takes `n` units from `key`'s bucket at `now`, or takes nothing and
    /// says how long until the bucket holds `n` (`None`: never, `n` is more
    /// than it holds).
    pub(crate) fn take(&self, key: &str, n: u64, now: Instant) -> Result<(), Option<Duration>> {
        let cap = self.per_minute as f64;
        let mut m = lock(&self.buckets);
        if m.len() > SWEEP_ABOVE {
            m.retain(|_, b| self.refilled(*b, now) < cap);
        }
        let level = m.get(key).map(|b| self.refilled(*b, now)).unwrap_or(cap);
        let want = n as f64;
        if want > level {
            return Err((want <= cap).then(|| {
                Duration::from_secs_f64((want - level) * 60.0 / cap.max(f64::MIN_POSITIVE))
            }));
        }
        m.insert(
            key.to_string(),
            Bucket {
                level: level - want,
                at: now,
            },
        );
        Ok(())
    }

    #[cfg(test)]
    fn keys(&self) -> usize {
        lock(&self.buckets).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gauge_counts_per_key_and_in_total_and_forgets_idle_keys() {
        let g = Gauge::new(2, 3);
        let a1 = g.take("a").unwrap();
        let a2 = g.take("a").unwrap();
        assert_eq!(g.take("a").unwrap_err(), GaugeFull::PerKey);
        let b1 = g.take("b").unwrap();
        assert_eq!(g.take("c").unwrap_err(), GaugeFull::Total);
        assert_eq!(g.keys(), 2, "a refused key leaves no entry");
        drop(a1);
        let c1 = g.take("c").unwrap();
        drop((a2, b1, c1));
        assert_eq!(g.keys(), 0);
    }

    #[test]
    fn the_bucket_allows_a_minutes_burst_then_the_rate() {
        let r = RateLimiter::new(600); // 10 a second
        let t0 = Instant::now();
        r.take("a", 600, t0).unwrap();
        assert_eq!(
            r.take("a", 10, t0),
            Err(Some(Duration::from_secs(1))),
            "empty: 10 more after a second"
        );
        r.take("b", 600, t0).unwrap();
        r.take("a", 10, t0 + Duration::from_secs(1)).unwrap();
        assert!(r.take("a", 1, t0 + Duration::from_secs(1)).is_err());
        assert_eq!(r.take("a", 601, t0), Err(None), "more than it ever holds");
        // A minute later it is full again, and no fuller.
        let later = t0 + Duration::from_secs(600);
        r.take("a", 600, later).unwrap();
        assert!(r.take("a", 1, later).is_err());
    }

    #[test]
    fn buckets_of_idle_callers_are_dropped() {
        let r = RateLimiter::new(60);
        let t0 = Instant::now();
        for i in 0..=SWEEP_ABOVE {
            r.take(&format!("k{i}"), 1, t0).unwrap();
        }
        assert_eq!(r.keys(), SWEEP_ABOVE + 1);
        // Two seconds later each has refilled (1 a second): all are dropped.
        r.take("new", 1, t0 + Duration::from_secs(2)).unwrap();
        assert_eq!(r.keys(), 1);
    }
}
