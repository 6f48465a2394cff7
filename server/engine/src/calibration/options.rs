//! How to calibrate: the method, the solver, the training trials.

use serde::{Deserialize, Serialize};

use crate::fit::Solver;
use crate::fusion::UsableRange;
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
