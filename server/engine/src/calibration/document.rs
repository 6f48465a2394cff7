//! The calibration document: what the service stores and run-time fusion
//! compiles ([`Calibration::fuser`]).

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::bias::BiasChoice;
use super::options::Method;
use super::own_prior::OwnPriorUse;
use crate::fit::{SensorBias, Solver, WahbaDiagnostics};
use crate::fusion::{Fuser, FusionError, FusionKind, FusionSet, UsableRange};
use crate::metrics::{AxisMetrics, Metric};
use crate::rotation::SensorToTrunk;
use crate::session::TrialSet;

/// The document format written into every calibration.
pub(super) const FORMAT: &str = "trunkcal.calibration.v1";
/// The engine that made it.
pub(super) const ENGINE_VERSION: &str = env!("CARGO_PKG_VERSION");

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
    /// The accelerometer offset corrected before the rotation (g, sensor
    /// frame); absent in documents without one, which fuse as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_g: Option<SensorBias>,
}

impl SensorCalibration {
    /// The rotation as run-time fusion uses it: the stored matrix projected
    /// onto the nearest proper rotation.
    pub(crate) fn rotation(&self) -> Matrix3<f64> {
        let m = Matrix3::from_fn(|i, j| self.matrix[i][j]);
        *SensorToTrunk::from_matrix(&m).matrix()
    }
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
    pub(super) fn of(s: Solver) -> Self {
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
    /// (`merge_rotations`): where each sensor's came from.
    /// Absent in fitted documents (and in documents written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotations_from: Option<RotationSources>,
    /// Set when a goniometer fit leaned on the recipient's own earlier
    /// motion-capture calibration (`CalibrationOptions::own_prior`): per
    /// sensor, its rotation change and whether it leaned. Absent otherwise
    /// (and in documents written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub own_prior: Option<OwnPriorUse>,
    /// How the offsets on the sensors were chosen, if one was asked for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias: Option<BiasChoice>,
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

impl Evaluation {
    /// A placeholder before scoring.
    pub(super) fn empty() -> Self {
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
        Fuser::new(
            self.rotations(),
            self.biases(),
            self.fusions.clone(),
            self.usable,
        )
    }

    /// Every sensor's offset (zero where it has none), or `None` if no
    /// sensor has one: then readings are used exactly as they come.
    fn biases(&self) -> Option<Vec<Vector3<f64>>> {
        self.sensors
            .iter()
            .any(|s| s.bias_g.is_some())
            .then(|| self.offsets())
    }

    /// Every sensor's accelerometer offset, zero where it has none (for
    /// code that corrects window means itself: `a − 0 = a` exactly).
    pub(crate) fn offsets(&self) -> Vec<Vector3<f64>> {
        self.sensors
            .iter()
            .map(|s| s.bias_g.map_or_else(Vector3::zeros, |b| b.vector()))
            .collect()
    }

    /// Each sensor's rotation as run-time fusion uses it.
    fn rotations(&self) -> Vec<Matrix3<f64>> {
        self.sensors
            .iter()
            .map(SensorCalibration::rotation)
            .collect()
    }

    /// The sensors the fusion uses (all but those excluded by re-weighting).
    pub(crate) fn active_sensor_names(&self) -> Vec<String> {
        let active = self.fusions.active();
        self.sensors
            .iter()
            .enumerate()
            .filter(|(k, _)| active.contains(*k))
            .map(|(_, s)| s.name.clone())
            .collect()
    }
}
