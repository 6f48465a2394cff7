//! The held-out tissue variants of issue 11's second round: fixed before any
//! tuning of the motion-capture model selection and used only for its
//! baseline and its final evaluation (docs/accuracy.md section 8). Each is
//! structurally unlike the gain model's "gain on a lagged angle" and unlike
//! the five variants of [`super::variant`]:
//!
//! - [`TissueVariant::Breathing`]: respiration rocks every chest and
//!   abdomen module with one periodic signal (0.2–0.35 Hz, its depth
//!   changing slowly from breath to breath), by a different amount and
//!   phase at each site, independent of the trunk's lean; and moves the
//!   module in and out by a few millimetres (its specific force).
//! - [`TissueVariant::TissueResonance`]: the module and the tissue under it
//!   are a mass on a spring (3–8 Hz, damping ratio 0.2–0.5) driven by the
//!   acceleration of the bone beneath: it overshoots and wobbles after quick
//!   moves, tilting with the tissue's displacement and adding the tissue's
//!   own acceleration to the specific force. Driven by body acceleration, so
//!   it needs [`super::Realism::body_acceleration`].
//!
//! Parameters come from their own stream ([`super::Stream::HeldOutVariant`]),
//! so neither variant changes any mounting, tissue, protocol, noise or
//! older variant draw.

use std::f64::consts::TAU;

use nalgebra::Vector3;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::body::Site;
use super::config::STANDARD_GRAVITY;
use super::variant::TissueVariant;

/// The body's breathing pattern (drawn once per body, before the sensors).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Breathing {
    pub frequency_hz: f64,
    pub phase_rad: f64,
    /// The slow change of depth from breath to breath (±30 %).
    pub depth_frequency_hz: f64,
    pub depth_phase_rad: f64,
}

impl Breathing {
    pub(super) fn draw(rng: &mut impl Rng) -> Self {
        let u: [f64; 4] = std::array::from_fn(|_| rng.random());
        Breathing {
            frequency_hz: 0.2 + 0.15 * u[0],
            phase_rad: TAU * u[1],
            depth_frequency_hz: 0.02 + 0.03 * u[2],
            depth_phase_rad: TAU * u[3],
        }
    }

    /// The breathing waveform at `t` for a site breathing `lead_rad` ahead,
    /// in −1.3…1.3.
    fn wave(&self, t: f64, lead_rad: f64) -> f64 {
        let depth = 1.0 + 0.3 * (TAU * self.depth_frequency_hz * t + self.depth_phase_rad).sin();
        depth * (TAU * self.frequency_hz * t + self.phase_rad + lead_rad).sin()
    }
}

/// One sensor's draw of the held-out variants' parameters (all drawn
/// whatever the variant, so the stream stays aligned).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeldOutParams {
    /// Breathing: the module's peak rocking per axis (pitch, roll), degrees.
    pub breath_tilt_deg: [f64; 2],
    /// Breathing: this site's phase lead over the body's breath, rad
    /// (chest and abdomen do not move in step).
    pub breath_lead_rad: f64,
    /// Breathing: the peak in-and-out displacement along the site's outward
    /// normal, metres.
    pub breath_displacement_m: f64,
    /// Resonance: natural frequency, Hz (abdomen softer than chest).
    pub resonance_hz: f64,
    /// Resonance: damping ratio.
    pub resonance_damping: f64,
    /// Resonance: tissue displacement per radian of module tilt, metres.
    pub rocking_radius_m: f64,
}

/// Draws per sensor from [`super::Stream::HeldOutVariant`].
const DRAWS_PER_SENSOR: usize = 8;

impl HeldOutParams {
    pub(super) fn draw(site: Site, rng: &mut impl Rng) -> Self {
        let u: [f64; DRAWS_PER_SENSOR] = std::array::from_fn(|_| rng.random());
        let lerp = |r: [f64; 2], u: f64| r[0] + u * (r[1] - r[0]);
        let chest = site.is_chest();
        // Breathing rocks the abdomen more in pitch (the belly wall moves
        // most) and the chest a little more in roll (ribs open sideways).
        let (pitch_deg, roll_deg) = if chest {
            ([0.3, 0.8], [0.15, 0.5])
        } else {
            ([0.4, 1.0], [0.1, 0.4])
        };
        let freq = if chest { [5.0, 8.0] } else { [3.0, 6.0] };
        HeldOutParams {
            breath_tilt_deg: [lerp(pitch_deg, u[0]), lerp(roll_deg, u[1])],
            breath_lead_rad: lerp([-0.6, 0.6], u[2]),
            breath_displacement_m: lerp(
                if chest {
                    [0.002, 0.006]
                } else {
                    [0.003, 0.008]
                },
                u[3],
            ),
            resonance_hz: lerp(freq, u[4]),
            resonance_damping: lerp([0.2, 0.5], u[5]),
            rocking_radius_m: lerp([0.04, 0.10], u[6]),
            // u[7] is kept free, so a later parameter can be added without
            // shifting the next sensor's draws.
        }
    }
}

/// Sub-steps per frame of the resonance's integration (semi-implicit Euler
/// stays accurate for ω·h ≤ 0.05 at 100 Hz and 8 Hz).
const SUBSTEPS: usize = 10;

/// The per-sensor state of a held-out variant while recording.
#[derive(Clone, Copy, Debug)]
pub(super) struct HeldOutState {
    variant: TissueVariant,
    params: HeldOutParams,
    /// +1 for a module on the front of the trunk, −1 on the back.
    outward: f64,
    dt: f64,
    /// Resonance: the tissue's displacement relative to the bone (trunk x, y;
    /// metres) and its velocity.
    u: [f64; 2],
    v: [f64; 2],
}

impl HeldOutState {
    /// `None` unless `variant` is one of the held-out ones (the other
    /// variants record exactly as before).
    pub(super) fn new(
        variant: TissueVariant,
        params: HeldOutParams,
        lever_arm_x_m: f64,
        dt: f64,
    ) -> Option<Self> {
        matches!(
            variant,
            TissueVariant::Breathing | TissueVariant::TissueResonance
        )
        .then_some(HeldOutState {
            variant,
            params,
            outward: if lever_arm_x_m < 0.0 { -1.0 } else { 1.0 },
            dt,
            u: [0.0; 2],
            v: [0.0; 2],
        })
    }

    /// One frame at `t`: the tissue's angles `(p_k, r_k)` (rad, after gain
    /// and coupling) get the variant's tilt, and the returned vector (trunk
    /// frame, g) is added to the module's specific force. `bone_accel_g` is
    /// the acceleration of the bone under the module, trunk frame, g.
    pub(super) fn step(
        &mut self,
        t: f64,
        breathing: &Breathing,
        bone_accel_g: Vector3<f64>,
        angles: [f64; 2],
    ) -> ([f64; 2], Vector3<f64>) {
        let p = &self.params;
        match self.variant {
            TissueVariant::Breathing => {
                let w = breathing.wave(t, p.breath_lead_rad);
                let tilt = p.breath_tilt_deg.map(|d| d.to_radians() * w);
                // d = D·w along the outward normal; its acceleration, the
                // slow change of depth neglected: −(2πf)² d.
                let omega = TAU * breathing.frequency_hz;
                let accel = -omega * omega * p.breath_displacement_m * w / STANDARD_GRAVITY;
                (
                    [angles[0] + tilt[0], angles[1] + tilt[1]],
                    Vector3::new(self.outward * accel, 0.0, 0.0),
                )
            }
            TissueVariant::TissueResonance => {
                // ü + 2ζω u̇ + ω² u = −a_bone (the tissue's displacement
                // relative to the bone; along the trunk axis it is stiff).
                let omega = TAU * p.resonance_hz;
                let zeta = p.resonance_damping;
                let h = self.dt / SUBSTEPS as f64;
                let a = [
                    bone_accel_g.x * STANDARD_GRAVITY,
                    bone_accel_g.y * STANDARD_GRAVITY,
                ];
                let rel = |u: f64, v: f64, a: f64| -a - 2.0 * zeta * omega * v - omega * omega * u;
                for _ in 0..SUBSTEPS {
                    for ((u, v), a) in self.u.iter_mut().zip(self.v.iter_mut()).zip(a) {
                        *v += h * rel(*u, *v, a);
                        *u += h * *v;
                    }
                }
                let acc: [f64; 2] =
                    std::array::from_fn(|i| rel(self.u[i], self.v[i], a[i]) / STANDARD_GRAVITY);
                // Displaced forward the module tips forward (pitch); sideways
                // to the left it rolls left.
                let r = p.rocking_radius_m;
                (
                    [angles[0] + self.u[0] / r, angles[1] - self.u[1] / r],
                    Vector3::new(acc[0], acc[1], 0.0),
                )
            }
            _ => (angles, Vector3::zeros()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> HeldOutParams {
        HeldOutParams {
            breath_tilt_deg: [0.8, 0.3],
            breath_lead_rad: 0.2,
            breath_displacement_m: 0.005,
            resonance_hz: 5.0,
            resonance_damping: 0.3,
            rocking_radius_m: 0.05,
        }
    }

    const BREATH: Breathing = Breathing {
        frequency_hz: 0.25,
        phase_rad: 0.0,
        depth_frequency_hz: 0.03,
        depth_phase_rad: 0.0,
    };

    /// Breathing rocks the module at the breathing rate by its own amount,
    /// whatever the lean, and its specific force is tiny (mm at 0.25 Hz).
    #[test]
    fn breathing_rocks_at_the_breathing_rate_independent_of_the_lean() {
        let dt = 0.01;
        let mut s = HeldOutState::new(TissueVariant::Breathing, params(), 0.12, dt).unwrap();
        let (mut peak, mut peak_force) = ([0.0f64; 2], 0.0f64);
        let mut crossings = 0;
        let mut last = 0.0;
        for i in 0..4000 {
            let (a, f) = s.step(i as f64 * dt, &BREATH, Vector3::zeros(), [0.3, -0.2]);
            let d = [(a[0] - 0.3).to_degrees(), (a[1] + 0.2).to_degrees()];
            peak = [peak[0].max(d[0].abs()), peak[1].max(d[1].abs())];
            peak_force = peak_force.max(f.norm());
            if d[0] * last < 0.0 {
                crossings += 1;
            }
            last = d[0];
        }
        // 40 s at 0.25 Hz: 10 breaths, 20 sign changes.
        assert!((19..=21).contains(&crossings), "{crossings}");
        assert!(peak[0] > 0.8 && peak[0] < 0.8 * 1.3 + 1e-9, "{peak:?}");
        assert!(peak[1] > 0.3 && peak[1] < 0.3 * 1.3 + 1e-9, "{peak:?}");
        assert!(peak_force > 1e-4 && peak_force < 2e-3, "{peak_force}");
        assert!(HeldOutState::new(TissueVariant::Standard, params(), 0.1, dt).is_none());
    }

    /// After a quick push of the bone the tissue overshoots and rings at its
    /// own frequency, dying away with its damping.
    #[test]
    fn resonance_overshoots_and_rings_after_a_quick_move() {
        let dt = 0.01;
        let mut s = HeldOutState::new(TissueVariant::TissueResonance, params(), 0.12, dt).unwrap();
        // 0.2 s forward push at 0.2 g, then nothing.
        let tilts: Vec<f64> = (0..200)
            .map(|i| {
                let a = if i < 20 { 0.2 } else { 0.0 };
                let (ang, _) = s.step(i as f64 * dt, &BREATH, Vector3::new(a, 0.0, 0.0), [0.0; 2]);
                ang[0].to_degrees()
            })
            .collect();
        // While pushed the tissue lags back (tips back), then swings past 0.
        let min = tilts[..30].iter().cloned().fold(0.0, f64::min);
        let max = tilts[20..].iter().cloned().fold(0.0, f64::max);
        assert!(min < -0.5, "{min}");
        assert!(max > 0.1 * -min, "overshoot {max} after {min}");
        // Zero crossings after the push: about one per half period (0.1 s).
        let crossings = tilts[20..120]
            .windows(2)
            .filter(|w| w[0].signum() != w[1].signum())
            .count();
        assert!((6..=12).contains(&crossings), "{crossings}");
        assert!(tilts[199].abs() < 1e-3 * -min, "{}", tilts[199]);
    }
}
