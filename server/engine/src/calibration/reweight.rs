//! A calibration with some sensors taken out of the fusion (a module that
//! moved), its weights refitted on the original training statistics.

use super::document::{Calibration, Reweighting};
use crate::fusion::{FusionError, SensorMask};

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

impl Calibration {
    /// A new document whose fusion ignores `excluded` (e.g. a module that
    /// migrated) and uses the optimal weights of the remaining sensors,
    /// refitted on this calibration's training statistics
    /// (`FusionSet::without`). The excluded sensors stay in the document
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
