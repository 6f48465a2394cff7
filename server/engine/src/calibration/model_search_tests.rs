//! The model search in whole calibrations (issue 11, round 2): the default
//! of each method, and per-sensor rate terms applied identically offline and
//! in a stream.

use super::*;
use crate::fusion::{FusionKind, GainTerms, ModelSearch, StreamState};
use crate::session::TrialSet;
use crate::simulate::{SimConfig, simulate};

/// A motion-capture calibration searches with the plain CV minimum and
/// per-sensor rates by default, reports the nested CV of that choice, and
/// a fuser compiled from its JSON document, its stream state carried from
/// batch to batch, gives the offline fuser's estimates bit for bit.
#[test]
fn per_sensor_rate_terms_fuse_the_same_offline_and_streamed() {
    let sim = simulate(&SimConfig {
        seed: 3,
        sensors: 4,
        ..SimConfig::default()
    })
    .unwrap();
    let cal = calibrate(
        &sim.mocap,
        &CalibrationOptions {
            trials: Some(TrialSet::parse("0-4").unwrap()),
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    let f = &cal.fusions;
    assert_eq!(f.model_search, ModelSearch::CvMinimum);
    assert_eq!(f.stats.dim, 4 * 4 + 3);
    assert!(f.nested_cv_rmse_deg.is_some());
    let gain = f.gain.as_ref().unwrap();
    assert!(
        [&gain.pitch, &gain.roll].iter().any(|g| matches!(
            g.terms,
            GainTerms::SensorRate | GainTerms::CrossSensorRate
        ) && g.sensor_rate_s.iter().any(|&c| c != 0.0)),
        "{gain:?}"
    );
    let back: Calibration = serde_json::from_str(&serde_json::to_string(&cal).unwrap()).unwrap();
    assert_eq!(back, cal);
    let (offline, streamed) = (cal.fuser().unwrap(), back.fuser().unwrap());
    let mut a = StreamState::default();
    let mut b = StreamState::default();
    let s = &sim.mocap;
    let mut differs_from_weighted = false;
    for batch in (0..s.len()).collect::<Vec<_>>().chunks(41) {
        let mut carried = b.clone();
        for &i in batch {
            let x = offline.fuse(s.t(i), s.frame_readings(i), &mut a);
            let y = streamed.fuse(s.t(i), s.frame_readings(i), &mut carried);
            assert_eq!(x, y, "frame {i}");
            differs_from_weighted |=
                x.estimate(FusionKind::Gain) != x.estimate(FusionKind::Weighted);
        }
        b = carried;
    }
    assert!(differs_from_weighted);
}

/// A goniometer calibration fits and reports the gain model but defaults
/// to the weighted average: its holds cannot show which gain terms
/// generalise (docs/accuracy.md, section 4).
#[test]
fn a_goniometer_calibration_defaults_to_the_weighted_model() {
    let sim = simulate(&SimConfig {
        seed: 18,
        ..SimConfig::default()
    })
    .unwrap();
    let cal = calibrate(
        &sim.goniometer,
        &CalibrationOptions {
            method: Method::Goniometer,
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    assert_eq!(cal.fusions.model_search, ModelSearch::WeightedDefault);
    assert_eq!(cal.fusions.default, FusionKind::Weighted);
    assert!(cal.fusions.gain.is_some());
    assert_eq!(cal.fusions.stats.dim, 2 * 6 + 3);
}

/// Block folds (round 3): a motion-capture calibration with
/// `CvMinimumBlocks` cuts each of its five training trials into four
/// blocks (20 folds), every training row is scored exactly once, no fold
/// trains on the rows within the gap of the block it holds out, and the
/// nested CV of the choice is reported; the document reads back equal.
#[test]
fn block_folds_hold_out_each_block_with_a_gap() {
    use crate::fusion::{BLOCK_GAP_S, BLOCKS_PER_TRIAL};
    let (sim, opts, sel) = mocap_training(ModelSearch::CvMinimumBlocks);
    assert_eq!(sel.fold_by, crate::fusion::FoldBy::Block);
    // Per block: its rows' times; per group: its part (the group mod 3).
    let mut blocks: std::collections::BTreeMap<u32, Vec<(f64, u32)>> = Default::default();
    for (&i, g) in sel.frames.iter().zip(&sel.training) {
        if let Some(g) = g {
            blocks
                .entry(g / 3)
                .or_default()
                .push((sim.mocap.t(i), g % 3));
        }
    }
    assert_eq!(blocks.len() as u32, 5 * BLOCKS_PER_TRIAL);
    for (b, rows) in &blocks {
        let (t0, t1) = rows
            .iter()
            .fold((f64::MAX, f64::MIN), |a, r| (a.0.min(r.0), a.1.max(r.0)));
        let first = b % BLOCKS_PER_TRIAL == 0;
        let last = b % BLOCKS_PER_TRIAL == BLOCKS_PER_TRIAL - 1;
        for &(t, part) in rows {
            // An edge faces a neighbour in the same trial, within the gap.
            let expect = if !first && t - t0 < BLOCK_GAP_S - 0.02 {
                Some(0)
            } else if !last && t1 - t < BLOCK_GAP_S - 0.02 {
                Some(2)
            } else if (first || t - t0 > BLOCK_GAP_S + 0.02)
                && (last || t1 - t > BLOCK_GAP_S + 0.02)
            {
                Some(1)
            } else {
                None // within a sample of the gap's end
            };
            if let Some(p) = expect {
                assert_eq!(part, p, "block {b} at t = {t}");
            }
        }
    }
    assert_calibrated_with_folds(
        &sim.mocap,
        &opts,
        crate::fusion::FoldBy::Block,
        (5 * BLOCKS_PER_TRIAL) as usize,
    );
}

/// Three sensors' motion capture (seed 4), trials 0–4 as the training set
/// with `search`, and the rows and folds it selects.
fn mocap_training(
    search: ModelSearch,
) -> (
    crate::simulate::SimulatedRecipient,
    CalibrationOptions,
    super::selection::Selection,
) {
    let sim = simulate(&SimConfig {
        seed: 4,
        sensors: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let opts = CalibrationOptions {
        trials: Some(TrialSet::parse("0-4").unwrap()),
        model_search: Some(search),
        ..CalibrationOptions::default()
    };
    let sel = super::selection::select_training(&sim.mocap, &opts).unwrap();
    (sim, opts, sel)
}

/// What a calibration with smaller folds records (the folds, the nested
/// CV, a gain model), and that its document reads back unchanged.
fn assert_calibrated_with_folds(
    session: &crate::session::Session,
    opts: &CalibrationOptions,
    fold_by: crate::fusion::FoldBy,
    folds: usize,
) {
    let cal = calibrate(session, opts).unwrap();
    let f = &cal.fusions;
    assert_eq!(f.fold_by, fold_by);
    assert_eq!(f.cv_folds, folds);
    assert!(f.nested_cv_rmse_deg.is_some());
    assert!(f.gain.is_some());
    let back: Calibration = serde_json::from_str(&serde_json::to_string(&cal).unwrap()).unwrap();
    assert_eq!(back, cal);
}

/// Per-term penalties (round 3): the per-term search tries every
/// single-penalty candidate of `CvMinimum` first, so its CV error is never
/// above `CvMinimum`'s; when it gives the rate terms their own penalty the
/// document keeps it, the refit without a sensor uses it, and streamed =
/// offline fusion bit for bit.
#[test]
fn per_term_penalties_never_cross_validate_worse_and_are_kept() {
    let sim = simulate(&SimConfig {
        seed: 3,
        sensors: 4,
        ..SimConfig::default()
    })
    .unwrap();
    let fit = |search| {
        calibrate(
            &sim.mocap,
            &CalibrationOptions {
                trials: Some(TrialSet::parse("0-4").unwrap()),
                model_search: Some(search),
                ..CalibrationOptions::default()
            },
        )
        .unwrap()
    };
    let (plain, per_term) = (
        fit(ModelSearch::CvMinimum),
        fit(ModelSearch::CvMinimumPerTerm),
    );
    let cv = |c: &Calibration| c.fusions.cv_rmse_deg[&FusionKind::Gain];
    assert!(cv(&per_term).pitch <= cv(&plain).pitch);
    assert!(cv(&per_term).roll <= cv(&plain).roll);
    // The single-penalty search never writes a rate penalty.
    let g = plain.fusions.gain.as_ref().unwrap();
    assert!(g.pitch.rate_lambda.is_none() && g.roll.rate_lambda.is_none());
    let json = serde_json::to_string(&plain).unwrap();
    assert!(!json.contains("rate_lambda"));
    let back: Calibration =
        serde_json::from_str(&serde_json::to_string(&per_term).unwrap()).unwrap();
    assert_eq!(back, per_term);
    let (a, b) = (per_term.fuser().unwrap(), back.fuser().unwrap());
    let (mut sa, mut sb) = (StreamState::default(), StreamState::default());
    let s = &sim.mocap;
    for i in (0..s.len()).step_by(7) {
        assert_eq!(
            a.fuse(s.t(i), s.frame_readings(i), &mut sa),
            b.fuse(s.t(i), s.frame_readings(i), &mut sb)
        );
    }
}

/// Segment folds (round 4, docs/accuracy.md §11): a motion-capture
/// calibration with `CvMinimumSegments` finds each training trial's holds
/// from the reference angle (the simulator's holds, within 0.4 s, one
/// segment per hold and per transition), its folds hold out every segment
/// exactly once and never train on a row within the gap of the segment
/// held out, the nested CV is reported and the document reads back equal.
#[test]
fn segment_folds_are_the_holds_and_transitions_with_a_gap() {
    use crate::fusion::{BLOCK_GAP_S, FoldBy, MAX_SEGMENTS_PER_TRIAL, segment_plans};
    let (sim, opts, sel) = mocap_training(ModelSearch::CvMinimumSegments);
    assert_eq!(sel.fold_by, FoldBy::Segment);
    // Per segment (group / 9): its rows' times.
    let mut segments: std::collections::BTreeMap<u32, Vec<f64>> = Default::default();
    let mut rows: Vec<(f64, u32)> = Vec::new();
    for (&i, g) in sel.frames.iter().zip(&sel.training) {
        if let Some(g) = *g {
            segments.entry(g / 9).or_default().push(sim.mocap.t(i));
            rows.push((sim.mocap.t(i), g));
        }
    }
    let trial_of = |s: u32| s / MAX_SEGMENTS_PER_TRIAL;
    for trial in 0..5 {
        let truth: Vec<_> = sim
            .truth
            .mocap_holds
            .iter()
            .filter(|h| h.trial == trial)
            .collect();
        let mine: Vec<&Vec<f64>> = segments
            .iter()
            .filter(|(s, _)| trial_of(**s) == trial)
            .map(|(_, t)| t)
            .collect();
        // Hold, transition, hold, …: the even segments are the holds.
        assert_eq!(mine.len(), 2 * truth.len() - 1, "trial {trial}");
        for (h, t) in truth.iter().zip(mine.iter().step_by(2)) {
            let (first, last) = (t[0], t[t.len() - 1]);
            assert!((first - h.start_s).abs() < 0.4, "{first} vs {h:?}");
            assert!((last - h.end_s).abs() < 0.4, "{last} vs {h:?}");
        }
    }
    // Every segment held out once; no fold trains within the gap of it.
    let keys = rows.iter().map(|r| r.1).collect();
    let plans = segment_plans(&keys);
    assert_eq!(plans.len(), segments.len());
    for p in &plans {
        let s = p.held[0] / 9;
        assert!(p.held.iter().all(|g| g / 9 == s));
        let times = &segments[&s];
        let (lo, hi) = (times[0] - BLOCK_GAP_S, times[times.len() - 1] + BLOCK_GAP_S);
        for &(t, g) in &rows {
            let trains = !p.removed.contains(&g);
            let same_trial = trial_of(g / 9) == trial_of(s);
            assert!(
                !(trains && same_trial && t >= lo && t <= hi),
                "segment {s}, t = {t}"
            );
            assert_eq!(p.held.contains(&g), g / 9 == s);
        }
    }
    assert_calibrated_with_folds(&sim.mocap, &opts, FoldBy::Segment, segments.len());
}

/// The fallback: when one training trial never holds still (its reference
/// keeps swinging), the whole calibration uses block folds, and the
/// document says so (`fold_by: block` beside `model_search:
/// cv_minimum_segments`).
#[test]
fn segment_folds_fall_back_to_blocks_without_a_hold() {
    use crate::fusion::{BLOCKS_PER_TRIAL, FoldBy};
    use crate::session::Session;
    let sim = simulate(&SimConfig {
        seed: 5,
        sensors: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let s = &sim.mocap;
    // Trial 2's reference swings by ±20° at 0.5 Hz on top of the truth:
    // never below 10°/s for more than ~0.1 s.
    let frames = (0..s.len())
        .map(|i| {
            let mut f = s.raw_frame(i);
            if f.trial == 2 {
                let swing = 20.0 * (std::f64::consts::PI * f.t).sin();
                f.ref_pitch = f.ref_pitch.map(|p| p + swing);
            }
            f
        })
        .collect();
    let swinging = Session::new(s.sensors().to_vec(), frames).unwrap();
    let opts = CalibrationOptions {
        trials: Some(TrialSet::parse("0-4").unwrap()),
        model_search: Some(ModelSearch::CvMinimumSegments),
        ..CalibrationOptions::default()
    };
    let sel = super::selection::select_training(&swinging, &opts).unwrap();
    assert_eq!(sel.fold_by, FoldBy::Block);
    let cal = calibrate(&swinging, &opts).unwrap();
    assert_eq!(cal.fusions.fold_by, FoldBy::Block);
    assert_eq!(cal.fusions.model_search, ModelSearch::CvMinimumSegments);
    assert_eq!(cal.fusions.cv_folds, (5 * BLOCKS_PER_TRIAL) as usize);
    let json = serde_json::to_value(&cal).unwrap();
    assert_eq!(json["fusions"]["fold_by"], "block");
    // Without the swing the same trials are cut into segments.
    let sel = super::selection::select_training(s, &opts).unwrap();
    assert_eq!(sel.fold_by, FoldBy::Segment);
}
