//! Tissue and motion effects that are *structurally* different from what the
//! gain model assumes (a linear gain on a linearly lagged angle): robustness
//! tests for the fusion, so that a claim measured on the simulator is not
//! only a claim about the simulator's own tissue model (issue 11).
//!
//! Each variant is one named option ([`TissueVariant`], in
//! [`super::Realism::variant`]); [`TissueVariant::Standard`] is the
//! simulator as it always was, bit for bit. Variant parameters come from
//! their own random stream ([`super::Stream::Variant`]), so switching a
//! variant on changes no mounting, tissue gain, protocol or noise draw.

use std::f64::consts::TAU;

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Which structural effect the tissue (or the body's motion) adds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TissueVariant {
    /// The gain/lag/creep model of [`super::SoftTissue`] alone.
    #[default]
    Standard,
    /// The tissue's gain differs between leaning one way and the other
    /// (flexion vs extension, left vs right): ±8–20 % per sensor and axis.
    DirectionalGain,
    /// Backlash between leaning in and coming back: the tissue follows the
    /// trunk only once the trunk has moved more than a play of 1.5–4° the
    /// other way, so a hold reached by leaning in sits on the other side of
    /// the same hold reached by coming back (no linear lag does this).
    Hysteresis,
    /// A second, slow creep (time constant 6–20 s, 20–40 % of the tilt) that
    /// a 4 s hold never sees settle.
    SlowCreep,
    /// A gain that changes with the lean angle: `g·(1 + k·|θ|/45°)`, k in
    /// ±10–25 % per sensor and axis (tissue stiffening or bunching).
    AngleDependentGain,
    /// Wheelchair propulsion: the whole body is pushed fore and aft at
    /// 0.8–1.2 Hz with 0.03–0.08 g (with a second harmonic), specific force
    /// that is not gravity on every sensor at once.
    Propulsion,
    /// Held out (round 3, [`super::held_out`]): respiration rocks each
    /// module at 0.2–0.35 Hz by 0.1–1° (different per site) and moves it in
    /// and out by a few millimetres.
    Breathing,
    /// Held out (round 3, [`super::held_out`]): an under-damped tissue
    /// (3–8 Hz, ζ 0.2–0.5) driven by the bone's acceleration: overshoot and
    /// wobble after quick moves.
    TissueResonance,
}

impl TissueVariant {
    /// The variants that defaults have been chosen on (`--variant all`).
    pub const ALL: [TissueVariant; 6] = [
        TissueVariant::Standard,
        TissueVariant::DirectionalGain,
        TissueVariant::Hysteresis,
        TissueVariant::SlowCreep,
        TissueVariant::AngleDependentGain,
        TissueVariant::Propulsion,
    ];

    /// Variants fixed before the round-3 model selection and kept out of its
    /// design (docs/accuracy.md section 8): run them only for a baseline or
    /// a final evaluation (`--variant held_out`).
    pub const HELD_OUT: [TissueVariant; 2] =
        [TissueVariant::Breathing, TissueVariant::TissueResonance];

    /// Every variant: [`Self::ALL`], then [`Self::HELD_OUT`] (built from
    /// them, so a variant added to either list is here too).
    pub const EVERY: [TissueVariant; TissueVariant::ALL.len() + TissueVariant::HELD_OUT.len()] = {
        let mut every =
            [TissueVariant::Standard; TissueVariant::ALL.len() + TissueVariant::HELD_OUT.len()];
        let mut i = 0;
        while i < every.len() {
            every[i] = if i < Self::ALL.len() {
                Self::ALL[i]
            } else {
                Self::HELD_OUT[i - Self::ALL.len()]
            };
            i += 1;
        }
        every
    };

    pub fn name(self) -> &'static str {
        match self {
            TissueVariant::Standard => "standard",
            TissueVariant::DirectionalGain => "directional_gain",
            TissueVariant::Hysteresis => "hysteresis",
            TissueVariant::SlowCreep => "slow_creep",
            TissueVariant::AngleDependentGain => "angle_dependent_gain",
            TissueVariant::Propulsion => "propulsion",
            TissueVariant::Breathing => "breathing",
            TissueVariant::TissueResonance => "tissue_resonance",
        }
    }

    pub fn from_name(s: &str) -> Option<TissueVariant> {
        Self::EVERY.into_iter().find(|v| v.name() == s)
    }
}

/// One sensor's draw of every variant's parameters (all drawn whatever the
/// variant, so that the streams stay aligned; only the active one is used).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VariantParams {
    /// Directional gain: relative gain change per axis (pitch, roll) for
    /// positive angles; negative angles get the opposite change.
    pub asymmetry: [f64; 2],
    /// Hysteresis: the play (full width), degrees.
    pub play_deg: f64,
    /// Slow creep: share and time constant.
    pub slow_fraction: f64,
    pub slow_tau_s: f64,
    /// Angle-dependent gain: relative change at 45° per axis.
    pub stiffening: [f64; 2],
}

/// Draws per sensor from [`super::Stream::Variant`].
const DRAWS_PER_SENSOR: usize = 11;

impl VariantParams {
    pub(super) fn draw(rng: &mut impl Rng) -> Self {
        let u: [f64; DRAWS_PER_SENSOR] = std::array::from_fn(|_| rng.random());
        let signed = |mag: f64, sign: f64| if sign < 0.5 { -mag } else { mag };
        VariantParams {
            asymmetry: [
                signed(0.08 + 0.12 * u[0], u[1]),
                signed(0.08 + 0.12 * u[2], u[3]),
            ],
            play_deg: 1.5 + 2.5 * u[4],
            slow_fraction: 0.2 + 0.2 * u[5],
            slow_tau_s: 6.0 + 14.0 * u[6],
            stiffening: [
                signed(0.10 + 0.15 * u[7], u[9]),
                signed(0.10 + 0.15 * u[8], u[10]),
            ],
        }
    }
}

/// The body's propulsion pattern (drawn once per body, before the sensors).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Propulsion {
    pub frequency_hz: f64,
    /// Peak of the fundamental, g.
    pub amplitude_g: f64,
    pub phase_rad: f64,
}

impl Propulsion {
    pub(super) fn draw(rng: &mut impl Rng) -> Self {
        let u: [f64; 3] = std::array::from_fn(|_| rng.random());
        Propulsion {
            frequency_hz: 0.8 + 0.4 * u[0],
            amplitude_g: 0.03 + 0.05 * u[1],
            phase_rad: TAU * u[2],
        }
    }

    /// Forward acceleration at time `t`, g: a push stroke is sharper than a
    /// sine, hence the second harmonic.
    pub(super) fn forward_g(&self, t: f64) -> f64 {
        let x = TAU * self.frequency_hz * t + self.phase_rad;
        self.amplitude_g * (x.sin() + 0.4 * (2.0 * x).sin())
    }
}

/// The per-sensor state a variant needs while recording (both axes).
#[derive(Clone, Copy, Debug)]
pub(super) struct VariantState {
    variant: TissueVariant,
    params: VariantParams,
    /// Hysteresis: the play operator's output; slow creep: the slow lag.
    state: Option<[f64; 2]>,
    alpha_slow: f64,
}

/// 45° in radians: the scale of the angle-dependent gain.
const STIFFENING_SCALE_RAD: f64 = std::f64::consts::FRAC_PI_4;

impl VariantState {
    pub(super) fn new(variant: TissueVariant, params: VariantParams, dt: f64) -> Self {
        VariantState {
            variant,
            params,
            state: None,
            alpha_slow: 1.0 - (-dt / params.slow_tau_s.max(1e-9)).exp(),
        }
    }

    /// Before the tissue's lag: the trunk angles the tissue is driven by
    /// (rad). Only hysteresis acts here (play operator, per axis).
    pub(super) fn drive(&mut self, x: [f64; 2]) -> [f64; 2] {
        if self.variant != TissueVariant::Hysteresis {
            return x;
        }
        let half = 0.5 * self.params.play_deg.to_radians();
        let y = self.state.get_or_insert(x);
        for a in 0..2 {
            y[a] = y[a].clamp(x[a] - half, x[a] + half);
        }
        *y
    }

    /// After the lag: the lagged angles `l` (rad) become the tissue's
    /// angles before gain and coupling; `x` is the undelayed drive.
    pub(super) fn shape(&mut self, x: [f64; 2], l: [f64; 2]) -> [f64; 2] {
        let p = &self.params;
        match self.variant {
            TissueVariant::Standard
            | TissueVariant::Hysteresis
            | TissueVariant::Propulsion
            | TissueVariant::Breathing
            | TissueVariant::TissueResonance => l,
            TissueVariant::DirectionalGain => std::array::from_fn(|a| {
                // A smooth sign (tanh over 5°) so the gain does not jump at 0.
                l[a] * (1.0 + p.asymmetry[a] * (l[a] / 5f64.to_radians()).tanh())
            }),
            TissueVariant::AngleDependentGain => std::array::from_fn(|a| {
                l[a] * (1.0 + p.stiffening[a] * l[a].abs() / STIFFENING_SCALE_RAD)
            }),
            TissueVariant::SlowCreep => {
                let s = self.state.get_or_insert(x);
                for a in 0..2 {
                    s[a] += self.alpha_slow * (x[a] - s[a]);
                }
                let c = p.slow_fraction;
                std::array::from_fn(|a| (1.0 - c) * l[a] + c * s[a])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> VariantParams {
        VariantParams {
            asymmetry: [0.1, -0.1],
            play_deg: 4.0,
            slow_fraction: 0.3,
            slow_tau_s: 10.0,
            stiffening: [0.2, -0.2],
        }
    }

    /// The play operator: leaning in to 20° leaves the tissue 2° short; it
    /// stays there until the trunk has come back 4°, and upright again it
    /// sits 2° on the other side (direction-dependent, rate-independent).
    #[test]
    fn hysteresis_is_a_play_between_leaning_in_and_coming_back() {
        let mut s = VariantState::new(TissueVariant::Hysteresis, params(), 0.01);
        let deg = |d: f64| d.to_radians();
        assert_eq!(s.drive([0.0, 0.0]), [0.0, 0.0]);
        let mut last = [0.0; 2];
        for i in 0..=200 {
            last = s.drive([deg(0.1 * i as f64), 0.0]);
        }
        assert!(
            (last[0] - deg(18.0)).abs() < 1e-12,
            "{}",
            last[0].to_degrees()
        );
        assert!((s.drive([deg(17.0), 0.0])[0] - deg(18.0)).abs() < 1e-12);
        assert!((s.drive([deg(0.0), 0.0])[0] - deg(2.0)).abs() < 1e-12);
    }

    #[test]
    fn directional_and_angle_dependent_gains_differ_by_sign_and_size() {
        let x = 20f64.to_radians();
        let mut d = VariantState::new(TissueVariant::DirectionalGain, params(), 0.01);
        let up = d.shape([x, x], [x, x]);
        let down = d.shape([-x, -x], [-x, -x]);
        assert!(
            up[0] > x && -down[0] < x,
            "pitch gains more leaning forward"
        );
        assert!(up[1] < x && -down[1] > x, "roll the other way");
        let mut a = VariantState::new(TissueVariant::AngleDependentGain, params(), 0.01);
        let small = a.shape([0.1 * x; 2], [0.1 * x; 2])[0] / (0.1 * x);
        let large = a.shape([x; 2], [x; 2])[0] / x;
        assert!(large > small && small > 1.0);
        let mut s = VariantState::new(TissueVariant::Standard, params(), 0.01);
        assert_eq!(s.drive([x, -x]), [x, -x]);
        assert_eq!(s.shape([x, -x], [0.5 * x, x]), [0.5 * x, x]);
    }

    #[test]
    fn propulsion_pushes_both_ways_around_zero() {
        let p = Propulsion {
            frequency_hz: 1.0,
            amplitude_g: 0.05,
            phase_rad: 0.3,
        };
        let v: Vec<f64> = (0..1000).map(|i| p.forward_g(i as f64 * 0.001)).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        assert!(mean.abs() < 1e-3, "{mean}");
        assert!(v.iter().cloned().fold(0.0, f64::max) > 0.05);
    }
}
