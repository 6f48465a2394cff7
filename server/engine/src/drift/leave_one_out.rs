//! Step 2: each sensor against the fusion of the *other* sensors (eqs. 8–9,
//! refitted for that subset) in a still window, and its robust statistics
//! over many windows.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::error::DriftError;
use super::robust::median;
use super::still::StillWindow;
use crate::calibration::{Calibration, SensorCalibration};
use crate::fusion::{Fuser, FusionKind, StreamState};
use crate::inclination::{Inclination, pitch_of, roll_of, up_vector};
use crate::units::{Radians, wrap_degrees};

/// One sensor against the fusion of the others in one window.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct LeaveOneOut {
    /// Angle between the two up-directions, degrees (≥ 0).
    pub(super) angle_deg: f64,
    /// Sensor minus the others, wrapped, degrees.
    pub(super) pitch_diff_deg: f64,
    pub(super) roll_diff_deg: f64,
    /// The others' fused inclination.
    pub(super) fused: [f64; 2],
}

/// Robust statistics of one sensor's disagreement over a session.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DisagreementStats {
    pub median_deg: f64,
    /// Median absolute deviation from the median (unscaled), degrees.
    pub mad_deg: f64,
    pub median_pitch_diff_deg: f64,
    pub median_roll_diff_deg: f64,
}

/// One sensor's disagreement over a set of windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorDisagreement {
    pub name: String,
    /// Windows in which the sensor and at least one other were usable.
    pub windows: usize,
    /// `None` without windows.
    pub stats: Option<DisagreementStats>,
    /// The rotation since the baseline that this recording's windows imply,
    /// degrees: what the sequential test watches (set by `assess_drift`
    /// once the baseline exists; `None` otherwise).
    #[serde(default)]
    pub change_deg: Option<f64>,
}

/// The fusion the others' reference uses: eq. (8) with the optimal weights
/// refitted for the subset (the Fuser's table). Not the calibration's
/// default model on purpose: the gain model's free per-sensor coefficients
/// (often large and of opposite signs, e.g. −0.9 and +1.2) pass a migrated
/// sensor's error, amplified, into every other sensor's reference, so all
/// sensors appear to drift; simplex weights bound a sensor's influence on
/// the others' reference by its weight.
const REFERENCE_FUSION: FusionKind = FusionKind::Weighted;

/// The calibration compiled once, for leave-one-out fusion of window means.
pub(super) struct Loo {
    pub(super) fuser: Fuser,
    pub(super) kind: FusionKind,
    pub(super) rotations: Vec<Matrix3<f64>>,
    /// Each sensor's accelerometer offset (zero where none), subtracted
    /// before its rotation as the Fuser does.
    pub(super) biases: Vec<Vector3<f64>>,
    pub(super) names: Vec<String>,
    pub(super) active: Vec<bool>,
}

impl Loo {
    pub(super) fn new(cal: &Calibration) -> Result<Self, DriftError> {
        let fuser = cal.fuser()?;
        let active_mask = cal.fusions.active();
        Ok(Loo {
            kind: REFERENCE_FUSION,
            fuser,
            rotations: cal
                .sensors
                .iter()
                .map(SensorCalibration::rotation)
                .collect(),
            biases: cal.offsets(),
            names: cal.sensor_names(),
            active: (0..cal.sensors.len())
                .map(|k| active_mask.contains(k))
                .collect(),
        })
    }

    pub(super) fn check(&self, w: &StillWindow) -> Result<(), DriftError> {
        if w.sensors.len() != self.names.len() {
            return Err(DriftError::WindowSensorMismatch {
                expected: self.names.len(),
                got: w.sensors.len(),
            });
        }
        Ok(())
    }

    /// Sensor `k` against the default fusion of the window's other sensors
    /// (the Fuser's optimal weights for that subset). A fresh stream state
    /// per call: a still window has no rate, so the gain model uses its
    /// static terms. `None` if `k` or every other sensor is unusable.
    pub(super) fn one(&self, w: &StillWindow, k: usize) -> Option<LeaveOneOut> {
        let own = w.mean(k)?;
        let readings: Vec<Vector3<f64>> = (0..self.names.len())
            .map(|j| {
                if j == k {
                    Vector3::repeat(f64::NAN)
                } else {
                    w.mean(j).unwrap_or_else(|| Vector3::repeat(f64::NAN))
                }
            })
            .collect();
        let f = self
            .fuser
            .fuse(w.start_t, &readings, &mut StreamState::default());
        let fused = f.estimate(self.kind)?;
        let v = self.rotations[k] * (own - self.biases[k]);
        if v.norm().is_nan() || v.norm() <= 1e-9 {
            return None;
        }
        // Eqs. (6)–(7) on the rotated mean, as the Fuser computes them.
        let (p, r) = (pitch_of(&v).to_degrees(), roll_of(&v).to_degrees());
        let u = up_vector(Inclination::from_trunk_angles(fused)).0;
        Some(LeaveOneOut {
            angle_deg: angle_between(&v, &u).to_degrees().0,
            pitch_diff_deg: wrap_degrees(p - fused.pitch.0),
            roll_diff_deg: wrap_degrees(r - fused.roll.0),
            fused: [fused.pitch.0, fused.roll.0],
        })
    }
}

/// The angle between two vectors, robust at 0 and π (atan2 of the cross
/// and dot products).
pub(super) fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Radians {
    Radians(a.cross(b).norm().atan2(a.dot(b)))
}

/// Every window × sensor leave-one-out comparison (`[window][sensor]`).
/// Sensors excluded from the calibration's fusion are still compared with
/// the others (that is how one sees whether an excluded module moved back).
pub(super) fn leave_one_out_samples(
    cal: &Calibration,
    windows: &[StillWindow],
) -> Result<Vec<Vec<Option<LeaveOneOut>>>, DriftError> {
    let loo = Loo::new(cal)?;
    windows
        .iter()
        .map(|w| {
            loo.check(w)?;
            Ok((0..loo.names.len()).map(|k| loo.one(w, k)).collect())
        })
        .collect()
}

fn summarise(name: &str, samples: impl Iterator<Item = LeaveOneOut>) -> SensorDisagreement {
    let s: Vec<LeaveOneOut> = samples.collect();
    let pick = |f: fn(&LeaveOneOut) -> f64| s.iter().map(f).collect::<Vec<f64>>();
    let stats = median(&mut pick(|x| x.angle_deg)).map(|med| {
        let mut dev: Vec<f64> = s.iter().map(|x| (x.angle_deg - med).abs()).collect();
        DisagreementStats {
            median_deg: med,
            mad_deg: median(&mut dev).unwrap_or(0.0),
            median_pitch_diff_deg: median(&mut pick(|x| x.pitch_diff_deg)).unwrap_or(0.0),
            median_roll_diff_deg: median(&mut pick(|x| x.roll_diff_deg)).unwrap_or(0.0),
        }
    });
    SensorDisagreement {
        name: name.to_string(),
        windows: s.len(),
        stats,
        change_deg: None,
    }
}

/// Each sensor's [`summarise`]d comparisons, in the calibration's order.
pub(super) fn per_sensor(
    cal: &Calibration,
    samples: &[Vec<Option<LeaveOneOut>>],
) -> Vec<SensorDisagreement> {
    cal.sensors
        .iter()
        .enumerate()
        .map(|(k, s)| summarise(&s.name, samples.iter().filter_map(|w| w[k])))
        .collect()
}

/// Per sensor (calibration order): how far its inclination is from the
/// leave-one-out fusion of the others over `windows` (typically one
/// session's), as robust statistics.
pub fn leave_one_out_disagreement(
    cal: &Calibration,
    windows: &[StillWindow],
) -> Result<Vec<SensorDisagreement>, DriftError> {
    let samples = leave_one_out_samples(cal, windows)?;
    Ok(per_sensor(cal, &samples))
}
