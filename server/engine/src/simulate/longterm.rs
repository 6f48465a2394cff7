//! Months of one recipient's life: an initial calibration session, a short
//! wear session every day, periodic goniometer sessions, and modules that
//! migrate on a configurable schedule — for the drift engine
//! (`drift`).
//!
//! The body is the ordinary [`SimulatedBody`]; a migration rotates a
//! sensor's true mounting in the trunk frame, `R_k(day) = ΔR_k(day) · R_k(0)`.
//! Sessions are generated on demand, one day at a time, so months of data
//! never sit in memory together. Everything is deterministic from the seed.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::body::SimulatedBody;
use super::config::{PeakAngles, SimConfig, SimError, Stream, stream_rng};
use super::protocol::{Builder, Sway, goniometer_protocol, mocap_protocol};
use crate::rotation::SensorToTrunk;
use crate::session::{Posture, Session};
use crate::units::TrunkAngles;

/// How a sensor's mounting changes over time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum MigrationKind {
    /// Rotates steadily from `start_day` at `deg_per_day`, up to `max_deg`.
    Slow {
        start_day: f64,
        deg_per_day: f64,
        max_deg: f64,
    },
    /// Rotates by `deg` at once on `day`.
    Jump { day: f64, deg: f64 },
}

/// One sensor's migration: about `axis` (trunk frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Migration {
    /// 0-based sensor index.
    pub sensor: usize,
    pub axis: [f64; 3],
    pub kind: MigrationKind,
}

impl Migration {
    /// The migration angle on `day`, degrees.
    pub(crate) fn angle_deg(&self, day: f64) -> f64 {
        match self.kind {
            MigrationKind::Slow {
                start_day,
                deg_per_day,
                max_deg,
            } => ((day - start_day).max(0.0) * deg_per_day).min(max_deg),
            MigrationKind::Jump { day: d, deg } => {
                if day >= d {
                    deg
                } else {
                    0.0
                }
            }
        }
    }
}

/// The long-term scenario.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LongTermConfig {
    /// The recipient (body, realism, rate, initial protocols).
    pub base: SimConfig,
    /// Days of wear after the calibration (days 1..=days).
    pub days: u32,
    /// Length of each daily wear session, s.
    pub wear_s: f64,
    /// A goniometer session every this many days (0: none).
    pub goniometer_every_days: u32,
    pub migrations: Vec<Migration>,
}

impl Default for LongTermConfig {
    /// 90 days, six sensors with the default realism; `s3` starts migrating
    /// on day 20 at 0.3°/day (about the trunk's x axis: it tilts in roll)
    /// and settles at 10° (day 53),
    /// `s5` jumps by 12° on day 45 (about an axis mostly along y), the
    /// others stay put.
    fn default() -> Self {
        LongTermConfig {
            base: SimConfig {
                seed: 2026,
                mocap_trials: 6,
                ..SimConfig::default()
            },
            days: 90,
            wear_s: 150.0,
            goniometer_every_days: 30,
            migrations: vec![
                Migration {
                    sensor: 2,
                    axis: [1.0, 0.0, 0.0],
                    kind: MigrationKind::Slow {
                        start_day: 20.0,
                        deg_per_day: 0.3,
                        max_deg: 10.0,
                    },
                },
                Migration {
                    sensor: 4,
                    axis: [0.2, 1.0, 0.3],
                    kind: MigrationKind::Jump {
                        day: 45.0,
                        deg: 12.0,
                    },
                },
            ],
        }
    }
}

/// The truth of one day.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DayTruth {
    pub day: u32,
    /// Each sensor's true mounting (trunk ← sensor), row-major.
    pub rotations: Vec<[[f64; 3]; 3]>,
    /// Each sensor's rotation away from its day-0 mounting, degrees.
    pub migration_deg: Vec<f64>,
}

/// A long-term simulated recipient; sessions are made on demand.
#[derive(Clone, Debug)]
pub struct LongTermSim {
    pub config: LongTermConfig,
    /// The body on day 0 (the calibration's truth).
    pub body: SimulatedBody,
    subject: PeakAngles,
}

/// Independent streams per day and session kind, past [`Stream`]'s ids.
#[derive(Clone, Copy, Debug)]
enum DayStream {
    WearPlan = 0,
    WearRecording = 1,
    GoniometerProtocol = 2,
    GoniometerRecording = 3,
    MocapProtocol = 4,
    MocapRecording = 5,
}

fn day_rng(seed: u64, day: u32, which: DayStream) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1_000 + 8 * day as u64 + which as u64);
    rng
}

impl LongTermSim {
    pub fn new(config: LongTermConfig) -> Result<Self, SimError> {
        config.base.validate()?;
        let bad = |why: String| Err(SimError::InvalidConfig(why));
        if !(config.wear_s.is_finite() && (10.0..=86_400.0).contains(&config.wear_s)) {
            return bad("wear_s must be between 10 and 86400".into());
        }
        for m in &config.migrations {
            if m.sensor >= config.base.sensors {
                return bad(format!(
                    "migration of sensor index {}: no such sensor",
                    m.sensor
                ));
            }
            if Unit::try_new(Vector3::from(m.axis), 1e-9).is_none() {
                return bad("migration axis must be non-zero".into());
            }
        }
        let seed = config.base.seed;
        let body = SimulatedBody::generate(seed, config.base.sensors, &config.base.realism);
        let p = &config.base.protocol;
        let subject = PeakAngles::draw(
            &p.peak_mean,
            &p.peak_sd,
            &mut stream_rng(seed, Stream::Subject),
        );
        Ok(LongTermSim {
            config,
            body,
            subject,
        })
    }

    /// Sensor `k`'s migration on `day` as a trunk-frame rotation.
    pub(crate) fn migration(&self, day: u32, k: usize) -> Matrix3<f64> {
        let mut r = Matrix3::identity();
        for m in self.config.migrations.iter().filter(|m| m.sensor == k) {
            let axis = Unit::new_normalize(Vector3::from(m.axis));
            let angle = m.angle_deg(day as f64).to_radians();
            r = Rotation3::from_axis_angle(&axis, angle).matrix() * r;
        }
        r
    }

    /// The body on `day`, mountings migrated.
    pub(crate) fn body_at(&self, day: u32) -> SimulatedBody {
        let mut body = self.body.clone();
        for (k, s) in body.sensors.iter_mut().enumerate() {
            let moved = self.migration(day, k) * s.trunk_from_sensor.matrix();
            s.trunk_from_sensor = SensorToTrunk::from_matrix(&moved);
        }
        body
    }

    /// The truth of `day`.
    pub fn truth(&self, day: u32) -> DayTruth {
        let body = self.body_at(day);
        DayTruth {
            day,
            rotations: body
                .sensors
                .iter()
                .map(|s| {
                    let m = s.trunk_from_sensor.matrix();
                    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
                })
                .collect(),
            migration_deg: (0..body.sensors.len())
                .map(|k| {
                    crate::rotation::rotation_angle(&self.migration(day, k))
                        .to_degrees()
                        .0
                })
                .collect(),
        }
    }

    /// The day-0 mocap calibration session (references on every row).
    pub fn initial_session(&self) -> Result<Session, SimError> {
        self.mocap_session(0)
    }

    /// A mocap session on `day` with the day's mountings: the truth check.
    pub fn mocap_session(&self, day: u32) -> Result<Session, SimError> {
        let seed = self.config.base.seed;
        let path = mocap_protocol(
            &self.config.base,
            &self.subject,
            &mut day_rng(seed, day, DayStream::MocapProtocol),
        );
        Ok(self
            .body_at(day)
            .record(&path, &mut day_rng(seed, day, DayStream::MocapRecording))?)
    }

    /// The days with a goniometer session.
    pub fn goniometer_days(&self) -> Vec<u32> {
        let every = self.config.goniometer_every_days;
        if every == 0 {
            return Vec::new();
        }
        (1..=self.config.days).filter(|d| d % every == 0).collect()
    }

    /// A clinical goniometer session on `day` (targets as references).
    pub fn goniometer_session(&self, day: u32) -> Result<Session, SimError> {
        let seed = self.config.base.seed;
        let path = goniometer_protocol(
            &self.config.base,
            &mut day_rng(seed, day, DayStream::GoniometerProtocol),
        );
        Ok(self.body_at(day).record(
            &path,
            &mut day_rng(seed, day, DayStream::GoniometerRecording),
        )?)
    }

    /// The wear session of `day` (no labels, no references): still holds
    /// at several postures — upright, leaning forward, back, left, right, in
    /// a shuffled order, so that every day has distinct tilts — separated by
    /// bouts of everyday movement (quick moves between random poses).
    pub fn wear_session(&self, day: u32) -> Result<Session, SimError> {
        let cfg = &self.config.base;
        let seed = cfg.seed;
        let mut plan = day_rng(seed, day, DayStream::WearPlan);
        let sway = Sway::draw(cfg.realism.sway_rms_deg, &mut plan);
        let mut b = Builder::new(cfg.sample_rate_hz, sway, TrunkAngles::default());
        let postures = [
            Posture::Upright,
            Posture::Flexion,
            Posture::Upright,
            Posture::Extension,
            Posture::Right,
            Posture::Upright,
            Posture::Left,
        ];
        let mut elapsed = 0.0;
        let mut round = 0usize;
        while elapsed < self.config.wear_s {
            // Fisher–Yates, so each round visits every posture.
            let mut order = postures;
            for i in (1..order.len()).rev() {
                order.swap(i, plan.random_range(0..=i));
            }
            for posture in order {
                let lean = plan.random_range(12.0..32.0);
                let off = (plan.random_range(-3.0..3.0), plan.random_range(-3.0..3.0));
                let pose = match posture {
                    Posture::Upright => TrunkAngles::new(off.0, off.1),
                    Posture::Flexion => TrunkAngles::new(lean, off.1),
                    Posture::Extension => TrunkAngles::new(-0.6 * lean, off.1),
                    Posture::Right => TrunkAngles::new(off.0, -lean),
                    Posture::Left => TrunkAngles::new(off.0, lean),
                };
                let move_s = plan.random_range(0.8..1.6);
                let hold_s = plan.random_range(4.0..9.0);
                b.move_to(0, pose, move_s);
                b.hold(0, posture, hold_s, None);
                // Everyday movement: a few quick moves without pauses.
                let bouts = plan.random_range(1..4);
                let mut moved = 0.0;
                for _ in 0..bouts {
                    let to = TrunkAngles::new(
                        plan.random_range(-20.0..35.0),
                        plan.random_range(-25.0..25.0),
                    );
                    let s = plan.random_range(0.5..1.2);
                    b.move_to(0, to, s);
                    moved += s;
                }
                elapsed += move_s + hold_s + moved;
                if elapsed >= self.config.wear_s {
                    break;
                }
            }
            round += 1;
            if round > 10_000 {
                break;
            }
        }
        let mut path = b.finish();
        // Wear data carry no labels and no references.
        for f in &mut path.frames {
            f.label = None;
            f.reference = None;
        }
        Ok(self
            .body_at(day)
            .record(&path, &mut day_rng(seed, day, DayStream::WearRecording))?)
    }
}
