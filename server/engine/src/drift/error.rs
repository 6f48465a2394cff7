//! What can go wrong in drift analysis.

use crate::fusion::FusionError;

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
