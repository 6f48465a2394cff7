//! The optional pre-filter of the readings (issue 11): a causal 2nd-order
//! Butterworth low-pass on each sensor's raw reading, before rotation and
//! inclination (eqs. 5–7).
//!
//! Why: specific force during motion is not gravity (paper §4, Figure 5c);
//! a low-pass removes vibration and fast translation, but its lag hurts
//! slow rotations. So it is a model choice made per calibration by the same
//! leave-one-group-out cross-validation as the fusion terms, "no filter"
//! included, and run-time fusion applies exactly what the calibration chose:
//! training features, offline evaluation and a live stream all go through
//! [`super::StreamState::prefilter`].
//!
//! The filter is designed for each step's own `dt` (bilinear transform with
//! pre-warping), so a stream at another rate keeps the cut-off in hertz.

use serde::{Deserialize, Serialize};

/// The cut-offs cross-validation tries besides "no filter", Hz.
pub(crate) const CANDIDATE_CUTOFFS_HZ: [f64; 4] = [1.0, 2.0, 4.0, 8.0];

/// A causal 2nd-order Butterworth low-pass of the readings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PreFilter {
    pub cutoff_hz: f64,
}

/// Coefficients of one step (direct form II transposed), normalised so that
/// `a0 = 1`; the DC gain is exactly `b0 + b1 + b2 = 1 + a1 + a2`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Biquad {
    b0: f64,
    b1: f64,
    b2: f64,
    a1: f64,
    a2: f64,
}

impl Biquad {
    /// The Butterworth low-pass (Q = 1/√2) for a step of `dt` seconds;
    /// `None` when the cut-off is at or above 0.45× the step's Nyquist rate
    /// (the filter would pass everything, or the design would blow up): the
    /// reading then passes unfiltered.
    pub(crate) fn low_pass(cutoff_hz: f64, dt: f64) -> Option<Biquad> {
        if !(cutoff_hz > 0.0 && dt > 0.0 && cutoff_hz * dt < 0.45) {
            return None;
        }
        let k = (std::f64::consts::PI * cutoff_hz * dt).tan();
        let k2 = k * k;
        let norm = 1.0 / (1.0 + std::f64::consts::SQRT_2 * k + k2);
        let b0 = k2 * norm;
        Some(Biquad {
            b0,
            b1: 2.0 * b0,
            b2: b0,
            a1: 2.0 * (k2 - 1.0) * norm,
            a2: (1.0 - std::f64::consts::SQRT_2 * k + k2) * norm,
        })
    }

    /// One step of one channel: `z` is the two-element state.
    #[inline]
    pub(crate) fn step(&self, x: f64, z: &mut [f64; 2]) -> f64 {
        let y = self.b0 * x + z[0];
        z[0] = self.b1 * x - self.a1 * y + z[1];
        z[1] = self.b2 * x - self.a2 * y;
        y
    }

    /// The state of a filter that has seen `x` forever (output `x`): a new
    /// sensor, or one back after a gap, starts at rest rather than at zero.
    #[inline]
    pub(crate) fn rest(&self, x: f64) -> [f64; 2] {
        let z1 = (self.b2 - self.a2) * x;
        [(self.b1 - self.a1) * x + z1, z1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(f: &Biquad, x: impl IntoIterator<Item = f64>) -> Vec<f64> {
        let mut z = [0.0; 2];
        x.into_iter().map(|x| f.step(x, &mut z)).collect()
    }

    /// A known filter is recovered: unit DC gain, −3 dB (1/√2) at the
    /// cut-off, and the −40 dB/decade roll-off of a 2nd-order low-pass.
    #[test]
    fn butterworth_gain_is_one_at_dc_and_half_power_at_the_cutoff() {
        let dt = 0.01;
        let f = Biquad::low_pass(2.0, dt).unwrap();
        let y = run(&f, std::iter::repeat_n(1.0, 2000));
        assert!((y[1999] - 1.0).abs() < 1e-12);
        let gain = |hz: f64| {
            let n = 4000;
            let y = run(
                &f,
                (0..n).map(|i| (std::f64::consts::TAU * hz * i as f64 * dt).sin()),
            );
            // Amplitude over the last second, after the transient.
            y[n - 100..].iter().fold(0.0f64, |m, v| m.max(v.abs()))
        };
        assert!(
            (gain(2.0) - std::f64::consts::FRAC_1_SQRT_2).abs() < 0.01,
            "{}",
            gain(2.0)
        );
        let g20 = gain(20.0);
        assert!((0.005..0.012).contains(&g20), "{g20}");
        let mut z = f.rest(0.7);
        assert!((f.step(0.7, &mut z) - 0.7).abs() < 1e-15);
        assert!((f.step(0.7, &mut z) - 0.7).abs() < 1e-15);
        assert!(Biquad::low_pass(50.0, dt).is_none());
        assert!(Biquad::low_pass(f64::NAN, dt).is_none());
    }
}
