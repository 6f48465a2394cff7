//! Why a session cannot be calibrated or evaluated.

use super::options::MIN_POSTURE_SPREAD_DEG;
use crate::fit::FitError;
use crate::fusion::{FusionError, MAX_SENSORS};
use crate::session::TrialSet;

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
    #[error("own_prior: {0}")]
    OwnPrior(String),
    #[error("gain_prior: {0}")]
    GainPrior(String),
    #[error("bias: {0}")]
    Bias(String),
    #[error("consistency: {0}")]
    Consistency(String),
    #[error("cancelled")]
    Cancelled,
}
