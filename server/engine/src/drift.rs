//! Longitudinal drift tracking from everyday wear data (no reference).
//!
//! Implanted modules migrate after surgery. Between calibrations only `wear`
//! data exist, but during still periods every calibrated sensor should report
//! the same trunk inclination: a sensor that moved disagrees with the others.
//!
//! Pipeline:
//! 1. [`StillDetector`] / [`still_windows`]: compact summaries of still
//!    windows ([`StillWindow`], serialisable; the only thing kept over months).
//! 2. [`leave_one_out_disagreement`]: per sensor, the angle between its own
//!    inclination (eqs. 5–7) and the calibration's fusion of the *other*
//!    sensors (eqs. 8–9 or the gain model, refitted for that subset).
//! 3. [`estimate_rotation_change`]: the rotation that best explains the
//!    disagreement (Wahba's problem, as in the calibration fit).
//! 4. [`rotation_angle_between`], [`compare_calibrations`].
//! 5. [`assess_drift`]: flags sensors whose disagreement rose above their
//!    own post-calibration baseline.
//! 6. [`consistency_score`]: compares candidate calibrations on the same
//!    still-window evidence.
//!
//! Frames: readings and means are in the sensor frame (g); "rotated" vectors
//! and up-directions are in the trunk frame. Angles are degrees unless a name
//! says otherwise.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use super::calibration::Calibration;
use super::fit::{RotationSamples, WahbaDiagnostics, wahba_rotation};
use super::fusion::{Fuser, FusionError, FusionKind, PerAxis, StreamState, townsend_weights};
use super::inclination::{Inclination, pitch_of, roll_of, up_vector};
use super::rotation::{SensorToTrunk, rotation_angle};
use super::session::Session;
use super::units::{Degrees, Radians, TrunkVector, wrap_degrees};

/// Seconds per day, for trends.
const DAY_S: f64 = 86_400.0;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriftError {
    #[error("still-window config: {0}")]
    BadConfig(String),
    #[error("expected {expected} sensor readings, got {got}")]
    WrongSensorCount { expected: usize, got: usize },
    #[error("a still window has {got} sensors, the calibration {expected}")]
    WindowSensorMismatch { expected: usize, got: usize },
    #[error("sensor {0:?} is not in the calibration")]
    UnknownSensor(String),
    #[error("sensor {sensor:?}: {why}")]
    NoEvidence { sensor: String, why: String },
    #[error("session times must be finite and non-decreasing (session {0})")]
    SessionOrder(usize),
    #[error("session {session}: {got} sensor summaries, the calibration has {expected} sensors")]
    SessionSensorMismatch {
        session: usize,
        expected: usize,
        got: usize,
    },
    #[error("fusion: {0}")]
    Fusion(#[from] FusionError),
}

// ---------------------------------------------------------------------------
// 1. Still windows

/// What counts as still.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StillConfig {
    /// A window spans this long from its first to its last frame, s.
    pub window_s: f64,
    /// Largest per-axis standard deviation of any summarised sensor, g.
    pub max_std_g: f64,
    /// Largest `| |mean| − 1 g |` of any summarised sensor, g. Checked on the
    /// window mean, not per frame, and looser than the std bound because
    /// uncalibrated bias and scale errors shift |a| by a few percent; it
    /// rejects sustained non-gravity acceleration (a car, a lift).
    pub max_norm_dev_g: f64,
    /// Fewest frames in a window, and in a sensor's summary.
    pub min_frames: usize,
    /// A gap between frames longer than this restarts the window, s.
    pub max_gap_s: f64,
}

impl Default for StillConfig {
    fn default() -> Self {
        StillConfig {
            window_s: 2.0,
            max_std_g: 0.02,
            max_norm_dev_g: 0.1,
            min_frames: 20,
            max_gap_s: 0.25,
        }
    }
}

impl StillConfig {
    pub fn validate(&self) -> Result<(), DriftError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.window_s)
            || !positive(self.max_std_g)
            || !positive(self.max_norm_dev_g)
            || !positive(self.max_gap_s)
        {
            return Err(DriftError::BadConfig(
                "window_s, max_std_g, max_norm_dev_g and max_gap_s must be positive".into(),
            ));
        }
        if self.min_frames < 2 {
            return Err(DriftError::BadConfig(
                "min_frames must be at least 2".into(),
            ));
        }
        Ok(())
    }
}

/// One sensor's part of a still window.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorStill {
    /// Mean raw reading, sensor frame, g.
    pub mean_g: [f64; 3],
    /// RMS over the axes of the per-axis standard deviation, g.
    pub spread_g: f64,
    /// Frames in which the sensor was present.
    pub frames: usize,
}

/// A still window's summary: all that drift analysis keeps of raw data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StillWindow {
    /// Seconds, in the time base of the frames pushed (session time).
    pub start_t: f64,
    pub end_t: f64,
    pub frames: usize,
    /// Per sensor in the recipient's sensor order; `None` when the sensor was
    /// absent (present in fewer than half the frames, or `min_frames`).
    pub sensors: Vec<Option<SensorStill>>,
}

impl StillWindow {
    /// Sensor `k`'s mean reading, if present.
    pub fn mean(&self, k: usize) -> Option<Vector3<f64>> {
        self.sensors
            .get(k)
            .copied()
            .flatten()
            .map(|s| Vector3::from(s.mean_g))
    }
}

/// Welford's running mean and sum of squared deviations, per axis.
#[derive(Clone, Copy, Debug, Default)]
struct Welford {
    n: usize,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
}

impl Welford {
    fn push(&mut self, x: &Vector3<f64>) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(x - self.mean));
    }

    /// Population variance per axis.
    fn var(&self) -> Vector3<f64> {
        if self.n == 0 {
            Vector3::zeros()
        } else {
            self.m2 / self.n as f64
        }
    }

    fn max_std(&self) -> f64 {
        self.var().max().max(0.0).sqrt()
    }
}

/// Incremental still-window detector: push frames one at a time.
///
/// A window opens at a frame and closes when it spans `window_s`; it is
/// emitted if every summarised sensor's per-axis std is ≤ `max_std_g` and
/// its mean's length within `max_norm_dev_g` of 1 g. Windows never overlap.
/// A window that breaks the criteria (checked as frames arrive, once a
/// sensor has a few frames, and again at the close) is dropped and the
/// detector restarts at the current frame.
#[derive(Clone, Debug)]
pub struct StillDetector {
    cfg: StillConfig,
    start_t: f64,
    last_t: f64,
    frames: usize,
    acc: Vec<Welford>,
}

/// Frames a sensor needs before its running std is trusted to end a window
/// early (a std from 2–3 samples of white noise exceeds twice its true value
/// too often).
const EARLY_CHECK_FRAMES: usize = 10;

impl StillDetector {
    pub fn new(sensors: usize, cfg: StillConfig) -> Result<Self, DriftError> {
        cfg.validate()?;
        Ok(StillDetector {
            cfg,
            start_t: f64::NAN,
            last_t: f64::NAN,
            frames: 0,
            acc: vec![Welford::default(); sensors],
        })
    }

    fn restart(&mut self) {
        self.frames = 0;
        self.acc.iter_mut().for_each(|a| *a = Welford::default());
    }

    /// Feeds one frame; readings in g, `None` (or non-finite) = missing.
    pub fn push(
        &mut self,
        t: f64,
        readings: &[Option<Vector3<f64>>],
    ) -> Result<Option<StillWindow>, DriftError> {
        self.push_iter(t, readings.len(), readings.iter().copied())
    }

    /// [`StillDetector::push`] with the session convention: a missing reading
    /// is NaN.
    pub fn push_nan(
        &mut self,
        t: f64,
        readings: &[Vector3<f64>],
    ) -> Result<Option<StillWindow>, DriftError> {
        self.push_iter(t, readings.len(), readings.iter().map(|r| Some(*r)))
    }

    fn push_iter(
        &mut self,
        t: f64,
        count: usize,
        readings: impl Iterator<Item = Option<Vector3<f64>>>,
    ) -> Result<Option<StillWindow>, DriftError> {
        if count != self.acc.len() {
            return Err(DriftError::WrongSensorCount {
                expected: self.acc.len(),
                got: count,
            });
        }
        if !t.is_finite() {
            self.restart();
            return Ok(None);
        }
        // A gap or a step back in time breaks contiguity.
        if self.frames > 0 && !(t >= self.last_t && t - self.last_t <= self.cfg.max_gap_s) {
            self.restart();
        }
        // Would this frame close the window? Then emit first and let the
        // frame open the next one, so windows never share a frame.
        if self.frames > 0 && t - self.start_t > self.cfg.window_s {
            let out = self.close();
            self.restart();
            self.add(t, readings);
            return Ok(out);
        }
        self.add(t, readings);
        if self
            .acc
            .iter()
            .any(|a| a.n >= EARLY_CHECK_FRAMES && a.max_std() > self.cfg.max_std_g)
        {
            // Moving: start again from this frame on.
            self.restart();
        }
        Ok(None)
    }

    fn add(&mut self, t: f64, readings: impl Iterator<Item = Option<Vector3<f64>>>) {
        if self.frames == 0 {
            self.start_t = t;
        }
        self.frames += 1;
        self.last_t = t;
        for (acc, r) in self.acc.iter_mut().zip(readings) {
            if let Some(r) = r.filter(|r| r.iter().all(|v| v.is_finite())) {
                acc.push(&r);
            }
        }
    }

    /// Ends the stream: the open window is emitted if it already spans
    /// `window_s` (a shorter tail is dropped).
    pub fn finish(&mut self) -> Option<StillWindow> {
        let out =
            if self.frames > 0 && self.last_t - self.start_t >= self.cfg.window_s * (1.0 - 1e-9) {
                self.close()
            } else {
                None
            };
        self.restart();
        out
    }

    /// The summary of the open window if it meets the criteria.
    fn close(&self) -> Option<StillWindow> {
        let cfg = &self.cfg;
        if self.frames < cfg.min_frames {
            return None;
        }
        let need = cfg.min_frames.max(self.frames.div_ceil(2));
        let mut sensors = Vec::with_capacity(self.acc.len());
        for a in &self.acc {
            if a.n < need {
                sensors.push(None);
                continue;
            }
            if a.max_std() > cfg.max_std_g || (a.mean.norm() - 1.0).abs() > cfg.max_norm_dev_g {
                return None;
            }
            sensors.push(Some(SensorStill {
                mean_g: a.mean.into(),
                spread_g: (a.var().sum() / 3.0).max(0.0).sqrt(),
                frames: a.n,
            }));
        }
        if sensors.iter().all(Option::is_none) {
            return None;
        }
        Some(StillWindow {
            start_t: self.start_t,
            end_t: self.last_t,
            frames: self.frames,
            sensors,
        })
    }
}

/// The still windows of an uploaded (wear) session, in time order.
pub fn still_windows(session: &Session, cfg: &StillConfig) -> Result<Vec<StillWindow>, DriftError> {
    let mut det = StillDetector::new(session.sensor_count(), *cfg)?;
    let mut out = Vec::new();
    for i in 0..session.len() {
        if let Some(w) = det.push_nan(session.t(i), session.frame_readings(i))? {
            out.push(w);
        }
    }
    out.extend(det.finish());
    Ok(out)
}

// ---------------------------------------------------------------------------
// 2. Leave-one-out disagreement

/// One sensor against the fusion of the others in one window.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LeaveOneOut {
    /// Angle between the two up-directions, degrees (≥ 0).
    pub angle_deg: f64,
    /// Sensor minus the others, wrapped, degrees.
    pub pitch_diff_deg: f64,
    pub roll_diff_deg: f64,
    /// The others' fused inclination.
    pub fused: [f64; 2],
}

/// Robust statistics of one sensor's disagreement over a session.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DisagreementStats {
    pub median_deg: f64,
    /// Median absolute deviation from the median (unscaled), degrees.
    pub mad_deg: f64,
    pub median_pitch_diff_deg: f64,
    pub median_roll_diff_deg: f64,
}

/// One sensor's disagreement over a set of windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorDisagreement {
    pub name: String,
    /// Windows in which the sensor and at least one other were usable.
    pub windows: usize,
    /// `None` without windows.
    pub stats: Option<DisagreementStats>,
}

/// The fusion the others' reference uses: eq. (8) with the optimal weights
/// refitted for the subset (the Fuser's table). Not the calibration's
/// default model on purpose: the gain model's free per-sensor coefficients
/// (often large and of opposite signs, e.g. −0.9 and +1.2) pass a migrated
/// sensor's error, amplified, into every other sensor's reference, so all
/// sensors appear to drift; simplex weights bound a sensor's influence on
/// the others' reference by its weight.
pub const REFERENCE_FUSION: FusionKind = FusionKind::Weighted;

/// The calibration compiled once, for leave-one-out fusion of window means.
struct Loo {
    fuser: Fuser,
    kind: FusionKind,
    rotations: Vec<Matrix3<f64>>,
    names: Vec<String>,
    active: Vec<bool>,
}

impl Loo {
    fn new(cal: &Calibration) -> Result<Self, DriftError> {
        let fuser = cal.fuser()?;
        let active_mask = cal.fusions.active();
        Ok(Loo {
            kind: REFERENCE_FUSION,
            fuser,
            rotations: cal.sensors.iter().map(rotation_of).collect(),
            names: cal.sensor_names(),
            active: (0..cal.sensors.len())
                .map(|k| active_mask.contains(k))
                .collect(),
        })
    }

    fn check(&self, w: &StillWindow) -> Result<(), DriftError> {
        if w.sensors.len() != self.names.len() {
            return Err(DriftError::WindowSensorMismatch {
                expected: self.names.len(),
                got: w.sensors.len(),
            });
        }
        Ok(())
    }

    /// Sensor `k` against the default fusion of the window's other sensors
    /// (the Fuser's optimal weights for that subset). A fresh stream state
    /// per call: a still window has no rate, so the gain model uses its
    /// static terms. `None` if `k` or every other sensor is unusable.
    fn one(&self, w: &StillWindow, k: usize) -> Option<LeaveOneOut> {
        let own = w.mean(k)?;
        let readings: Vec<Vector3<f64>> = (0..self.names.len())
            .map(|j| {
                if j == k {
                    Vector3::repeat(f64::NAN)
                } else {
                    w.mean(j).unwrap_or_else(|| Vector3::repeat(f64::NAN))
                }
            })
            .collect();
        let f = self
            .fuser
            .fuse(w.start_t, &readings, &mut StreamState::default());
        let fused = f.estimate(self.kind)?;
        let v = self.rotations[k] * own;
        if v.norm().is_nan() || v.norm() <= 1e-9 {
            return None;
        }
        // Eqs. (6)–(7) on the rotated mean, as the Fuser computes them.
        let (p, r) = (pitch_of(&v).to_degrees(), roll_of(&v).to_degrees());
        let u = up_vector(Inclination::from_trunk_angles(fused)).0;
        Some(LeaveOneOut {
            angle_deg: angle_between(&v, &u).to_degrees().0,
            pitch_diff_deg: wrap_degrees(p - fused.pitch.0),
            roll_diff_deg: wrap_degrees(r - fused.roll.0),
            fused: [fused.pitch.0, fused.roll.0],
        })
    }
}

fn rotation_of(s: &super::calibration::SensorCalibration) -> Matrix3<f64> {
    *SensorToTrunk::from_matrix(&Matrix3::from_fn(|i, j| s.matrix[i][j])).matrix()
}

/// The angle between two vectors, robust at 0 and π (atan2 of the cross
/// and dot products).
fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Radians {
    Radians(a.cross(b).norm().atan2(a.dot(b)))
}

/// Every window × sensor leave-one-out comparison (`[window][sensor]`).
/// Sensors excluded from the calibration's fusion are still compared with
/// the others (that is how one sees whether an excluded module moved back).
pub fn leave_one_out_samples(
    cal: &Calibration,
    windows: &[StillWindow],
) -> Result<Vec<Vec<Option<LeaveOneOut>>>, DriftError> {
    let loo = Loo::new(cal)?;
    windows
        .iter()
        .map(|w| {
            loo.check(w)?;
            Ok((0..loo.names.len()).map(|k| loo.one(w, k)).collect())
        })
        .collect()
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    })
}

fn summarise(name: &str, samples: impl Iterator<Item = LeaveOneOut>) -> SensorDisagreement {
    let s: Vec<LeaveOneOut> = samples.collect();
    let pick = |f: fn(&LeaveOneOut) -> f64| s.iter().map(f).collect::<Vec<f64>>();
    let stats = median(&mut pick(|x| x.angle_deg)).map(|med| {
        let mut dev: Vec<f64> = s.iter().map(|x| (x.angle_deg - med).abs()).collect();
        DisagreementStats {
            median_deg: med,
            mad_deg: median(&mut dev).unwrap_or(0.0),
            median_pitch_diff_deg: median(&mut pick(|x| x.pitch_diff_deg)).unwrap_or(0.0),
            median_roll_diff_deg: median(&mut pick(|x| x.roll_diff_deg)).unwrap_or(0.0),
        }
    });
    SensorDisagreement {
        name: name.to_string(),
        windows: s.len(),
        stats,
    }
}

/// Per sensor (calibration order): how far its inclination is from the
/// leave-one-out fusion of the others over `windows` (typically one
/// session's), as robust statistics.
pub fn leave_one_out_disagreement(
    cal: &Calibration,
    windows: &[StillWindow],
) -> Result<Vec<SensorDisagreement>, DriftError> {
    let samples = leave_one_out_samples(cal, windows)?;
    Ok(cal
        .sensors
        .iter()
        .enumerate()
        .map(|(k, s)| summarise(&s.name, samples.iter().filter_map(|w| w[k])))
        .collect())
}

// ---------------------------------------------------------------------------
// 3. Rotation change

/// The rotation change of one sensor estimated from still windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RotationChange {
    pub sensor: String,
    /// Geodesic size of `delta`, degrees.
    pub angle_deg: f64,
    /// `ΔR` in the trunk frame, row-major: the corrected mounting is
    /// `ΔR · R_old`.
    pub delta: [[f64; 3]; 3],
    /// `ΔR · R_old` (trunk ← sensor), row-major.
    pub corrected: [[f64; 3]; 3],
    pub windows: usize,
    /// The windows span (nearly) one posture: only the tilt is identifiable,
    /// and `delta` is the smallest rotation explaining it (no rotation about
    /// gravity).
    pub tilt_only: bool,
    /// Wahba diagnostics of the windows' directions.
    pub wahba: WahbaDiagnostics,
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// The rotation `ΔR` that best maps sensor `sensor`'s rotated window means
/// `R_old â` onto the leave-one-out fused up-directions `u` (Wahba's
/// problem by SVD, [`wahba_rotation`], on the raw means, then
/// `ΔR = R_new R_oldᵀ`). With one posture only (`conditioning` below
/// [`WahbaDiagnostics::WARN_BELOW`]) the rotation about gravity is free: the
/// minimal rotation from the mean rotated direction to the mean target is
/// returned with `tilt_only`.
pub fn estimate_rotation_change(
    cal: &Calibration,
    windows: &[StillWindow],
    sensor: &str,
) -> Result<RotationChange, DriftError> {
    let loo = Loo::new(cal)?;
    let k = loo
        .names
        .iter()
        .position(|n| n == sensor)
        .ok_or_else(|| DriftError::UnknownSensor(sensor.to_string()))?;
    let mut pairs = Vec::new();
    for w in windows {
        loo.check(w)?;
        if let (Some(a), Some(l)) = (w.mean(k), loo.one(w, k)) {
            let target = Inclination::from_trunk_angles(super::units::TrunkAngles::new(
                l.fused[0], l.fused[1],
            ));
            pairs.push((a, target));
        }
    }
    if pairs.is_empty() {
        return Err(DriftError::NoEvidence {
            sensor: sensor.to_string(),
            why: "no still window has this sensor and another usable one".into(),
        });
    }
    let old = loo.rotations[k];
    let samples = RotationSamples::new(pairs.iter().copied());
    let (new, wahba) = wahba_rotation(&samples);
    let tilt_only = wahba.is_poorly_determined();
    let delta = if tilt_only {
        let mean_dir: Vector3<f64> = pairs
            .iter()
            .map(|(a, _)| (old * a).normalize())
            .sum::<Vector3<f64>>();
        let mean_up: Vector3<f64> = pairs
            .iter()
            .map(|(_, t)| up_vector(*t).0)
            .sum::<Vector3<f64>>();
        minimal_rotation(&mean_dir, &mean_up)
    } else {
        new.matrix() * old.transpose()
    };
    Ok(RotationChange {
        sensor: sensor.to_string(),
        angle_deg: rotation_angle(&delta).to_degrees().0,
        delta: rows(&delta),
        corrected: rows(&(delta * old)),
        windows: pairs.len(),
        tilt_only,
        wahba,
    })
}

/// The smallest rotation taking direction `a` onto direction `b`.
fn minimal_rotation(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let (Some(a), Some(b)) = (Unit::try_new(*a, 1e-12), Unit::try_new(*b, 1e-12)) else {
        return Matrix3::identity();
    };
    let axis = a.cross(&b);
    let angle = angle_between(&a, &b).0;
    match Unit::try_new(axis, 1e-12) {
        Some(axis) => *Rotation3::from_axis_angle(&axis, angle).matrix(),
        // Parallel: nothing to do. Antiparallel: any perpendicular axis.
        None if angle < 1.0 => Matrix3::identity(),
        None => {
            let perp = a.cross(&Vector3::x()).try_normalize(1e-6);
            let perp = perp.unwrap_or_else(|| a.cross(&Vector3::y()).normalize());
            *Rotation3::from_axis_angle(&Unit::new_unchecked(perp), angle).matrix()
        }
    }
}

// ---------------------------------------------------------------------------
// 4. Rotations and calibrations compared

/// The geodesic angle of `aᵀ b`, degrees in [0, 180]: the size of the
/// rotation between two mountings. atan2 of the skew-part norm and the
/// trace form ([`rotation_angle`]), so it stays accurate near 0° and 180°
/// where `acos` of the trace loses half the digits.
pub fn rotation_angle_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> Degrees {
    rotation_angle(&(a.transpose() * b)).to_degrees()
}

/// A weight before and after.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WeightChange {
    pub a: f64,
    pub b: f64,
    /// `b − a`.
    pub delta: f64,
}

/// One sensor present in both calibrations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorComparison {
    pub name: String,
    /// Geodesic angle between the two mountings, degrees.
    pub rotation_change_deg: f64,
    /// Eq. (8) normalised weights.
    pub weighted: PerAxis<WeightChange>,
    /// Eq. (9) effective weights.
    pub townsend: PerAxis<WeightChange>,
    /// Left out of A's / B's fusion by a re-weighting (its rotation is
    /// still in the document, its weights are zero).
    pub excluded: [bool; 2],
}

/// Two calibrations of one recipient, side by side (scores on data are
/// [`super::calibration::evaluate`]'s job).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationComparison {
    pub sensors: Vec<SensorComparison>,
    pub only_in_a: Vec<String>,
    pub only_in_b: Vec<String>,
}

/// Normalised eq. (8) weights and eq. (9) effective weights per axis, with
/// excluded sensors at zero.
fn effective_weights(cal: &Calibration) -> (PerAxis<Vec<f64>>, PerAxis<Vec<f64>>) {
    let f = &cal.fusions;
    let active = f.active();
    let norm = |w: &[f64]| {
        let s: f64 = w.iter().sum();
        w.iter()
            .enumerate()
            .map(|(k, x)| {
                if active.contains(k) && s > 0.0 {
                    x / s
                } else {
                    0.0
                }
            })
            .collect::<Vec<f64>>()
    };
    let town = |sigma: &[f64]| {
        let eff = townsend_weights(sigma).unwrap_or_else(|| vec![f64::NAN; sigma.len()]);
        norm(&eff)
    };
    (
        PerAxis {
            pitch: norm(&f.weighted.pitch),
            roll: norm(&f.weighted.roll),
        },
        PerAxis {
            pitch: town(&f.townsend.pitch),
            roll: town(&f.townsend.roll),
        },
    )
}

/// Per sensor (matched by name): the rotation change and every weight change.
pub fn compare_calibrations(a: &Calibration, b: &Calibration) -> CalibrationComparison {
    let (wa, ta) = effective_weights(a);
    let (wb, tb) = effective_weights(b);
    let get = |v: &[f64], k: usize| v.get(k).copied().unwrap_or(f64::NAN);
    let change = |x: f64, y: f64| WeightChange {
        a: x,
        b: y,
        delta: y - x,
    };
    let mut sensors = Vec::new();
    let mut only_in_a = Vec::new();
    for (i, sa) in a.sensors.iter().enumerate() {
        let Some(j) = b.sensors.iter().position(|s| s.name == sa.name) else {
            only_in_a.push(sa.name.clone());
            continue;
        };
        let pair = |va: &PerAxis<Vec<f64>>, vb: &PerAxis<Vec<f64>>| PerAxis {
            pitch: change(get(&va.pitch, i), get(&vb.pitch, j)),
            roll: change(get(&va.roll, i), get(&vb.roll, j)),
        };
        sensors.push(SensorComparison {
            name: sa.name.clone(),
            rotation_change_deg: rotation_angle_between(
                &rotation_of(sa),
                &rotation_of(&b.sensors[j]),
            )
            .0,
            weighted: pair(&wa, &wb),
            townsend: pair(&ta, &tb),
            excluded: [
                a.fusions.excluded.contains(i),
                b.fusions.excluded.contains(j),
            ],
        });
    }
    let only_in_b = b
        .sensors
        .iter()
        .filter(|s| !a.sensors.iter().any(|x| x.name == s.name))
        .map(|s| s.name.clone())
        .collect();
    CalibrationComparison {
        sensors,
        only_in_a,
        only_in_b,
    }
}

// ---------------------------------------------------------------------------
// 5. Drift across sessions

/// One session's leave-one-out summary, as stored per recipient.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionDisagreement {
    /// Session start, unix seconds.
    pub time_s: f64,
    /// Per sensor, in the calibration's sensor order
    /// ([`leave_one_out_disagreement`]).
    pub sensors: Vec<SensorDisagreement>,
}

/// When to call a sensor drifted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DriftConfig {
    /// Rise over the baseline that counts, degrees; `None`: per sensor,
    /// [`default_threshold_deg`].
    pub threshold_deg: Option<f64>,
    /// Sessions in a row above baseline + threshold before flagging.
    pub consecutive: usize,
    /// A session with fewer of the sensor's windows does not count (neither
    /// for the baseline nor for a run).
    pub min_windows: usize,
    /// Sessions after the calibration whose median disagreement forms the
    /// baseline.
    pub baseline_sessions: usize,
}

impl Default for DriftConfig {
    fn default() -> Self {
        DriftConfig {
            threshold_deg: None,
            consecutive: 2,
            min_windows: 5,
            baseline_sessions: 3,
        }
    }
}

/// Floor of the default threshold, degrees: below this, day-to-day changes
/// of posture mix and tissue state move the median disagreement by itself.
pub const MIN_THRESHOLD_DEG: f64 = 3.0;

/// The default threshold for sensor `k`: `max(3°, e_k)` where `e_k` is the
/// sensor's own RMS training residual after its rotation,
/// `√((e_pitch² + e_roll²) / 2)`. Rationale: the residual is what a rigid
/// rotation cannot explain (soft tissue, noise), i.e. the scale of the
/// sensor's posture-dependent disagreement; the baseline already absorbs its
/// typical level, so a rise by a whole residual is beyond what the day's
/// posture mix does (in simulation the session medians vary by about half
/// of it), and 3° is about what a goniometer can resolve. Twice the
/// residual (6–12° with abdominal tissue) delayed a 12° jump past detection.
pub fn default_threshold_deg(cal: &Calibration, k: usize) -> f64 {
    let e = cal
        .sensors
        .get(k)
        .map(|s| {
            let r = s.training_rms_deg;
            ((r.pitch * r.pitch + r.roll * r.roll) / 2.0).sqrt()
        })
        .filter(|e| e.is_finite())
        .unwrap_or(0.0);
    MIN_THRESHOLD_DEG.max(e)
}

/// A sensor's verdict.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriftStatus {
    /// Not enough qualifying sessions for a baseline.
    Insufficient,
    Stable,
    /// Disagrees with a consistent majority of the others.
    Drifted,
    /// Disagrees, but the others do not form a consistent majority (always
    /// so with two sensors): it may be this one or the others that moved.
    Ambiguous,
}

/// One sensor's drift assessment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorDrift {
    pub name: String,
    pub status: DriftStatus,
    pub threshold_deg: f64,
    pub baseline_deg: Option<f64>,
    /// Median disagreement of the latest qualifying session.
    pub latest_deg: Option<f64>,
    /// `latest − baseline`.
    pub excess_deg: Option<f64>,
    /// Time (unix s) of the first session of the first run of `consecutive`
    /// sessions above baseline + threshold.
    pub since_s: Option<f64>,
    /// Theil–Sen slope of the median disagreement over the qualifying
    /// sessions, degrees per day.
    pub trend_deg_per_day: Option<f64>,
    /// For a flagged sensor: the rotation change from the recent windows.
    pub rotation_change: Option<RotationChange>,
    /// Qualifying sessions.
    pub sessions: usize,
}

/// The recipient's drift verdict.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftVerdict {
    pub sensors: Vec<SensorDrift>,
    pub recommend_recalibration: bool,
    pub reason: String,
}

/// Theil–Sen slope: the median of the pairwise slopes (robust to a few
/// outlying sessions). `None` with fewer than two distinct times.
pub fn theil_sen_slope(points: &[(f64, f64)]) -> Option<f64> {
    let mut slopes = Vec::with_capacity(points.len() * points.len().saturating_sub(1) / 2);
    for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            let dx = b.0 - a.0;
            if dx.abs() > 1e-12 {
                slopes.push((b.1 - a.1) / dx);
            }
        }
    }
    median(&mut slopes)
}

/// Sessions a trend uses at most (the latest), to bound the O(n²) slope.
const TREND_MAX_SESSIONS: usize = 120;

/// Assesses drift since the calibration.
///
/// `sessions`: time-ordered per-session summaries made with this
/// calibration. `recent`: still windows of the latest sessions (e.g. since
/// the earliest `since`), used only to estimate the rotation change of
/// flagged sensors. A sensor is flagged when its median disagreement
/// exceeds baseline + threshold in `consecutive` qualifying sessions in a
/// row (the flag is sticky: modules do not move back by themselves). With
/// ≥ 3 sensors it is called drifted only if the unflagged sensors are a
/// strict majority; otherwise, and always with 2 sensors, every flagged
/// sensor is ambiguous. Sensors excluded from the fusion are assessed too.
pub fn assess_drift(
    cal: &Calibration,
    sessions: &[SessionDisagreement],
    recent: &[StillWindow],
    cfg: &DriftConfig,
) -> Result<DriftVerdict, DriftError> {
    let n = cal.sensors.len();
    let mut prev = f64::NEG_INFINITY;
    for (i, s) in sessions.iter().enumerate() {
        if !(s.time_s.is_finite() && s.time_s >= prev) {
            return Err(DriftError::SessionOrder(i));
        }
        prev = s.time_s;
        if s.sensors.len() != n {
            return Err(DriftError::SessionSensorMismatch {
                session: i,
                expected: n,
                got: s.sensors.len(),
            });
        }
    }
    if cfg.consecutive == 0 || cfg.baseline_sessions == 0 {
        return Err(DriftError::BadConfig(
            "consecutive and baseline_sessions must be at least 1".into(),
        ));
    }
    if let Some(t) = cfg.threshold_deg {
        if !(t.is_finite() && t > 0.0) {
            return Err(DriftError::BadConfig(
                "threshold_deg must be positive".into(),
            ));
        }
    }
    let mut out: Vec<SensorDrift> = Vec::with_capacity(n);
    let mut flagged = vec![false; n];
    for (k, sc) in cal.sensors.iter().enumerate() {
        let threshold = cfg
            .threshold_deg
            .unwrap_or_else(|| default_threshold_deg(cal, k));
        // (time, median) of the sessions that count.
        let series: Vec<(f64, f64)> = sessions
            .iter()
            .filter_map(|s| {
                let d = &s.sensors[k];
                (d.windows >= cfg.min_windows)
                    .then_some(d.stats)
                    .flatten()
                    .map(|st| (s.time_s, st.median_deg))
            })
            .filter(|(_, m)| m.is_finite())
            .collect();
        let mut drift = SensorDrift {
            name: sc.name.clone(),
            status: DriftStatus::Insufficient,
            threshold_deg: threshold,
            baseline_deg: None,
            latest_deg: series.last().map(|p| p.1),
            excess_deg: None,
            since_s: None,
            trend_deg_per_day: None,
            rotation_change: None,
            sessions: series.len(),
        };
        let tail = &series[series.len().saturating_sub(TREND_MAX_SESSIONS)..];
        let days: Vec<(f64, f64)> = tail.iter().map(|(t, m)| (t / DAY_S, *m)).collect();
        drift.trend_deg_per_day = theil_sen_slope(&days);
        if series.len() >= cfg.baseline_sessions {
            let mut base: Vec<f64> = series[..cfg.baseline_sessions]
                .iter()
                .map(|p| p.1)
                .collect();
            let baseline = median(&mut base).unwrap_or(0.0);
            drift.baseline_deg = Some(baseline);
            drift.excess_deg = drift.latest_deg.map(|l| l - baseline);
            drift.status = DriftStatus::Stable;
            let mut run = 0usize;
            for (i, &(_, m)) in series.iter().enumerate() {
                run = if m > baseline + threshold { run + 1 } else { 0 };
                if run >= cfg.consecutive {
                    drift.since_s = Some(series[i + 1 - run].0);
                    flagged[k] = true;
                    break;
                }
            }
        }
        out.push(drift);
    }
    let n_flagged = flagged.iter().filter(|&&f| f).count();
    let consistent_majority = n >= 3 && 2 * (n - n_flagged) > n;
    for (k, d) in out.iter_mut().enumerate() {
        if !flagged[k] {
            continue;
        }
        d.status = if consistent_majority {
            DriftStatus::Drifted
        } else {
            DriftStatus::Ambiguous
        };
        if !recent.is_empty() {
            d.rotation_change = estimate_rotation_change(cal, recent, &d.name).ok();
        }
    }
    let names = |st: DriftStatus| {
        out.iter()
            .filter(|d| d.status == st)
            .map(|d| d.name.as_str())
            .collect::<Vec<_>>()
    };
    let (drifted, ambiguous) = (names(DriftStatus::Drifted), names(DriftStatus::Ambiguous));
    let insufficient = names(DriftStatus::Insufficient);
    let mut reason = if !drifted.is_empty() {
        format!(
            "{} disagree{} with the other sensors beyond baseline + threshold in {} sessions in a row: the module{} probably moved",
            drifted.join(", "),
            if drifted.len() == 1 { "s" } else { "" },
            cfg.consecutive,
            if drifted.len() == 1 { "" } else { "s" },
        )
    } else if !ambiguous.is_empty() {
        let odd: Vec<&str> = out
            .iter()
            .zip(&flagged)
            .filter(|(_, f)| !**f)
            .map(|(d, _)| d.name.as_str())
            .collect();
        if n == 2 {
            "the two sensors disagree with each other: with two sensors it cannot be told which one moved".to_string()
        } else if odd.len() == 1 {
            format!(
                "all sensors but {} disagree with the others: no consistent majority; {} may be the one that moved",
                odd[0], odd[0]
            )
        } else {
            format!(
                "{} disagree with the others, but they are not a minority: cannot tell which moved",
                ambiguous.join(", ")
            )
        }
    } else if insufficient.len() == n {
        format!(
            "not enough sessions with at least {} still windows for a baseline",
            cfg.min_windows
        )
    } else {
        "every sensor agrees with the others within its threshold".to_string()
    };
    if (!drifted.is_empty() || !ambiguous.is_empty()) && !insufficient.is_empty() {
        reason.push_str(&format!(
            "; no baseline yet for {}",
            insufficient.join(", ")
        ));
    }
    Ok(DriftVerdict {
        recommend_recalibration: !drifted.is_empty() || !ambiguous.is_empty(),
        sensors: out,
        reason,
    })
}

// ---------------------------------------------------------------------------
// 7. Consistency

/// How consistent a calibration's sensors are on some still windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConsistencyScore {
    /// Median leave-one-out disagreement over every sensor and window,
    /// degrees; `None` without comparisons.
    pub median_deg: Option<f64>,
    /// Comparisons behind it.
    pub samples: usize,
    pub sensors: Vec<SensorDisagreement>,
}

/// Scores a calibration on recent still windows: lower is more consistent.
/// Two candidates (say the newest and the active one) scored on the same
/// windows can be compared without reference data. Only the sensors the
/// calibration fuses enter the overall median.
pub fn consistency_score(
    cal: &Calibration,
    windows: &[StillWindow],
) -> Result<ConsistencyScore, DriftError> {
    let loo = Loo::new(cal)?;
    let samples = leave_one_out_samples(cal, windows)?;
    let mut all: Vec<f64> = samples
        .iter()
        .flat_map(|w| {
            w.iter()
                .enumerate()
                .filter(|(k, _)| loo.active[*k])
                .filter_map(|(_, s)| s.map(|s| s.angle_deg))
        })
        .collect();
    let sensors = cal
        .sensors
        .iter()
        .enumerate()
        .map(|(k, s)| summarise(&s.name, samples.iter().filter_map(|w| w[k])))
        .collect();
    Ok(ConsistencyScore {
        samples: all.len(),
        median_deg: median(&mut all),
        sensors,
    })
}

/// The rotated mean of sensor `k` in a window (trunk frame), for callers
/// that want the raw evidence.
pub fn rotated_mean(cal: &Calibration, w: &StillWindow, k: usize) -> Option<TrunkVector> {
    let s = cal.sensors.get(k)?;
    Some(TrunkVector(rotation_of(s) * w.mean(k)?))
}

#[cfg(test)]
mod tests;
