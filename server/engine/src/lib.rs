//! The calibration engine: pure mathematics, no I/O.
//!
//! Pipeline (paper, Figure 4): rotate each sensor's raw signal onto the trunk
//! axes ([`rotation`], [`fit`]), convert to pitch and roll ([`inclination`]),
//! fuse the sensors ([`fusion`]); score with [`metrics`]; [`simulate`] makes
//! synthetic recipients with known truth.

pub mod calibration;
pub mod drift;
pub mod drift_sweep;
mod fastmath;
pub mod fit;
pub mod fusion;
pub mod inclination;
pub mod metrics;
pub mod reference;
pub mod replicate;
pub mod rotation;
pub mod session;
pub mod simulate;
pub mod sweep;
pub mod units;
