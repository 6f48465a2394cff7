//! CalibrationService: fits as background jobs, versions, activation and
//! evaluation.

use super::client::{Client, all_pages};
use crate::error::{ClientError, Result};
use crate::names::recipient_name;
use crate::pb;

impl Client {
    /// Queues a fit, once (retried with one request id); returns its job at
    /// once.
    pub async fn start_calibration(
        &self,
        recipient: &str,
        spec: pb::CalibrationSpec,
    ) -> Result<pb::Job> {
        self.once(|request_id| {
            let mut client = self.calibrations.clone();
            let req = pb::StartCalibrationRequest {
                parent: recipient_name(recipient),
                spec: Some(spec.clone()),
                request_id,
            };
            async move { Ok(client.start_calibration(req).await?.into_inner()) }
        })
        .await
    }

    /// Every calibration of a recipient, newest first.
    pub async fn list_calibrations(&self, recipient: &str) -> Result<Vec<pb::Calibration>> {
        all_pages(|page_token| {
            let mut client = self.calibrations.clone();
            let req = pb::ListCalibrationsRequest {
                parent: recipient_name(recipient),
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_calibrations(req).await?.into_inner();
                Ok((resp.calibrations, resp.next_page_token))
            }
        })
        .await
    }

    pub async fn get_calibration(&self, name: &str) -> Result<pb::Calibration> {
        Ok(self
            .calibrations
            .clone()
            .get_calibration(pb::GetCalibrationRequest {
                name: name.to_string(),
            })
            .await?
            .into_inner())
    }

    /// Activates a version, once (retried with one request id: one
    /// activation recorded).
    pub async fn activate_calibration(&self, name: &str, actor: &str) -> Result<pb::Calibration> {
        self.activate_calibration_with_reason(name, actor, "").await
    }

    /// As [`Self::activate_calibration`], recording why (`reason`, empty:
    /// none) with the activation and in the audit trail.
    pub async fn activate_calibration_with_reason(
        &self,
        name: &str,
        actor: &str,
        reason: &str,
    ) -> Result<pb::Calibration> {
        self.once(|request_id| {
            let mut client = self.calibrations.clone();
            let req = pb::ActivateCalibrationRequest {
                name: name.to_string(),
                actor: actor.to_string(),
                request_id,
                reason: reason.to_string(),
            };
            async move { Ok(client.activate_calibration(req).await?.into_inner()) }
        })
        .await
    }

    /// Scores a calibration on a stored session (`trials` empty: the second
    /// half of its trials).
    pub async fn evaluate_calibration(
        &self,
        name: &str,
        session: &str,
        trials: &str,
    ) -> Result<pb::Metrics> {
        self.calibrations
            .clone()
            .evaluate_calibration(pb::EvaluateCalibrationRequest {
                name: name.to_string(),
                session: session.to_string(),
                trials: trials.to_string(),
            })
            .await?
            .into_inner()
            .metrics
            .ok_or_else(|| ClientError::Protocol("EvaluateCalibration returned no metrics".into()))
    }
}
