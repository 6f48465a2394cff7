//! A follow-up goniometer calibration that leans on the recipient's own
//! earlier motion-capture calibration (issue 11, docs/accuracy.md section 6).
//!
//! Five holds pin each rotation but show nothing of the lag and little of
//! the gain (section 4); the recipient's own motion-capture calibration
//! showed both, at these very sites. So each sensor's single-sensor
//! correction `θ_k = (c, G, X, L)` from the earlier document becomes the
//! prior of the gain model (`fusion::prior`, spreads at the floors, κ by
//! `eb_strength`), for the sensors whose rotation did not move: a module
//! that was taken off and put back sits on other tissue, so it leans on
//! nothing and enters as in eq. (8). The rule was fixed before evaluation.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use super::document::Calibration;
use super::options::Method;
use crate::fusion::{AxisPrior, PerAxis, PriorError, SitePrior, corrections};
use crate::rotation::rotation_angle;

/// A sensor leans on its earlier correction only if its rotation changed by
/// at most this much beyond the change common to all sensors, degrees (the
/// drift monitor's threshold for a moved module).
pub const MOVED_SENSOR_DEG: f64 = 3.0;

/// Fewest sensors with an earlier rotation for the common change to be
/// their medoid; with fewer, each sensor's change is taken as it is.
const MEDOID_MIN_SENSORS: usize = 3;

/// One sensor's part of an [`OwnPrior`].
#[derive(Clone, Debug, PartialEq)]
struct Earlier {
    /// The earlier document's rotation (trunk ← sensor).
    rotation: Matrix3<f64>,
    /// Its correction per axis, `(c, G, X, L)`.
    theta: PerAxis<[f64; 4]>,
}

/// The recipient's earlier motion-capture calibration, read for a new
/// session's sensors (in its order; by name).
#[derive(Clone, Debug, PartialEq)]
pub struct OwnPrior {
    names: Vec<String>,
    /// `None`: the earlier calibration has no sensor of that name.
    sensors: Vec<Option<Earlier>>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OwnPriorError {
    #[error(
        "the earlier calibration is a {0} calibration; only a motion-capture one shows the gain and lag a goniometer session lacks"
    )]
    NotMocap(&'static str),
    #[error(
        "the earlier calibration has none of this session's sensors ({sensors:?}); it has {earlier:?}"
    )]
    NoSensorInCommon {
        sensors: Vec<String>,
        earlier: Vec<String>,
    },
    #[error(
        "the earlier calibration holds no per-sensor rates in its training statistics \
         (calibrated before issue 11's second round, or with a conservative search)"
    )]
    NoSensorRates,
    #[error("the earlier calibration is unusable as a prior: {0}")]
    Unusable(String),
    #[error(
        "the earlier calibration has sensors excluded after training ({0:?}); lean on the calibration it was derived from"
    )]
    Excluded(Vec<String>),
}

/// What a calibration leaned on, per sensor in its order (stored in the
/// document, [`Calibration::own_prior`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OwnPriorUse {
    pub sensors: Vec<OwnPriorSensor>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OwnPriorSensor {
    pub name: String,
    /// Rotation change since the earlier calibration beyond the change
    /// common to all sensors, degrees; `None` when the earlier calibration
    /// did not have this sensor.
    pub rotation_change_deg: Option<f64>,
    /// Whether its gain terms leaned on the earlier correction (else they
    /// are eq. 8's).
    pub leaned: bool,
}

impl OwnPrior {
    /// Reads `earlier` for a session with `sensors` (names, in order).
    pub fn from_calibration(
        earlier: &Calibration,
        sensors: &[String],
    ) -> Result<OwnPrior, OwnPriorError> {
        if earlier.method != Method::Mocap {
            return Err(OwnPriorError::NotMocap(earlier.method.name()));
        }
        let excluded: Vec<String> = earlier
            .fusions
            .excluded
            .indices()
            .filter_map(|k| earlier.sensors.get(k).map(|s| s.name.clone()))
            .collect();
        if !excluded.is_empty() {
            return Err(OwnPriorError::Excluded(excluded));
        }
        let theta = corrections(&earlier.fusions).map_err(|e| match e {
            PriorError::NoSensorRates { .. } => OwnPriorError::NoSensorRates,
            e => OwnPriorError::Unusable(e.to_string()),
        })?;
        let found: Vec<Option<Earlier>> = sensors
            .iter()
            .map(|name| {
                let k = earlier.sensors.iter().position(|s| &s.name == name)?;
                Some(Earlier {
                    rotation: earlier.sensors[k].rotation(),
                    theta: PerAxis {
                        pitch: theta.pitch[k],
                        roll: theta.roll[k],
                    },
                })
            })
            .collect();
        if found.iter().all(Option::is_none) {
            return Err(OwnPriorError::NoSensorInCommon {
                sensors: sensors.to_vec(),
                earlier: earlier.sensors.iter().map(|s| s.name.clone()).collect(),
            });
        }
        Ok(OwnPrior {
            names: sensors.to_vec(),
            sensors: found,
        })
    }

    /// How many sensors it is for.
    pub fn sensors(&self) -> usize {
        self.sensors.len()
    }

    /// The gain prior for a fit whose rotations are `rotations` (this
    /// session's sensors, in order), and what each sensor leaned on.
    pub(super) fn lean(&self, rotations: &[Matrix3<f64>]) -> (PerAxis<AxisPrior>, OwnPriorUse) {
        // ΔR_k = R_new R_oldᵀ: the change in the trunk frame.
        let changes: Vec<Option<Matrix3<f64>>> = self
            .sensors
            .iter()
            .zip(rotations)
            .map(|(e, r)| e.as_ref().map(|e| r * e.rotation.transpose()))
            .collect();
        let known: Vec<&Matrix3<f64>> = changes.iter().flatten().collect();
        let common = (known.len() >= MEDOID_MIN_SENSORS).then(|| medoid(&known));
        let use_ = OwnPriorUse {
            sensors: self
                .names
                .iter()
                .zip(&changes)
                .map(|(name, d)| {
                    let change = d.map(|d| {
                        let beyond = match common {
                            Some(c) => d * c.transpose(),
                            None => d,
                        };
                        rotation_angle(&beyond).to_degrees().0
                    });
                    OwnPriorSensor {
                        name: name.clone(),
                        rotation_change_deg: change,
                        leaned: change.is_some_and(|c| c <= MOVED_SENSOR_DEG),
                    }
                })
                .collect(),
        };
        let prior = PerAxis {
            pitch: self.axis_prior(&use_, |t| t.pitch),
            roll: self.axis_prior(&use_, |t| t.roll),
        };
        (prior, use_)
    }

    fn axis_prior(
        &self,
        use_: &OwnPriorUse,
        axis: impl Fn(&PerAxis<[f64; 4]>) -> [f64; 4],
    ) -> AxisPrior {
        AxisPrior {
            calibrations: 1,
            sensor: self
                .sensors
                .iter()
                .zip(&use_.sensors)
                .map(|(e, u)| match e {
                    Some(e) if u.leaned => SitePrior::from_one(axis(&e.theta)),
                    _ => SitePrior::pinned_rigid(),
                })
                .collect(),
        }
    }
}

/// The change with the least summed angle to the others: with one module
/// moved among three or more, an unmoved one's.
fn medoid(changes: &[&Matrix3<f64>]) -> Matrix3<f64> {
    let cost = |a: &Matrix3<f64>| -> f64 {
        changes
            .iter()
            .map(|b| rotation_angle(&(a * b.transpose())).0)
            .sum()
    };
    **changes
        .iter()
        .min_by(|a, b| cost(a).total_cmp(&cost(b)))
        .expect("at least one change")
}
