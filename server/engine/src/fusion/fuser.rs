//! Run-time fusion: a calibration compiled into a [`Fuser`] that holds the
//! optimal parameters of every sensor subset and fuses one frame at a time.

use std::collections::HashMap;
use std::ops::Deref;
use std::sync::{Arc, Mutex};

use nalgebra::{Matrix3, Vector3};

use super::angles::{UsableRange, sensor_angles_into};
use super::gain::GainAxis;
use super::prefilter::PreFilter;
use super::set::FusionSet;
use super::simplex::fit_weights;
use super::stream::StreamState;
use super::townsend::{townsend_sigma_for, townsend_weights};
use super::types::{Axis, FusionError, FusionKind, MAX_SENSORS, SensorMask};
use crate::units::TrunkAngles;

/// Up to this many sensors, the optimal fusion for every subset is
/// precomputed when a [`Fuser`] is built (1023 subsets); above it, subsets are
/// solved on first use and cached.
const SUBSET_TABLE_MAX_SENSORS: usize = 10;

/// Fusion parameters for one sensor subset, all three models, both axes.
#[derive(Clone, Debug)]
struct SubsetParams {
    weighted: [[f64; MAX_SENSORS]; 2],
    townsend: [[f64; MAX_SENSORS]; 2],
    gain: Option<[GainRow; 2]>,
}

#[derive(Clone, Copy, Debug)]
struct GainRow {
    intercept: f64,
    sensor: [f64; MAX_SENSORS],
    cross: [f64; MAX_SENSORS],
    rate: f64,
    /// Coefficients on each sensor's own rate; `None` without those terms
    /// (the fusion then never reads them: old documents fuse bit for bit).
    sensor_rate: Option<[f64; MAX_SENSORS]>,
}

fn to_array(v: &[f64]) -> [f64; MAX_SENSORS] {
    let mut a = [0.0; MAX_SENSORS];
    a[..v.len()].copy_from_slice(v);
    a
}

fn gain_row(g: &GainAxis) -> GainRow {
    GainRow {
        intercept: g.intercept_deg,
        sensor: to_array(&g.sensor),
        cross: to_array(&g.cross),
        rate: g.rate_s,
        sensor_rate: (!g.sensor_rate_s.is_empty()).then(|| to_array(&g.sensor_rate_s)),
    }
}

impl FusionSet {
    /// Optimal parameters of every model for the sensors in `mask` (less the
    /// excluded ones): refitted on the training statistics, not merely
    /// renormalised.
    fn subset_params(&self, mask: SensorMask) -> Result<SubsetParams, FusionError> {
        let layout = self.layout()?;
        let n = self.sensors;
        let mask = SensorMask(mask.0 & self.active().0);
        if mask.is_empty() {
            return Err(FusionError::Inconsistent(
                "no active sensor in the subset".into(),
            ));
        }
        if mask == SensorMask::all(n) {
            return self.full_params();
        }
        let present: Vec<usize> = mask.indices().filter(|&k| k < n).collect();
        let mut weighted = [[0.0; MAX_SENSORS]; 2];
        let mut townsend = [[0.0; MAX_SENSORS]; 2];
        let mut gain_rows = [None, None];
        for axis in Axis::BOTH {
            let w = fit_weights(&self.stats, layout, axis, mask)?;
            let eff = townsend_weights(&townsend_sigma_for(w.as_slice()))
                .ok_or_else(|| FusionError::Inconsistent("townsend weights".into()))?;
            for (a, &k) in present.iter().enumerate() {
                weighted[axis as usize][k] = w[a];
                townsend[axis as usize][k] = eff[a];
            }
            if let Some(fitted) = self.refit_gain(axis, mask, &w)? {
                gain_rows[axis as usize] = Some(gain_row(&fitted));
            }
        }
        Ok(SubsetParams {
            weighted,
            townsend,
            gain: match gain_rows {
                [Some(p), Some(r)] => Some([p, r]),
                _ => None,
            },
        })
    }

    /// The stored full-set parameters, used verbatim.
    fn full_params(&self) -> Result<SubsetParams, FusionError> {
        let n = self.sensors;
        let check = |v: &[f64], what: &str| {
            if v.len() == n && v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(FusionError::Inconsistent(format!(
                    "{what} must have {n} finite values"
                )))
            }
        };
        let mut weighted = [[0.0; MAX_SENSORS]; 2];
        let mut townsend = [[0.0; MAX_SENSORS]; 2];
        for axis in Axis::BOTH {
            let w = self.weighted.get(axis);
            check(w, "weighted weights")?;
            let sum: f64 = w.iter().sum();
            if sum.is_nan() || sum <= 0.0 || w.iter().any(|&x| x < 0.0) {
                return Err(FusionError::Inconsistent(
                    "weights must be ≥ 0 with a positive sum".into(),
                ));
            }
            weighted[axis as usize] = to_array(&w.iter().map(|x| x / sum).collect::<Vec<_>>());
            let s = self.townsend.get(axis);
            check(s, "townsend sigma")?;
            if s.iter().any(|x| x.abs() > 1.0) {
                return Err(FusionError::Inconsistent(
                    "townsend sigma must lie in [-1, 1]".into(),
                ));
            }
            let eff = townsend_weights(s).ok_or_else(|| {
                FusionError::Inconsistent("townsend sigma has two or more zeros".into())
            })?;
            townsend[axis as usize] = to_array(&eff);
        }
        let gain = match &self.gain {
            Some(g) => {
                for axis in Axis::BOTH {
                    let ga = g.get(axis);
                    check(&ga.sensor, "gain sensor coefficients")?;
                    check(&ga.cross, "gain cross coefficients")?;
                    if !ga.sensor_rate_s.is_empty() {
                        check(&ga.sensor_rate_s, "gain sensor rate coefficients")?;
                    }
                }
                Some([gain_row(&g.pitch), gain_row(&g.roll)])
            }
            None => None,
        };
        Ok(SubsetParams {
            weighted,
            townsend,
            gain,
        })
    }
}

/// One frame's features exactly as run-time fusion computes them, shared by
/// [`Fuser::fuse`] and the training of a calibration so that both see the
/// same numbers: the pre-filter (if any) on the raw readings, eqs. (5)–(7)
/// into `angles` (all zeros on entry), then the smoothed rate. Excluded
/// sensors are read (the stream sends every sensor) but never used, not even
/// for the rate. Returns the sensors used and the rate (pitch, roll).
#[allow(clippy::too_many_arguments)]
pub(crate) fn frame_features(
    rotations: &[Matrix3<f64>],
    biases: Option<&[Vector3<f64>]>,
    usable: UsableRange,
    prefilter: Option<PreFilter>,
    excluded: SensorMask,
    state: &mut StreamState,
    t: f64,
    readings: &[Vector3<f64>],
    angles: &mut [[f64; 2]; MAX_SENSORS],
) -> (SensorMask, [f64; 2]) {
    // Each initialised only when used: the path without an offset or a
    // filter stays as fast as it was.
    let mut corrected;
    let readings = match biases {
        Some(b) => {
            corrected = [Vector3::zeros(); MAX_SENSORS];
            for ((c, a), b) in corrected.iter_mut().zip(readings).zip(b) {
                *c = a - b;
            }
            &corrected[..readings.len().min(MAX_SENSORS)]
        }
        None => readings,
    };
    let mut filtered;
    let readings = match prefilter {
        Some(f) => {
            filtered = [Vector3::zeros(); MAX_SENSORS];
            state.prefilter(t, f, usable, readings, &mut filtered);
            &filtered[..readings.len().min(MAX_SENSORS)]
        }
        None => readings,
    };
    let mask = sensor_angles_into(rotations, usable, readings, angles);
    let mask = SensorMask(mask.0 & !excluded.0);
    let rate = state.update(t, mask, angles);
    (mask, rate)
}

/// The fused estimate of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusedFrame {
    /// The sensors that contributed.
    pub used: SensorMask,
    /// Per model (indexed by [`FusionKind`]); `None` = no estimate (no usable
    /// sensor, or the model is not part of this calibration).
    estimates: [Option<TrunkAngles>; 3],
    /// Each usable sensor's own (pitch, roll) after its rotation, degrees.
    pub sensor_angles: [[f64; 2]; MAX_SENSORS],
}

impl FusedFrame {
    /// No sensor, no estimate.
    const NONE: FusedFrame = FusedFrame {
        used: SensorMask(0),
        estimates: [None; 3],
        sensor_angles: [[0.0; 2]; MAX_SENSORS],
    };

    pub fn estimate(&self, kind: FusionKind) -> Option<TrunkAngles> {
        self.estimates[kind.index()]
    }
}

/// A calibration compiled for run-time fusion: rotations, and the optimal
/// fusion of every sensor subset.
#[derive(Debug)]
pub struct Fuser {
    n: usize,
    rotations: Vec<Matrix3<f64>>,
    /// Per sensor, the offset subtracted from its reading first (sensor
    /// frame, g); `None`: readings used as they come.
    biases: Option<Vec<Vector3<f64>>>,
    usable: UsableRange,
    default: FusionKind,
    /// Every subset's parameters by mask (up to [`SUBSET_TABLE_MAX_SENSORS`];
    /// index 0, no sensor, is `None`).
    table: Vec<Option<SubsetParams>>,
    lazy: Mutex<HashMap<u16, Arc<SubsetParams>>>,
    fusions: FusionSet,
}

/// One subset's parameters: borrowed from the table, or shared out of the
/// lazily filled cache.
enum ParamsRef<'a> {
    Table(&'a SubsetParams),
    Cached(Arc<SubsetParams>),
}

impl Deref for ParamsRef<'_> {
    type Target = SubsetParams;

    fn deref(&self) -> &SubsetParams {
        match self {
            ParamsRef::Table(p) => p,
            ParamsRef::Cached(p) => p,
        }
    }
}

impl Fuser {
    pub(crate) fn new(
        rotations: Vec<Matrix3<f64>>,
        biases: Option<Vec<Vector3<f64>>>,
        fusions: FusionSet,
        usable: UsableRange,
    ) -> Result<Fuser, FusionError> {
        let n = rotations.len();
        if n == 0 || n > MAX_SENSORS {
            return Err(FusionError::TooManySensors(n));
        }
        if fusions.sensors != n {
            return Err(FusionError::Inconsistent(format!(
                "{} rotations but fusions for {} sensors",
                n, fusions.sensors
            )));
        }
        if let Some(b) = &biases {
            if b.len() != n {
                return Err(FusionError::Inconsistent(format!(
                    "{n} rotations but {} offsets",
                    b.len()
                )));
            }
        }
        let mut table = Vec::new();
        let active = fusions.active();
        if n <= SUBSET_TABLE_MAX_SENSORS {
            table.push(None);
            for m in 1..(1u32 << n) {
                // A subset of excluded sensors only has no estimate.
                let params = if m as u16 & active.0 == 0 {
                    None
                } else {
                    Some(fusions.subset_params(SensorMask(m as u16))?)
                };
                table.push(params);
            }
        } else {
            table.push(None);
            // The active set is always ready; other subsets are solved on use.
            let mut lazy = HashMap::new();
            if active.is_empty() {
                return Err(FusionError::Inconsistent("every sensor is excluded".into()));
            }
            lazy.insert(active.0, Arc::new(fusions.subset_params(active)?));
            return Ok(Fuser {
                n,
                rotations,
                biases,
                usable,
                default: fusions.default,
                table,
                lazy: Mutex::new(lazy),
                fusions,
            });
        }
        Ok(Fuser {
            n,
            rotations,
            biases,
            usable,
            default: fusions.default,
            table,
            lazy: Mutex::new(HashMap::new()),
            fusions,
        })
    }

    pub fn default_kind(&self) -> FusionKind {
        self.default
    }

    pub fn has(&self, kind: FusionKind) -> bool {
        kind != FusionKind::Gain || self.fusions.gain.is_some()
    }

    fn params(&self, mask: SensorMask) -> Option<ParamsRef<'_>> {
        if let Some(Some(p)) = self.table.get(mask.0 as usize) {
            return Some(ParamsRef::Table(p));
        }
        let mut lazy = self.lazy.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = lazy.get(&mask.0) {
            return Some(ParamsRef::Cached(p.clone()));
        }
        let p = Arc::new(self.fusions.subset_params(mask).ok()?);
        lazy.insert(mask.0, p.clone());
        Some(ParamsRef::Cached(p))
    }

    /// Fuses one frame. `state` carries the stream's history (rates); use a
    /// fresh [`StreamState`] per stream. A frame whose reading count differs
    /// from the calibration's sensor count gets no estimate.
    pub fn fuse(&self, t: f64, readings: &[Vector3<f64>], state: &mut StreamState) -> FusedFrame {
        // Built in place (the frame is a few hundred bytes) and filled in.
        let mut out = FusedFrame::NONE;
        if readings.len() != self.n {
            return out;
        }
        let (mask, rate) = frame_features(
            &self.rotations,
            self.biases.as_deref(),
            self.usable,
            self.fusions.prefilter,
            self.fusions.excluded,
            state,
            t,
            readings,
            &mut out.sensor_angles,
        );
        let angles = &out.sensor_angles;
        if mask.is_empty() {
            return out;
        }
        let Some(p) = self.params(mask) else {
            return FusedFrame::NONE;
        };
        // Eqs. (8)–(9) and the gain model, pitch and roll side by side (the
        // two lanes of a register); each sum in sensor order.
        let angles = &angles[..self.n];
        let (mut weighted, mut townsend) = ([0.0f64; 2], [0.0f64; 2]);
        for (k, a) in angles.iter().enumerate() {
            for c in 0..2 {
                weighted[c] += p.weighted[c][k] * a[c];
                townsend[c] += p.townsend[c][k] * a[c];
            }
        }
        let mut gain = [0.0f64; 2];
        if let Some(g) = &p.gain {
            gain = [0, 1].map(|c| g[c].intercept + g[c].rate * rate[c]);
            for (k, a) in angles.iter().enumerate() {
                for c in 0..2 {
                    gain[c] += g[c].sensor[k] * a[c] + g[c].cross[k] * a[1 - c];
                }
            }
            if g.iter().any(|row| row.sensor_rate.is_some()) {
                let rates = state.sensor_rates(mask);
                for (c, row) in g.iter().enumerate() {
                    if let Some(coef) = &row.sensor_rate {
                        for (k, r) in rates[..self.n].iter().enumerate() {
                            gain[c] += coef[k] * r[c];
                        }
                    }
                }
            }
        }
        let est = [weighted, townsend, gain];
        let angle = |e: [f64; 2]| Some(TrunkAngles::new(e[0], e[1]));
        out.used = mask;
        out.estimates = [
            angle(est[0]),
            angle(est[1]),
            if p.gain.is_some() {
                angle(est[2])
            } else {
                None
            },
        ];
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::cross_validation::fit_fusions;
    use crate::fusion::set::FoldBy;
    use crate::fusion::stats::Layout;
    use crate::fusion::test_support::synthetic;
    use approx::assert_relative_eq;

    fn identity_fuser(fusions: FusionSet) -> Fuser {
        let n = fusions.sensors;
        Fuser::new(
            vec![Matrix3::identity(); n],
            None,
            fusions,
            UsableRange::default(),
        )
        .unwrap()
    }

    fn reading(p: f64, r: f64) -> Vector3<f64> {
        crate::inclination::up_vector_deg(crate::units::Degrees(p), crate::units::Degrees(r)).0
    }

    #[test]
    fn identical_sensors_fuse_to_that_sensor() {
        let fusions = fit_fusions(&synthetic(4, &[1.0; 4], 3, 3), FoldBy::Trial).unwrap();
        let fuser = identity_fuser(fusions);
        let mut state = StreamState::default();
        for (i, &(p, r)) in [(10.0, -5.0), (30.0, 2.0), (-20.0, 15.0)]
            .iter()
            .enumerate()
        {
            let f = fuser.fuse(i as f64 * 0.01, &[reading(p, r); 4], &mut state);
            for kind in [FusionKind::Weighted, FusionKind::Townsend] {
                let e = f.estimate(kind).unwrap();
                assert_relative_eq!(e.pitch.0, p, epsilon = 1e-9);
                assert_relative_eq!(e.roll.0, r, epsilon = 1e-9);
            }
        }
    }

    #[test]
    fn dropout_uses_the_subset_optimum_and_no_sensor_means_no_estimate() {
        let fusions = fit_fusions(&synthetic(3, &[0.8, 0.9, 1.0], 4, 4), FoldBy::Trial).unwrap();
        let stats = fusions.stats.clone();
        let fuser = identity_fuser(fusions);
        let mut state = StreamState::default();
        let nan = Vector3::new(f64::NAN, f64::NAN, f64::NAN);
        let readings = vec![reading(20.0, 0.0), nan, reading(25.0, 1.0)];
        let f = fuser.fuse(0.0, &readings, &mut state);
        assert_eq!(f.used, SensorMask(0b101));
        // The weights used are the simplex optimum of sensors {0, 2}.
        let layout = Layout::of(3, stats.dim).unwrap();
        let w = fit_weights(&stats, layout, Axis::Pitch, SensorMask(0b101)).unwrap();
        let expected = w[0] * f.sensor_angles[0][0] + w[1] * f.sensor_angles[2][0];
        assert_relative_eq!(
            f.estimate(FusionKind::Weighted).unwrap().pitch.0,
            expected,
            epsilon = 1e-12
        );
        assert!((w.sum() - 1.0).abs() < 1e-12);
        // Zero vector, far from 1 g, NaN: no usable sensor, no estimate.
        let bad = vec![Vector3::zeros(), Vector3::new(0.0, 0.0, 3.0), nan];
        let f = fuser.fuse(0.01, &bad, &mut state);
        assert!(f.used.is_empty());
        for kind in FusionKind::ALL {
            assert!(f.estimate(kind).is_none());
        }
        // The wrong number of readings: no estimate either.
        assert!(
            fuser
                .fuse(0.02, &readings[..2], &mut state)
                .estimate(FusionKind::Weighted)
                .is_none()
        );
    }

    #[test]
    fn renormalised_subset_weights_sum_to_one() {
        let fusions =
            fit_fusions(&synthetic(4, &[0.8, 0.9, 1.0, 1.1], 3, 5), FoldBy::Trial).unwrap();
        for m in 1u16..16 {
            let p = fusions.subset_params(SensorMask(m)).unwrap();
            for axis in 0..2 {
                let s: f64 = p.weighted[axis].iter().sum();
                assert!((s - 1.0).abs() < 1e-12);
                for k in 0..4 {
                    if m & (1 << k) == 0 {
                        assert_eq!(p.weighted[axis][k], 0.0);
                    }
                }
            }
        }
    }
}
