//! A whole calibration (paper Figure 4): choose the training rows, fit each
//! sensor's rotation, fit every fusion, and score it — producing the
//! versioned, serialisable [`Calibration`] document that the service stores
//! and run-time fusion compiles ([`Calibration::fuser`]).

//!
//! Code map: `options` (how to calibrate), `selection` (which rows train),
//! `calibrate` (the fit: rotations, then fusion, then training metrics),
//! `evaluate` (scoring a calibration through run-time fusion), `own_prior` (a goniometer fit leaning on the recipient's
//! own earlier motion-capture calibration), `document`
//! (the stored [`Calibration`] and its parts), `reweight` (a document with
//! sensors left out of the fusion), `merge` (rotations taken from two
//! documents) and `error`.

mod bias;
#[cfg(test)]
mod bias_tests;
mod calibrate;
mod document;
mod error;
mod evaluate;
mod merge;
#[cfg(test)]
mod model_search_tests;
mod options;
mod own_prior;
#[cfg(test)]
mod own_prior_tests;
#[cfg(test)]
mod prefilter_tests;
#[cfg(test)]
mod prior_tests;
mod reweight;
mod segments;
mod selection;
#[cfg(test)]
mod test_support;

pub use bias::{BIAS_RIDGES, BiasChoice, BiasCvScore, BiasSearch};
pub use calibrate::{FitControl, calibrate, calibrate_with};
pub use document::{
    Calibration, Evaluation, Reweighting, RotationOrigin, RotationSources, SensorCalibration,
    SensorMetrics, SensorRotationSource, SolverInfo, TrainingInfo, TrainingResidual,
};
pub use error::CalibrationError;
pub use evaluate::evaluate;
pub use merge::{MergeError, check_rotation_merge, merge_rotations};
pub use options::{
    CalibrationOptions, ConsistencyOptions, DEFAULT_HOLD_SECONDS, Method, PreFilterSearch,
    default_model_search,
};
pub use own_prior::{MOVED_SENSOR_DEG, OwnPrior, OwnPriorError, OwnPriorSensor, OwnPriorUse};
pub use reweight::ReweightError;
pub use selection::check_training_selection;
