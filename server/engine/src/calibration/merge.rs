//! A calibration whose rotations come from two documents: the moved
//! sensors' from a fresh fit, the rest and the fusion from the base.

use super::calibrate::{rotation_warnings, training_info};
use super::document::{
    Calibration, ENGINE_VERSION, Evaluation, FORMAT, RotationOrigin, RotationSources,
    SensorCalibration, SensorRotationSource,
};
use super::error::CalibrationError;
use super::evaluate::score_training;
use super::options::CalibrationOptions;
use super::selection::select_training;
use crate::fusion::SensorMask;
use crate::session::Session;

/// Why two calibrations cannot be merged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MergeError {
    #[error("name at least one sensor whose rotation to take from the candidate")]
    NoSensors,
    #[error("sensor {0:?} is not in the calibrations")]
    UnknownSensor(String),
    #[error("sensor {0:?} is named twice")]
    DuplicateSensor(String),
    #[error("the calibrations have different sensors: {base:?} and {candidate:?}")]
    SensorSetsDiffer {
        base: Vec<String>,
        candidate: Vec<String>,
    },
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
}

/// Checks a merge of `candidate`'s rotations for `sensors` into `base`
/// without fitting: both documents have the same sensors in the same order,
/// and `sensors` names each at most once. Returns the mask of the sensors
/// taken from the candidate.
pub fn check_rotation_merge(
    base: &Calibration,
    candidate: &Calibration,
    sensors: &[String],
) -> Result<SensorMask, MergeError> {
    let names = base.sensor_names();
    if candidate.sensor_names() != names {
        return Err(MergeError::SensorSetsDiffer {
            base: names,
            candidate: candidate.sensor_names(),
        });
    }
    if sensors.is_empty() {
        return Err(MergeError::NoSensors);
    }
    let mut take = 0u16;
    for s in sensors {
        let k = names
            .iter()
            .position(|n| n == s)
            .ok_or_else(|| MergeError::UnknownSensor(s.clone()))?;
        if take & (1 << k) != 0 {
            return Err(MergeError::DuplicateSensor(s.clone()));
        }
        take |= 1 << k;
    }
    Ok(SensorMask(take))
}

/// When only some modules moved (issue 6, "prefer keeping the rest of the
/// active calibration"): a calibration whose rotations for `sensors` are the
/// `candidate`'s (a fresh fit, e.g. a home goniometer session) and whose
/// other rotations and fusion models are exactly `base`'s (usually the
/// active version, fitted on better reference data).
///
/// Why the base's fusion is kept, not refitted on the candidate's session: a
/// moved sensor's new rotation maps its readings back to the trunk frame, so
/// its angles are again those the base's fusion was fitted on; refitting the
/// fusion on a home goniometer session would instead spread that session's
/// operator error (often several degrees, carried by its offset and gain
/// terms) to every sensor. The moved sensor's rotation carries the
/// candidate's error, diluted by its weight. Sensors `base` excluded from
/// its fusion and not taken from the candidate stay excluded; a taken one
/// is included again, the fusion refitted on the base's training statistics
/// (`FusionSet::with_excluded`). Training metrics are scored on the rows
/// `opts` selects from `session` (the candidate's training session). The
/// document records where each rotation came from
/// ([`Calibration::rotations_from`]). Deterministic: no randomness, no clock.
pub fn merge_rotations(
    base: &Calibration,
    candidate: &Calibration,
    sensors: &[String],
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<Calibration, MergeError> {
    let take = check_rotation_merge(base, candidate, sensors)?;
    let names = base.sensor_names();
    if session.sensors() != names.as_slice() {
        return Err(CalibrationError::SensorMismatch {
            session: session.sensors().to_vec(),
            calibration: names,
        }
        .into());
    }
    let sel = select_training(session, opts)?;
    let merged: Vec<SensorCalibration> = (0..names.len())
        .map(|k| {
            if take.contains(k) {
                candidate.sensors[k].clone()
            } else {
                base.sensors[k].clone()
            }
        })
        .collect();
    let still_excluded = SensorMask(base.fusions.excluded.0 & !take.0);
    let fusions = if still_excluded == base.fusions.excluded {
        base.fusions.clone()
    } else {
        base.fusions
            .with_excluded(still_excluded)
            .map_err(CalibrationError::from)?
    };
    let pick =
        |mask: SensorMask| -> Vec<String> { mask.indices().map(|k| names[k].clone()).collect() };
    let mut warnings = rotation_warnings(&merged);
    warnings.push(format!(
        "rotations of {} taken from the calibration of {}; the other rotations and the fusion kept from the calibration of {}",
        pick(take).join(", "),
        candidate.created_at,
        base.created_at
    ));
    if !still_excluded.is_empty() {
        warnings.push(format!(
            "{} stay excluded from the fusion, as in the calibration of {}",
            pick(still_excluded).join(", "),
            base.created_at
        ));
    }
    let mut cal = Calibration {
        format: FORMAT.into(),
        engine_version: ENGINE_VERSION.into(),
        created_at: opts.created_at.clone(),
        method: opts.method,
        solver: base.solver.clone(),
        training: training_info(opts, &sel, 0),
        sensors: merged,
        fusions,
        usable: opts.usable,
        training_metrics: Evaluation::empty(),
        warnings,
        reweighted: None,
        own_prior: None,
        // Each sensor keeps its own offset (`bias_g`) with its rotation.
        bias: None,
        rotations_from: Some(RotationSources {
            sensors: names
                .iter()
                .enumerate()
                .map(|(k, n)| SensorRotationSource {
                    name: n.clone(),
                    from: if take.contains(k) {
                        RotationOrigin::Candidate
                    } else {
                        RotationOrigin::Base
                    },
                })
                .collect(),
            base_created_at: base.created_at.clone(),
            base_solver: base.solver.clone(),
            candidate_created_at: candidate.created_at.clone(),
            candidate_solver: candidate.solver.clone(),
            still_excluded: pick(still_excluded),
        }),
    };
    score_training(&mut cal, session, &sel)?;
    cal.training.rows = cal.training_metrics.samples;
    Ok(cal)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    use crate::calibration::calibrate::calibrate;
    use crate::calibration::evaluate::evaluate;
    use crate::calibration::options::Method;
    use crate::session::TrialSet;
    use crate::simulate::{SimConfig, simulate};

    /// `session` with every reference shifted by an operator bias, degrees.
    fn biased(session: &Session, pitch: f64, roll: f64) -> Session {
        let frames = (0..session.len())
            .map(|i| {
                let mut f = session.raw_frame(i);
                f.ref_pitch = f.ref_pitch.map(|p| p + pitch);
                f.ref_roll = f.ref_roll.map(|r| r + roll);
                f
            })
            .collect();
        Session::new(session.sensors().to_vec(), frames).unwrap()
    }

    fn rotation_error_deg(s: &SensorCalibration, truth: &[[f64; 3]; 3]) -> f64 {
        let a = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| s.matrix[i][j]));
        let b = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| truth[i][j]));
        crate::rotation::geodesic_angle(&a, &b).to_degrees().0
    }

    /// Issue 6, "when only some sensors moved, prefer keeping the rest":
    /// s5 jumps 12° on day 45; on day 60 a home goniometer session whose
    /// operator leans every reference by (+4°, −3°) (on top of the
    /// simulator's per-hold error) is fitted. Taking only s5's rotation from
    /// that fit and keeping the lab's for the rest beats the stale lab
    /// calibration on a day-90 mocap session, and the stable sensors keep
    /// rotations closer to the truth than the biased fit's.
    #[test]
    fn merge_rotations_takes_only_the_moved_sensor() {
        use crate::simulate::longterm::{LongTermConfig, LongTermSim};
        let lt = LongTermConfig::default();
        let jump = lt.migrations[1];
        let sim = LongTermSim::new(LongTermConfig {
            migrations: vec![jump],
            ..lt
        })
        .unwrap();
        let active = calibrate(
            &sim.initial_session().unwrap(),
            &CalibrationOptions::default(),
        )
        .unwrap();
        let gonio = biased(&sim.goniometer_session(60).unwrap(), 4.0, -3.0);
        let gopts = CalibrationOptions {
            method: Method::Goniometer,
            created_at: "day 60".into(),
            ..CalibrationOptions::default()
        };
        let candidate = calibrate(&gonio, &gopts).unwrap();
        let moved = vec![sim.body.sensors[jump.sensor].name.clone()];
        let merged = merge_rotations(&active, &candidate, &moved, &gonio, &gopts).unwrap();

        let truth = sim.truth(90);
        for (k, s) in merged.sensors.iter().enumerate() {
            if k == jump.sensor {
                assert_eq!(s, &candidate.sensors[k]);
            } else {
                assert_eq!(
                    s, &active.sensors[k],
                    "stable rotations are the active's exactly"
                );
                let (m, c) = (
                    rotation_error_deg(s, &truth.rotations[k]),
                    rotation_error_deg(&candidate.sensors[k], &truth.rotations[k]),
                );
                assert!(
                    m <= c,
                    "{}: kept {m:.2}° vs candidate {c:.2}° from the truth",
                    s.name
                );
            }
        }
        let from = merged.rotations_from.as_ref().unwrap();
        assert_eq!(from.sensors.len(), 6);
        for (k, f) in from.sensors.iter().enumerate() {
            assert_eq!(f.name, merged.sensors[k].name);
            let want = if k == jump.sensor {
                RotationOrigin::Candidate
            } else {
                RotationOrigin::Base
            };
            assert_eq!(f.from, want);
        }
        assert_eq!(from.candidate_created_at, "day 60");
        assert_eq!(merged.method, Method::Goniometer);
        for w in [
            &merged.fusions.weighted.pitch,
            &merged.fusions.weighted.roll,
        ] {
            assert!(w.iter().all(|&v| v >= 0.0), "{w:?}");
            approx::assert_abs_diff_eq!(w.iter().sum::<f64>(), 1.0, epsilon = 1e-9);
        }

        let late = sim.mocap_session(90).unwrap();
        let all = TrialSet::new(late.trials());
        let rmse = |c: &Calibration| {
            let e = evaluate(c, &late, Some(&all)).unwrap();
            let m = e.fusion[&e.default_fusion];
            (m.pitch.rmse_deg + m.roll.rmse_deg) / 2.0
        };
        let (stale, cand, fixed) = (rmse(&active), rmse(&candidate), rmse(&merged));
        eprintln!("day 90: stale {stale:.2}°, candidate {cand:.2}°, merged {fixed:.2}°");
        assert_eq!(merged.fusions, active.fusions, "the base's fusion is kept");
        assert!(fixed < stale, "merged {fixed:.2}° vs stale {stale:.2}°");

        // Deterministic, and it survives the JSON round trip.
        let again = merge_rotations(&active, &candidate, &moved, &gonio, &gopts).unwrap();
        assert_eq!(again, merged);
        let back: Calibration =
            serde_json::from_str(&serde_json::to_string(&merged).unwrap()).unwrap();
        assert_eq!(back.rotations_from, merged.rotations_from);

        // Base re-weighted without the moved sensor: taking it back from the
        // candidate brings it back into the fusion, refitted on the base's
        // statistics (the same weights as before the exclusion).
        let reweighted = active.without_sensors(&moved).unwrap();
        let back_in = merge_rotations(&reweighted, &candidate, &moved, &gonio, &gopts).unwrap();
        assert!(back_in.fusions.excluded.is_empty());
        assert!(back_in.rotations_from.unwrap().still_excluded.is_empty());
        for (a, b) in [
            (
                &back_in.fusions.weighted.pitch,
                &active.fusions.weighted.pitch,
            ),
            (
                &back_in.fusions.weighted.roll,
                &active.fusions.weighted.roll,
            ),
        ] {
            for (x, y) in a.iter().zip(b.iter()) {
                approx::assert_abs_diff_eq!(x, y, epsilon = 1e-9);
            }
        }
        // Another sensor excluded in the base stays excluded.
        let other = vec![active.sensors[(jump.sensor + 1) % 6].name.clone()];
        let still = merge_rotations(
            &active.without_sensors(&other).unwrap(),
            &candidate,
            &moved,
            &gonio,
            &gopts,
        )
        .unwrap();
        assert_eq!(still.rotations_from.unwrap().still_excluded, other);
        assert_eq!(still.fusions.excluded.indices().count(), 1);
    }

    #[test]
    fn merge_rotations_rejects_bad_sensor_lists() {
        let sim = simulate(&SimConfig::ideal(5)).unwrap();
        let a = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        let opts = CalibrationOptions::default();
        let merge = |c: &Calibration, names: &[&str]| {
            let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
            merge_rotations(&a, c, &names, &sim.mocap, &opts)
        };
        assert_eq!(
            merge(&a, &["s9"]).unwrap_err(),
            MergeError::UnknownSensor("s9".into())
        );
        assert_eq!(merge(&a, &[]).unwrap_err(), MergeError::NoSensors);
        assert_eq!(
            merge(&a, &["s1", "s1"]).unwrap_err(),
            MergeError::DuplicateSensor("s1".into())
        );
        let mut other = a.clone();
        other.sensors.swap(0, 1);
        assert!(matches!(
            merge(&other, &["s1"]).unwrap_err(),
            MergeError::SensorSetsDiffer { .. }
        ));
        // A session with other sensors cannot refit the fusion.
        let mut fewer = a.clone();
        fewer.sensors.pop();
        let e = merge_rotations(&fewer, &fewer, &["s1".into()], &sim.mocap, &opts).unwrap_err();
        assert!(
            matches!(
                e,
                MergeError::Calibration(CalibrationError::SensorMismatch { .. })
            ),
            "{e:?}"
        );
        // Merging a calibration with itself reproduces its rotations.
        let same = merge(&a, &["s2"]).unwrap();
        assert_eq!(same.sensors, a.sensors);
    }
}
