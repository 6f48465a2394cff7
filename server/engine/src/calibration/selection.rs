//! Which rows a calibration trains on: the trials, the goniometer holds,
//! the cross-validation groups, and the checks that refuse a selection that
//! cannot identify a rotation.

use super::error::CalibrationError;
use super::options::{CalibrationOptions, MIN_POSTURE_SPREAD_DEG, Method, model_search_of};
use super::segments::trial_segments;
use crate::fusion::{
    BLOCK_GAP_S, BLOCKS_PER_TRIAL, BlockPart, FoldBy, MAX_SEGMENTS_PER_TRIAL, block_group,
    segment_group,
};
use crate::session::{Session, TrialSet};
use crate::units::TrunkAngles;

/// The rows a calibration trains on.
#[derive(Debug)]
pub(super) struct Selection {
    pub(super) trials: TrialSet,
    /// Every frame of the selected trials, in order (history for rates).
    pub(super) frames: Vec<usize>,
    /// Per entry of `frames`: the CV group, if it is a training row.
    pub(super) training: Vec<Option<u32>>,
    pub(super) fold_by: FoldBy,
}

pub(super) fn check_trials(session: &Session, trials: &TrialSet) -> Result<(), CalibrationError> {
    let have = session.trials();
    for &t in trials.as_slice() {
        if have.binary_search(&t).is_err() {
            return Err(CalibrationError::UnknownTrial(t, TrialSet::new(have)));
        }
    }
    Ok(())
}

pub(super) fn select_training(
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<Selection, CalibrationError> {
    let all = session.trials();
    let trials = match &opts.trials {
        Some(t) => t.clone(),
        None => match opts.method {
            Method::Mocap => TrialSet::first_half(&all),
            Method::Goniometer => TrialSet::new(all.clone()),
        },
    };
    check_trials(session, &trials)?;
    if opts.method == Method::Goniometer
        && !(opts.hold_seconds.is_finite() && opts.hold_seconds > 0.0)
    {
        return Err(CalibrationError::BadHoldSeconds(opts.hold_seconds));
    }
    let frames: Vec<usize> = (0..session.len())
        .filter(|&i| trials.contains(session.trial(i)))
        .collect();
    // Holds: maximal runs of one label within one trial.
    let mut hold_index = 0u32;
    let mut hold_start = f64::NAN;
    let mut prev: Option<(u32, Option<crate::session::Posture>)> = None;
    let mut holds = Vec::with_capacity(frames.len());
    for &i in &frames {
        let key = (session.trial(i), session.label(i));
        if prev != Some(key) {
            if key.1.is_some() {
                hold_index += 1;
            }
            hold_start = session.t(i);
            prev = Some(key);
        }
        holds.push((hold_index, key.1.is_some(), session.t(i) - hold_start));
    }
    let is_training = |pos: usize, i: usize| {
        session.reference(i).is_some()
            && match opts.method {
                Method::Mocap => true,
                Method::Goniometer => {
                    let (_, labelled, since) = holds[pos];
                    labelled && since < opts.hold_seconds
                }
            }
    };
    let training_trials: std::collections::BTreeSet<u32> = frames
        .iter()
        .enumerate()
        .filter(|&(pos, &i)| is_training(pos, i))
        .map(|(_, &i)| session.trial(i))
        .collect();
    let search = model_search_of(opts);
    let mut fold_by = match training_trials.len() >= 3 {
        true if opts.method == Method::Mocap && search.block_folds() => FoldBy::Block,
        true if opts.method == Method::Mocap && search.segment_folds() => FoldBy::Segment,
        true => FoldBy::Trial,
        false => FoldBy::Hold,
    };
    // Segment folds: per frame position, its group; a training trial
    // without any hold sends the whole calibration to block folds.
    let mut segment_of: Vec<Option<u32>> = Vec::new();
    if fold_by == FoldBy::Segment {
        match segment_groups(session, &frames, &|pos, i| is_training(pos, i)) {
            Some(groups) => segment_of = groups,
            None => fold_by = FoldBy::Block,
        }
    }
    // Block folds: each training trial's span of training rows, in order.
    let mut spans: std::collections::BTreeMap<u32, (f64, f64)> = Default::default();
    if fold_by == FoldBy::Block {
        for (pos, &i) in frames.iter().enumerate() {
            if is_training(pos, i) {
                let e = spans
                    .entry(session.trial(i))
                    .or_insert((session.t(i), session.t(i)));
                e.0 = e.0.min(session.t(i));
                e.1 = e.1.max(session.t(i));
            }
        }
    }
    let trial_order: std::collections::BTreeMap<u32, u32> = spans
        .keys()
        .enumerate()
        .map(|(n, &t)| (t, n as u32))
        .collect();
    let block_of = |i: usize| {
        let trial = session.trial(i);
        let (t0, t1) = spans[&trial];
        block_group_of(trial_order[&trial], session.t(i), t0, t1)
    };
    let training = frames
        .iter()
        .enumerate()
        .map(|(pos, &i)| {
            is_training(pos, i).then(|| match fold_by {
                FoldBy::Trial => session.trial(i),
                FoldBy::Hold => holds[pos].0,
                FoldBy::Block => block_of(i),
                FoldBy::Segment => segment_of[pos].expect("every training row has a segment"),
            })
        })
        .collect::<Vec<_>>();
    if training.iter().all(Option::is_none) {
        let why = match opts.method {
            Method::Mocap => {
                format!("trials {trials} have no rows with both ref_pitch and ref_roll")
            }
            Method::Goniometer => {
                format!("trials {trials} have no labelled hold with a goniometer reference")
            }
        };
        return Err(CalibrationError::NoTrainingRows(why));
    }
    check_posture_spread(session, &frames, &training)?;
    Ok(Selection {
        trials,
        frames,
        training,
        fold_by,
    })
}

/// The CV group of a training row at `t` of the `trial_index`-th training
/// trial, whose training rows span `[t0, t1]`: [`BLOCKS_PER_TRIAL`] blocks
/// of equal duration, with the rows within [`BLOCK_GAP_S`] of a boundary
/// between two of them marked as that block's edge.
fn block_group_of(trial_index: u32, t: f64, t0: f64, t1: f64) -> u32 {
    let k = BLOCKS_PER_TRIAL;
    let len = (t1 - t0).max(f64::MIN_POSITIVE) / k as f64;
    let local = (((t - t0) / len).floor().max(0.0) as u32).min(k - 1);
    let start = t0 + local as f64 * len;
    let part = if local > 0 && t - start < BLOCK_GAP_S {
        BlockPart::Start
    } else if local + 1 < k && start + len - t <= BLOCK_GAP_S {
        BlockPart::End
    } else {
        BlockPart::Core
    };
    block_group(trial_index * k + local, part)
}

/// Segment folds: per position in `frames`, the CV group of a training
/// row (see [`segment_group`]); `None` if a training trial has no hold (or
/// an absurd number of segments).
fn segment_groups(
    session: &Session,
    frames: &[usize],
    is_training: &dyn Fn(usize, usize) -> bool,
) -> Option<Vec<Option<u32>>> {
    // Per training trial, in order: its training rows' positions.
    let mut by_trial: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for (pos, &i) in frames.iter().enumerate() {
        if is_training(pos, i) {
            by_trial.entry(session.trial(i)).or_default().push(pos);
        }
    }
    let mut out = vec![None; frames.len()];
    for (trial_index, positions) in by_trial.values().enumerate() {
        let t: Vec<f64> = positions.iter().map(|&p| session.t(frames[p])).collect();
        let refs: Vec<(f64, f64)> = positions
            .iter()
            .map(|&p| {
                let r = session
                    .reference(frames[p])
                    .expect("a training row has a reference");
                (r.pitch.0, r.roll.0)
            })
            .collect();
        let seg = trial_segments(&t, &refs)?;
        if seg.holds.len() >= (MAX_SEGMENTS_PER_TRIAL - 2) as usize {
            return None;
        }
        for (&p, &(s, part)) in positions.iter().zip(&seg.rows) {
            out[p] = Some(segment_group(trial_index as u32, s, part));
        }
    }
    Some(out)
}

/// With a single posture all gravity directions coincide and the rotation
/// about gravity is free (Wahba's problem has rank one): refuse rather than
/// return an arbitrary rotation.
fn check_posture_spread(
    session: &Session,
    frames: &[usize],
    training: &[Option<u32>],
) -> Result<(), CalibrationError> {
    let refs: Vec<TrunkAngles> = frames
        .iter()
        .zip(training)
        .filter(|(_, g)| g.is_some())
        .filter_map(|(&i, _)| session.reference(i))
        .collect();
    let Some(first) = refs.first() else {
        return Ok(());
    };
    let spread = refs
        .iter()
        .map(|r| {
            let dp = crate::units::wrap_degrees(r.pitch.0 - first.pitch.0).abs();
            let dr = crate::units::wrap_degrees(r.roll.0 - first.roll.0).abs();
            dp.max(dr)
        })
        .fold(0.0, f64::max);
    if spread < MIN_POSTURE_SPREAD_DEG {
        return Err(CalibrationError::NotIdentifiable(format!(
            "the {} training references span only {spread:.1}° of pitch and roll",
            refs.len()
        )));
    }
    Ok(())
}

/// Checks a training selection without fitting: the errors
/// `calibrate` would return for a bad selection, at once.
pub fn check_training_selection(
    session: &Session,
    opts: &CalibrationOptions,
) -> Result<(), CalibrationError> {
    select_training(session, opts).map(|_| ())
}
