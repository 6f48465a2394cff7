//! A whole calibration (paper Figure 4): fit each sensor's rotation, fit
//! every fusion on the rows where all sensors are usable, and score it.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::bias::{BIAS_RIDGES, BiasSearch, WholeFitScore, choose_biases, choose_jointly};
use super::document::{
    Calibration, ENGINE_VERSION, Evaluation, FORMAT, SensorCalibration, SolverInfo, TrainingInfo,
    TrainingResidual,
};
use super::error::CalibrationError;
use super::evaluate::score_training;
use super::options::{
    CalibrationOptions, ConsistencyOptions, Method, PreFilterSearch, model_search_of,
};
use super::own_prior::OwnPriorUse;
use super::selection::{Selection, select_training};
use crate::fit::{
    BiasRow, FitError, RotationFit, SensorBias, WahbaDiagnostics, corrected_samples,
    fit_rotation_until,
};
use crate::fusion::{
    AxisPrior, CANDIDATE_CUTOFFS_HZ, Consistency, ConsistencyRows, CvError, FoldScores,
    FusionError, FusionKind, FusionSet, FusionTrainingSet, MAX_SENSORS, ModelSearch, PerAxis,
    PreFilter, PreFilterScore, SensorMask, StreamState, UsableRange, beats_fold_by_fold,
    fit_fusions_scored, frame_features,
};
use crate::inclination::Inclination;
use crate::rotation::EulerAngles;
use crate::session::Session;

/// Progress reports and cancellation, for long fits run by a service.
pub trait FitControl: Sync {
    /// `fraction` in [0, 1].
    fn progress(&self, _fraction: f64, _stage: &str) {}
    fn cancelled(&self) -> bool {
        false
    }
}

/// No progress, never cancelled.
#[derive(Debug, Default, Clone, Copy)]
struct NoControl;
impl FitControl for NoControl {}

/// Calibrates a session.
pub fn calibrate(
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    calibrate_with(session, opts, &NoControl)
}

/// Calibrates a session, reporting progress and honouring cancellation.
pub fn calibrate_with(
    session: &Session,
    opts: &CalibrationOptions,
    control: &dyn FitControl,
) -> Result<Calibration, CalibrationError> {
    let n = session.sensor_count();
    if n > MAX_SENSORS {
        return Err(CalibrationError::TooManySensors(n));
    }
    let model_search = model_search_of(opts);
    if let Some(own) = &opts.own_prior {
        let bad = |why: String| Err(CalibrationError::OwnPrior(why));
        if opts.method != Method::Goniometer {
            return bad("only a goniometer calibration leans on an earlier one".into());
        }
        if opts.gain_prior.is_some() {
            return bad(
                "a calibration leans on its own earlier one or on gain_prior, not both".into(),
            );
        }
        if own.sensors() != n {
            return bad(format!(
                "it was read for {} sensors, the session has {n}",
                own.sensors()
            ));
        }
    }
    match &opts.gain_prior {
        None if model_search.uses_prior() && opts.own_prior.is_none() => {
            return Err(CalibrationError::GainPrior(format!(
                "model search {} needs a prior from other recipients' calibrations",
                model_search.name()
            )));
        }
        Some(p) => {
            for (axis, a) in [("pitch", &p.pitch), ("roll", &p.roll)] {
                a.check(n)
                    .map_err(|e| CalibrationError::GainPrior(format!("{axis}: {e}")))?;
            }
        }
        None => {}
    }
    if let Some(c) = &opts.consistency {
        let bad = |why: String| Err(CalibrationError::Consistency(why));
        if opts.method != Method::Goniometer {
            return bad("only a goniometer session has unreferenced rows to weigh".into());
        }
        if opts.gain_prior.is_none() && opts.own_prior.is_none() {
            return bad(
                "it refines a prior's gain model: give gain_prior or own_prior as well".into(),
            );
        }
        if !(c.scale.is_finite() && c.scale > 0.0) {
            return bad(format!(
                "scale must be a positive finite number, got {}",
                c.scale
            ));
        }
    }
    let sel = select_training(session, opts)?;
    control.progress(0.0, "rotations");

    // 0. Each sensor's training rows, raw, and the accelerometer offsets
    // (none unless asked for: docs/accuracy.md §10), chosen before the fit
    // or, `Joint`, with it (§14).
    let (rows, groups) = training_rows(session, &sel);
    let whole = |biases: Option<&[SensorBias]>, span: (f64, f64)| {
        fit_rotations_and_fusion(
            session,
            &sel,
            opts,
            model_search,
            &rows,
            biases,
            span,
            control,
        )
    };
    let (fitted, bias) = if opts.bias == BiasSearch::Joint {
        let span = |i: usize| {
            let step = 1.0 / (1 + BIAS_RIDGES.len()) as f64;
            (i as f64 * step, (i + 1) as f64 * step)
        };
        choose_jointly(session.sensors(), &rows, &groups, &mut |biases, i| {
            let f = whole(biases, span(i))?;
            let score = f.score();
            Ok((f, score))
        })?
    } else {
        let bias = choose_biases(opts.bias, session.sensors(), &rows, &groups, &|| {
            control.cancelled()
        })?;
        (whole(bias.biases.as_deref(), (0.0, 1.0))?, bias)
    };
    let Fitted {
        fits,
        fusions,
        rows,
        own,
        ..
    } = fitted;

    let sensors: Vec<SensorCalibration> = fits
        .iter()
        .zip(session.sensors())
        .enumerate()
        .map(|(k, (f, name))| {
            let e: EulerAngles = f.euler;
            let m = f.rotation.matrix();
            SensorCalibration {
                name: name.clone(),
                euler_deg: [
                    e.phi.to_degrees().0,
                    e.theta.to_degrees().0,
                    e.psi.to_degrees().0,
                ],
                matrix: [
                    [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
                    [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
                    [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
                ],
                training_rms_deg: TrainingResidual {
                    pitch: f.pitch_rms_deg,
                    roll: f.roll_rms_deg,
                },
                samples: f.samples,
                wahba: f.wahba,
                poorly_determined: f.wahba.is_poorly_determined(),
                bias_g: bias.biases.as_ref().map(|b| b[k]),
            }
        })
        .collect();
    let mut warnings = rotation_warnings(&sensors);
    warnings.extend(cv_warning(&fusions));
    if let (Some(c), None) = (&opts.consistency, &fusions.consistency) {
        warnings.push(format!(
            "consistency: no {} rows with every sensor usable (or no gain model): \
             the gain model leans on the prior and the holds alone",
            c.rows.name()
        ));
    }
    let mut cal = Calibration {
        format: FORMAT.into(),
        engine_version: ENGINE_VERSION.into(),
        created_at: opts.created_at.clone(),
        method: opts.method,
        solver: SolverInfo::of(opts.solver),
        training: training_info(opts, &sel, rows),
        sensors,
        fusions,
        usable: opts.usable,
        training_metrics: Evaluation::empty(),
        warnings,
        reweighted: None,
        rotations_from: None,
        own_prior: own,
        bias: bias.choice,
    };
    // 3. Training metrics, through the same run-time path as any evaluation.
    score_training(&mut cal, session, &sel)?;
    control.progress(1.0, "done");
    Ok(cal)
}

/// Steps 1 and 2 of a calibration for given offsets.
struct Fitted {
    fits: Vec<RotationFit>,
    fusions: FusionSet,
    rows: usize,
    folds: Option<FoldScores>,
    own: Option<OwnPriorUse>,
}

impl Fitted {
    /// Its CV score for the joint bias choice (`None` without CV).
    fn score(&self) -> Option<WholeFitScore> {
        let ss = |k: FusionKind| {
            let e = self.fusions.cv_rmse_deg.get(&k)?;
            Some(e.pitch * e.pitch + e.roll * e.roll)
        };
        Some(WholeFitScore {
            default_ss: ss(self.fusions.default)?,
            weighted_ss: ss(FusionKind::Weighted)?,
            folds: self.folds.clone()?,
        })
    }
}

/// Steps 1 (rotations) and 2 (fusion) on the readings corrected by
/// `biases`, reporting progress within `span` of the whole calibration.
#[allow(clippy::too_many_arguments)]
fn fit_rotations_and_fusion(
    session: &Session,
    sel: &Selection,
    opts: &CalibrationOptions,
    model_search: ModelSearch,
    rows: &[Vec<BiasRow>],
    biases: Option<&[SensorBias]>,
    span: (f64, f64),
    control: &dyn FitControl,
) -> Result<Fitted, CalibrationError> {
    let n = session.sensor_count();
    let at = |f: f64| span.0 + f * (span.1 - span.0);
    control.progress(at(0.0), "rotations");

    // 1. Rotations, each sensor separately (paper §2.3), in parallel.
    let done = std::sync::atomic::AtomicUsize::new(0);
    let fits = (0..n)
        .into_par_iter()
        .map(|k| {
            if control.cancelled() {
                return Err(CalibrationError::Cancelled);
            }
            let samples = corrected_samples(&rows[k], biases.map(|b| b[k]));
            let fit = fit_rotation_until(&samples, opts.solver, &|| control.cancelled()).map_err(
                |source| match source {
                    FitError::Stopped => CalibrationError::Cancelled,
                    source => CalibrationError::Fit {
                        sensor: session.sensors()[k].clone(),
                        source,
                    },
                },
            )?;
            let finished = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            control.progress(at(0.8 * finished as f64 / n as f64), "rotations");
            Ok(fit)
        })
        .collect::<Result<Vec<_>, _>>()?;
    if control.cancelled() {
        return Err(CalibrationError::Cancelled);
    }
    let rotations: Vec<Matrix3<f64>> = fits.iter().map(|f| *f.rotation.matrix()).collect();
    let offsets: Option<Vec<Vector3<f64>>> = biases.map(|b| b.iter().map(|b| b.vector()).collect());

    // 2. Fusion on the rows where every sensor is usable.
    control.progress(at(0.8), "fusion");
    // Holds cannot show a filter's lag (see `PreFilterSearch`).
    let search = match (opts.method, opts.prefilter) {
        (Method::Goniometer, PreFilterSearch::CrossValidated) => PreFilterSearch::Off,
        (_, search) => search,
    };
    // Which sensors lean on the earlier calibration depends on these
    // rotations (a moved one leans on nothing).
    let own = opts.own_prior.as_ref().map(|p| p.lean(&rotations));
    let prior = own.as_ref().map(|(p, _)| p).or(opts.gain_prior.as_ref());
    let (fusions, rows, folds) = fit_fusion_on(
        session,
        sel,
        &rotations,
        offsets.as_deref(),
        opts.usable,
        search,
        model_search,
        prior,
        opts.consistency,
    )?;
    Ok(Fitted {
        fits,
        fusions,
        rows,
        folds,
        own: own.map(|(_, u)| u),
    })
}

/// Step 2 of a calibration: every fusion model (eq. 8 on the simplex,
/// eq. 9, the gain model) fitted on the selection's training rows where
/// every sensor is usable under `rotations`, with the pre-filter chosen by
/// the same leave-one-group-out cross-validation. Returns the rows used too.
///
/// The filter choice, as conservative as the gain model's: each candidate
/// (no filter first) is a whole fusion fit; a filter replaces "no filter"
/// only if its default model beats no filter's *fold by fold* (the rule
/// that admits a gain model, [`beats_fold_by_fold`]) and its weighted
/// model (eq. 8) does not cross-validate worse: the paper's model fitted by
/// trunkcal must not pay for a filter that only the gain model's rate term
/// can compensate. Among those, the lowest pooled CV error wins.
#[allow(clippy::too_many_arguments)]
fn fit_fusion_on(
    session: &Session,
    sel: &Selection,
    rotations: &[Matrix3<f64>],
    biases: Option<&[Vector3<f64>]>,
    usable: UsableRange,
    search: PreFilterSearch,
    model_search: ModelSearch,
    prior: Option<&PerAxis<AxisPrior>>,
    consistency: Option<ConsistencyOptions>,
) -> Result<(FusionSet, usize, Option<FoldScores>), CalibrationError> {
    let fit = |prefilter| {
        fit_fusion_with(
            session,
            sel,
            rotations,
            biases,
            usable,
            prefilter,
            model_search,
            prior,
            consistency,
        )
    };
    if let PreFilterSearch::Fixed { cutoff_hz } = search {
        if !(cutoff_hz.is_finite() && cutoff_hz > 0.0) {
            return Err(FusionError::Inconsistent(format!(
                "prefilter cutoff_hz must be a positive number of hertz, got {cutoff_hz}"
            ))
            .into());
        }
        return fit(Some(PreFilter { cutoff_hz }));
    }
    let (base, rows, base_folds) = fit(None)?;
    let Some(base_folds) = base_folds
        .clone()
        .filter(|_| search != PreFilterSearch::Off)
    else {
        return Ok((base, rows, base_folds));
    };
    let score = |f: &FusionSet, cutoff_hz: Option<f64>| {
        let cv = |k: FusionKind| f.cv_rmse_deg.get(&k).copied();
        let (weighted, default) = (cv(FusionKind::Weighted)?, cv(f.default)?);
        Some(PreFilterScore {
            cutoff_hz,
            weighted,
            default,
            default_kind: f.default,
        })
    };
    let ss = |e: &CvError| e.pitch * e.pitch + e.roll * e.roll;
    let Some(base_score) = score(&base, None) else {
        return Ok((base, rows, Some(base_folds)));
    };
    let mut scores = vec![base_score.clone()];
    let mut best = (base, rows, ss(&base_score.default), base_folds.clone());
    for cutoff_hz in CANDIDATE_CUTOFFS_HZ {
        let filter = PreFilter { cutoff_hz };
        // A candidate that leaves no complete training row is no candidate.
        let Ok((fusions, rows, Some(folds))) = fit(Some(filter)) else {
            continue;
        };
        let Some(s) = score(&fusions, Some(cutoff_hz)) else {
            continue;
        };
        let better = ss(&s.default) < best.2 * (1.0 - 1e-9)
            && ss(&s.weighted) <= ss(&base_score.weighted)
            && beats_fold_by_fold(&base_folds, &folds);
        if better {
            best = (fusions, rows, ss(&s.default), folds);
        }
        scores.push(s);
    }
    let (mut fusions, rows, _, folds) = best;
    fusions.prefilter_cv = scores;
    Ok((fusions, rows, Some(folds)))
}

/// The fusion fit for one pre-filter: the training rows' features through
/// [`frame_features`], the very function run-time fusion uses.
#[allow(clippy::too_many_arguments)]
fn fit_fusion_with(
    session: &Session,
    sel: &Selection,
    rotations: &[Matrix3<f64>],
    biases: Option<&[Vector3<f64>]>,
    usable: UsableRange,
    prefilter: Option<PreFilter>,
    model_search: ModelSearch,
    prior: Option<&PerAxis<AxisPrior>>,
    consistency: Option<ConsistencyOptions>,
) -> Result<(FusionSet, usize, Option<FoldScores>), CalibrationError> {
    let n = session.sensor_count();
    let mut set = FusionTrainingSet::new(n, model_search.sensor_rates())?;
    let mut unreferenced = FusionTrainingSet::new(n, model_search.sensor_rates())?;
    // The current run of consistency rows (trial, label), and how many.
    let mut run: Option<(u32, Option<crate::session::Posture>)> = None;
    let mut runs = 0usize;
    let mut state = StreamState::default();
    let all = SensorMask::all(n);
    for (&i, group) in sel.frames.iter().zip(&sel.training) {
        let mut angles = [[0.0; 2]; MAX_SENSORS];
        let (mask, rate) = frame_features(
            rotations,
            biases,
            usable,
            prefilter,
            SensorMask(0),
            &mut state,
            session.t(i),
            session.frame_readings(i),
            &mut angles,
        );
        if let (Some(g), Some(r)) = (group, session.reference(i)) {
            if mask == all {
                set.push(*g, &angles, rate, &state.sensor_rates(mask), r);
            }
        }
        // Consistency rows: never a training row (their reference, if any,
        // unused); each maximal run of one trial and label is one
        // independent observation (docs/accuracy.md §13).
        let label = session.label(i);
        let wanted = consistency.is_some_and(|c| match c.rows {
            ConsistencyRows::Transitions => label.is_none(),
            ConsistencyRows::Unreferenced => true,
        });
        if group.is_none() && wanted && mask == all {
            let key = (session.trial(i), label);
            if run != Some(key) {
                runs += 1;
                run = Some(key);
            }
            let own = state.sensor_rates(mask);
            unreferenced.push(runs as u32, &angles, rate, &own, Default::default());
        } else {
            run = None;
        }
    }
    if set.rows() == 0 {
        return Err(CalibrationError::NoTrainingRows(
            "no training row has every sensor present and near 1 g".into(),
        ));
    }
    let consistency = consistency
        .filter(|_| unreferenced.rows() > 0)
        .map(|c| Consistency {
            rows: c.rows,
            about: c.about,
            weight_rule: c.weight_rule,
            scale: c.scale,
            groups: runs,
            stats: unreferenced.total(),
        });
    let (mut fusions, folds) =
        fit_fusions_scored(&set, sel.fold_by, model_search, prior, consistency)?;
    fusions.prefilter = prefilter;
    Ok((fusions, set.rows(), folds))
}

/// Per sensor, the raw training rows that have a reference, in frame order,
/// and each row's CV group (the same frames for every sensor).
fn training_rows(session: &Session, sel: &Selection) -> (Vec<Vec<BiasRow>>, Vec<u32>) {
    let picked: Vec<(usize, u32, Inclination)> = sel
        .frames
        .iter()
        .zip(&sel.training)
        .filter_map(|(&i, g)| {
            let r = session.reference(i)?;
            Some((i, (*g)?, Inclination::from_trunk_angles(r)))
        })
        .collect();
    let rows = (0..session.sensor_count())
        .map(|k| {
            picked
                .iter()
                .map(|&(i, _, reference)| BiasRow {
                    reading: session.reading(i, k).0,
                    reference,
                })
                .collect()
        })
        .collect();
    (rows, picked.iter().map(|&(_, g, _)| g).collect())
}

pub(super) fn rotation_warnings(sensors: &[SensorCalibration]) -> Vec<String> {
    sensors
        .iter()
        .filter(|s| s.poorly_determined)
        .map(|s| {
            format!(
                "sensor {}: rotation poorly determined (Wahba conditioning s2/s1 = {:.4} < {}): the training postures barely tilt, so rotation about gravity is unconstrained; train on more distinct postures",
                s.name,
                s.wahba.conditioning,
                WahbaDiagnostics::WARN_BELOW
            )
        })
        .collect()
}

fn cv_warning(fusions: &FusionSet) -> Option<String> {
    (fusions.cv_folds == 0).then(|| {
        "cross-validation needs at least two trials or holds: only the paper's weighted and Townsend fusions were fitted"
            .into()
    })
}

pub(super) fn training_info(
    opts: &CalibrationOptions,
    sel: &Selection,
    rows: usize,
) -> TrainingInfo {
    TrainingInfo {
        trials: sel.trials.clone(),
        hold_seconds: (opts.method == Method::Goniometer).then_some(opts.hold_seconds),
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::evaluate::evaluate;
    use crate::fit::Solver;
    use crate::fusion::FoldBy;
    use crate::session::TrialSet;
    use crate::simulate::{SimConfig, simulate};

    #[test]
    fn document_round_trips_through_json() {
        let sim = simulate(&SimConfig::ideal(1)).unwrap();
        let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        let json = serde_json::to_string(&cal).unwrap();
        let back: Calibration = serde_json::from_str(&json).unwrap();
        assert_eq!(back.sensors, cal.sensors);
        assert_eq!(back.fusions.weighted, cal.fusions.weighted);
        // And it fuses identically after the trip.
        let a = evaluate(&cal, &sim.mocap, None).unwrap();
        let b = evaluate(&back, &sim.mocap, None).unwrap();
        assert_eq!(a.fusion, b.fusion);
    }

    /// The first acceptance line: a noise-free rigid simulation is
    /// recovered within 0.05° per sensor and fused within 0.05° RMSE, by
    /// both solvers.
    #[test]
    fn noise_free_rigid_simulation_is_recovered_by_both_solvers() {
        let sim = simulate(&SimConfig::ideal(7)).unwrap();
        for solver in [
            Solver::Exact,
            Solver::Paper {
                starts: 50,
                seed: 7,
            },
        ] {
            let cal = calibrate(
                &sim.mocap,
                &CalibrationOptions {
                    solver,
                    trials: Some(TrialSet::parse("0-4").unwrap()),
                    ..CalibrationOptions::default()
                },
            )
            .unwrap();
            for (fitted, truth) in cal.sensors.iter().zip(&sim.truth.sensors) {
                let a = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| {
                    fitted.matrix[i][j]
                }));
                let b = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::from_fn(|i, j| {
                    truth.rotation[i][j]
                }));
                let err = crate::rotation::geodesic_angle(&a, &b).to_degrees().0;
                assert!(
                    err < 0.05,
                    "{}: {} off by {err}°",
                    solver.name(),
                    fitted.name
                );
            }
            let test = evaluate(&cal, &sim.mocap, Some(&TrialSet::parse("5-9").unwrap())).unwrap();
            assert_eq!(test.fusion.len(), 3);
            for (kind, m) in &test.fusion {
                assert!(
                    m.pitch.rmse_deg < 0.05 && m.roll.rmse_deg < 0.05,
                    "{} {kind:?}: {m:?}",
                    solver.name()
                );
            }
        }
    }

    #[test]
    fn goniometer_trains_on_the_first_seconds_of_each_hold() {
        let sim = simulate(&SimConfig::ideal(3)).unwrap();
        let opts = CalibrationOptions {
            method: Method::Goniometer,
            ..CalibrationOptions::default()
        };
        let cal = calibrate(&sim.goniometer, &opts).unwrap();
        // Five holds × 2.5 s × 100 Hz.
        assert!(
            (1240..=1260).contains(&cal.training.rows),
            "{}",
            cal.training.rows
        );
        assert_eq!(cal.fusions.fold_by, FoldBy::Hold);
        assert_eq!(cal.fusions.cv_folds, 5);
        let longer = calibrate(
            &sim.goniometer,
            &CalibrationOptions {
                hold_seconds: 5.0,
                ..opts.clone()
            },
        )
        .unwrap();
        assert!(
            (2490..=2510).contains(&longer.training.rows),
            "{}",
            longer.training.rows
        );
        assert!(matches!(
            calibrate(
                &sim.goniometer,
                &CalibrationOptions {
                    hold_seconds: 0.0,
                    ..opts
                }
            ),
            Err(CalibrationError::BadHoldSeconds(_))
        ));
    }

    #[test]
    fn bad_selections_are_clear_errors() {
        let sim = simulate(&SimConfig::ideal(4)).unwrap();
        let e = calibrate(
            &sim.mocap,
            &CalibrationOptions {
                trials: Some(TrialSet::parse("12").unwrap()),
                ..CalibrationOptions::default()
            },
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "trials: 12 not in the session (it has 0-9)");
        // A goniometer session has no trial 5-9 to test on.
        let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        assert!(
            evaluate(
                &cal,
                &sim.goniometer,
                Some(&TrialSet::parse("5-9").unwrap())
            )
            .is_err()
        );
    }
}
