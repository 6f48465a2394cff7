//! JobService: background jobs, followed until they are done.

use tokio_stream::StreamExt;

use super::client::{Client, all_pages};
use crate::error::{ClientError, Result};
use crate::names::{job_name, recipient_name};
use crate::pb;

impl Client {
    pub async fn get_job(&self, name: &str) -> Result<pb::Job> {
        Ok(self
            .jobs
            .clone()
            .get_job(pb::GetJobRequest {
                name: job_name(name),
            })
            .await?
            .into_inner())
    }

    /// Every job, or every job of one recipient.
    pub async fn list_jobs(&self, recipient: Option<&str>) -> Result<Vec<pb::Job>> {
        all_pages(|page_token| {
            let mut client = self.jobs.clone();
            let req = pb::ListJobsRequest {
                parent: recipient.map(recipient_name).unwrap_or_default(),
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_jobs(req).await?.into_inner();
                Ok((resp.jobs, resp.next_page_token))
            }
        })
        .await
    }

    /// Cancels a job: a queued one comes back cancelled; a running one comes
    /// back still running with `cancel_requested` set, and stops at its
    /// worker's next progress report ([`Client::watch_job`] follows it).
    pub async fn cancel_job(&self, name: &str) -> Result<pb::Job> {
        Ok(self
            .jobs
            .clone()
            .cancel_job(pb::CancelJobRequest {
                name: job_name(name),
            })
            .await?
            .into_inner())
    }

    /// The raw WatchJob stream.
    pub async fn watch_job_stream(&self, name: &str) -> Result<tonic::Streaming<pb::Job>> {
        Ok(self
            .jobs
            .clone()
            .watch_job(pb::WatchJobRequest {
                name: job_name(name),
            })
            .await?
            .into_inner())
    }

    /// Follows a job until it is done, calling `on_update` on every state
    /// the server reports; returns the final job (whatever its state).
    pub async fn watch_job(
        &self,
        name: &str,
        mut on_update: impl FnMut(&pb::Job),
    ) -> Result<pb::Job> {
        let mut stream = self.watch_job_stream(name).await?;
        while let Some(job) = stream.next().await {
            let job = job?;
            on_update(&job);
            if job.done {
                return Ok(job);
            }
        }
        Err(ClientError::Protocol(format!(
            "WatchJob {name} ended before the job was done"
        )))
    }
}
