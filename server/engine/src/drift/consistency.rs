//! Step 6: how consistent a calibration's sensors are on the same
//! still-window evidence, to compare candidate calibrations.

use serde::{Deserialize, Serialize};

use super::error::DriftError;
use super::leave_one_out::{Loo, SensorDisagreement, leave_one_out_samples, per_sensor};
use super::robust::median;
use super::still::StillWindow;
use crate::calibration::Calibration;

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
    let sensors = per_sensor(cal, &samples);
    Ok(ConsistencyScore {
        samples: all.len(),
        median_deg: median(&mut all),
        sensors,
    })
}
