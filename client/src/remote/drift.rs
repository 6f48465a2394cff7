//! DriftService: calibration history, the drift monitor, derived versions
//! (re-weighted, merged) and recalibration requests.

use super::client::{Client, all_pages};
use crate::error::Result;
use crate::names::recipient_name;
use crate::pb;

impl Client {
    /// Every version of a recipient, oldest first, with its active periods.
    pub async fn calibration_history(
        &self,
        recipient: &str,
    ) -> Result<Vec<pb::CalibrationHistoryEntry>> {
        all_pages(|page_token| {
            let mut client = self.drift.clone();
            let req = pb::ListCalibrationHistoryRequest {
                parent: recipient_name(recipient),
                page_size: 1000,
                page_token,
                ..Default::default()
            };
            async move {
                let resp = client.list_calibration_history(req).await?.into_inner();
                Ok((resp.entries, resp.next_page_token))
            }
        })
        .await
    }

    pub async fn compare_calibrations(
        &self,
        a: &str,
        b: &str,
    ) -> Result<pb::CalibrationComparison> {
        Ok(self
            .drift
            .clone()
            .compare_calibrations(pb::CompareCalibrationsRequest {
                a: a.to_string(),
                b: b.to_string(),
            })
            .await?
            .into_inner())
    }

    /// The drift monitor's verdict (`version` 0: the active one;
    /// `threshold_deg` 0: the default rule).
    pub async fn drift_report(
        &self,
        recipient: &str,
        version: i64,
        threshold_deg: f64,
    ) -> Result<pb::DriftReport> {
        Ok(self
            .drift
            .clone()
            .get_drift_report(pb::GetDriftReportRequest {
                recipient: recipient_name(recipient),
                version,
                threshold_deg,
            })
            .await?
            .into_inner())
    }

    /// Queues a re-weighting, once (retried with one request id).
    pub async fn reweight_calibration(&self, name: &str, exclude: &[String]) -> Result<pb::Job> {
        self.once(|request_id| {
            let mut client = self.drift.clone();
            let req = pb::ReweightCalibrationRequest {
                name: name.to_string(),
                exclude_sensors: exclude.to_vec(),
                request_id,
            };
            async move { Ok(client.reweight_calibration(req).await?.into_inner()) }
        })
        .await
    }

    /// `base` empty: the active version; `sensors` empty: those whose
    /// rotation changed by more than 3°. Once (retried with one request id).
    pub async fn refit_moved_sensors(
        &self,
        candidate: &str,
        base: &str,
        sensors: &[String],
    ) -> Result<pb::Job> {
        self.once(|request_id| {
            let mut client = self.drift.clone();
            let req = pb::RefitMovedSensorsRequest {
                candidate: candidate.to_string(),
                base: base.to_string(),
                sensors: sensors.to_vec(),
                request_id,
            };
            async move { Ok(client.refit_moved_sensors(req).await?.into_inner()) }
        })
        .await
    }

    pub async fn recalibration_advice(&self, recipient: &str) -> Result<pb::RecalibrationAdvice> {
        Ok(self
            .drift
            .clone()
            .get_recalibration_advice(pb::GetRecalibrationAdviceRequest {
                recipient: recipient_name(recipient),
            })
            .await?
            .into_inner())
    }

    /// Asks the clinic for a recalibration, once (retried with one request
    /// id: a retry is not refused as a second open request).
    pub async fn request_recalibration(
        &self,
        recipient: &str,
        reason: &str,
    ) -> Result<pb::RecalibrationRequest> {
        self.once(|request_id| {
            let mut client = self.drift.clone();
            let req = pb::RequestRecalibrationRequest {
                recipient: recipient_name(recipient),
                reason: reason.to_string(),
                request_id,
            };
            async move { Ok(client.request_recalibration(req).await?.into_inner()) }
        })
        .await
    }

    /// Requests newest first: one recipient's, or every one the caller may see.
    pub async fn list_recalibration_requests(
        &self,
        recipient: Option<&str>,
        open_only: bool,
    ) -> Result<Vec<pb::RecalibrationRequest>> {
        all_pages(|page_token| {
            let mut client = self.drift.clone();
            let req = pb::ListRecalibrationRequestsRequest {
                parent: recipient.map(recipient_name).unwrap_or_default(),
                open_only,
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_recalibration_requests(req).await?.into_inner();
                Ok((resp.requests, resp.next_page_token))
            }
        })
        .await
    }

    /// Resolves a request, once (retried with one request id).
    pub async fn resolve_recalibration_request(
        &self,
        name: &str,
        resolution: &str,
        activate: bool,
    ) -> Result<pb::RecalibrationRequest> {
        self.once(|request_id| {
            let mut client = self.drift.clone();
            let req = pb::ResolveRecalibrationRequestRequest {
                name: name.to_string(),
                resolution: resolution.to_string(),
                activate,
                request_id,
            };
            async move {
                Ok(client
                    .resolve_recalibration_request(req)
                    .await?
                    .into_inner())
            }
        })
        .await
    }

    pub async fn review_calibration(&self, name: &str) -> Result<pb::CalibrationReview> {
        Ok(self
            .drift
            .clone()
            .review_calibration(pb::ReviewCalibrationRequest {
                name: name.to_string(),
            })
            .await?
            .into_inner())
    }
}
