//! The drift monitor's verdict on a version (GetDriftReport) and what it
//! advises (GetRecalibrationAdvice; the advice itself is decided in
//! [`crate::monitor::advise`]).

use trunkcal_proto::v1 as pb;

use super::DriftsService;
use crate::api::access::Action;
use crate::api::convert::{
    calibration_name, parse_recipient, request_name, session_kind_pb, session_name, timestamp,
};
use crate::api::error::{ApiError, invalid};
use crate::auth::Principal;
use crate::monitor::{self, Affected, RecalibrationAction, Report, advise, next_check};
use crate::store::{CalibrationRecord, UnixMs};
use trunkcal_engine::drift::{DriftStatus, SensorDrift};

fn drift_state_pb(s: DriftStatus) -> pb::DriftState {
    match s {
        DriftStatus::Insufficient => pb::DriftState::InsufficientData,
        DriftStatus::Stable => pb::DriftState::Stable,
        DriftStatus::Drifted => pb::DriftState::Drifted,
        DriftStatus::Ambiguous => pb::DriftState::Ambiguous,
    }
}

fn action_pb(a: RecalibrationAction) -> pb::RecalibrationAction {
    match a {
        RecalibrationAction::None => pb::RecalibrationAction::None,
        RecalibrationAction::Goniometer => pb::RecalibrationAction::Goniometer,
        RecalibrationAction::MocapLab => pb::RecalibrationAction::MocapLab,
    }
}

fn unix_s(t: f64) -> UnixMs {
    UnixMs((t * 1000.0).round() as i64)
}

fn sensor_drift_pb(s: &SensorDrift, report: &Report) -> pb::SensorDrift {
    let nan = f64::NAN;
    pb::SensorDrift {
        sensor: s.name.clone(),
        state: drift_state_pb(s.status) as i32,
        baseline_deg: s.baseline_deg.unwrap_or(nan),
        threshold_deg: s.threshold_deg,
        latest_deg: s.latest_deg.unwrap_or(nan),
        excess_deg: s.excess_deg.unwrap_or(nan),
        trend_deg_per_day: s.trend_deg_per_day.unwrap_or(nan),
        since: s.since_s.map(|t| timestamp(unix_s(t))),
        estimated_rotation_change_deg: s.rotation_change.as_ref().map_or(nan, |r| r.angle_deg),
        points: report
            .points
            .get(&s.name)
            .map(|ps| {
                ps.iter()
                    .map(|p| pb::DisagreementPoint {
                        time: Some(timestamp(p.at)),
                        median_deg: p.median_deg,
                        windows: p.windows as i32,
                        rotation_since_baseline_deg: p.change_deg.unwrap_or(nan),
                    })
                    .collect()
            })
            .unwrap_or_default(),
        flagged: s.flagged_s.map(|t| timestamp(unix_s(t))),
        last_agreed: s.last_agreed_s.map(|t| timestamp(unix_s(t))),
        rotation_since_baseline_deg: s.change_deg.unwrap_or(nan),
    }
}

fn affected_pb(recipient: &str, a: &Affected) -> Vec<pb::AffectedRecording> {
    a.recordings
        .iter()
        .map(|r| pb::AffectedRecording {
            session: r
                .session_id
                .as_deref()
                .map(|id| session_name(recipient, id))
                .unwrap_or_default(),
            kind: session_kind_pb(r.kind) as i32,
            streamed: r.streamed,
            time: Some(timestamp(r.at)),
        })
        .collect()
}

fn sensors_pb(report: &Report) -> Vec<pb::SensorDrift> {
    report
        .verdict
        .sensors
        .iter()
        .map(|s| sensor_drift_pb(s, report))
        .collect()
}

impl DriftsService {
    /// The version a drift question is about: `version`, or the active one.
    async fn subject(&self, recipient: &str, version: i64) -> Result<CalibrationRecord, ApiError> {
        self.state
            .version_or_active("version", recipient, version, || {
                format!("recipients/{recipient} has no active calibration to monitor")
            })
            .await
    }

    pub(super) async fn drift_report(
        &self,
        p: &Principal,
        req: pb::GetDriftReportRequest,
    ) -> Result<pb::DriftReport, ApiError> {
        let r = parse_recipient("recipient", &req.recipient)?;
        self.state.recipient_for(p, &r, Action::Read).await?;
        if !(req.threshold_deg.is_finite() && req.threshold_deg >= 0.0) {
            return Err(invalid(
                "threshold_deg",
                "must be a non-negative number of degrees",
            ));
        }
        let record = self.subject(&r, req.version).await?;
        let threshold = (req.threshold_deg > 0.0).then_some(req.threshold_deg);
        let report = monitor::drift_report(&self.state.store, &record, threshold).await?;
        Ok(pb::DriftReport {
            calibration: calibration_name(&r, record.version),
            sensors: sensors_pb(&report),
            recommend_recalibration: report.verdict.recommend_recalibration,
            reason: report.verdict.reason.clone(),
            recordings: report.recordings as i32,
            still_windows: report.still_windows as i64,
        })
    }

    pub(super) async fn advice(
        &self,
        p: &Principal,
        req: pb::GetRecalibrationAdviceRequest,
    ) -> Result<pb::RecalibrationAdvice, ApiError> {
        let r = parse_recipient("recipient", &req.recipient)?;
        self.state
            .recipient_for(p, &r, Action::Recalibration)
            .await?;
        let record = self.subject(&r, 0).await?;
        let report = monitor::drift_report(&self.state.store, &record, None).await?;
        let advice = advise(&report.verdict);
        let open = self.state.store.open_recalibration_request(&r).await?;
        let affected = match monitor::affected_since(&report) {
            Some(since) => Some(
                monitor::affected_recordings(&self.state.store, &r, since, &report.sources).await?,
            ),
            None => None,
        };
        let plan = next_check(
            record.created_at,
            report.sources.last().map(|s| s.started_at),
            &report.verdict,
            self.answered_a_change(&r, record.version).await?,
        );
        Ok(pb::RecalibrationAdvice {
            recommended: advice.recommended,
            reason: advice.reason,
            action: action_pb(advice.action) as i32,
            sensors: sensors_pb(&report),
            calibration: calibration_name(&r, record.version),
            interim_reweight_possible: advice.interim_reweight_possible,
            open_request: open
                .map(|q| request_name(&q.recipient_id, &q.id))
                .unwrap_or_default(),
            affected_since: affected.as_ref().map(|a| timestamp(a.since)),
            affected: affected
                .as_ref()
                .map(|a| affected_pb(&r, a))
                .unwrap_or_default(),
            affected_total: affected.as_ref().map_or(0, |a| a.total as i32),
            next_check_due: Some(timestamp(plan.due)),
            next_check_reason: plan.reason,
        })
    }

    /// Whether `version` was made to answer a recalibration request (a
    /// module had moved): the next check then comes sooner.
    async fn answered_a_change(&self, recipient: &str, version: i64) -> Result<bool, ApiError> {
        let page = self
            .state
            .store
            .list_recalibration_requests(Some(recipient), None, false, 20, None)
            .await?;
        Ok(page
            .items
            .iter()
            .any(|q| q.resolved_at.is_some() && q.job_version == Some(version)))
    }
}
