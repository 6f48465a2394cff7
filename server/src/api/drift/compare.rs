//! Two versions side by side: CompareCalibrations (rotations, fusion
//! weights and a cross-evaluation on held-out data) and ReviewCalibration
//! (a candidate against the active version, judged by the monitor).

use trunkcal_proto::v1 as pb;

use super::{DriftsService, document_of, spec_of};
use crate::api::access::Action;
use crate::api::convert::{calibration_name, fusion_pb, metrics_pb, session_name, trials_text};
use crate::api::error::{ApiError, internal, invalid};
use crate::auth::Principal;
use crate::monitor::{self, headline_rmse};
use crate::store::StoreError;
use trunkcal_engine::calibration::evaluate;
use trunkcal_engine::drift::{CalibrationComparison, WeightChange, compare_calibrations};
use trunkcal_engine::fusion::{FusionKind, PerAxis};

fn comparison_pb(c: &CalibrationComparison) -> Vec<pb::SensorComparison> {
    let change = |fusion: FusionKind, w: &PerAxis<WeightChange>| pb::FusionWeightChange {
        fusion: fusion_pb(fusion) as i32,
        pitch_before: w.pitch.a,
        pitch_after: w.pitch.b,
        roll_before: w.roll.a,
        roll_after: w.roll.b,
    };
    let only = |name: &String| pb::SensorComparison {
        sensor: name.clone(),
        in_both: false,
        ..Default::default()
    };
    c.sensors
        .iter()
        .map(|s| pb::SensorComparison {
            sensor: s.name.clone(),
            in_both: true,
            rotation_change_deg: s.rotation_change_deg,
            excluded_in_a: s.excluded[0],
            excluded_in_b: s.excluded[1],
            weights: vec![
                change(FusionKind::Weighted, &s.weighted),
                change(FusionKind::Townsend, &s.townsend),
            ],
        })
        .chain(c.only_in_a.iter().map(only))
        .chain(c.only_in_b.iter().map(only))
        .collect()
}

impl DriftsService {
    pub(super) async fn compare(
        &self,
        p: &Principal,
        req: pb::CompareCalibrationsRequest,
    ) -> Result<pb::CalibrationComparison, ApiError> {
        let a = self.calibration(p, "a", &req.a, Action::Read).await?;
        let b = self.calibration(p, "b", &req.b, Action::Read).await?;
        if a.recipient_id != b.recipient_id {
            return Err(invalid("b", "must be a version of the same recipient as a"));
        }
        let (da, db) = (document_of(&a)?, document_of(&b)?);
        let comparison = compare_calibrations(&da, &db);
        // Cross-evaluation on b's held-out data (or its training session).
        let spec_b = spec_of(&b)?;
        let (session_id, trials) = match &spec_b.test_session {
            Some(t) => (t.clone(), spec_b.test_trials.clone()),
            None => (spec_b.training_session.clone(), None),
        };
        let cross = match self.state.store.load_session(&session_id).await {
            Ok(session) => {
                let selected = trials.clone();
                let (ea, eb) = tokio::task::spawn_blocking(move || {
                    (
                        evaluate(&da, &session, selected.as_ref()),
                        evaluate(&db, &session, selected.as_ref()),
                    )
                })
                .await
                .map_err(|e| internal("cross-evaluation", e))?;
                match (ea, eb) {
                    (Ok(ea), Ok(eb)) => Some(pb::CrossEvaluation {
                        session: session_name(&b.recipient_id, &session_id),
                        trials: trials_text(trials.as_ref()),
                        cost_of_not_recalibrating_deg: headline_rmse(&ea).unwrap_or(f64::NAN)
                            - headline_rmse(&eb).unwrap_or(f64::NAN),
                        a_metrics: Some(metrics_pb(&ea)),
                        b_metrics: Some(metrics_pb(&eb)),
                    }),
                    _ => None,
                }
            }
            // Retention may have pruned it; the comparison stands without.
            Err(StoreError::NotFound { .. }) => None,
            Err(e) => return Err(e.into()),
        };
        Ok(pb::CalibrationComparison {
            a: calibration_name(&a.recipient_id, a.version),
            b: calibration_name(&b.recipient_id, b.version),
            sensors: comparison_pb(&comparison),
            cross_evaluation: cross,
        })
    }

    pub(super) async fn review(
        &self,
        p: &Principal,
        req: pb::ReviewCalibrationRequest,
    ) -> Result<pb::CalibrationReview, ApiError> {
        let cand = self.calibration(p, "name", &req.name, Action::Read).await?;
        let r = cand.recipient_id.clone();
        let candidate_name = calibration_name(&r, cand.version);
        let Some(active) = self.state.store.get_active_calibration(&r).await? else {
            return Ok(pb::CalibrationReview {
                candidate: candidate_name,
                verdict: pb::ReviewVerdict::NoActive as i32,
                summary: "there is no active version to compare against: activating this one \
                          is the only choice"
                    .into(),
                ..Default::default()
            });
        };
        let (dc, da) = (document_of(&cand)?, document_of(&active)?);
        let review = monitor::review(&self.state.store, &r, &cand, &dc, &active, &da).await?;
        let comparison = compare_calibrations(&da, &dc);
        Ok(pb::CalibrationReview {
            candidate: candidate_name,
            active: calibration_name(&r, active.version),
            verdict: match review.verdict {
                monitor::ReviewVerdict::Better => pb::ReviewVerdict::Better,
                monitor::ReviewVerdict::Similar => pb::ReviewVerdict::Similar,
                monitor::ReviewVerdict::Worse => pb::ReviewVerdict::Worse,
            } as i32,
            summary: review.summary,
            candidate_consistency_deg: review.consistency[0],
            active_consistency_deg: review.consistency[1],
            still_windows: review.still_windows as i64,
            candidate_metrics: review.metrics[0].as_ref().map(metrics_pb),
            active_metrics: review.metrics[1].as_ref().map(metrics_pb),
            moved_sensors: review.moved_sensors,
            sensors: comparison_pb(&comparison),
        })
    }
}
