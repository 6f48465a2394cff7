//! What defines a synthetic recipient ([`SimConfig`]: the realism effects
//! and the protocols' timings and angles) and the seeded random streams
//! everything is drawn from.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::variant::TissueVariant;
use crate::session::{Posture, SessionError};

/// Standard gravity, m/s²: converts body acceleration into g.
pub(crate) const STANDARD_GRAVITY: f64 = 9.806_65;

/// The physical effects, each one switchable (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Realism {
    /// Add the acceleration of each sensor's site (lever arm from the hip
    /// pivot) to gravity; makes transitions noisy (paper §4, Figure 5c).
    pub body_acceleration: bool,
    /// Non-rigid tissue under the sensors.
    pub tissue: SoftTissue,
    /// White noise per axis, g.
    pub noise_g: f64,
    /// Standard deviation of the constant per-axis bias, g.
    pub bias_g: f64,
    /// Standard deviation of the per-axis scale factor around 1.
    pub scale_sd: f64,
    /// RMS per axis of the postural sway added to the trunk angle, degrees.
    pub sway_rms_deg: f64,
    /// White noise of the mocap reference angles, degrees.
    pub reference_noise_deg: f64,
    /// White noise of each marker coordinate, mm.
    pub marker_noise_mm: f64,
    /// How far the person really is from the goniometer target in a clinical
    /// hold (operator and person error), standard deviation per axis, degrees.
    pub goniometer_error_deg: f64,
    /// A structural effect beyond the standard tissue model (robustness
    /// tests; `standard` adds nothing).
    pub variant: TissueVariant,
}

impl Default for Realism {
    fn default() -> Self {
        Self {
            body_acceleration: true,
            tissue: SoftTissue::default(),
            noise_g: 0.01,
            bias_g: 0.02,
            scale_sd: 0.02,
            sway_rms_deg: 0.7,
            reference_noise_deg: 0.3,
            marker_noise_mm: 1.0,
            goniometer_error_deg: 3.0,
            variant: TissueVariant::Standard,
        }
    }
}

impl Realism {
    /// Every effect off: rigid mounting, no noise, no sway, no errors.
    #[cfg(test)]
    pub(crate) fn ideal() -> Self {
        Self {
            body_acceleration: false,
            tissue: SoftTissue {
                enabled: false,
                ..SoftTissue::default()
            },
            noise_g: 0.0,
            bias_g: 0.0,
            scale_sd: 0.0,
            sway_rms_deg: 0.0,
            reference_noise_deg: 0.0,
            marker_noise_mm: 0.0,
            goniometer_error_deg: 0.0,
            variant: TissueVariant::Standard,
        }
    }
}

/// How the tissue under a sensor follows the trunk. The tissue tilts by
/// `p_k = g_p·L(p) + c_p·L(r)`, `r_k = g_r·L(r) + c_r·L(p)`, where `L` is a
/// causal lag: a fast first-order lag plus a slow "creep" part that keeps the
/// sensor drifting during a hold. Gains below 1 make the estimates undershoot
/// and the creep makes the hold offsets of the paper's Figure 5.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SoftTissue {
    /// Off: every sensor is rigidly attached to the trunk.
    pub enabled: bool,
    /// Range of the chest gains (stiffer tissue over the ribs).
    pub chest_gain: [f64; 2],
    /// Range of the abdomen gains (soft tissue).
    pub abdomen_gain: [f64; 2],
    /// Cross-axis couplings are drawn uniformly in ±this.
    pub coupling_max: f64,
    /// Range of the fast lag's time constant, s.
    pub lag_s: [f64; 2],
    /// Mean share of the slow creep in the lag (per sensor ×0.7–1.3).
    pub creep_fraction: f64,
    /// Mean creep time constant, s (per sensor ×0.7–1.3).
    pub creep_tau_s: f64,
}

impl Default for SoftTissue {
    fn default() -> Self {
        Self {
            enabled: true,
            chest_gain: [0.92, 1.0],
            abdomen_gain: [0.75, 0.9],
            coupling_max: 0.05,
            lag_s: [0.05, 0.25],
            creep_fraction: 0.15,
            creep_tau_s: 1.5,
        }
    }
}

/// A duration drawn uniformly in `mean_s ± jitter_s`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub mean_s: f64,
    pub jitter_s: f64,
}

impl Timing {
    pub(crate) fn new(mean_s: f64, jitter_s: f64) -> Self {
        Self { mean_s, jitter_s }
    }

    /// One draw; always consumes one random number so streams stay aligned.
    pub(crate) fn draw(&self, rng: &mut impl Rng) -> f64 {
        let u: f64 = rng.random();
        (self.mean_s + self.jitter_s * (2.0 * u - 1.0)).max(0.0)
    }
}

/// Peak angles of the four leaning postures, degrees with the contract's
/// signs (flexion +, extension −, right −, left +).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PeakAngles {
    pub flexion: f64,
    pub extension: f64,
    pub right: f64,
    pub left: f64,
}

impl PeakAngles {
    /// The paper's §3.1 means across subjects.
    pub const PAPER_MEAN: PeakAngles = PeakAngles {
        flexion: 37.8,
        extension: -38.9,
        right: -45.3,
        left: 45.5,
    };
    /// The paper's §3.1 standard deviations across subjects.
    pub(crate) const PAPER_SD: PeakAngles = PeakAngles {
        flexion: 7.1,
        extension: 10.9,
        right: 6.4,
        left: 8.3,
    };

    /// `mean + sd·z` per posture, each kept on its own sign and within
    /// 10°–75° so that a rare draw cannot turn flexion into extension.
    pub fn draw(mean: &PeakAngles, sd: &PeakAngles, rng: &mut impl Rng) -> PeakAngles {
        let mut one = |m: f64, s: f64| {
            let z: f64 = rng.sample(StandardNormal);
            m.signum() * (m + s * z).abs().clamp(10.0, 75.0)
        };
        PeakAngles {
            flexion: one(mean.flexion, sd.flexion),
            extension: one(mean.extension, sd.extension),
            right: one(mean.right, sd.right),
            left: one(mean.left, sd.left),
        }
    }

    /// The peak for a posture (upright is 0).
    pub(crate) fn get(&self, posture: Posture) -> f64 {
        match posture {
            Posture::Upright => 0.0,
            Posture::Flexion => self.flexion,
            Posture::Extension => self.extension,
            Posture::Right => self.right,
            Posture::Left => self.left,
        }
    }
}

/// What the person does: timings and angles of the two protocols.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ProtocolParams {
    /// Mocap holds (§2.3 asks for 5 s; ≈4 s gives the contract's ≈4400 frames
    /// per trial at 100 Hz).
    pub mocap_hold: Timing,
    /// Mocap transitions (minimum-jerk).
    pub mocap_transition: Timing,
    /// Subject peak angles are drawn `N(mean, sd)` (§3.1).
    pub peak_mean: PeakAngles,
    pub peak_sd: PeakAngles,
    /// Trial-to-trial spread of the peaks around the subject's, SD in degrees.
    pub trial_spread_deg: f64,
    /// SD of the off-axis angle of a hold (roll while flexing, pitch while
    /// bending, both when upright), degrees.
    pub off_axis_deg: f64,
    /// The goniometer's lean target, degrees (§2.4: 30°).
    pub goniometer_target_deg: f64,
    pub goniometer_hold: Timing,
    pub goniometer_transition: Timing,
    /// How many times the clinical protocol's five holds are recorded in
    /// a row (the paper: once). More rounds average the operator's
    /// misjudged targets (docs/accuracy.md, section 9); absent = 1, so
    /// configurations and truth files written before it read and simulate
    /// as they always did.
    #[serde(skip_serializing_if = "is_one")]
    pub goniometer_rounds: u32,
}

fn is_one(n: &u32) -> bool {
    *n == 1
}

impl Default for ProtocolParams {
    fn default() -> Self {
        Self {
            mocap_hold: Timing::new(4.0, 0.5),
            mocap_transition: Timing::new(1.0, 0.3),
            peak_mean: PeakAngles::PAPER_MEAN,
            peak_sd: PeakAngles::PAPER_SD,
            trial_spread_deg: 3.0,
            off_axis_deg: 2.0,
            goniometer_target_deg: 30.0,
            goniometer_hold: Timing::new(10.0, 0.5),
            goniometer_transition: Timing::new(2.0, 0.3),
            goniometer_rounds: 1,
        }
    }
}

/// Everything that defines a synthetic recipient.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    pub seed: u64,
    /// Number of accelerometers, named `s1`…`sN`; sites cycle through the six.
    pub sensors: usize,
    pub sample_rate_hz: f64,
    /// Mocap trials (§2.3: 10, half for calibration, half for testing).
    pub mocap_trials: u32,
    pub protocol: ProtocolParams,
    pub realism: Realism,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            sensors: 6,
            sample_rate_hz: 100.0,
            mocap_trials: 10,
            protocol: ProtocolParams::default(),
            realism: Realism::default(),
        }
    }
}

impl SimConfig {
    /// The default protocol with every realism effect off.
    #[cfg(test)]
    pub(crate) fn ideal(seed: u64) -> Self {
        Self {
            seed,
            realism: Realism::ideal(),
            ..Self::default()
        }
    }

    /// Rejects configurations that would make an invalid or absurd session.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |why: &str| Err(SimError::InvalidConfig(why.to_string()));
        if !(1..=256).contains(&self.sensors) {
            return bad("sensors must be between 1 and 256");
        }
        if !(self.sample_rate_hz.is_finite() && (1.0..=10_000.0).contains(&self.sample_rate_hz)) {
            return bad("sample_rate_hz must be between 1 and 10000");
        }
        if !(1..=1000).contains(&self.mocap_trials) {
            return bad("mocap_trials must be between 1 and 1000");
        }
        let p = &self.protocol;
        for (name, t) in [
            ("mocap_hold", p.mocap_hold),
            ("mocap_transition", p.mocap_transition),
            ("goniometer_hold", p.goniometer_hold),
            ("goniometer_transition", p.goniometer_transition),
        ] {
            if !(t.mean_s.is_finite() && t.jitter_s.is_finite())
                || t.jitter_s < 0.0
                || t.mean_s - t.jitter_s <= 0.0
                || t.mean_s > 600.0
            {
                return Err(SimError::InvalidConfig(format!(
                    "{name}: need 0 ≤ jitter_s < mean_s ≤ 600"
                )));
            }
        }
        if !(1..=20).contains(&p.goniometer_rounds) {
            return bad("goniometer_rounds must be between 1 and 20");
        }
        let r = &self.realism;
        let t = &r.tissue;
        let non_negative = [
            r.noise_g,
            r.bias_g,
            r.scale_sd,
            r.sway_rms_deg,
            r.reference_noise_deg,
            r.marker_noise_mm,
            r.goniometer_error_deg,
            p.trial_spread_deg,
            p.off_axis_deg,
            t.coupling_max,
            t.creep_fraction,
            t.creep_tau_s,
            t.lag_s[0],
            t.lag_s[1],
        ];
        if non_negative.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return bad("noise levels, spreads and time constants must be finite and ≥ 0");
        }
        if t.creep_fraction > 1.0 {
            return bad("tissue.creep_fraction must be ≤ 1");
        }
        let peaks = [p.peak_mean, p.peak_sd];
        if !p.goniometer_target_deg.is_finite()
            || peaks
                .iter()
                .flat_map(|a| [a.flexion, a.extension, a.right, a.left])
                .chain(t.chest_gain.into_iter().chain(t.abdomen_gain))
                .any(|v| !v.is_finite())
        {
            return bad("peak angles, targets and gains must be finite");
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    #[error("invalid simulation config: {0}")]
    InvalidConfig(String),
    #[error("simulated session is invalid: {0}")]
    Session(#[from] SessionError),
}

/// The independent random streams of one seed. Each consumer draws a fixed
/// number of values per item, so changing one effect's magnitude never shifts
/// another stream, and adding a sensor leaves the others unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Heading and hip-pivot position in the lab.
    Placement = 1,
    /// Sensor mountings and lever arms.
    Mounting = 2,
    /// Soft-tissue parameters.
    Tissue = 3,
    /// Accelerometer bias and scale.
    SensorErrors = 4,
    /// The subject's peak angles.
    Subject = 5,
    MocapProtocol = 6,
    GoniometerProtocol = 7,
    /// Accelerometer white noise of the mocap session.
    MocapRecording = 8,
    GoniometerRecording = 9,
    Markers = 10,
    /// Parameters of the structural tissue variants and of propulsion.
    Variant = 11,
    /// Parameters of the held-out variants (breathing, tissue resonance).
    HeldOutVariant = 12,
}

/// The ChaCha8 generator of one stream of a seed.
pub fn stream_rng(seed: u64, stream: Stream) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream as u64);
    rng
}
