//! The simulated recipient's body: where the sensors sit, how they are
//! mounted, how the tissue under them follows the trunk, and how each
//! accelerometer errs. [`SimulatedBody::record`] plays a [`Trajectory`] through
//! it.

use std::f64::consts::TAU;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::config::{Realism, STANDARD_GRAVITY, SoftTissue, Stream, stream_rng};
use super::held_out::{Breathing, HeldOutParams, HeldOutState};
use super::protocol::Trajectory;
use super::variant::{Propulsion, TissueVariant, VariantParams, VariantState};
use crate::rotation::{SensorToTrunk, rx, ry, rz};
use crate::session::{MarkerFrame, RawFrame, Session, SessionError};
use crate::units::{Radians, TrunkAngles};

/// The six sensor sites of the paper's §2.2 (Figure 6 numbering).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Site {
    RightChest,
    LeftChest,
    RightFrontAbdomen,
    LeftFrontAbdomen,
    RightBackAbdomen,
    LeftBackAbdomen,
}

impl Site {
    pub const ALL: [Site; 6] = [
        Site::RightChest,
        Site::LeftChest,
        Site::RightFrontAbdomen,
        Site::LeftFrontAbdomen,
        Site::RightBackAbdomen,
        Site::LeftBackAbdomen,
    ];

    /// Sensor `k` (0-based) sits at the `k mod 6`-th site.
    pub(crate) fn for_index(k: usize) -> Site {
        Self::ALL[k % Self::ALL.len()]
    }

    /// Chest tissue over the ribs is stiffer than the abdomen.
    pub(crate) fn is_chest(self) -> bool {
        matches!(self, Site::RightChest | Site::LeftChest)
    }

    /// Typical position relative to the hip pivot, trunk frame, metres.
    pub(crate) fn base_lever_arm(self) -> Vector3<f64> {
        match self {
            Site::RightChest => Vector3::new(0.12, -0.08, 0.40),
            Site::LeftChest => Vector3::new(0.12, 0.08, 0.40),
            Site::RightFrontAbdomen => Vector3::new(0.13, -0.07, 0.18),
            Site::LeftFrontAbdomen => Vector3::new(0.13, 0.07, 0.18),
            Site::RightBackAbdomen => Vector3::new(-0.10, -0.07, 0.20),
            Site::LeftBackAbdomen => Vector3::new(-0.10, 0.07, 0.20),
        }
    }
}

/// One sensor's soft-tissue response (see [`SoftTissue`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TissueParams {
    pub gain_pitch: f64,
    pub gain_roll: f64,
    /// Share of the trunk's roll that appears in the tissue's pitch.
    pub coupling_pitch: f64,
    /// Share of the trunk's pitch that appears in the tissue's roll.
    pub coupling_roll: f64,
    /// Fast lag time constant, s (0: none).
    pub lag_s: f64,
    /// Share of the slow creep lag, 0–1.
    pub creep_fraction: f64,
    pub creep_tau_s: f64,
}

impl TissueParams {
    /// Tissue that moves exactly with the trunk.
    pub(crate) const RIGID: TissueParams = TissueParams {
        gain_pitch: 1.0,
        gain_roll: 1.0,
        coupling_pitch: 0.0,
        coupling_roll: 0.0,
        lag_s: 0.0,
        creep_fraction: 0.0,
        creep_tau_s: 0.0,
    };

    /// Draws a sensor's parameters; always 7 uniform draws. Disabled tissue
    /// gives [`TissueParams::RIGID`].
    pub(crate) fn draw(site: Site, model: &SoftTissue, rng: &mut impl Rng) -> Self {
        let u: [f64; 7] = std::array::from_fn(|_| rng.random());
        let lerp = |r: [f64; 2], u: f64| r[0] + u * (r[1] - r[0]);
        let gains = if site.is_chest() {
            model.chest_gain
        } else {
            model.abdomen_gain
        };
        if !model.enabled {
            return Self::RIGID;
        }
        Self {
            gain_pitch: lerp(gains, u[0]),
            gain_roll: lerp(gains, u[1]),
            coupling_pitch: model.coupling_max * (2.0 * u[2] - 1.0),
            coupling_roll: model.coupling_max * (2.0 * u[3] - 1.0),
            lag_s: lerp(model.lag_s, u[4]),
            creep_fraction: (model.creep_fraction * (0.7 + 0.6 * u[5])).min(1.0),
            creep_tau_s: model.creep_tau_s * (0.7 + 0.6 * u[6]),
        }
    }

    pub(crate) fn is_rigid(&self) -> bool {
        *self == Self::RIGID
    }
}

/// The causal lag `L` of one sensor's tissue, both axes.
#[derive(Clone, Copy, Debug)]
struct Lag {
    alpha_fast: f64,
    alpha_creep: f64,
    creep: f64,
    /// (fast, creep) state per axis; `None` until the first sample.
    state: Option<[[f64; 2]; 2]>,
}

impl Lag {
    fn new(p: &TissueParams, dt: f64) -> Self {
        // Discrete first-order lag: y += α (x − y), α = 1 − e^(−dt/τ).
        let alpha = |tau: f64| {
            if tau > 0.0 {
                1.0 - (-dt / tau).exp()
            } else {
                1.0
            }
        };
        Self {
            alpha_fast: alpha(p.lag_s),
            alpha_creep: alpha(p.creep_tau_s),
            creep: p.creep_fraction,
            state: None,
        }
    }

    /// Feeds the trunk angles (rad) and returns the lagged ones. The state
    /// starts at the first sample: the person has been sitting there.
    fn step(&mut self, x: [f64; 2]) -> [f64; 2] {
        let s = self.state.get_or_insert([x, x]);
        for axis in 0..2 {
            s[0][axis] += self.alpha_fast * (x[axis] - s[0][axis]);
            s[1][axis] += self.alpha_creep * (x[axis] - s[1][axis]);
        }
        let c = self.creep;
        std::array::from_fn(|a| (1.0 - c) * s[0][a] + c * s[1][a])
    }
}

/// One simulated accelerometer.
#[derive(Clone, Debug, PartialEq)]
pub struct SimulatedSensor {
    pub name: String,
    pub site: Site,
    /// The calibration target `R_k`: `a_trunk = R_k a_raw` when rigid.
    pub trunk_from_sensor: SensorToTrunk,
    /// Position relative to the hip pivot, trunk frame, metres.
    pub lever_arm_m: Vector3<f64>,
    pub tissue: TissueParams,
    /// Constant bias per axis, g.
    pub bias_g: Vector3<f64>,
    /// Scale factor per axis.
    pub scale: Vector3<f64>,
    /// This sensor's draw of the structural tissue variants (only
    /// `realism.variant` is applied).
    pub variant: VariantParams,
    /// This sensor's draw of the held-out variants.
    pub held_out: HeldOutParams,
}

/// A recipient's body with its sensors.
#[derive(Clone, Debug, PartialEq)]
pub struct SimulatedBody {
    /// The person's heading in the lab (unobservable by accelerometers, but
    /// it orients the body accelerations and the markers).
    pub heading: Radians,
    /// The hip pivot the trunk leans about, lab frame, metres.
    pub pivot_m: Vector3<f64>,
    pub sensors: Vec<SimulatedSensor>,
    /// The push pattern of [`TissueVariant::Propulsion`].
    pub propulsion: Propulsion,
    /// The breathing of [`TissueVariant::Breathing`].
    pub breathing: Breathing,
    /// The effects applied when recording.
    pub realism: Realism,
}

/// Trunk-from-world rotation `A = Rx(−r) Ry(p) Rz(h)` (paper's passive
/// matrices): `A ẑ` is [`crate::inclination::up_vector`] of (p, r).
pub(crate) fn trunk_from_world(angles: TrunkAngles, heading: Radians) -> Matrix3<f64> {
    rx(Radians(-angles.roll.to_radians().0)) * ry(angles.pitch.to_radians()) * rz(heading)
}

fn normal3(rng: &mut impl Rng) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal))
}

impl SimulatedBody {
    /// Builds a body from the seed's [`Stream`]s: placement, mounting, tissue
    /// and sensor errors each have their own, and every sensor takes a fixed
    /// number of draws, so sensor `k` does not depend on how many follow it.
    pub fn generate(seed: u64, sensors: usize, realism: &Realism) -> Self {
        let mut place = stream_rng(seed, Stream::Placement);
        let heading = Radians(place.random_range(0.0..TAU));
        let pivot_m = Vector3::new(
            place.random_range(-0.5..0.5),
            place.random_range(-0.5..0.5),
            0.55,
        );
        let mut mount = stream_rng(seed, Stream::Mounting);
        let mut tissue = stream_rng(seed, Stream::Tissue);
        let mut errors = stream_rng(seed, Stream::SensorErrors);
        let mut variant = stream_rng(seed, Stream::Variant);
        let propulsion = Propulsion::draw(&mut variant);
        let mut held_out = stream_rng(seed, Stream::HeldOutVariant);
        let breathing = Breathing::draw(&mut held_out);
        let sensors = (0..sensors)
            .map(|k| {
                let site = Site::for_index(k);
                // Haar-uniform on SO(3): a normalised Gaussian quaternion
                // (§2.2: "random unquantified orientations").
                let q = normal3(&mut mount);
                let w: f64 = mount.sample(StandardNormal);
                let q = UnitQuaternion::from_quaternion(Quaternion::new(w, q.x, q.y, q.z));
                let jitter = Vector3::from_fn(|_, _| mount.random_range(-0.02..0.02));
                let bias = normal3(&mut errors) * realism.bias_g;
                let scale = Vector3::repeat(1.0) + normal3(&mut errors) * realism.scale_sd;
                SimulatedSensor {
                    name: format!("s{}", k + 1),
                    site,
                    trunk_from_sensor: SensorToTrunk::from_rotation(q.to_rotation_matrix()),
                    lever_arm_m: site.base_lever_arm() + jitter,
                    tissue: TissueParams::draw(site, &realism.tissue, &mut tissue),
                    bias_g: bias,
                    scale,
                    variant: VariantParams::draw(&mut variant),
                    held_out: HeldOutParams::draw(site, &mut held_out),
                }
            })
            .collect();
        Self {
            heading,
            pivot_m,
            sensors,
            propulsion,
            breathing,
            realism: realism.clone(),
        }
    }

    pub fn sensor_names(&self) -> Vec<String> {
        self.sensors.iter().map(|s| s.name.clone()).collect()
    }

    /// Records a trajectory: for each frame and sensor,
    /// `a_raw = scale ⊙ (R_kᵀ · TissueFromWorld · f_W) + bias + noise`, where
    /// `f_W = ẑ + ẍ_k / g` is the specific force at the sensor's site and
    /// `TissueFromWorld = Rx(−r_k) Ry(p_k) Rz(h)` uses the tissue's lagged,
    /// scaled angles. `rng` supplies the white noise (3 draws per reading).
    pub fn record(&self, path: &Trajectory, rng: &mut impl Rng) -> Result<Session, SessionError> {
        let dt = 1.0 / path.sample_rate_hz;
        let n = path.frames.len();
        // Body acceleration: the sensor's lab position is pivot + Aᵀ ρ_k, so
        // its acceleration is (d²Aᵀ/dt²) ρ_k; central differences of the
        // smooth sampled trajectory, in g per metre of lever arm.
        let mut accel = vec![Matrix3::zeros(); n];
        if self.realism.body_acceleration && n >= 3 {
            let world_from_trunk: Vec<Matrix3<f64>> = path
                .frames
                .iter()
                .map(|f| trunk_from_world(f.truth, self.heading).transpose())
                .collect();
            let k = 1.0 / (dt * dt * STANDARD_GRAVITY);
            for i in 1..n - 1 {
                accel[i] = (world_from_trunk[i + 1] - 2.0 * world_from_trunk[i]
                    + world_from_trunk[i - 1])
                    * k;
            }
            accel[0] = accel[1];
            accel[n - 1] = accel[n - 2];
        }
        let mut lags: Vec<(Lag, VariantState, Option<HeldOutState>)> = self
            .sensors
            .iter()
            .map(|s| {
                (
                    Lag::new(&s.tissue, dt),
                    VariantState::new(self.realism.variant, s.variant, dt),
                    HeldOutState::new(self.realism.variant, s.held_out, s.lever_arm_m.x, dt),
                )
            })
            .collect();
        let heading = rz(self.heading);
        // Propulsion pushes along the person's heading (the trunk frame's x
        // axis at zero tilt), in the lab frame.
        let forward = heading.transpose() * Vector3::x();
        let propelled = self.realism.variant == TissueVariant::Propulsion;
        let noise_g = self.realism.noise_g;
        let mut frames = Vec::with_capacity(n);
        for (f, acc) in path.frames.iter().zip(&accel) {
            let trunk = [f.truth.pitch.to_radians().0, f.truth.roll.to_radians().0];
            let readings = self
                .sensors
                .iter()
                .zip(&mut lags)
                .map(|(s, (lag, variant, held_out))| {
                    let bone_accel = acc * s.lever_arm_m;
                    // A held-out variant's own specific force (trunk frame).
                    let mut extra: Option<Vector3<f64>> = None;
                    let tissue_from_world = if s.tissue.is_rigid() {
                        trunk_from_world(f.truth, self.heading)
                    } else {
                        let drive = variant.drive(trunk);
                        let [lp, lr] = variant.shape(drive, lag.step(drive));
                        let t = &s.tissue;
                        let mut pk = t.gain_pitch * lp + t.coupling_pitch * lr;
                        let mut rk = t.gain_roll * lr + t.coupling_roll * lp;
                        if let Some(h) = held_out {
                            let trunk_now = trunk_from_world(f.truth, self.heading);
                            let (a, force) =
                                h.step(f.t, &self.breathing, trunk_now * bone_accel, [pk, rk]);
                            [pk, rk] = a;
                            extra = Some(trunk_now.transpose() * force);
                        }
                        rx(Radians(-rk)) * ry(Radians(pk)) * heading
                    };
                    let mut f_w = Vector3::z() + bone_accel;
                    if let Some(e) = extra {
                        f_w += e;
                    }
                    if propelled {
                        f_w += forward * self.propulsion.forward_g(f.t);
                    }
                    let v = s.trunk_from_sensor.matrix().transpose() * tissue_from_world * f_w;
                    s.scale.component_mul(&v) + s.bias_g + normal3(rng) * noise_g
                })
                .collect();
            frames.push(RawFrame {
                t: f.t,
                trial: f.trial,
                label: f.label,
                ref_pitch: f.reference.map(|r| r.pitch.0),
                ref_roll: f.reference.map(|r| r.roll.0),
                readings,
            });
        }
        Session::new(self.sensor_names(), frames)
    }

    /// Optical markers for a trajectory, mm, lab frame Z up: C7 and SACR ride
    /// on the trunk (C7 − SACR is the trunk's z axis, 0.5 m), the pelvis
    /// (LASI left, RASI right) stays put. With these the contract's
    /// marker-derived pitch is the true pitch exactly. `rng` supplies the
    /// marker noise (12 draws per frame).
    pub(crate) fn markers(&self, path: &Trajectory, rng: &mut impl Rng) -> Vec<MarkerFrame> {
        let sd = self.realism.marker_noise_mm;
        let pelvis = rz(self.heading).transpose();
        let mm = |v: Vector3<f64>| (self.pivot_m + v) * 1000.0;
        let lasi = mm(pelvis * Vector3::new(0.10, 0.12, 0.0));
        let rasi = mm(pelvis * Vector3::new(0.10, -0.12, 0.0));
        path.frames
            .iter()
            .map(|f| {
                let world_from_trunk = trunk_from_world(f.truth, self.heading).transpose();
                let c7 = mm(world_from_trunk * Vector3::new(-0.10, 0.0, 0.50));
                let sacr = mm(world_from_trunk * Vector3::new(-0.10, 0.0, 0.0));
                let mut noisy = |v: Vector3<f64>| v + normal3(rng) * sd;
                MarkerFrame {
                    c7: noisy(c7),
                    sacr: noisy(sacr),
                    lasi: Some(noisy(lasi)),
                    rasi: Some(noisy(rasi)),
                }
            })
            .collect()
    }
}
