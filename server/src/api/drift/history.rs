//! ListCalibrationHistory: every version of a recipient with how it was
//! made and when it was served.

use trunkcal_proto::v1 as pb;

use super::{DriftsService, document_of, spec_of};
use crate::api::access::Action;
use crate::api::convert::{
    calibration_name, derivation, method_pb, metrics_pb, optional_unix_ms, own_prior_pb, page_size,
    parse_recipient, timestamp,
};
use crate::api::error::{ApiError, internal};
use crate::auth::Principal;
use crate::store::MAX_ACTIVATIONS_SHOWN;
use trunkcal_engine::calibration::Evaluation;
use trunkcal_engine::fit::Solver;

fn evaluation_of(json: Option<&str>) -> Result<Option<Evaluation>, ApiError> {
    json.map(serde_json::from_str)
        .transpose()
        .map_err(|e| internal("stored metrics", e))
}

impl DriftsService {
    pub(super) async fn history(
        &self,
        p: &Principal,
        req: pb::ListCalibrationHistoryRequest,
    ) -> Result<pb::ListCalibrationHistoryResponse, ApiError> {
        let r = parse_recipient("parent", &req.parent)?;
        self.state.recipient_for(p, &r, Action::Read).await?;
        let after = optional_unix_ms("created_after", req.created_after.as_ref())?;
        let before = optional_unix_ms("created_before", req.created_before.as_ref())?;
        let store = &self.state.store;
        let list = format!("ListCalibrationHistory|{r}|{after:?}|{before:?}");
        let position = self.state.page_tokens.open(&list, &req.page_token)?;
        let page = store
            .list_calibration_history(
                &r,
                after,
                before,
                page_size("page_size", req.page_size)?,
                position.as_deref(),
            )
            .await?;
        // A version's active period ends at the next activation of any version.
        let timeline = store.list_recipient_activations_with_reasons(&r).await?;
        let mut entries = Vec::with_capacity(page.items.len());
        for c in &page.items {
            let spec = spec_of(c)?;
            let doc = document_of(c)?;
            let (from, excluded, base, candidate, merged) = derivation(&spec);
            let active_periods = timeline
                .iter()
                .enumerate()
                .filter(|(_, a)| a.version == c.version)
                .map(|(i, a)| pb::ActivePeriod {
                    start_time: Some(timestamp(a.activation.activated_at)),
                    end_time: timeline
                        .get(i + 1)
                        .map(|next| timestamp(next.activation.activated_at)),
                    actor: a.activation.actor.clone(),
                    reason: a.activation.reason.clone(),
                })
                .collect::<Vec<_>>();
            // The newest periods only, as a calibration's activations: a
            // version re-activated without end must not grow its entry
            // past the message limit (the audit trail keeps them all).
            let shown = active_periods.len().min(MAX_ACTIVATIONS_SHOWN as usize);
            let active_periods = active_periods[active_periods.len() - shown..].to_vec();
            entries.push(pb::CalibrationHistoryEntry {
                name: calibration_name(&r, c.version),
                version: c.version,
                create_time: Some(timestamp(c.created_at)),
                method: method_pb(doc.method) as i32,
                solver: match spec.solver {
                    Solver::Exact => pb::Solver::Exact,
                    Solver::Paper { .. } => pb::Solver::Paper,
                } as i32,
                training_metrics: evaluation_of(Some(&c.training_metrics_json))?
                    .as_ref()
                    .map(metrics_pb),
                test_metrics: evaluation_of(c.test_metrics_json.as_deref())?
                    .as_ref()
                    .map(metrics_pb),
                active_periods,
                active: c.active,
                reweighted_from_version: from,
                excluded_sensors: excluded,
                merged_base_version: base,
                merged_candidate_version: candidate,
                merged_sensors: merged,
                own_prior: spec
                    .lean_on
                    .as_ref()
                    .map(|l| own_prior_pb(&r, l, doc.own_prior.clone())),
            });
        }
        Ok(pb::ListCalibrationHistoryResponse {
            entries,
            next_page_token: self.state.page_tokens.seal(&list, page.next_page_token)?,
        })
    }
}
