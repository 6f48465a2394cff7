//! The per-stream history behind the gain model's rate features: each
//! sensor's smoothed angular rate.

use nalgebra::Vector3;

use super::angles::UsableRange;
use super::prefilter::{Biquad, PreFilter};
use super::types::{MAX_SENSORS, SensorMask};
use crate::units::wrap_degrees;

/// Time constant of the rate smoother, seconds.
const RATE_TAU_S: f64 = 0.1;
/// A sensor unseen for longer than this loses its rate history.
const MAX_GAP_S: f64 = 0.25;
/// Frames closer in time than this count as simultaneous for the rate (as
/// equal times do): no accelerometer samples at a megahertz, and over a
/// subnormal step 1/dt overflows and the rate, then the fused angle, would
/// be infinite (found by the server's `api::decode::fuzz`).
const MIN_RATE_STEP_S: f64 = 1e-6;

/// Per-stream history for the rate features: each sensor's last angles and
/// smoothed rates. A sensor seen for the first time, or after a gap longer
/// than `MAX_GAP_S`, starts with no history and contributes no rate; a
/// frame where no sensor has history has rate 0, so the gain model falls back
/// to its static terms.
#[derive(Clone, Debug)]
pub struct StreamState {
    last_t: [f64; MAX_SENSORS],
    prev: [[f64; 2]; MAX_SENSORS],
    rate: [[f64; 2]; MAX_SENSORS],
    has_history: [bool; MAX_SENSORS],
    seen: [bool; MAX_SENSORS],
    /// The pre-filter's history per sensor: last time fed (−∞: none), the
    /// state of each axis, the last output.
    filter_t: [f64; MAX_SENSORS],
    filter_z: [[[f64; 2]; 3]; MAX_SENSORS],
    filter_out: [Vector3<f64>; MAX_SENSORS],
    filter_fresh: [bool; MAX_SENSORS],
    /// The pre-filter's coefficients for the last `dt` (and cut-off) seen.
    filter_step: Option<(f64, f64, Option<Biquad>)>,
}

impl Default for StreamState {
    fn default() -> Self {
        StreamState {
            last_t: [f64::NEG_INFINITY; MAX_SENSORS],
            prev: [[0.0; 2]; MAX_SENSORS],
            rate: [[0.0; 2]; MAX_SENSORS],
            has_history: [false; MAX_SENSORS],
            seen: [false; MAX_SENSORS],
            filter_t: [f64::NEG_INFINITY; MAX_SENSORS],
            filter_z: [[[0.0; 2]; 3]; MAX_SENSORS],
            filter_out: [Vector3::zeros(); MAX_SENSORS],
            filter_fresh: [true; MAX_SENSORS],
            filter_step: None,
        }
    }
}

impl StreamState {
    /// Applies the calibration's pre-filter to one frame's raw readings:
    /// `out[k]` is sensor k's filtered reading, or NaN when its raw reading
    /// is unusable (missing, non-finite, too far from 1 g: it is then not
    /// fed to the filter either). The gap rules are the rate's: a sensor
    /// seen for the first time, after more than `MAX_GAP_S` or with time
    /// going backwards starts at rest on its reading; frames closer than
    /// `MIN_RATE_STEP_S` repeat the last output.
    pub(crate) fn prefilter(
        &mut self,
        t: f64,
        filter: PreFilter,
        usable: UsableRange,
        readings: &[Vector3<f64>],
        out: &mut [Vector3<f64>; MAX_SENSORS],
    ) {
        let (lo, hi) = (usable.min_g * usable.min_g, usable.max_g * usable.max_g);
        let n = readings.len().min(MAX_SENSORS);
        // Nearly every frame of a stream: every sensor usable, all fed last
        // at the same time, one regular step. The same arithmetic as the
        // general loop below (so the same bits), without its branches.
        if let Some(b) = self.regular_step(t, filter, lo, hi, &readings[..n]) {
            for (k, a) in readings[..n].iter().enumerate() {
                let z = &mut self.filter_z[k];
                let y = Vector3::new(
                    b.step(a.x, &mut z[0]),
                    b.step(a.y, &mut z[1]),
                    b.step(a.z, &mut z[2]),
                );
                self.filter_t[k] = t;
                self.filter_out[k] = y;
                out[k] = y;
            }
            return;
        }
        for (k, a) in readings.iter().enumerate().take(MAX_SENSORS) {
            let norm2 = a.norm_squared();
            // NaN fails both comparisons.
            if !(norm2 >= lo && norm2 <= hi) {
                out[k] = Vector3::repeat(f64::NAN);
                continue;
            }
            let dt = t - self.filter_t[k];
            if (0.0..MIN_RATE_STEP_S).contains(&dt) {
                out[k] = self.filter_out[k];
                continue;
            }
            self.filter_t[k] = t;
            let biquad = if (MIN_RATE_STEP_S..=MAX_GAP_S).contains(&dt) {
                match self.filter_step {
                    Some((d, c, b)) if d == dt && c == filter.cutoff_hz => b,
                    _ => {
                        let b = Biquad::low_pass(filter.cutoff_hz, dt);
                        self.filter_step = Some((dt, filter.cutoff_hz, b));
                        b
                    }
                }
            } else {
                // First sight, a gap, or time going backwards: at rest.
                None
            };
            let z = &mut self.filter_z[k];
            let y = match biquad {
                Some(b) => {
                    // The rest state depends on the coefficients, so a
                    // fresh history is set at rest on the last output
                    // when the first step's dt is known.
                    if self.filter_fresh[k] {
                        let prev = self.filter_out[k];
                        for c in 0..3 {
                            z[c] = b.rest(prev[c]);
                        }
                        self.filter_fresh[k] = false;
                    }
                    Vector3::from_fn(|c, _| b.step(a[c], &mut z[c]))
                }
                None => {
                    self.filter_fresh[k] = true;
                    *a
                }
            };
            self.filter_out[k] = y;
            out[k] = y;
        }
    }

    /// The filter step of a regular frame (see [`Self::prefilter`]), or
    /// `None` when any sensor needs the general path.
    fn regular_step(
        &mut self,
        t: f64,
        filter: PreFilter,
        lo: f64,
        hi: f64,
        readings: &[Vector3<f64>],
    ) -> Option<Biquad> {
        let last = self.filter_t[0];
        let dt = t - last;
        if !(MIN_RATE_STEP_S..=MAX_GAP_S).contains(&dt) {
            return None;
        }
        for (k, a) in readings.iter().enumerate() {
            let norm2 = a.norm_squared();
            if !(norm2 >= lo && norm2 <= hi) || self.filter_fresh[k] || self.filter_t[k] != last {
                return None;
            }
        }
        match self.filter_step {
            Some((d, c, b)) if d == dt && c == filter.cutoff_hz => b,
            _ => {
                let b = Biquad::low_pass(filter.cutoff_hz, dt);
                self.filter_step = Some((dt, filter.cutoff_hz, b));
                b
            }
        }
    }

    /// Each sensor's own smoothed rate (pitch, roll) in degrees/s after the
    /// last [`Self::update`], 0 for a sensor outside `mask` or without
    /// history (as the mean rate falls back to 0).
    pub(crate) fn sensor_rates(&self, mask: SensorMask) -> [[f64; 2]; MAX_SENSORS] {
        let mut out = [[0.0; 2]; MAX_SENSORS];
        for k in mask.indices() {
            if self.has_history[k] {
                out[k] = self.rate[k];
            }
        }
        out
    }

    /// Feeds one frame's sensor angles (degrees; only sensors in `mask` are
    /// read) and returns the mean smoothed rate (pitch, roll) in degrees/s.
    pub(crate) fn update(
        &mut self,
        t: f64,
        mask: SensorMask,
        angles: &[[f64; 2]; MAX_SENSORS],
    ) -> [f64; 2] {
        let mut sum = [0.0; 2];
        let mut count = 0usize;
        // The smoother's step for the last `dt` seen: the sensors of a frame
        // nearly always share it, so it costs two divisions per frame.
        let mut step = (f64::NAN, 0.0, 0.0);
        for k in mask.indices() {
            let a = angles[k];
            let dt = t - self.last_t[k];
            if self.seen[k] && (MIN_RATE_STEP_S..=MAX_GAP_S).contains(&dt) {
                if dt != step.0 {
                    step = (dt, dt / (RATE_TAU_S + dt), 1.0 / dt);
                }
                let (_, alpha, inv_dt) = step;
                for (c, &ac) in a.iter().enumerate() {
                    let inst = wrap_degrees(ac - self.prev[k][c]) * inv_dt;
                    self.rate[k][c] += alpha * (inst - self.rate[k][c]);
                }
                self.has_history[k] = true;
            } else if !(self.seen[k] && (0.0..MIN_RATE_STEP_S).contains(&dt)) {
                // First sight, a gap, or time going backwards: start over.
                self.rate[k] = [0.0; 2];
                self.has_history[k] = false;
            }
            self.seen[k] = true;
            self.prev[k] = a;
            self.last_t[k] = t;
            if self.has_history[k] {
                sum[0] += self.rate[k][0];
                sum[1] += self.rate[k][1];
                count += 1;
            }
        }
        if count == 0 {
            [0.0; 2]
        } else {
            [sum[0] / count as f64, sum[1] / count as f64]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_state_falls_back_without_history() {
        let mut s = StreamState::default();
        let mut a = [[0.0; 2]; MAX_SENSORS];
        assert_eq!(s.update(0.0, SensorMask(1), &a), [0.0, 0.0]);
        a[0] = [1.0, 0.0];
        let r = s.update(0.01, SensorMask(1), &a);
        assert!(r[0] > 0.0);
        // A gap: history is dropped.
        assert_eq!(s.update(5.0, SensorMask(1), &a), [0.0, 0.0]);
    }

    /// The pre-filter against a plain per-sensor reference: each sensor
    /// filtered on its own with the Butterworth step of its own dt, at rest
    /// on its first reading; sensor 1 drops out for a frame (its next step is
    /// twice as long, the others' regular), sensor 2 is never usable. Bit
    /// for bit, through the regular-frame fast path and the general one.
    #[test]
    fn prefilter_matches_a_per_sensor_reference_bit_for_bit() {
        let filter = PreFilter { cutoff_hz: 3.0 };
        let mut s = StreamState::default();
        // Per sensor: last time fed, last output, state, fresh.
        type Reference = (f64, Option<Vector3<f64>>, [[f64; 2]; 3], bool);
        let mut refs: Vec<Reference> = vec![(f64::NEG_INFINITY, None, [[0.0; 2]; 3], true); 3];
        for i in 0..300 {
            let t = i as f64 * 0.01;
            let w = std::f64::consts::TAU * 1.7 * t;
            let mut readings = vec![
                Vector3::new(0.3 * w.sin(), 0.1, 0.95),
                Vector3::new(0.1, 0.2 * w.cos(), 0.97),
                Vector3::new(0.0, 0.0, 3.0),
            ];
            if i == 150 {
                readings[1] = Vector3::repeat(f64::NAN);
            }
            let mut out = [Vector3::zeros(); MAX_SENSORS];
            s.prefilter(t, filter, UsableRange::default(), &readings, &mut out);
            for (k, a) in readings.iter().enumerate() {
                let n2 = a.norm_squared();
                if !(0.25..=2.25).contains(&n2) {
                    assert!(out[k].iter().all(|v| v.is_nan()), "{i} {k}");
                    continue;
                }
                let (last, prev, z, fresh) = &mut refs[k];
                let expected = match (*prev, Biquad::low_pass(3.0, t - *last)) {
                    (Some(p), Some(b)) => {
                        if *fresh {
                            for c in 0..3 {
                                z[c] = b.rest(p[c]);
                            }
                            *fresh = false;
                        }
                        Vector3::from_fn(|c, _| b.step(a[c], &mut z[c]))
                    }
                    _ => *a,
                };
                *last = t;
                *prev = Some(expected);
                assert_eq!(
                    out[k].map(f64::to_bits),
                    expected.map(f64::to_bits),
                    "{i} {k}"
                );
            }
        }
    }

    /// the server's `api::decode::fuzz` found this: a step of 6e-309 s made 1/dt infinite,
    /// and the gain model's fused angle -inf.
    #[test]
    fn rate_over_a_subnormal_time_step_stays_finite() {
        let mut s = StreamState::default();
        let mut a = [[0.0; 2]; MAX_SENSORS];
        s.update(-5e-324, SensorMask(1), &a);
        a[0] = [30.0, -20.0];
        let r = s.update(6.217495280438097e-309, SensorMask(1), &a);
        assert!(r.iter().all(|v| v.is_finite()), "{r:?}");
        // The history is kept: the next ordinary step has a rate.
        a[0] = [31.0, -20.0];
        let r = s.update(0.01, SensorMask(1), &a);
        assert!(r[0].is_finite() && r[0] > 0.0, "{r:?}");
    }
}
