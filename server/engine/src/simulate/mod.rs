//! A seeded, deterministic synthetic recipient: the ground truth that proves
//! the solvers and lets the demo and CI run without patients.
//!
//! The simulator is split the way the world is: a [`SimulatedBody`] (where the
//! sensors sit and how they are mounted, how the tissue under them moves, how
//! each accelerometer errs) is separate from a [`Trajectory`] (what the person
//! does: the protocols of the paper's §2.3 and §2.4). Recording a trajectory
//! with a body gives a [`Session`]. A live "companion" stream or a months-long
//! drift study can reuse either half.
//!
//! It is meant to make the problem *honest*, not easy: with
//! [`Realism::default`] the sensors' estimates undershoot the trunk's tilt
//! (soft tissue), drift during holds (tissue creep) and fluctuate during
//! transitions (body acceleration), the effects the paper reports in §3.1 and
//! §4. With every effect off (`Realism::ideal`, the tests' preset) each
//! sensor rotated by its true mounting reads exactly the trunk's inclination.
//!
//! Determinism: every random quantity comes from a ChaCha8 stream derived from
//! the seed and a [`Stream`] id, so the mountings do not change when, say, the
//! sample rate or the noise level does.

mod body;
mod config;
mod held_out;
pub mod longterm;
mod protocol;
mod variant;

#[cfg(test)]
use body::trunk_from_world;
pub use body::{SimulatedBody, SimulatedSensor, Site, TissueParams};
pub use config::{
    PeakAngles, ProtocolParams, Realism, SimConfig, SimError, SoftTissue, Stream, Timing,
    stream_rng,
};
pub use held_out::{Breathing, HeldOutParams};
pub(crate) use protocol::goniometer_protocol;
#[cfg(test)]
use protocol::{GONIOMETER_SEQUENCE, MOCAP_SEQUENCE, goniometer_target};
pub use protocol::{Hold, PoseFrame, Sway, Trajectory, mocap_protocol};
pub use variant::{Propulsion, TissueVariant, VariantParams};

use serde::{Deserialize, Serialize};

use super::rotation::EulerAngles;
use super::session::{MarkerFrame, Posture, Session};

/// One synthetic recipient: the two sessions of the paper's protocol, the
/// markers of the mocap session, the ground truth, and the body itself.
#[derive(Clone, Debug)]
pub struct SimulatedRecipient {
    pub mocap: Session,
    pub mocap_markers: Vec<MarkerFrame>,
    pub goniometer: Session,
    pub truth: Truth,
    pub body: SimulatedBody,
}

/// The ground truth, written as `truth.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub seed: u64,
    pub config: SimConfig,
    /// The person's lab heading, degrees in [0, 360).
    pub heading_deg: f64,
    /// The hip pivot in the lab, metres.
    pub pivot_m: [f64; 3],
    pub sensors: Vec<SensorTruth>,
    /// The subject's mean peak angles.
    pub subject_peaks: PeakAngles,
    /// Peak angles of each mocap trial (index = trial).
    pub mocap_trial_peaks: Vec<PeakAngles>,
    /// Every mocap hold, with the pose held (before sway).
    pub mocap_holds: Vec<Hold>,
    /// Every goniometer hold: the true pose and the target it was paired with.
    pub goniometer_holds: Vec<Hold>,
}

/// The truth about one sensor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorTruth {
    pub name: String,
    pub site: Site,
    /// The calibration target `R_k` (trunk ← sensor, `a_trunk = R_k a_raw`),
    /// row-major.
    pub rotation: [[f64; 3]; 3],
    /// `R_k` as the paper's eq. (4) angles (φ, θ, ψ), degrees in [0, 360).
    pub euler_deg: [f64; 3],
    /// Position relative to the hip pivot in the trunk frame, metres.
    pub lever_arm_m: [f64; 3],
    pub tissue: TissueParams,
    pub bias_g: [f64; 3],
    pub scale: [f64; 3],
    /// The sensor's variant parameters (only `config.realism.variant`'s apply).
    #[serde(default)]
    pub variant: VariantParams,
    /// The sensor's held-out variant parameters (only
    /// `config.realism.variant`'s apply).
    #[serde(default)]
    pub held_out: HeldOutParams,
}

impl SensorTruth {
    fn of(s: &SimulatedSensor) -> Self {
        let m = s.trunk_from_sensor.matrix();
        let euler = EulerAngles::from_matrix(m).to_degrees();
        Self {
            name: s.name.clone(),
            site: s.site,
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)])),
            euler_deg: euler.map(|d| d.0),
            lever_arm_m: s.lever_arm_m.into(),
            tissue: s.tissue,
            bias_g: s.bias_g.into(),
            scale: s.scale.into(),
            variant: s.variant,
            held_out: s.held_out,
        }
    }
}

/// Simulates one recipient: body, both protocols, both recordings, markers.
pub fn simulate(cfg: &SimConfig) -> Result<SimulatedRecipient, SimError> {
    cfg.validate()?;
    let seed = cfg.seed;
    let body = SimulatedBody::generate(seed, cfg.sensors, &cfg.realism);
    let p = &cfg.protocol;
    let subject = PeakAngles::draw(
        &p.peak_mean,
        &p.peak_sd,
        &mut stream_rng(seed, Stream::Subject),
    );
    let mocap_path = mocap_protocol(cfg, &subject, &mut stream_rng(seed, Stream::MocapProtocol));
    let gonio_path = goniometer_protocol(cfg, &mut stream_rng(seed, Stream::GoniometerProtocol));
    let mocap = body.record(&mocap_path, &mut stream_rng(seed, Stream::MocapRecording))?;
    let mocap_markers = body.markers(&mocap_path, &mut stream_rng(seed, Stream::Markers));
    let goniometer = body.record(
        &gonio_path,
        &mut stream_rng(seed, Stream::GoniometerRecording),
    )?;

    let peak = |trial: u32, posture: Posture| {
        mocap_path
            .holds
            .iter()
            .find(|h| h.trial == trial && h.posture == posture)
            .map_or(f64::NAN, |h| match posture {
                Posture::Flexion | Posture::Extension => h.angles.pitch.0,
                _ => h.angles.roll.0,
            })
    };
    let truth = Truth {
        seed,
        config: cfg.clone(),
        heading_deg: body.heading.0.to_degrees(),
        pivot_m: body.pivot_m.into(),
        sensors: body.sensors.iter().map(SensorTruth::of).collect(),
        subject_peaks: subject,
        mocap_trial_peaks: (0..cfg.mocap_trials)
            .map(|t| PeakAngles {
                flexion: peak(t, Posture::Flexion),
                extension: peak(t, Posture::Extension),
                right: peak(t, Posture::Right),
                left: peak(t, Posture::Left),
            })
            .collect(),
        mocap_holds: mocap_path.holds,
        goniometer_holds: gonio_path.holds,
    };
    Ok(SimulatedRecipient {
        mocap,
        mocap_markers,
        goniometer,
        truth,
        body,
    })
}

/// `session` with module `sensor` turned on the body by `turn_deg` about
/// `axis` (in its own frame) at the start: its raw readings are
/// `Qᵀ a_raw`, its mounting becomes `R Q`, and the tissue under it is
/// unchanged. A module taken off and put back between two sessions
/// (issue 11's own-prior evaluation); the other sensors are untouched.
pub fn remount(
    session: &Session,
    sensor: usize,
    axis: [f64; 3],
    turn_deg: f64,
) -> Result<Session, crate::session::SessionError> {
    let q = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis)),
        turn_deg.to_radians(),
    );
    let frames = (0..session.len())
        .map(|i| {
            let mut f = session.raw_frame(i);
            if let Some(r) = f.readings.get_mut(sensor) {
                *r = q.inverse() * *r;
            }
            f
        })
        .collect();
    Session::new(session.sensors().to_vec(), frames)
}

#[cfg(test)]
mod tests;
