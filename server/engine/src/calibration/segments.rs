//! Holds and transitions of a motion-capture trial, found from its
//! reference angle (known at training), for the segment folds of
//! [`crate::fusion::ModelSearch::CvMinimumSegments`] (docs/accuracy.md §11).

use crate::fusion::{
    BLOCK_GAP_S, Reach, SEGMENT_MIN_HOLD_S, SEGMENT_SPEED_WINDOW_S, SEGMENT_STILL_DEG_S,
    SegmentPart,
};

/// One trial's training rows cut into segments: per row (in the order
/// given) its segment within the trial and its part, and which segments
/// are holds.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct TrialSegments {
    pub(super) rows: Vec<(u32, SegmentPart)>,
    pub(super) holds: Vec<bool>,
}

/// The reference speed at each row, °/s: the norm of the pitch and roll
/// change across the centred [`SEGMENT_SPEED_WINDOW_S`] (0 where the window
/// holds one row only).
fn speeds(t: &[f64], refs: &[(f64, f64)]) -> Vec<f64> {
    let half = SEGMENT_SPEED_WINDOW_S / 2.0;
    let (mut lo, mut hi) = (0usize, 0usize);
    (0..t.len())
        .map(|i| {
            while t[lo] < t[i] - half {
                lo += 1;
            }
            while hi + 1 < t.len() && t[hi + 1] <= t[i] + half {
                hi += 1;
            }
            let dt = t[hi] - t[lo];
            if dt <= 0.0 {
                return 0.0;
            }
            let (dp, dr) = (refs[hi].0 - refs[lo].0, refs[hi].1 - refs[lo].1);
            dp.hypot(dr) / dt
        })
        .collect()
}

/// Cuts one trial's training rows (times ascending, reference pitch and
/// roll in degrees) into holds — runs where the reference speed stays below
/// [`SEGMENT_STILL_DEG_S`] for at least [`SEGMENT_MIN_HOLD_S`] — and the
/// transitions between, before and after them, and marks the rows within
/// [`BLOCK_GAP_S`] of a neighbouring segment. `None` if the trial has no
/// hold (the caller's fallback).
pub(super) fn trial_segments(t: &[f64], refs: &[(f64, f64)]) -> Option<TrialSegments> {
    debug_assert_eq!(t.len(), refs.len());
    let still: Vec<bool> = speeds(t, refs)
        .into_iter()
        .map(|v| v < SEGMENT_STILL_DEG_S)
        .collect();
    // Per row: whether it lies in a hold (a long enough still run).
    let mut in_hold = vec![false; t.len()];
    let mut i = 0;
    while i < t.len() {
        let mut j = i;
        while j + 1 < t.len() && still[j + 1] == still[i] {
            j += 1;
        }
        if still[i] && t[j] - t[i] >= SEGMENT_MIN_HOLD_S {
            in_hold[i..=j].fill(true);
        }
        i = j + 1;
    }
    if !in_hold.contains(&true) {
        return None;
    }
    // Segments: maximal runs of hold or not-hold rows; per segment its
    // first and last row.
    let mut bounds: Vec<(usize, usize)> = Vec::new();
    for (r, &h) in in_hold.iter().enumerate() {
        match bounds.last_mut() {
            Some(b) if in_hold[b.0] == h => b.1 = r,
            _ => bounds.push((r, r)),
        }
    }
    let n = bounds.len();
    // How many segments on one side are within the gap of row `r` of
    // segment `s`: at most two (see `Reach`).
    let reach = |within: &dyn Fn(usize) -> bool| match (within(1), within(2)) {
        (false, _) => Reach::None,
        (true, false) => Reach::One,
        (true, true) => Reach::Two,
    };
    let mut rows = Vec::with_capacity(t.len());
    for (s, &(first, end)) in bounds.iter().enumerate() {
        for r in first..=end {
            // Within the gap of segment s − k's last row / s + k's first row.
            let back = reach(&|k| s >= k && t[r] - t[bounds[s - k].1] <= BLOCK_GAP_S);
            let fwd = reach(&|k| s + k < n && t[bounds[s + k].0] - t[r] <= BLOCK_GAP_S);
            rows.push((s as u32, SegmentPart { back, fwd }));
        }
    }
    Some(TrialSegments {
        rows,
        holds: bounds.iter().map(|b| in_hold[b.0]).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 100 Hz; pitch holds at 0, 30 and 0° for 3 s each with 1 s linear
    /// moves between (30°/s), plus a short 0.5 s pause mid-move.
    fn trajectory() -> (Vec<f64>, Vec<(f64, f64)>) {
        let mut t = Vec::new();
        let mut r = Vec::new();
        let pitch = |s: f64| -> f64 {
            match s {
                s if s < 3.0 => 0.0,
                s if s < 4.0 => 30.0 * (s - 3.0),
                s if s < 7.0 => 30.0,
                s if s < 7.5 => 30.0 - 30.0 * (s - 7.0),
                s if s < 8.0 => 15.0,
                s if s < 8.5 => 15.0 - 30.0 * (s - 8.0),
                _ => 0.0,
            }
        };
        for i in 0..1150 {
            let s = i as f64 / 100.0;
            t.push(s);
            r.push((pitch(s), 0.0));
        }
        (t, r)
    }

    #[test]
    fn holds_and_transitions_are_recovered_with_their_gaps() {
        let (t, r) = trajectory();
        let seg = trial_segments(&t, &r).unwrap();
        // Hold, move, hold, move (with its 0.5 s pause), hold.
        assert_eq!(seg.holds, vec![true, false, true, false, true]);
        let seg_at = |s: f64| seg.rows[(s * 100.0).round() as usize].0;
        for (s, want) in [(1.0, 0), (3.5, 1), (5.5, 2), (8.0, 3), (10.5, 4)] {
            assert_eq!(seg_at(s), want, "at {s} s");
        }
        // Boundaries within the speed window of the true ones.
        let first_of = |k: u32| t[seg.rows.iter().position(|r| r.0 == k).unwrap()];
        for (k, b) in [(1, 3.0), (2, 4.0), (3, 7.0), (4, 8.5)] {
            assert!((first_of(k) - b).abs() <= SEGMENT_SPEED_WINDOW_S, "{k}");
        }
        // Parts: every row's reach matches its distance to the segments
        // around it.
        let first_row = |k: u32| seg.rows.iter().position(|r| r.0 == k).map(|j| t[j]);
        let last_row = |k: u32| seg.rows.iter().rposition(|r| r.0 == k).map(|j| t[j]);
        let count = |f: &dyn Fn(u32) -> bool| (1..=3).take_while(|&k| f(k)).count();
        for (i, &(s, part)) in seg.rows.iter().enumerate() {
            let back =
                count(&|k| s >= k && last_row(s - k).is_some_and(|e| t[i] - e <= BLOCK_GAP_S));
            let fwd = count(&|k| first_row(s + k).is_some_and(|b| b - t[i] <= BLOCK_GAP_S));
            assert_eq!(
                (part.back as usize, part.fwd as usize),
                (back, fwd),
                "row {i}"
            );
        }
        // The 1 s moves are found shorter than the gap (their slow ends
        // count as still): the gap of the hold before reaches the next.
        assert!(seg.rows.iter().any(|r| r.1.fwd == Reach::Two));
        assert!(seg.rows.iter().any(|r| r.1.back == Reach::Two));
    }

    #[test]
    fn a_trial_that_never_holds_still_has_no_segments() {
        // A slow, never-ending rotation at 25°/s, and a still trial with
        // pauses shorter than a hold.
        let t: Vec<f64> = (0..1000).map(|i| i as f64 / 100.0).collect();
        let moving: Vec<(f64, f64)> = t.iter().map(|s| (25.0 * s, 0.0)).collect();
        assert_eq!(trial_segments(&t, &moving), None);
        let pausing: Vec<(f64, f64)> = t
            .iter()
            .map(|s| {
                let k = (s / 1.5).floor();
                let u = s - 1.5 * k;
                (30.0 * k + 30.0 * u.min(1.0), 0.0)
            })
            .collect();
        assert_eq!(trial_segments(&t, &pausing), None);
    }

    #[test]
    fn a_trial_held_throughout_is_one_hold() {
        let t: Vec<f64> = (0..500).map(|i| i as f64 / 100.0).collect();
        let r = vec![(5.0, -3.0); t.len()];
        let seg = trial_segments(&t, &r).unwrap();
        assert_eq!(seg.holds, vec![true]);
        assert!(seg.rows.iter().all(|&r| r
            == (
                0,
                SegmentPart {
                    back: Reach::None,
                    fwd: Reach::None
                }
            )));
    }
}
