//! Per-caller quotas: counts of things a caller has open (Fuse streams,
//! uploads in progress) and token buckets for the upload and Fuse rates. Both
//! are keyed by the caller's actor (`token:{id}`), behind a std mutex held for
//! a few instructions, and forget a caller that has nothing open or has been
//! idle long enough to refill. One server-wide [`Budget`] bounds the bytes
//! of frames held for uploads and recordings in progress, with a share per
//! caller so that one token can never hold it all.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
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

/// A server-wide budget of bytes, shared by every holder: a holder reserves
/// before it allocates, and its [`Reservation`] gives the bytes back when
/// dropped, so the sum held can never pass the limit.
#[derive(Debug, Clone)]
pub(crate) struct Budget {
    limit: u64,
    per_key_limit: u64,
    meter: Arc<Meter>,
    /// Bytes each key (a caller) holds now; a key holding nothing has no entry.
    by_key: Arc<Mutex<HashMap<String, u64>>>,
}

/// Why a [`Reservation`] could not grow, with what is held now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum BudgetFull {
    /// This caller's share: what the caller holds now.
    PerKey(u64),
    /// All callers together: what they hold now.
    Total(u64),
}

/// What a [`Budget`] holds now and the most it ever held: tests read it to
/// check a flood stayed within the limit.
#[derive(Debug, Default)]
struct Meter {
    held: AtomicU64,
    peak: AtomicU64,
}

/// A view of a [`Budget`]'s use, for tests and operators.
#[derive(Debug, Clone)]
pub struct BudgetMeter(Arc<Meter>);

impl BudgetMeter {
    /// Bytes reserved now.
    pub fn held(&self) -> u64 {
        self.0.held.load(Ordering::SeqCst)
    }

    /// The most bytes ever reserved at once.
    pub fn peak(&self) -> u64 {
        self.0.peak.load(Ordering::SeqCst)
    }
}

/// Bytes taken from a [`Budget`]; it can grow, and gives all back on drop.
#[derive(Debug)]
pub(crate) struct Reservation {
    meter: Arc<Meter>,
    by_key: Arc<Mutex<HashMap<String, u64>>>,
    key: String,
    limit: u64,
    per_key_limit: u64,
    bytes: u64,
}

impl Budget {
    /// A budget of `limit` bytes of which one key may hold `per_key_limit`
    /// at most, so one caller can never take it all from the others.
    pub(crate) fn new(limit: u64, per_key_limit: u64) -> Self {
        Budget {
            limit,
            per_key_limit: per_key_limit.min(limit),
            meter: Arc::default(),
            by_key: Arc::default(),
        }
    }

    pub(crate) fn limit(&self) -> u64 {
        self.limit
    }

    pub(crate) fn per_key_limit(&self) -> u64 {
        self.per_key_limit
    }

    /// Keys holding bytes now (a key that holds nothing leaves no entry).
    #[cfg(test)]
    fn keys(&self) -> usize {
        self.by_key.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    pub(crate) fn meter(&self) -> BudgetMeter {
        BudgetMeter(self.meter.clone())
    }

    /// An empty reservation held for `key`, to [`Reservation::grow`].
    pub(crate) fn reserve(&self, key: &str) -> Reservation {
        Reservation {
            meter: self.meter.clone(),
            by_key: self.by_key.clone(),
            key: key.to_string(),
            limit: self.limit,
            per_key_limit: self.per_key_limit,
            bytes: 0,
        }
    }
}

impl Reservation {
    /// Takes `n` more bytes, or nothing if that would pass this key's share
    /// or the limit of all keys together.
    pub(crate) fn grow(&mut self, n: u64) -> Result<(), BudgetFull> {
        // The key's entry is locked for the whole step, so two reservations
        // of one key cannot both pass its share.
        let mut by_key = self.by_key.lock().unwrap_or_else(|e| e.into_inner());
        let mine = by_key.get(&self.key).copied().unwrap_or(0);
        if mine.saturating_add(n) > self.per_key_limit {
            return Err(BudgetFull::PerKey(mine));
        }
        let m = &self.meter;
        let mut held = m.held.load(Ordering::SeqCst);
        loop {
            let want = held.saturating_add(n);
            if want > self.limit {
                return Err(BudgetFull::Total(held));
            }
            match m
                .held
                .compare_exchange(held, want, Ordering::SeqCst, Ordering::SeqCst)
            {
                Ok(_) => {
                    m.peak.fetch_max(want, Ordering::SeqCst);
                    if n > 0 {
                        by_key.insert(self.key.clone(), mine + n);
                    }
                    self.bytes += n;
                    return Ok(());
                }
                Err(now) => held = now,
            }
        }
    }

    pub(crate) fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Gives back up to `n` bytes (what was stored and is no longer held).
    pub(crate) fn shrink(&mut self, n: u64) {
        let n = n.min(self.bytes);
        if n == 0 {
            return;
        }
        let mut by_key = self.by_key.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(mine) = by_key.get_mut(&self.key) {
            *mine = mine.saturating_sub(n);
            if *mine == 0 {
                by_key.remove(&self.key);
            }
        }
        self.meter.held.fetch_sub(n, Ordering::SeqCst);
        self.bytes -= n;
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.shrink(self.bytes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_never_holds_more_than_its_limit_and_frees_on_drop() {
        let b = Budget::new(100, 100);
        let mut r1 = b.reserve("a");
        let mut r2 = b.reserve("b");
        r1.grow(60).unwrap();
        assert_eq!(
            r2.grow(41),
            Err(BudgetFull::Total(60)),
            "refused whole, nothing taken"
        );
        r2.grow(40).unwrap();
        assert_eq!((b.meter().held(), b.meter().peak()), (100, 100));
        drop(r1);
        assert_eq!(b.meter().held(), 40);
        r2.grow(60).unwrap();
        assert_eq!(r2.bytes(), 100);
        drop(r2);
        assert_eq!((b.meter().held(), b.meter().peak()), (0, 100));
    }

    #[test]
    fn one_key_never_holds_more_than_its_share_so_others_still_fit() {
        let b = Budget::new(100, 40);
        let mut a1 = b.reserve("device-a");
        let mut a2 = b.reserve("device-a");
        a1.grow(30).unwrap();
        assert_eq!(
            a2.grow(11),
            Err(BudgetFull::PerKey(30)),
            "a second upload of the same caller counts against the same share"
        );
        a2.grow(10).unwrap();
        assert_eq!(a1.grow(1), Err(BudgetFull::PerKey(40)));
        // However many reservations device-a opens, the rest stays for others.
        let mut other = b.reserve("clinic-b");
        other.grow(40).unwrap();
        let mut third = b.reserve("device-c");
        third.grow(20).unwrap();
        assert_eq!(third.grow(1), Err(BudgetFull::Total(100)));
        drop((a1, a2));
        assert_eq!(b.keys(), 2, "a key that holds nothing leaves no entry");
        assert_eq!(b.meter().held(), 60);
        drop((other, third));
        assert_eq!((b.keys(), b.meter().held()), (0, 0));
    }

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
