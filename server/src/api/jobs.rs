//! JobService: read, list, cancel and watch calibration jobs.

use std::pin::Pin;
use std::time::Duration;

use futures::Stream;
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use tracing::instrument;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::job_service_server::JobService;

use super::ApiState;
use super::access::{Action, actor_label, caller};
use super::convert::{job_pb, page_size, parse_job, parse_recipient};
use super::error::ApiError;
use crate::jobs::JobEvents;
use crate::store::{JobRecord, JobState};

/// The job as a client sees it: its record, and why it waits if this
/// process runs it and it cannot finish yet.
fn seen(j: &JobRecord, events: &JobEvents) -> pb::Job {
    let mut job = job_pb(j);
    if j.state == JobState::Running {
        job.wait_reason = events.wait_reason(&j.id).unwrap_or_default();
    }
    job
}

#[derive(Debug, Clone)]
pub(crate) struct JobsService {
    state: ApiState,
}

impl JobsService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }
}

type JobStream = Pin<Box<dyn Stream<Item = Result<pb::Job, Status>> + Send>>;

impl JobsService {
    /// The job, if `p` may do `action` to its recipient; a job outside the
    /// caller's scope is as absent as one that never existed.
    async fn job_for(
        &self,
        p: &crate::auth::Principal,
        id: &str,
        action: Action,
    ) -> Result<JobRecord, ApiError> {
        let j = self.state.store.get_job(id).await?;
        match self.state.recipient_for(p, &j.recipient_id, action).await {
            Ok(_) => Ok(j),
            Err(ApiError::NotFound(_)) => Err(ApiError::NotFound(format!("job {id} not found"))),
            Err(e) => Err(e),
        }
    }
}

#[tonic::async_trait]
impl JobService for JobsService {
    #[instrument(skip_all, fields(rpc = "GetJob"))]
    async fn get_job(&self, req: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        let p = caller(&req)?;
        let id = parse_job("name", &req.into_inner().name)?;
        let j = self.job_for(&p, &id, Action::Read).await?;
        Ok(Response::new(seen(&j, &self.state.events)))
    }

    #[instrument(skip_all, fields(rpc = "ListJobs"))]
    async fn list_jobs(
        &self,
        req: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let recipient = if req.parent.is_empty() {
            super::access::require_admin(&p).map_err(|_| {
                ApiError::PermissionDenied(
                    "parent: only an admin may list every recipient's jobs".into(),
                )
            })?;
            None
        } else {
            let r = parse_recipient("parent", &req.parent)?;
            self.state.recipient_for(&p, &r, Action::Read).await?;
            Some(r)
        };
        let list = format!("ListJobs|{}", recipient.as_deref().unwrap_or("*"));
        let position = self.state.page_tokens.open(&list, &req.page_token)?;
        let page = self
            .state
            .store
            .list_jobs(
                recipient.as_deref(),
                page_size("page_size", req.page_size)?,
                position.as_deref(),
            )
            .await?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: page
                .items
                .iter()
                .map(|j| seen(j, &self.state.events))
                .collect(),
            next_page_token: self.state.page_tokens.seal(&list, page.next_page_token)?,
        }))
    }

    #[instrument(skip_all, fields(rpc = "CancelJob"))]
    async fn cancel_job(
        &self,
        req: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let p = caller(&req)?;
        let id = parse_job("name", &req.into_inner().name)?;
        self.job_for(&p, &id, Action::Write).await?;
        let j = self
            .state
            .store
            .cancel_job(&id, &actor_label(&p, ""))
            .await?;
        self.state.events.changed(&id);
        Ok(Response::new(seen(&j, &self.state.events)))
    }

    type WatchJobStream = JobStream;

    /// Sends the job now and after every change, until it is done. Changes
    /// arrive as events from the workers; a periodic re-read covers any
    /// missed event.
    #[instrument(skip_all, fields(rpc = "WatchJob"))]
    async fn watch_job(
        &self,
        req: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let p = caller(&req)?;
        let id = parse_job("name", &req.into_inner().name)?;
        let store = self.state.store.clone();
        let first = self.job_for(&p, &id, Action::Read).await?;
        let job_events = self.state.events.clone();
        let mut events = job_events.subscribe();
        let shutdown = self.state.shutdown.clone();
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(async move {
            let mut last = seen(&first, &job_events);
            if tx.send(Ok(last.clone())).await.is_err() || last.done {
                return;
            }
            let mut tick = tokio::time::interval(Duration::from_millis(500));
            loop {
                tokio::select! {
                    ev = events.recv() => match ev {
                        Ok(changed) if changed != id => continue,
                        Ok(_) | Err(RecvError::Lagged(_)) => {}
                        Err(RecvError::Closed) => return,
                    },
                    _ = tick.tick() => {}
                    _ = tx.closed() => return,
                    _ = shutdown.cancelled() => {
                        let _ = tx.send(Err(ApiError::shutting_down().into())).await;
                        return;
                    }
                }
                let job = match store.get_job(&id).await {
                    Ok(j) => seen(&j, &job_events),
                    Err(e) => {
                        let _ = tx.send(Err(e.into())).await;
                        return;
                    }
                };
                if job != last {
                    last = job.clone();
                    if tx.send(Ok(job)).await.is_err() || last.done {
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
