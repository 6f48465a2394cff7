//! Scoring a calibration against reference data, through the same run-time
//! fusion a stream uses.

use std::collections::BTreeMap;

use super::document::{Calibration, Evaluation, SensorMetrics};
use super::error::CalibrationError;
use super::selection::{Selection, check_trials};
use crate::fusion::{Fuser, FusionKind, StreamState};
use crate::metrics::{AxisMetrics, Metric, MetricAccumulator};
use crate::session::{Session, TrialSet};

/// Step 3: training metrics through the same run-time path as any evaluation.
pub(super) fn score_training(
    cal: &mut Calibration,
    session: &Session,
    sel: &Selection,
) -> Result<(), CalibrationError> {
    let fuser = cal.fuser()?;
    let include: Vec<bool> = sel.training.iter().map(Option::is_some).collect();
    cal.training_metrics = score(cal, &fuser, session, &sel.frames, &include)
        .ok_or_else(|| CalibrationError::NoTrainingRows("no scored training rows".into()))?;
    Ok(())
}

/// Streams `frames` through the fuser (keeping history) and scores the rows
/// where `include` is true.
fn score(
    cal: &Calibration,
    fuser: &Fuser,
    session: &Session,
    frames: &[usize],
    include: &[bool],
) -> Option<Evaluation> {
    let n = session.sensor_count();
    let mut fused: BTreeMap<FusionKind, [MetricAccumulator; 2]> = FusionKind::ALL
        .into_iter()
        .filter(|&k| fuser.has(k))
        .map(|k| (k, Default::default()))
        .collect();
    let mut per_sensor = vec![[MetricAccumulator::default(); 2]; n];
    let mut state = StreamState::default();
    let mut samples = 0;
    let mut no_estimate = 0;
    for (&i, &inc) in frames.iter().zip(include) {
        let f = fuser.fuse(session.t(i), session.frame_readings(i), &mut state);
        if !inc {
            continue;
        }
        let refs = [session.ref_pitch(i), session.ref_roll(i)];
        if refs.iter().all(Option::is_none) {
            continue;
        }
        samples += 1;
        if f.estimate(fuser.default_kind()).is_none() {
            no_estimate += 1;
        }
        for (axis, r) in refs.iter().enumerate() {
            let Some(r) = *r else { continue };
            for (kind, acc) in fused.iter_mut() {
                if let Some(e) = f.estimate(*kind) {
                    let v = if axis == 0 { e.pitch.0 } else { e.roll.0 };
                    acc[axis].push(v, r);
                }
            }
            for (k, acc) in per_sensor.iter_mut().enumerate() {
                if f.used.contains(k) {
                    acc[axis].push(f.sensor_angles[k][axis], r);
                }
            }
        }
    }
    if samples == 0 {
        return None;
    }
    let nan = Metric {
        rmse_deg: f64::NAN,
        r: f64::NAN,
    };
    let pair = |a: &[MetricAccumulator; 2]| AxisMetrics {
        pitch: a[0].finish().unwrap_or(nan),
        roll: a[1].finish().unwrap_or(nan),
    };
    Some(Evaluation {
        samples,
        default_fusion: fuser.default_kind(),
        fusion: fused.iter().map(|(k, a)| (*k, pair(a))).collect(),
        sensors: cal
            .sensors
            .iter()
            .zip(&per_sensor)
            .map(|(s, a)| {
                let m = pair(a);
                SensorMetrics {
                    name: s.name.clone(),
                    pitch: m.pitch,
                    roll: m.roll,
                }
            })
            .collect(),
        no_estimate,
    })
}

/// Scores a calibration on a session's trials (default: the second half of
/// its trials, the paper's test split).
pub fn evaluate(
    cal: &Calibration,
    session: &Session,
    trials: Option<&TrialSet>,
) -> Result<Evaluation, CalibrationError> {
    if session.sensors() != cal.sensor_names().as_slice() {
        return Err(CalibrationError::SensorMismatch {
            session: session.sensors().to_vec(),
            calibration: cal.sensor_names(),
        });
    }
    let trials = match trials {
        Some(t) => t.clone(),
        None => TrialSet::second_half(&session.trials()),
    };
    check_trials(session, &trials)?;
    let fuser = cal.fuser()?;
    let frames: Vec<usize> = (0..session.len())
        .filter(|&i| trials.contains(session.trial(i)))
        .collect();
    let include = vec![true; frames.len()];
    score(cal, &fuser, session, &frames, &include).ok_or_else(|| {
        CalibrationError::NoEvaluationRows(format!(
            "trials {{{trials}}} have no rows with a reference"
        ))
    })
}
