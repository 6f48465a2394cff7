//! The review of a new version against the active one: newest is not
//! best, so both are scored on the same evidence before a clinician
//! activates the new one.

use super::{MonitorError, corrupt, decode_windows};
use crate::jobs::JobSpec;
use crate::store::{CalibrationRecord, Store, StoreError};
use trunkcal_engine::calibration::{Calibration, Evaluation, evaluate};
use trunkcal_engine::drift::{
    CalibrationComparison, ConsistencyScore, compare_calibrations, consistency_score,
};

/// Differences smaller than this (degrees) are noise for a review.
pub(crate) const REVIEW_MARGIN_DEG: f64 = 0.5;
/// A rotation that changed more than this between two versions moved.
pub(crate) const MOVED_SENSOR_DEG: f64 = 3.0;
/// A review's still-window evidence: the newest recordings.
pub(crate) const REVIEW_RECORDINGS: u32 = 14;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ReviewVerdict {
    Better,
    Similar,
    Worse,
}

/// A candidate version against the active one on the same evidence.
#[derive(Debug)]
pub(crate) struct Review {
    pub(crate) verdict: ReviewVerdict,
    pub(crate) summary: String,
    /// Median leave-one-out disagreement, [candidate, active], degrees.
    pub(crate) consistency: [f64; 2],
    pub(crate) still_windows: usize,
    /// Both on the candidate's held-out reference data, when it has some.
    pub(crate) metrics: [Option<Evaluation>; 2],
    pub(crate) moved_sensors: Vec<String>,
}

/// Mean of pitch and roll RMSE of the default fusion, degrees: one number
/// to compare two versions by.
pub(crate) fn headline_rmse(e: &Evaluation) -> Option<f64> {
    e.fusion
        .get(&e.default_fusion)
        .map(|m| (m.pitch.rmse_deg + m.roll.rmse_deg) / 2.0)
}

/// The sensors whose rotation changed by more than [`MOVED_SENSOR_DEG`]
/// between the two compared versions, in sensor order.
pub(crate) fn moved_sensors(comparison: &CalibrationComparison) -> Vec<String> {
    comparison
        .sensors
        .iter()
        .filter(|s| s.rotation_change_deg > MOVED_SENSOR_DEG)
        .map(|s| s.name.clone())
        .collect()
}

/// Newest is not best: scores `cand` and `active` on the recipient's recent
/// still windows (inter-sensor consistency) and on the candidate's test
/// session (never on its training session, which carries the operator's
/// error it was fitted to), and says which is better.
pub(crate) async fn review(
    store: &Store,
    recipient_id: &str,
    cand_record: &CalibrationRecord,
    cand: &Calibration,
    active_record: &CalibrationRecord,
    active: &Calibration,
) -> Result<Review, MonitorError> {
    let summaries = store
        .list_wear_summaries(recipient_id, None, None, REVIEW_RECORDINGS)
        .await?;
    let mut windows = Vec::new();
    for rec in &summaries {
        if let Some(w) = decode_windows(cand, rec)? {
            windows.extend(w);
        }
    }
    let sc: ConsistencyScore = consistency_score(cand, &windows)?;
    let sa = consistency_score(active, &windows)?;
    let consistency = [
        sc.median_deg.unwrap_or(f64::NAN),
        sa.median_deg.unwrap_or(f64::NAN),
    ];

    let spec: JobSpec = serde_json::from_str(&cand_record.spec_json)
        .map_err(|e| corrupt(format!("calibration spec: {e}")))?;
    let mut metrics = [None, None];
    if let Some(test) = &spec.test_session {
        match store.load_session(test).await {
            Ok(session) => {
                for (slot, c) in metrics.iter_mut().zip([cand, active]) {
                    *slot = evaluate(c, &session, spec.test_trials.as_ref()).ok();
                }
            }
            Err(StoreError::NotFound { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }

    let comparison = compare_calibrations(active, cand);
    let moved_sensors = moved_sensors(&comparison);

    // Each kind of evidence votes better (-1), worse (+1) or nothing.
    let vote = |delta: f64| {
        if delta < -REVIEW_MARGIN_DEG {
            -1
        } else if delta > REVIEW_MARGIN_DEG {
            1
        } else {
            0
        }
    };
    let mut votes = Vec::new();
    let mut said = Vec::new();
    let (cv, av) = (cand_record.version, active_record.version);
    if !windows.is_empty() && consistency.iter().all(|c| c.is_finite()) {
        votes.push(vote(consistency[0] - consistency[1]));
        said.push(format!(
            "in {} recent still windows its sensors disagree by {:.1}° (median) against {:.1}° \
             for the active version {av}",
            windows.len(),
            consistency[0],
            consistency[1]
        ));
    } else {
        said.push("there are no recent still windows to compare on".to_string());
    }
    match (
        metrics[0].as_ref().and_then(headline_rmse),
        metrics[1].as_ref().and_then(headline_rmse),
    ) {
        (Some(c), Some(a)) => {
            votes.push(vote(c - a));
            said.push(format!(
                "on its held-out reference data its RMSE is {c:.1}° against {a:.1}°"
            ));
        }
        _ => said.push(
            "it has no held-out reference data (its own training session would flatter it)"
                .to_string(),
        ),
    }
    let worse = votes.contains(&1);
    let better = votes.contains(&-1);
    let verdict = match (better, worse) {
        (true, false) => ReviewVerdict::Better,
        (false, true) => ReviewVerdict::Worse,
        _ => ReviewVerdict::Similar,
    };
    let head = match (better, worse) {
        (true, false) => format!("version {cv} is better than the active version {av}"),
        (false, true) => {
            format!("version {cv} would make things worse than the active version {av}: keep {av}")
        }
        (true, true) => {
            format!("the evidence conflicts: treat version {cv} as no better than version {av}")
        }
        (false, false) => format!("version {cv} and the active version {av} perform alike"),
    };
    let n = comparison.sensors.len() + comparison.only_in_b.len();
    let advice = if !moved_sensors.is_empty() && moved_sensors.len() < n {
        format!(
            ". Only {} changed by more than {MOVED_SENSOR_DEG}°: prefer keeping the rest of \
             version {av} and re-fitting or re-weighting just those",
            moved_sensors.join(", ")
        )
    } else {
        String::new()
    };
    Ok(Review {
        verdict,
        summary: format!("{head}: {}{advice}.", said.join("; ")),
        consistency,
        still_windows: windows.len(),
        metrics,
        moved_sensors,
    })
}
