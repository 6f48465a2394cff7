//! What the person does: the protocols of the paper's §2.3 (motion capture)
//! and §2.4 (goniometer), sampled into a [`Trajectory`] of true trunk angles.
//! Nothing here knows about sensors; `SimulatedBody::record` turns a
//! trajectory into readings.

use std::f64::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::config::{PeakAngles, SimConfig};
use crate::session::Posture;
use crate::units::TrunkAngles;

/// One mocap trial (§2.3): each lean is separated by a return to upright.
pub(crate) const MOCAP_SEQUENCE: [Posture; 9] = [
    Posture::Upright,
    Posture::Flexion,
    Posture::Upright,
    Posture::Right,
    Posture::Upright,
    Posture::Extension,
    Posture::Upright,
    Posture::Left,
    Posture::Upright,
];

/// The clinical session (§2.4): each posture once.
pub(crate) const GONIOMETER_SEQUENCE: [Posture; 5] = [
    Posture::Upright,
    Posture::Flexion,
    Posture::Right,
    Posture::Extension,
    Posture::Left,
];

/// One sample of a trajectory.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseFrame {
    /// Seconds from the session start.
    pub t: f64,
    pub trial: u32,
    /// The posture held; `None` while moving.
    pub label: Option<Posture>,
    /// The trunk's true inclination, sway included.
    pub truth: TrunkAngles,
    /// What the session's reference columns will say: the mocap angle (truth
    /// plus reference noise) or the goniometer target; `None` if unknown.
    pub reference: Option<TrunkAngles>,
}

/// One hold of a protocol.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hold {
    pub trial: u32,
    pub posture: Posture,
    /// Time of the hold's first and last frame, s.
    pub start_s: f64,
    pub end_s: f64,
    /// The pose held, before sway.
    pub angles: TrunkAngles,
    /// The goniometer target the hold is paired with (clinical holds only).
    pub target: Option<TrunkAngles>,
}

/// True trunk angles sampled at a fixed rate, with labels and references.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    pub sample_rate_hz: f64,
    pub frames: Vec<PoseFrame>,
    pub holds: Vec<Hold>,
}

/// Postural sway: a sum of three sinusoids per axis at 0.2–1 Hz with random
/// phases, scaled to a given RMS. Smooth, so it adds realistic small body
/// accelerations as well as angle wobble.
#[derive(Clone, Debug, PartialEq)]
pub struct Sway {
    /// (amplitude °, frequency Hz, phase rad) per component; pitch, roll.
    components: [[(f64, f64, f64); 3]; 2],
}

impl Sway {
    /// Always consumes 18 uniform draws, whatever `rms_deg`.
    pub(crate) fn draw(rms_deg: f64, rng: &mut impl Rng) -> Self {
        let components = std::array::from_fn(|_| {
            let raw: [(f64, f64, f64); 3] = std::array::from_fn(|_| {
                let w = rng.random_range(0.5..1.0);
                let f = rng.random_range(0.2..1.0);
                let phase = rng.random_range(0.0..TAU);
                (w, f, phase)
            });
            // RMS of Σ aᵢ sin(…) with distinct frequencies is √(Σ aᵢ²/2).
            let rms = (raw.iter().map(|c| c.0 * c.0).sum::<f64>() / 2.0).sqrt();
            raw.map(|(w, f, ph)| (w * rms_deg / rms, f, ph))
        });
        Self { components }
    }

    /// Sway (pitch, roll) in degrees at time `t`.
    pub(crate) fn at(&self, t: f64) -> (f64, f64) {
        let axis = |c: &[(f64, f64, f64); 3]| {
            c.iter()
                .map(|(a, f, ph)| a * (TAU * f * t + ph).sin())
                .sum::<f64>()
        };
        (axis(&self.components[0]), axis(&self.components[1]))
    }
}

/// Emits frames segment by segment, keeping the commanded pose continuous so
/// that finite-difference accelerations never see a jump.
pub(super) struct Builder {
    fs: f64,
    sway: Sway,
    frames: Vec<PoseFrame>,
    holds: Vec<Hold>,
    pub(super) pose: (f64, f64),
}

impl Builder {
    pub(super) fn new(fs: f64, sway: Sway, start: TrunkAngles) -> Self {
        Self {
            fs,
            sway,
            frames: Vec::new(),
            holds: Vec::new(),
            pose: (start.pitch.0, start.roll.0),
        }
    }

    fn samples(&self, secs: f64) -> usize {
        ((secs * self.fs).round() as usize).max(1)
    }

    fn push(
        &mut self,
        trial: u32,
        label: Option<Posture>,
        pose: (f64, f64),
        reference: Option<TrunkAngles>,
    ) {
        let t = self.frames.len() as f64 / self.fs;
        let (sp, sr) = self.sway.at(t);
        self.frames.push(PoseFrame {
            t,
            trial,
            label,
            truth: TrunkAngles::new(pose.0 + sp, pose.1 + sr),
            reference,
        });
    }

    /// Holds the current pose; call [`Builder::move_to`] first to change it.
    pub(super) fn hold(
        &mut self,
        trial: u32,
        posture: Posture,
        secs: f64,
        target: Option<TrunkAngles>,
    ) {
        let n = self.samples(secs);
        let start_s = self.frames.len() as f64 / self.fs;
        for _ in 0..n {
            self.push(trial, Some(posture), self.pose, target);
        }
        self.holds.push(Hold {
            trial,
            posture,
            start_s,
            end_s: start_s + (n - 1) as f64 / self.fs,
            angles: TrunkAngles::new(self.pose.0, self.pose.1),
            target,
        });
    }

    /// A minimum-jerk (quintic) move: zero velocity and acceleration at both
    /// ends, so body acceleration is continuous.
    pub(super) fn move_to(&mut self, trial: u32, to: TrunkAngles, secs: f64) {
        let n = self.samples(secs);
        let from = self.pose;
        let to = (to.pitch.0, to.roll.0);
        for j in 0..n {
            let u = (j + 1) as f64 / (n + 1) as f64;
            let s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u));
            let pose = (from.0 + s * (to.0 - from.0), from.1 + s * (to.1 - from.1));
            self.push(trial, None, pose, None);
        }
        self.pose = to;
    }

    pub(super) fn finish(self) -> Trajectory {
        Trajectory {
            sample_rate_hz: self.fs,
            frames: self.frames,
            holds: self.holds,
        }
    }
}

/// `N(0, sd)`; always one draw.
fn normal(rng: &mut impl Rng, sd: f64) -> f64 {
    sd * rng.sample::<f64, _>(StandardNormal)
}

/// The pose of a mocap hold: the trial's peak on the posture's axis, a small
/// off-axis angle on the other (both axes when upright).
fn mocap_pose(posture: Posture, peaks: &PeakAngles, off: (f64, f64)) -> TrunkAngles {
    let peak = peaks.get(posture);
    match posture {
        Posture::Upright => TrunkAngles::new(off.0, off.1),
        Posture::Flexion | Posture::Extension => TrunkAngles::new(peak, off.1),
        Posture::Right | Posture::Left => TrunkAngles::new(off.0, peak),
    }
}

/// The motion-capture protocol (§2.3): `cfg.mocap_trials` trials of
/// `MOCAP_SEQUENCE`, holds labelled, transitions unlabelled, reference
/// (truth plus mocap noise) on every row, `t` continuous across trials.
/// Each trial's peaks vary around the `subject` peaks.
pub fn mocap_protocol(cfg: &SimConfig, subject: &PeakAngles, rng: &mut impl Rng) -> Trajectory {
    let (p, realism) = (&cfg.protocol, &cfg.realism);
    // Sub-streams, so that e.g. reference noise never shifts the timings.
    let mut plan = ChaCha8Rng::from_rng(rng);
    let mut sway_rng = ChaCha8Rng::from_rng(rng);
    let mut noise = ChaCha8Rng::from_rng(rng);
    let sway = Sway::draw(realism.sway_rms_deg, &mut sway_rng);

    let mut b = Builder::new(cfg.sample_rate_hz, sway, TrunkAngles::default());
    for trial in 0..cfg.mocap_trials {
        let spread = p.trial_spread_deg;
        let peaks = PeakAngles::draw(
            subject,
            &PeakAngles {
                flexion: spread,
                extension: spread,
                right: spread,
                left: spread,
            },
            &mut plan,
        );
        for (i, &posture) in MOCAP_SEQUENCE.iter().enumerate() {
            let off = (
                normal(&mut plan, p.off_axis_deg),
                normal(&mut plan, p.off_axis_deg),
            );
            let hold_s = p.mocap_hold.draw(&mut plan);
            let move_s = p.mocap_transition.draw(&mut plan);
            // A trial starts where the last one ended (the person stays
            // upright); the very first pose starts there too.
            if i > 0 || trial == 0 {
                let pose = mocap_pose(posture, &peaks, off);
                if i == 0 {
                    b.pose = (pose.pitch.0, pose.roll.0);
                } else {
                    b.move_to(trial, pose, move_s);
                }
            }
            b.hold(trial, posture, hold_s, None);
        }
    }
    let mut path = b.finish();
    let sd = realism.reference_noise_deg;
    for f in &mut path.frames {
        let (ep, er) = (normal(&mut noise, sd), normal(&mut noise, sd));
        f.reference = Some(TrunkAngles::new(f.truth.pitch.0 + ep, f.truth.roll.0 + er));
    }
    path
}

/// The goniometer target of a posture (§2.4): 0 or ±`deg` on its axis.
pub(crate) fn goniometer_target(posture: Posture, deg: f64) -> TrunkAngles {
    match posture {
        Posture::Upright => TrunkAngles::new(0.0, 0.0),
        Posture::Flexion => TrunkAngles::new(deg, 0.0),
        Posture::Extension => TrunkAngles::new(-deg, 0.0),
        Posture::Right => TrunkAngles::new(0.0, -deg),
        Posture::Left => TrunkAngles::new(0.0, deg),
    }
}

/// The clinical protocol (§2.4): one hold per posture of
/// [`GONIOMETER_SEQUENCE`] at the goniometer target plus the person's error.
/// Hold rows carry the label and the TARGET as reference; transition rows
/// carry neither. All rows are trial 0.
pub(crate) fn goniometer_protocol(cfg: &SimConfig, rng: &mut impl Rng) -> Trajectory {
    let (p, realism) = (&cfg.protocol, &cfg.realism);
    let mut plan = ChaCha8Rng::from_rng(rng);
    let mut sway_rng = ChaCha8Rng::from_rng(rng);
    let sway = Sway::draw(realism.sway_rms_deg, &mut sway_rng);
    let sd = realism.goniometer_error_deg;
    let mut b = Builder::new(cfg.sample_rate_hz, sway, TrunkAngles::default());
    // Extra rounds repeat the sequence after the first (no draw of the
    // first round changes).
    let sequence = GONIOMETER_SEQUENCE
        .iter()
        .cycle()
        .take(GONIOMETER_SEQUENCE.len() * p.goniometer_rounds as usize);
    for (i, &posture) in sequence.enumerate() {
        let target = goniometer_target(posture, p.goniometer_target_deg);
        let (ep, er) = (normal(&mut plan, sd), normal(&mut plan, sd));
        let hold_s = p.goniometer_hold.draw(&mut plan);
        let move_s = p.goniometer_transition.draw(&mut plan);
        let pose = TrunkAngles::new(target.pitch.0 + ep, target.roll.0 + er);
        if i == 0 {
            b.pose = (pose.pitch.0, pose.roll.0);
        } else {
            b.move_to(0, pose, move_s);
        }
        b.hold(0, posture, hold_s, Some(target));
    }
    b.finish()
}
