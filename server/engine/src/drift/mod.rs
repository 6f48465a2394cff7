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
//! 3. [`RotationChange`] (of a flagged sensor): the rotation that best
//!    explains the disagreement (Wahba's problem, as in the calibration fit).
//! 4. [`compare_calibrations`]: two calibrations' mountings (the geodesic
//!    angle between them) and weights side by side.
//! 5. [`assess_drift`]: per recording, each sensor against the median of
//!    the others (`reference`, flagged sensors left out), its rotation
//!    change since the post-calibration baseline (`change`), and a
//!    sequential test on it (`sequential`, a CUSUM) that flags it and dates
//!    the onset.
//! 6. [`consistency_score`]: compares candidate calibrations on the same
//!    still-window evidence.
//!
//! Frames: readings and means are in the sensor frame (g); "rotated" vectors
//! and up-directions are in the trunk frame. Angles are degrees unless a name
//! says otherwise.

//!
//! Code map: `still` (step 1), `leave_one_out` (2), `rotation_change` (3),
//! `compare` (4), `assess`, `reference`, `change`, `sequential` (5),
//! `consistency` (6), `robust` (the median and
//! the Theil–Sen slope) and `error`.

mod assess;
mod change;
mod compare;
mod consistency;
mod error;
mod leave_one_out;
mod reference;
mod robust;
mod rotation_change;
mod sequential;
mod still;
#[cfg(test)]
mod test_support;

pub use assess::{
    DriftAssessment, DriftConfig, DriftStatus, DriftVerdict, MIN_THRESHOLD_DEG, Recording,
    SensorDrift, SessionDisagreement, assess_drift,
};
pub use compare::{CalibrationComparison, SensorComparison, WeightChange, compare_calibrations};
pub use consistency::{ConsistencyScore, consistency_score};
pub use error::DriftError;
pub use leave_one_out::{DisagreementStats, SensorDisagreement, leave_one_out_disagreement};
pub use rotation_change::RotationChange;
pub use still::{SensorStill, StillConfig, StillDetector, StillWindow, still_windows};

#[cfg(test)]
mod tests;
