//! How to calibrate: the method, the solver, the training trials.

use serde::{Deserialize, Serialize};

use super::bias::BiasSearch;
use super::own_prior::OwnPrior;
use crate::fit::Solver;
use crate::fusion::{
    AxisPrior, ConsistencyMean, ConsistencyRows, ConsistencyWeight, ModelSearch, PerAxis,
    UsableRange,
};
use crate::session::TrialSet;

/// Default length of a goniometer hold used for training (paper §2.4).
pub const DEFAULT_HOLD_SECONDS: f64 = 2.5;

/// Training references must differ by at least this much in pitch or roll
/// (below it the data hold one posture; a spread just above it is accepted
/// with the Wahba conditioning warning, as for `broad_10`).
pub(super) const MIN_POSTURE_SPREAD_DEG: f64 = 5.0;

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

/// Whether cross-validation may choose a low-pass pre-filter of the
/// readings (issue 11).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PreFilterSearch {
    /// "No filter" and each candidate cut-off, by the fusion's
    /// leave-one-group-out cross-validation; motion-capture sessions only
    /// (a goniometer session's static holds show a filter's noise
    /// reduction but never its lag, so it gets no filter).
    CrossValidated,
    /// Never filter: the calibration of engines before the pre-filter. The
    /// default, because cross-validation on the training half did not pick
    /// filters that held up on held-out data (docs/accuracy.md, step 2).
    #[default]
    Off,
    /// Always this cut-off, Hz (experiments and tests).
    Fixed { cutoff_hz: f64 },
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
    pub prefilter: PreFilterSearch,
    /// How the gain model's terms and penalty are chosen; `None`: the
    /// method's default ([`default_model_search`]).
    pub model_search: Option<ModelSearch>,
    /// An empirical-Bayes prior for the gain model from other recipients'
    /// calibrations at the same body sites (`fusion::empirical_prior`), for
    /// this session's sensors in its order. With one, the model search is
    /// [`ModelSearch::EmpiricalPrior`] unless `model_search` names
    /// [`ModelSearch::EmpiricalPriorCv`].
    pub gain_prior: Option<PerAxis<AxisPrior>>,
    /// Goniometer only: lean on the recipient's own earlier motion-capture
    /// calibration for the sensors that did not move (docs/accuracy.md
    /// section 6). Like a `gain_prior`, the model search is then
    /// [`ModelSearch::EmpiricalPrior`] unless `model_search` names
    /// [`ModelSearch::EmpiricalPriorCv`]; the two priors exclude each other.
    pub own_prior: Option<OwnPrior>,
    /// A constant offset per accelerometer, corrected before rotation
    /// (docs/accuracy.md §10); default none.
    pub bias: BiasSearch,
    /// Goniometer with a prior (`gain_prior` or `own_prior`) only: also
    /// hold the sensors' corrected angles to agree with each other on the
    /// session's unreferenced rows (docs/accuracy.md §13); default none.
    pub consistency: Option<ConsistencyOptions>,
}

/// Which unreferenced rows weigh the sensors' agreement, and how much.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConsistencyOptions {
    pub rows: ConsistencyRows,
    pub about: ConsistencyMean,
    pub weight_rule: ConsistencyWeight,
    /// A multiplier of the stated weight rule (one transition weighs as
    /// much as one hold); 1 unless measuring its sensitivity.
    pub scale: f64,
}

impl ConsistencyOptions {
    /// These rows about the weighted mean at the per-observation weight.
    pub fn new(rows: ConsistencyRows) -> ConsistencyOptions {
        ConsistencyOptions {
            rows,
            about: ConsistencyMean::Weighted,
            weight_rule: ConsistencyWeight::PerObservation,
            scale: 1.0,
        }
    }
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
            prefilter: PreFilterSearch::default(),
            model_search: None,
            gain_prior: None,
            own_prior: None,
            bias: BiasSearch::Off,
            consistency: None,
        }
    }
}

/// The model search of a calibration with these options.
pub(super) fn model_search_of(opts: &CalibrationOptions) -> ModelSearch {
    let prior = opts.gain_prior.is_some() || opts.own_prior.is_some();
    match (opts.model_search, prior) {
        (Some(s), true) if s.uses_prior() => s,
        (_, true) => ModelSearch::EmpiricalPrior,
        (Some(s), false) => s,
        (None, false) => default_model_search(opts.method),
    }
}

/// The model search a calibration uses unless told otherwise
/// (docs/accuracy.md, section 4).
pub fn default_model_search(method: Method) -> ModelSearch {
    match method {
        Method::Mocap => ModelSearch::CvMinimum,
        Method::Goniometer => ModelSearch::WeightedDefault,
    }
}
