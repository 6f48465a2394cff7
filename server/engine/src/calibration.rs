//! A whole calibration (paper Figure 4): choose the training rows, fit each
//! sensor's rotation, fit every fusion, and score it — producing the
//! versioned, serialisable [`Calibration`] document that the service stores
//! and run-time fusion compiles ([`Calibration::fuser`]).

use std::collections::BTreeMap;

use nalgebra::Matrix3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::fit::{FitError, RotationSamples, Solver, WahbaDiagnostics, fit_rotation_until};
use super::fusion::{
    FoldBy, Fuser, FusionError, FusionKind, FusionSet, FusionTrainingSet, MAX_SENSORS, SensorMask,
    StreamState, UsableRange, fit_fusions, sensor_angles,
};
use super::inclination::Inclination;
use super::metrics::{AxisMetrics, Metric, MetricAccumulator};
use super::rotation::EulerAngles;
use super::session::{Session, TrialSet};
use super::units::TrunkAngles;

/// The document format written into every calibration.
pub const FORMAT: &str = "trunkcal.calibration.v1";
/// The engine that made it.
pub const ENGINE_VERSION: &str = env!("CARGO_PKG_VERSION");
/// Default length of a goniometer hold used for training (paper §2.4).
pub const DEFAULT_HOLD_SECONDS: f64 = 2.5;

/// What the reference is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Continuous motion-capture references on every row (paper §2.3).
    Mocap,
    /// Goniometer targets on labelled holds (paper §2.4).
    Goniometer,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Mocap => "mocap",
            Method::Goniometer => "goniometer",
        }
    }
}

/// How to calibrate.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationOptions {
    pub method: Method,
    pub solver: Solver,
    /// Training trials; default: the first half for mocap, all for goniometer.
    pub trials: Option<TrialSet>,
    /// Goniometer: seconds from the start of each hold used for training.
    pub hold_seconds: f64,
    pub usable: UsableRange,
    /// RFC 3339 time stamp written into the document (the engine reads no clock).
    pub created_at: String,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        CalibrationOptions {
            method: Method::Mocap,
            solver: Solver::Exact,
            trials: None,
            hold_seconds: DEFAULT_HOLD_SECONDS,
            usable: UsableRange::default(),
            created_at: String::new(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("{0} sensors: at most {MAX_SENSORS} are supported")]
    TooManySensors(usize),
    #[error("trials: {0} not in the session (it has {1})")]
    UnknownTrial(u32, TrialSet),
    #[error("hold_seconds must be a positive number of seconds, got {0}")]
    BadHoldSeconds(f64),
    #[error("no training rows: {0}")]
    NoTrainingRows(String),
    #[error(
        "the rotation is not identifiable: {0}; train on at least two postures \
         (e.g. upright and a flexion or lateral bend) at least {MIN_POSTURE_SPREAD_DEG}° apart"
    )]
    NotIdentifiable(String),
    #[error("sensor {sensor}: {source}")]
    Fit {
        sensor: String,
        #[source]
        source: FitError,
    },
    #[error("fusion: {0}")]
    Fusion(#[from] FusionError),
    #[error("no evaluation rows: {0}")]
    NoEvaluationRows(String),
    #[error("the session's sensors {session:?} do not match the calibration's {calibration:?}")]
    SensorMismatch {
        session: Vec<String>,
        calibration: Vec<String>,
    },
    #[error("cancelled")]
    Cancelled,
}

/// Progress reports and cancellation, for long fits run by a service.
pub trait FitControl: Sync {
    /// `fraction` in [0, 1].
    fn progress(&self, _fraction: f64, _stage: &str) {}
    fn cancelled(&self) -> bool {
        false
    }
}

/// No progress, never cancelled.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoControl;
impl FitControl for NoControl {}

/// One sensor's fitted mounting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorCalibration {
    pub name: String,
    /// (φ, θ, ψ) of eq. (4), degrees in [0, 360).
    pub euler_deg: [f64; 3],
    /// `R = Rx(φ) Ry(θ) Rz(ψ)`, row-major: trunk ← sensor.
    pub matrix: [[f64; 3]; 3],
    /// RMS training error of this sensor alone after its rotation.
    pub training_rms_deg: TrainingResidual,
    pub samples: usize,
    pub wahba: WahbaDiagnostics,
    /// The training data leave this rotation poorly determined.
    pub poorly_determined: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingResidual {
    pub pitch: f64,
    pub roll: f64,
}

/// Which solver made the rotations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SolverInfo {
    pub name: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub starts: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub seed: Option<u64>,
}

impl SolverInfo {
    fn of(s: Solver) -> Self {
        match s {
            Solver::Exact => SolverInfo {
                name: "exact".into(),
                starts: None,
                seed: None,
            },
            Solver::Paper { starts, seed } => SolverInfo {
                name: "paper".into(),
                starts: Some(starts),
                seed: Some(seed),
            },
        }
    }
}

/// What the calibration was trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingInfo {
    pub trials: TrialSet,
    /// Goniometer only.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub hold_seconds: Option<f64>,
    /// Rows with a reference that trained the fusion (every sensor present).
    pub rows: usize,
}

/// The calibration document.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub format: String,
    pub engine_version: String,
    pub created_at: String,
    pub method: Method,
    pub solver: SolverInfo,
    pub training: TrainingInfo,
    pub sensors: Vec<SensorCalibration>,
    pub fusions: FusionSet,
    pub usable: UsableRange,
    pub training_metrics: Evaluation,
    pub warnings: Vec<String>,
    /// Set when this document is an earlier calibration with some sensors
    /// taken out of the fusion ([`Calibration::without_sensors`]); absent in
    /// fitted documents (and in documents written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reweighted: Option<Reweighting>,
    /// Set when the rotations were taken from two calibrations
    /// ([`merge_rotations`]): where each sensor's came from.
    /// Absent in fitted documents (and in documents written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotations_from: Option<RotationSources>,
}

/// Which document a sensor's rotation was taken from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RotationOrigin {
    /// The calibration kept (usually the active one).
    Base,
    /// The fresh fit whose rotations replace the moved sensors'.
    Candidate,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorRotationSource {
    pub name: String,
    pub from: RotationOrigin,
}

/// Where the rotations of a merged calibration came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RotationSources {
    /// One entry per sensor, in the document's sensor order.
    pub sensors: Vec<SensorRotationSource>,
    /// `created_at` and solver of the two documents.
    pub base_created_at: String,
    pub base_solver: SolverInfo,
    pub candidate_created_at: String,
    pub candidate_solver: SolverInfo,
    /// Sensors the base's fusion excluded whose rotation was kept: still
    /// excluded here.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub still_excluded: Vec<String>,
}

/// Why two calibrations cannot be merged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MergeError {
    #[error("name at least one sensor whose rotation to take from the candidate")]
    NoSensors,
    #[error("sensor {0:?} is not in the calibrations")]
    UnknownSensor(String),
    #[error("sensor {0:?} is named twice")]
    DuplicateSensor(String),
    #[error("the calibrations have different sensors: {base:?} and {candidate:?}")]
    SensorSetsDiffer {
        base: Vec<String>,
        candidate: Vec<String>,
    },
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
}

/// Where a re-weighted calibration came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reweighting {
    /// The sensors whose readings the fusion now ignores (rotations kept).
    pub excluded: Vec<String>,
    /// The sensors the fusion used before this re-weighting.
    pub from_sensors: Vec<String>,
    /// `created_at` of the document it was derived from.
    pub from_created_at: String,
}

/// Why a calibration cannot be re-weighted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReweightError {
    #[error("sensor {0:?} is not in the calibration")]
    UnknownSensor(String),
    #[error("excluding {0:?} would leave no sensor to fuse")]
    NoSensorLeft(Vec<String>),
    #[error("fusion: {0}")]
    Fusion(#[from] FusionError),
}

/// Metrics of one sensor alone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorMetrics {
    pub name: String,
    pub pitch: Metric,
    pub roll: Metric,
}

/// A calibration scored against reference data (the `local evaluate --json`
/// object).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Rows with a known reference.
    pub samples: usize,
    pub default_fusion: FusionKind,
    pub fusion: BTreeMap<FusionKind, AxisMetrics>,
    pub sensors: Vec<SensorMetrics>,
    /// Rows with a reference where the default fusion had no estimate (no
    /// usable sensor); they are not in the metrics.
    pub no_estimate: usize,
}

/// The rows a calibration trains on.
#[derive(Debug)]
struct Selection {
    trials: TrialSet,
    /// Every frame of the selected trials, in order (history for rates).
    frames: Vec<usize>,
    /// Per entry of `frames`: the CV group, if it is a training row.
    training: Vec<Option<u32>>,
    fold_by: FoldBy,
}

fn check_trials(session: &Session, trials: &TrialSet) -> Result<(), CalibrationError> {
    let have = session.trials();
    for &t in trials.as_slice() {
        if have.binary_search(&t).is_err() {
            return Err(CalibrationError::UnknownTrial(t, TrialSet::new(have)));
        }
    }
    Ok(())
}

fn select_training(
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<Selection, CalibrationError> {
    let all = session.trials();
    let trials = match &opts.trials {
        Some(t) => t.clone(),
        None => match opts.method {
            Method::Mocap => TrialSet::first_half(&all),
            Method::Goniometer => TrialSet::new(all.clone()),
        },
    };
    check_trials(session, &trials)?;
    if opts.method == Method::Goniometer
        && !(opts.hold_seconds.is_finite() && opts.hold_seconds > 0.0)
    {
        return Err(CalibrationError::BadHoldSeconds(opts.hold_seconds));
    }
    let frames: Vec<usize> = (0..session.len())
        .filter(|&i| trials.contains(session.trial(i)))
        .collect();
    // Holds: maximal runs of one label within one trial.
    let mut hold_index = 0u32;
    let mut hold_start = f64::NAN;
    let mut prev: Option<(u32, Option<super::session::Posture>)> = None;
    let mut holds = Vec::with_capacity(frames.len());
    for &i in &frames {
        let key = (session.trial(i), session.label(i));
        if prev != Some(key) {
            if key.1.is_some() {
                hold_index += 1;
            }
            hold_start = session.t(i);
            prev = Some(key);
        }
        holds.push((hold_index, key.1.is_some(), session.t(i) - hold_start));
    }
    let is_training = |pos: usize, i: usize| {
        session.reference(i).is_some()
            && match opts.method {
                Method::Mocap => true,
                Method::Goniometer => {
                    let (_, labelled, since) = holds[pos];
                    labelled && since < opts.hold_seconds
                }
            }
    };
    let training_trials: std::collections::BTreeSet<u32> = frames
        .iter()
        .enumerate()
        .filter(|&(pos, &i)| is_training(pos, i))
        .map(|(_, &i)| session.trial(i))
        .collect();
    let fold_by = if training_trials.len() >= 3 {
        FoldBy::Trial
    } else {
        FoldBy::Hold
    };
    let training = frames
        .iter()
        .enumerate()
        .map(|(pos, &i)| {
            is_training(pos, i).then(|| match fold_by {
                FoldBy::Trial => session.trial(i),
                FoldBy::Hold => holds[pos].0,
            })
        })
        .collect::<Vec<_>>();
    if training.iter().all(Option::is_none) {
        let why = match opts.method {
            Method::Mocap => {
                format!("trials {trials} have no rows with both ref_pitch and ref_roll")
            }
            Method::Goniometer => {
                format!("trials {trials} have no labelled hold with a goniometer reference")
            }
        };
        return Err(CalibrationError::NoTrainingRows(why));
    }
    check_posture_spread(session, &frames, &training)?;
    Ok(Selection {
        trials,
        frames,
        training,
        fold_by,
    })
}

/// Training references must differ by at least this much in pitch or roll
/// (below it the data hold one posture; a spread just above it is accepted
/// with the Wahba conditioning warning, as for `broad_10`).
pub const MIN_POSTURE_SPREAD_DEG: f64 = 5.0;

/// With a single posture all gravity directions coincide and the rotation
/// about gravity is free (Wahba's problem has rank one): refuse rather than
/// return an arbitrary rotation.
fn check_posture_spread(
    session: &Session,
    frames: &[usize],
    training: &[Option<u32>],
) -> Result<(), CalibrationError> {
    let refs: Vec<TrunkAngles> = frames
        .iter()
        .zip(training)
        .filter(|(_, g)| g.is_some())
        .filter_map(|(&i, _)| session.reference(i))
        .collect();
    let Some(first) = refs.first() else {
        return Ok(());
    };
    let spread = refs
        .iter()
        .map(|r| {
            let dp = crate::units::wrap_degrees(r.pitch.0 - first.pitch.0).abs();
            let dr = crate::units::wrap_degrees(r.roll.0 - first.roll.0).abs();
            dp.max(dr)
        })
        .fold(0.0, f64::max);
    if spread < MIN_POSTURE_SPREAD_DEG {
        return Err(CalibrationError::NotIdentifiable(format!(
            "the {} training references span only {spread:.1}° of pitch and roll",
            refs.len()
        )));
    }
    Ok(())
}

/// Checks a training selection without fitting: the errors
/// [`calibrate`] would return for a bad selection, at once.
pub fn check_training_selection(
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<(), CalibrationError> {
    select_training(session, opts).map(|_| ())
}

/// Calibrates a session.
pub fn calibrate(
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    calibrate_with(session, opts, &NoControl)
}

/// Calibrates a session, reporting progress and honouring cancellation.
pub fn calibrate_with(
    session: &Session,
    opts: &CalibrationOptions,
    control: &dyn FitControl,
) -> Result<Calibration, CalibrationError> {
    let n = session.sensor_count();
    if n > MAX_SENSORS {
        return Err(CalibrationError::TooManySensors(n));
    }
    let sel = select_training(session, opts)?;
    control.progress(0.0, "rotations");

    // 1. Rotations, each sensor separately (paper §2.3), in parallel.
    let done = std::sync::atomic::AtomicUsize::new(0);
    let fits = (0..n)
        .into_par_iter()
        .map(|k| {
            if control.cancelled() {
                return Err(CalibrationError::Cancelled);
            }
            let samples =
                RotationSamples::new(sel.frames.iter().zip(&sel.training).filter_map(|(&i, g)| {
                    g.and(session.reference(i))
                        .map(|r| (session.reading(i, k).0, Inclination::from_trunk_angles(r)))
                }));
            let fit = fit_rotation_until(&samples, opts.solver, &|| control.cancelled()).map_err(
                |source| match source {
                    FitError::Stopped => CalibrationError::Cancelled,
                    source => CalibrationError::Fit {
                        sensor: session.sensors()[k].clone(),
                        source,
                    },
                },
            )?;
            let finished = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            control.progress(0.8 * finished as f64 / n as f64, "rotations");
            Ok(fit)
        })
        .collect::<Result<Vec<_>, _>>()?;
    if control.cancelled() {
        return Err(CalibrationError::Cancelled);
    }
    let rotations: Vec<Matrix3<f64>> = fits.iter().map(|f| *f.rotation.matrix()).collect();

    // 2. Fusion on the rows where every sensor is usable.
    control.progress(0.8, "fusion");
    let (fusions, rows) = fit_fusion_on(session, &sel, &rotations, opts.usable)?;

    let sensors: Vec<SensorCalibration> = fits
        .iter()
        .zip(session.sensors())
        .map(|(f, name)| {
            let e: EulerAngles = f.euler;
            let m = f.rotation.matrix();
            SensorCalibration {
                name: name.clone(),
                euler_deg: [
                    e.phi.to_degrees().0,
                    e.theta.to_degrees().0,
                    e.psi.to_degrees().0,
                ],
                matrix: [
                    [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
                    [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
                    [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
                ],
                training_rms_deg: TrainingResidual {
                    pitch: f.pitch_rms_deg,
                    roll: f.roll_rms_deg,
                },
                samples: f.samples,
                wahba: f.wahba,
                poorly_determined: f.wahba.is_poorly_determined(),
            }
        })
        .collect();
    let mut warnings = rotation_warnings(&sensors);
    warnings.extend(cv_warning(&fusions));
    let mut cal = Calibration {
        format: FORMAT.into(),
        engine_version: ENGINE_VERSION.into(),
        created_at: opts.created_at.clone(),
        method: opts.method,
        solver: SolverInfo::of(opts.solver),
        training: training_info(opts, &sel, rows),
        sensors,
        fusions,
        usable: opts.usable,
        training_metrics: Evaluation::empty(),
        warnings,
        reweighted: None,
        rotations_from: None,
    };
    // 3. Training metrics, through the same run-time path as any evaluation.
    score_training(&mut cal, session, &sel)?;
    control.progress(1.0, "done");
    Ok(cal)
}

/// Step 2 of a calibration, shared by [`calibrate_with`] and
/// [`merge_rotations`]: every fusion model (eq. 8 on the simplex,
/// eq. 9, the gain model) fitted on the selection's training rows where
/// every sensor is usable under `rotations`. Returns the rows used too.
fn fit_fusion_on(
    session: &Session,
    sel: &Selection,
    rotations: &[Matrix3<f64>],
    usable: UsableRange,
) -> Result<(FusionSet, usize), CalibrationError> {
    let n = session.sensor_count();
    let mut set = FusionTrainingSet::new(n)?;
    let mut state = StreamState::default();
    let all = SensorMask::all(n);
    for (&i, group) in sel.frames.iter().zip(&sel.training) {
        let (mask, angles) = sensor_angles(rotations, usable, session.frame_readings(i));
        let rate = state.update(session.t(i), mask, &angles);
        if let (Some(g), Some(r)) = (group, session.reference(i)) {
            if mask == all {
                set.push(*g, &angles, rate, r);
            }
        }
    }
    if set.rows() == 0 {
        return Err(CalibrationError::NoTrainingRows(
            "no training row has every sensor present and near 1 g".into(),
        ));
    }
    Ok((fit_fusions(&set, sel.fold_by)?, set.rows()))
}

fn rotation_warnings(sensors: &[SensorCalibration]) -> Vec<String> {
    sensors
        .iter()
        .filter(|s| s.poorly_determined)
        .map(|s| {
            format!(
                "sensor {}: rotation poorly determined (Wahba conditioning s2/s1 = {:.4} < {}): the training postures barely tilt, so rotation about gravity is unconstrained; train on more distinct postures",
                s.name,
                s.wahba.conditioning,
                WahbaDiagnostics::WARN_BELOW
            )
        })
        .collect()
}

fn cv_warning(fusions: &FusionSet) -> Option<String> {
    (fusions.cv_folds == 0).then(|| {
        "cross-validation needs at least two trials or holds: only the paper's weighted and Townsend fusions were fitted"
            .into()
    })
}

fn training_info(opts: &CalibrationOptions, sel: &Selection, rows: usize) -> TrainingInfo {
    TrainingInfo {
        trials: sel.trials.clone(),
        hold_seconds: (opts.method == Method::Goniometer).then_some(opts.hold_seconds),
        rows,
    }
}

/// Step 3: training metrics through the same run-time path as any evaluation.
fn score_training(
    cal: &mut Calibration,
    session: &Session,
    sel: &Selection,
) -> Result<(), CalibrationError> {
    let fuser = cal.fuser()?;
    let include: Vec<bool> = sel.training.iter().map(Option::is_some).collect();
    cal.training_metrics = score(cal, &fuser, session, &sel.frames, &include)
        .ok_or_else(|| CalibrationError::NoTrainingRows("no scored training rows".into()))?;
    Ok(())
}

impl Evaluation {
    /// A placeholder before scoring.
    fn empty() -> Self {
        Evaluation {
            samples: 0,
            default_fusion: FusionKind::Weighted,
            fusion: BTreeMap::new(),
            sensors: Vec::new(),
            no_estimate: 0,
        }
    }
}

impl Calibration {
    pub fn sensor_names(&self) -> Vec<String> {
        self.sensors.iter().map(|s| s.name.clone()).collect()
    }

    /// Compiles the document for run-time fusion.
    pub fn fuser(&self) -> Result<Fuser, FusionError> {
        Fuser::new(self.rotations(), self.fusions.clone(), self.usable)
    }

    /// Each sensor's rotation as run-time fusion uses it.
    fn rotations(&self) -> Vec<Matrix3<f64>> {
        self.sensors
            .iter()
            .map(|s| {
                let m = Matrix3::from_fn(|i, j| s.matrix[i][j]);
                *super::rotation::SensorToTrunk::from_matrix(&m).matrix()
            })
            .collect()
    }

    /// The sensors the fusion uses (all but those excluded by re-weighting).
    pub fn active_sensor_names(&self) -> Vec<String> {
        let active = self.fusions.active();
        self.sensors
            .iter()
            .enumerate()
            .filter(|(k, _)| active.contains(*k))
            .map(|(_, s)| s.name.clone())
            .collect()
    }

    /// A new document whose fusion ignores `excluded` (e.g. a module that
    /// migrated) and uses the optimal weights of the remaining sensors,
    /// refitted on this calibration's training statistics
    /// ([`FusionSet::without`]). The excluded sensors stay in the document
    /// with their rotations and zero weight, so the sensor list, the Fuser's
    /// frame layout and `evaluate` are unchanged: a Fuse stream keeps sending
    /// every sensor and the excluded readings are ignored. Excluding sensors
    /// of an already re-weighted document accumulates.
    pub fn without_sensors(&self, excluded: &[String]) -> Result<Calibration, ReweightError> {
        let names = self.sensor_names();
        let mut drop = 0u16;
        for e in excluded {
            let k = names
                .iter()
                .position(|n| n == e)
                .ok_or_else(|| ReweightError::UnknownSensor(e.clone()))?;
            drop |= 1 << k;
        }
        let before = self.active_sensor_names();
        if SensorMask(self.fusions.active().0 & !drop).is_empty() {
            return Err(ReweightError::NoSensorLeft(excluded.to_vec()));
        }
        let fusions = self.fusions.without(SensorMask(drop))?;
        let mut out = self.clone();
        out.fusions = fusions;
        let now_excluded: Vec<String> = names
            .iter()
            .enumerate()
            .filter(|(k, _)| out.fusions.excluded.contains(*k))
            .map(|(_, n)| n.clone())
            .collect();
        out.warnings.push(format!(
            "re-weighted without {}: the fusion ignores these sensors and uses weights refitted on the original training data for {}; training_metrics and cross-validation describe the calibration before re-weighting",
            now_excluded.join(", "),
            out.active_sensor_names().join(", ")
        ));
        out.reweighted = Some(Reweighting {
            excluded: now_excluded,
            from_sensors: before,
            from_created_at: self.created_at.clone(),
        });
        Ok(out)
    }
}

/// Checks a merge of `candidate`'s rotations for `sensors` into `base`
/// without fitting: both documents have the same sensors in the same order,
/// and `sensors` names each at most once. Returns the mask of the sensors
/// taken from the candidate.
pub fn check_rotation_merge(
    base: &Calibration,
    candidate: &Calibration,
    sensors: &[String],
) -> Result<SensorMask, MergeError> {
    let names = base.sensor_names();
    if candidate.sensor_names() != names {
        return Err(MergeError::SensorSetsDiffer {
            base: names,
            candidate: candidate.sensor_names(),
        });
    }
    if sensors.is_empty() {
        return Err(MergeError::NoSensors);
    }
    let mut take = 0u16;
    for s in sensors {
        let k = names
            .iter()
            .position(|n| n == s)
            .ok_or_else(|| MergeError::UnknownSensor(s.clone()))?;
        if take & (1 << k) != 0 {
            return Err(MergeError::DuplicateSensor(s.clone()));
        }
        take |= 1 << k;
    }
    Ok(SensorMask(take))
}

/// When only some modules moved (issue 6, "prefer keeping the rest of the
/// active calibration"): a calibration whose rotations for `sensors` are the
/// `candidate`'s (a fresh fit, e.g. a home goniometer session) and whose
/// other rotations and fusion models are exactly `base`'s (usually the
/// active version, fitted on better reference data).
///
/// Why the base's fusion is kept, not refitted on the candidate's session: a
/// moved sensor's new rotation maps its readings back to the trunk frame, so
/// its angles are again those the base's fusion was fitted on; refitting the
/// fusion on a home goniometer session would instead spread that session's
/// operator error (often several degrees, carried by its offset and gain
/// terms) to every sensor. The moved sensor's rotation carries the
/// candidate's error, diluted by its weight. Sensors `base` excluded from
/// its fusion and not taken from the candidate stay excluded; a taken one
/// is included again, the fusion refitted on the base's training statistics
/// ([`FusionSet::with_excluded`]). Training metrics are scored on the rows
/// `opts` selects from `session` (the candidate's training session). The
/// document records where each rotation came from
/// ([`Calibration::rotations_from`]). Deterministic: no randomness, no clock.
pub fn merge_rotations(
    base: &Calibration,
    candidate: &Calibration,
    sensors: &[String],
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<Calibration, MergeError> {
    let take = check_rotation_merge(base, candidate, sensors)?;
    let names = base.sensor_names();
    if session.sensors() != names.as_slice() {
        return Err(CalibrationError::SensorMismatch {
            session: session.sensors().to_vec(),
            calibration: names,
        }
        .into());
    }
    let sel = select_training(session, opts)?;
    let merged: Vec<SensorCalibration> = (0..names.len())
        .map(|k| {
            if take.contains(k) {
                candidate.sensors[k].clone()
            } else {
                base.sensors[k].clone()
            }
        })
        .collect();
    let still_excluded = SensorMask(base.fusions.excluded.0 & !take.0);
    let fusions = if still_excluded == base.fusions.excluded {
        base.fusions.clone()
    } else {
        base.fusions
            .with_excluded(still_excluded)
            .map_err(CalibrationError::from)?
    };
    let pick =
        |mask: SensorMask| -> Vec<String> { mask.indices().map(|k| names[k].clone()).collect() };
    let mut warnings = rotation_warnings(&merged);
    warnings.push(format!(
        "rotations of {} taken from the calibration of {}; the other rotations and the fusion kept from the calibration of {}",
        pick(take).join(", "),
        candidate.created_at,
        base.created_at
    ));
    if !still_excluded.is_empty() {
        warnings.push(format!(
            "{} stay excluded from the fusion, as in the calibration of {}",
            pick(still_excluded).join(", "),
            base.created_at
        ));
    }
    let mut cal = Calibration {
        format: FORMAT.into(),
        engine_version: ENGINE_VERSION.into(),
        created_at: opts.created_at.clone(),
        method: opts.method,
        solver: base.solver.clone(),
        training: training_info(opts, &sel, 0),
        sensors: merged,
        fusions,
        usable: opts.usable,
        training_metrics: Evaluation::empty(),
        warnings,
        reweighted: None,
        rotations_from: Some(RotationSources {
            sensors: names
                .iter()
                .enumerate()
                .map(|(k, n)| SensorRotationSource {
                    name: n.clone(),
                    from: if take.contains(k) {
                        RotationOrigin::Candidate
                    } else {
                        RotationOrigin::Base
                    },
                })
                .collect(),
            base_created_at: base.created_at.clone(),
            base_solver: base.solver.clone(),
            candidate_created_at: candidate.created_at.clone(),
            candidate_solver: candidate.solver.clone(),
            still_excluded: pick(still_excluded),
        }),
    };
    score_training(&mut cal, session, &sel)?;
    cal.training.rows = cal.training_metrics.samples;
    Ok(cal)
}

/// Streams `frames` through the fuser (keeping history) and scores the rows
/// where `include` is true.
fn score(
    cal: &Calibration,
    fuser: &Fuser,
    session: &Session,
    frames: &[usize],
    include: &[bool],
) -> Option<Evaluation> {
    let n = session.sensor_count();
    let mut fused: BTreeMap<FusionKind, [MetricAccumulator; 2]> = FusionKind::ALL
        .into_iter()
        .filter(|&k| fuser.has(k))
        .map(|k| (k, Default::default()))
        .collect();
    let mut per_sensor = vec![[MetricAccumulator::default(); 2]; n];
    let mut state = StreamState::default();
    let mut samples = 0;
    let mut no_estimate = 0;
    for (&i, &inc) in frames.iter().zip(include) {
        let f = fuser.fuse(session.t(i), session.frame_readings(i), &mut state);
        if !inc {
            continue;
        }
        let refs = [session.ref_pitch(i), session.ref_roll(i)];
        if refs.iter().all(Option::is_none) {
            continue;
        }
        samples += 1;
        if f.estimate(fuser.default_kind()).is_none() {
            no_estimate += 1;
        }
        for (axis, r) in refs.iter().enumerate() {
            let Some(r) = *r else { continue };
            for (kind, acc) in fused.iter_mut() {
                if let Some(e) = f.estimate(*kind) {
                    let v = if axis == 0 { e.pitch.0 } else { e.roll.0 };
                    acc[axis].push(v, r);
                }
            }
            for (k, acc) in per_sensor.iter_mut().enumerate() {
                if f.used.contains(k) {
                    acc[axis].push(f.sensor_angles[k][axis], r);
                }
            }
        }
    }
    if samples == 0 {
        return None;
    }
    let nan = Metric {
        rmse_deg: f64::NAN,
        r: f64::NAN,
    };
    let pair = |a: &[MetricAccumulator; 2]| AxisMetrics {
        pitch: a[0].finish().unwrap_or(nan),
        roll: a[1].finish().unwrap_or(nan),
    };
    Some(Evaluation {
        samples,
        default_fusion: fuser.default_kind(),
        fusion: fused.iter().map(|(k, a)| (*k, pair(a))).collect(),
        sensors: cal
            .sensors
            .iter()
            .zip(&per_sensor)
            .map(|(s, a)| {
                let m = pair(a);
                SensorMetrics {
                    name: s.name.clone(),
                    pitch: m.pitch,
                    roll: m.roll,
                }
            })
            .collect(),
        no_estimate,
    })
}

/// Scores a calibration on a session's trials (default: the second half of
/// its trials, the paper's test split).
pub fn evaluate(
    cal: &Calibration,
    session: &Session,
    trials: Option<&TrialSet>,
) -> Result<Evaluation, CalibrationError> {
    if session.sensors() != cal.sensor_names().as_slice() {
        return Err(CalibrationError::SensorMismatch {
            session: session.sensors().to_vec(),
            calibration: cal.sensor_names(),
        });
    }
    let trials = match trials {
        Some(t) => t.clone(),
        None => TrialSet::second_half(&session.trials()),
    };
    check_trials(session, &trials)?;
    let fuser = cal.fuser()?;
    let frames: Vec<usize> = (0..session.len())
        .filter(|&i| trials.contains(session.trial(i)))
        .collect();
    let include = vec![true; frames.len()];
    score(cal, &fuser, session, &frames, &include).ok_or_else(|| {
        CalibrationError::NoEvaluationRows(format!(
            "trials {{{trials}}} have no rows with a reference"
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::Solver;
    use crate::simulate::{SimConfig, simulate};

    #[test]
    fn document_round_trips_through_json() {
        let sim = simulate(&SimConfig::ideal(1)).unwrap();
        let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        let json = serde_json::to_string(&cal).unwrap();
        let back: Calibration = serde_json::from_str(&json).unwrap();
        assert_eq!(back.sensors, cal.sensors);
        assert_eq!(back.fusions.weighted, cal.fusions.weighted);
        // And it fuses identically after the trip.
        let a = evaluate(&cal, &sim.mocap, None).unwrap();
        let b = evaluate(&back, &sim.mocap, None).unwrap();
        assert_eq!(a.fusion, b.fusion);
    }

    /// The first acceptance line: a noise-free rigid simulation is
    /// recovered within 0.05° per sensor and fused within 0.05° RMSE, by
    /// both solvers.
    #[test]
    fn noise_free_rigid_simulation_is_recovered_by_both_solvers() {
        let sim = simulate(&SimConfig::ideal(7)).unwrap();
        for solver in [
            Solver::Exact,
            Solver::Paper {
                starts: 50,
                seed: 7,
            },
        ] {
            let cal = calibrate(
                &sim.mocap,
                &CalibrationOptions {
                    solver,
                    trials: Some(TrialSet::parse("0-4").unwrap()),
                    ..CalibrationOptions::default()
                },
            )
            .unwrap();
            for (fitted, truth) in cal.sensors.iter().zip(&sim.truth.sensors) {
                let a = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| {
                    fitted.matrix[i][j]
                }));
                let b = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| {
                    truth.rotation[i][j]
                }));
                let err = crate::rotation::geodesic_angle(&a, &b).to_degrees().0;
                assert!(
                    err < 0.05,
                    "{}: {} off by {err}°",
                    solver.name(),
                    fitted.name
                );
            }
            let test = evaluate(&cal, &sim.mocap, Some(&TrialSet::parse("5-9").unwrap())).unwrap();
            assert_eq!(test.fusion.len(), 3);
            for (kind, m) in &test.fusion {
                assert!(
                    m.pitch.rmse_deg < 0.05 && m.roll.rmse_deg < 0.05,
                    "{} {kind:?}: {m:?}",
                    solver.name()
                );
            }
        }
    }

    #[test]
    fn goniometer_trains_on_the_first_seconds_of_each_hold() {
        let sim = simulate(&SimConfig::ideal(3)).unwrap();
        let opts = CalibrationOptions {
            method: Method::Goniometer,
            ..CalibrationOptions::default()
        };
        let cal = calibrate(&sim.goniometer, &opts).unwrap();
        // Five holds × 2.5 s × 100 Hz.
        assert!(
            (1240..=1260).contains(&cal.training.rows),
            "{}",
            cal.training.rows
        );
        assert_eq!(cal.fusions.fold_by, FoldBy::Hold);
        assert_eq!(cal.fusions.cv_folds, 5);
        let longer = calibrate(
            &sim.goniometer,
            &CalibrationOptions {
                hold_seconds: 5.0,
                ..opts.clone()
            },
        )
        .unwrap();
        assert!(
            (2490..=2510).contains(&longer.training.rows),
            "{}",
            longer.training.rows
        );
        assert!(matches!(
            calibrate(
                &sim.goniometer,
                &CalibrationOptions {
                    hold_seconds: 0.0,
                    ..opts
                }
            ),
            Err(CalibrationError::BadHoldSeconds(_))
        ));
    }

    #[test]
    fn bad_selections_are_clear_errors() {
        let sim = simulate(&SimConfig::ideal(4)).unwrap();
        let e = calibrate(
            &sim.mocap,
            &CalibrationOptions {
                trials: Some(TrialSet::parse("12").unwrap()),
                ..CalibrationOptions::default()
            },
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "trials: 12 not in the session (it has 0-9)");
        // A goniometer session has no trial 5-9 to test on.
        let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        assert!(
            evaluate(
                &cal,
                &sim.goniometer,
                Some(&TrialSet::parse("5-9").unwrap())
            )
            .is_err()
        );
    }

    /// `session` with every reference shifted by an operator bias, degrees.
    fn biased(session: &Session, pitch: f64, roll: f64) -> Session {
        let frames = (0..session.len())
            .map(|i| {
                let mut f = session.raw_frame(i);
                f.ref_pitch = f.ref_pitch.map(|p| p + pitch);
                f.ref_roll = f.ref_roll.map(|r| r + roll);
                f
            })
            .collect();
        Session::new(session.sensors().to_vec(), frames).unwrap()
    }

    fn rotation_error_deg(s: &SensorCalibration, truth: &[[f64; 3]; 3]) -> f64 {
        let a = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| s.matrix[i][j]));
        let b = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| truth[i][j]));
        crate::rotation::geodesic_angle(&a, &b).to_degrees().0
    }

    /// Issue 6, "when only some sensors moved, prefer keeping the rest":
    /// s5 jumps 12° on day 45; on day 60 a home goniometer session whose
    /// operator leans every reference by (+4°, −3°) (on top of the
    /// simulator's per-hold error) is fitted. Taking only s5's rotation from
    /// that fit and keeping the lab's for the rest beats the stale lab
    /// calibration on a day-90 mocap session, and the stable sensors keep
    /// rotations closer to the truth than the biased fit's.
    #[test]
    fn merge_rotations_takes_only_the_moved_sensor() {
        use crate::simulate::longterm::{LongTermConfig, LongTermSim};
        let lt = LongTermConfig::default();
        let jump = lt.migrations[1];
        let sim = LongTermSim::new(LongTermConfig {
            migrations: vec![jump],
            ..lt
        })
        .unwrap();
        let active = calibrate(
            &sim.initial_session().unwrap(),
            &CalibrationOptions::default(),
        )
        .unwrap();
        let gonio = biased(&sim.goniometer_session(60).unwrap(), 4.0, -3.0);
        let gopts = CalibrationOptions {
            method: Method::Goniometer,
            created_at: "day 60".into(),
            ..CalibrationOptions::default()
        };
        let candidate = calibrate(&gonio, &gopts).unwrap();
        let moved = vec![sim.body.sensors[jump.sensor].name.clone()];
        let merged = merge_rotations(&active, &candidate, &moved, &gonio, &gopts).unwrap();

        let truth = sim.truth(90);
        for (k, s) in merged.sensors.iter().enumerate() {
            if k == jump.sensor {
                assert_eq!(s, &candidate.sensors[k]);
            } else {
                assert_eq!(
                    s, &active.sensors[k],
                    "stable rotations are the active's exactly"
                );
                let (m, c) = (
                    rotation_error_deg(s, &truth.rotations[k]),
                    rotation_error_deg(&candidate.sensors[k], &truth.rotations[k]),
                );
                assert!(
                    m <= c,
                    "{}: kept {m:.2}° vs candidate {c:.2}° from the truth",
                    s.name
                );
            }
        }
        let from = merged.rotations_from.as_ref().unwrap();
        assert_eq!(from.sensors.len(), 6);
        for (k, f) in from.sensors.iter().enumerate() {
            assert_eq!(f.name, merged.sensors[k].name);
            let want = if k == jump.sensor {
                RotationOrigin::Candidate
            } else {
                RotationOrigin::Base
            };
            assert_eq!(f.from, want);
        }
        assert_eq!(from.candidate_created_at, "day 60");
        assert_eq!(merged.method, Method::Goniometer);
        for w in [
            &merged.fusions.weighted.pitch,
            &merged.fusions.weighted.roll,
        ] {
            assert!(w.iter().all(|&v| v >= 0.0), "{w:?}");
            approx::assert_abs_diff_eq!(w.iter().sum::<f64>(), 1.0, epsilon = 1e-9);
        }

        let late = sim.mocap_session(90).unwrap();
        let all = TrialSet::new(late.trials());
        let rmse = |c: &Calibration| {
            let e = evaluate(c, &late, Some(&all)).unwrap();
            let m = e.fusion[&e.default_fusion];
            (m.pitch.rmse_deg + m.roll.rmse_deg) / 2.0
        };
        let (stale, cand, fixed) = (rmse(&active), rmse(&candidate), rmse(&merged));
        eprintln!("day 90: stale {stale:.2}°, candidate {cand:.2}°, merged {fixed:.2}°");
        assert_eq!(merged.fusions, active.fusions, "the base's fusion is kept");
        assert!(fixed < stale, "merged {fixed:.2}° vs stale {stale:.2}°");

        // Deterministic, and it survives the JSON round trip.
        let again = merge_rotations(&active, &candidate, &moved, &gonio, &gopts).unwrap();
        assert_eq!(again, merged);
        let back: Calibration =
            serde_json::from_str(&serde_json::to_string(&merged).unwrap()).unwrap();
        assert_eq!(back.rotations_from, merged.rotations_from);

        // Base re-weighted without the moved sensor: taking it back from the
        // candidate brings it back into the fusion, refitted on the base's
        // statistics (the same weights as before the exclusion).
        let reweighted = active.without_sensors(&moved).unwrap();
        let back_in = merge_rotations(&reweighted, &candidate, &moved, &gonio, &gopts).unwrap();
        assert!(back_in.fusions.excluded.is_empty());
        assert!(back_in.rotations_from.unwrap().still_excluded.is_empty());
        for (a, b) in [
            (
                &back_in.fusions.weighted.pitch,
                &active.fusions.weighted.pitch,
            ),
            (
                &back_in.fusions.weighted.roll,
                &active.fusions.weighted.roll,
            ),
        ] {
            for (x, y) in a.iter().zip(b.iter()) {
                approx::assert_abs_diff_eq!(x, y, epsilon = 1e-9);
            }
        }
        // Another sensor excluded in the base stays excluded.
        let other = vec![active.sensors[(jump.sensor + 1) % 6].name.clone()];
        let still = merge_rotations(
            &active.without_sensors(&other).unwrap(),
            &candidate,
            &moved,
            &gonio,
            &gopts,
        )
        .unwrap();
        assert_eq!(still.rotations_from.unwrap().still_excluded, other);
        assert_eq!(still.fusions.excluded.indices().count(), 1);
    }

    #[test]
    fn merge_rotations_rejects_bad_sensor_lists() {
        let sim = simulate(&SimConfig::ideal(5)).unwrap();
        let a = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        let opts = CalibrationOptions::default();
        let merge = |c: &Calibration, names: &[&str]| {
            let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
            merge_rotations(&a, c, &names, &sim.mocap, &opts)
        };
        assert_eq!(
            merge(&a, &["s9"]).unwrap_err(),
            MergeError::UnknownSensor("s9".into())
        );
        assert_eq!(merge(&a, &[]).unwrap_err(), MergeError::NoSensors);
        assert_eq!(
            merge(&a, &["s1", "s1"]).unwrap_err(),
            MergeError::DuplicateSensor("s1".into())
        );
        let mut other = a.clone();
        other.sensors.swap(0, 1);
        assert!(matches!(
            merge(&other, &["s1"]).unwrap_err(),
            MergeError::SensorSetsDiffer { .. }
        ));
        // A session with other sensors cannot refit the fusion.
        let mut fewer = a.clone();
        fewer.sensors.pop();
        let e = merge_rotations(&fewer, &fewer, &["s1".into()], &sim.mocap, &opts).unwrap_err();
        assert!(
            matches!(
                e,
                MergeError::Calibration(CalibrationError::SensorMismatch { .. })
            ),
            "{e:?}"
        );
        // Merging a calibration with itself reproduces its rotations.
        let same = merge(&a, &["s2"]).unwrap();
        assert_eq!(same.sensors, a.sensors);
    }
}
