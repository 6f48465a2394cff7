//! SessionService: recorded sessions in (upload, checked whole before one
//! commit) and out (metadata, frames).

use std::pin::Pin;
use std::time::Duration;

use futures::Stream;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};
use tracing::{info, instrument};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::session_service_server::SessionService;
use trunkcal_proto::wire;

use super::ApiState;
use super::access::{Action, caller};
use super::convert::{
    not_in_future, optional_unix_ms, page_size, parse_recipient, parse_session, session_kind,
    session_pb,
};
use super::decode::{UploadFrames, UploadHeader, upload_header};
use super::error::{ApiError, echo_list, internal, invalid};
use super::idempotency::{Once, RequestHash, check_request_id};
use super::own_prior::LeanRequest;
use crate::jobs::JobSpec;
use crate::monitor;
use crate::store::{NewSession, SessionFollowUp, SessionKind, UnixMs, WearSource};
use trunkcal_engine::calibration::{DEFAULT_HOLD_SECONDS, Method};
use trunkcal_engine::fit::Solver;

#[derive(Debug, Clone)]
pub(crate) struct SessionsService {
    state: ApiState,
}

impl SessionsService {
    pub(crate) fn new(state: ApiState) -> Self {
        Self { state }
    }
}

/// The upload's next message (`None`: the client closed its stream), or
/// the refusal naming the idle limit when none arrives within `idle`.
async fn next_message(
    stream: &mut Streaming<pb::UploadSessionRequest>,
    idle: Duration,
) -> Result<Option<pb::UploadSessionRequest>, Status> {
    match tokio::time::timeout(idle, stream.message()).await {
        Ok(msg) => msg,
        Err(_) => Err(ApiError::DeadlineExceeded(format!(
            "upload_idle_seconds: no message of the upload arrived for {} s, the server's \
             limit between messages; nothing was stored (an upload may take as long as it \
             needs while it keeps sending, and ends when the client closes its stream after \
             UploadEnd)",
            idle.as_secs()
        ))
        .into()),
    }
}

type FrameStream =
    Pin<Box<dyn Stream<Item = Result<pb::ReadSessionFramesResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SessionService for SessionsService {
    /// Reads the whole stream, validates it, then stores it in one
    /// transaction: nothing is written before the client has sent
    /// everything, so a broken stream leaves nothing behind. The upload may
    /// take as long as it keeps sending (each message within
    /// `--upload-idle-seconds`); the frames it holds count against the
    /// server-wide `--max-staged-bytes` until it is stored or refused.
    #[instrument(skip_all, fields(rpc = "UploadSession", recipient_id, session_id))]
    async fn upload_session(
        &self,
        req: Request<Streaming<pb::UploadSessionRequest>>,
    ) -> Result<Response<pb::Session>, Status> {
        let p = caller(&req)?;
        let mut stream = req.into_inner();
        let idle = self.state.limits.upload_idle;
        let UploadHeader {
            recipient_id,
            kind,
            recorded_at,
            mut header,
        } = upload_header(next_message(&mut stream, idle).await?)?;
        let request_id = std::mem::take(&mut header.request_id);
        check_request_id("header.request_id", &request_id)?;
        tracing::Span::current().record("recipient_id", recipient_id.as_str());
        not_in_future(
            "header.recorded_at",
            recorded_at,
            UnixMs::now(),
            self.state.limits.max_recording_skew,
        )?;
        let recipient = self
            .state
            .recipient_for(&p, &recipient_id, Action::Upload(kind))
            .await?;
        let expected: Vec<&str> = recipient.sensors.iter().map(|s| s.name.as_str()).collect();
        if header.sensors != expected {
            return Err(invalid(
                "header.sensors",
                format!(
                    "{} must be the recipient's sensors in order: {}",
                    echo_list(&header.sensors),
                    echo_list(&expected)
                ),
            )
            .into());
        }
        // A retry must send the same upload: the header and every message
        // after it are its fingerprint (only hashed when an id is given).
        let mut fingerprint = (!request_id.is_empty()).then(|| {
            let mut h = RequestHash::new("UploadSession");
            h.add(&header);
            h
        });
        let _slot = self.state.open_upload(&p.actor)?;
        let sensor_count = header.sensors.len();
        let mut staged = self.state.stage(&p.actor);
        let mut upload = UploadFrames::new(header.sensors, self.state.limits.max_session_frames);
        while let Some(msg) = next_message(&mut stream, idle).await? {
            let frames = UploadFrames::frames_in(&msg);
            self.state.upload_frames(&p.actor, frames)?;
            self.state.stage_frames(
                &mut staged,
                frames,
                sensor_count,
                "nothing of this upload was stored",
            )?;
            if let Some(h) = &mut fingerprint {
                h.add(&msg);
            }
            upload.push(msg)?;
        }
        let key = match fingerprint {
            Some(h) => h.key(&p, "header.request_id", &request_id)?,
            None => None,
        };
        let session = upload.finish()?;
        // Wear feeds the drift monitor: its still-window summary commits with it.
        let (session, wear_windows) = if kind == SessionKind::Wear {
            tokio::task::spawn_blocking(move || {
                let w = monitor::summarize_session(&session, recorded_at);
                (session, Some(w))
            })
            .await
            .map_err(|e| internal("still-window summary", e))?
        } else {
            (session, None)
        };
        let wear_windows = wear_windows
            .transpose()
            .map_err(|e| internal("still-window summary", e))?
            .map(|w| (WearSource::Upload, w));
        // A goniometer session answers an open recalibration request: its
        // calibration job is queued in the same transaction, leaning on
        // what a StartCalibration with lean_on unset would (the phone app
        // cannot be expected to ask; docs/accuracy.md, section 7).
        let lean_on = match kind {
            SessionKind::Goniometer => {
                self.state
                    .resolve_lean_on(
                        &recipient_id,
                        Method::Goniometer,
                        LeanRequest::Default,
                        session.sensors(),
                    )
                    .await?
            }
            _ => None,
        };
        let answer_open_request = (kind == SessionKind::Goniometer).then(|| {
            Box::new(move |session_id: &str| {
                serde_json::to_string(&JobSpec {
                    training_session: session_id.to_string(),
                    training_trials: None,
                    test_session: None,
                    test_trials: None,
                    method: Method::Goniometer,
                    solver: Solver::Exact,
                    hold_seconds: DEFAULT_HOLD_SECONDS,
                    reweight: None,
                    merge: None,
                    lean_on,
                })
                .expect("a job spec serialises")
            }) as Box<dyn FnOnce(&str) -> String + Send>
        });
        let insert = self.state.store.insert_session_keyed(
            NewSession {
                recipient_id: recipient_id.clone(),
                kind,
                sample_rate_hz: header.sample_rate_hz,
                recorded_at,
                notes: header.notes,
            },
            &session,
            SessionFollowUp {
                wear_windows,
                answer_open_request,
                replaces_summary: None,
                state: Default::default(),
                lease: None,
            },
            key.as_ref(),
        );
        let record = match self.state.once(key.as_ref(), insert).await? {
            Once::Acted((record, answered)) => {
                if let Some(a) = answered {
                    info!(request = %a.request_id, job_id = %a.job.id, "goniometer session answers a recalibration request");
                    self.state.events.queued(&a.job.id);
                }
                info!(frames = session.len(), "session stored");
                record
            }
            Once::Replayed(name) => {
                info!("a retried upload: the session its first attempt stored");
                self.state.replayed_session(&name).await?
            }
        };
        tracing::Span::current().record("session_id", record.id.as_str());
        // The session's bytes are given back with it.
        drop((session, staged));
        Ok(Response::new(session_pb(&record)))
    }

    #[instrument(skip_all, fields(rpc = "GetSession"))]
    async fn get_session(
        &self,
        req: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let p = caller(&req)?;
        let (r, s) = parse_session("name", &req.into_inner().name)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        let rec = self.state.store.get_session(&s).await?;
        if rec.recipient_id != r {
            return Err(ApiError::NotFound(format!("session {s} not found")).into());
        }
        Ok(Response::new(session_pb(&rec)))
    }

    #[instrument(skip_all, fields(rpc = "ListSessions"))]
    async fn list_sessions(
        &self,
        req: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let r = parse_recipient("parent", &req.parent)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        let kind: Option<SessionKind> = if req.kind == 0 {
            None
        } else {
            Some(session_kind("kind", req.kind)?)
        };
        let after = optional_unix_ms("recorded_after", req.recorded_after.as_ref())?;
        let before = optional_unix_ms("recorded_before", req.recorded_before.as_ref())?;
        let list = format!("ListSessions|{r}|{}|{after:?}|{before:?}", req.kind);
        let position = self.state.page_tokens.open(&list, &req.page_token)?;
        let page = self
            .state
            .store
            .list_sessions(
                &r,
                kind,
                after,
                before,
                page_size("page_size", req.page_size)?,
                position.as_deref(),
            )
            .await?;
        Ok(Response::new(pb::ListSessionsResponse {
            sessions: page.items.iter().map(session_pb).collect(),
            next_page_token: self.state.page_tokens.seal(&list, page.next_page_token)?,
        }))
    }

    type ReadSessionFramesStream = FrameStream;

    #[instrument(skip_all, fields(rpc = "ReadSessionFrames"))]
    async fn read_session_frames(
        &self,
        req: Request<pb::ReadSessionFramesRequest>,
    ) -> Result<Response<Self::ReadSessionFramesStream>, Status> {
        let p = caller(&req)?;
        let req = req.into_inner();
        let (r, s) = parse_session("name", &req.name)?;
        self.state.recipient_for(&p, &r, Action::Read).await?;
        if req.chunk_frames < 0 {
            return Err(invalid("chunk_frames", "must not be negative").into());
        }
        let chunk = if req.chunk_frames == 0 {
            1000
        } else {
            req.chunk_frames as usize
        };
        let rec = self.state.store.get_session(&s).await?;
        if rec.recipient_id != r {
            return Err(ApiError::NotFound(format!("session {s} not found")).into());
        }
        let session = self.state.store.load_session(&s).await?;
        let len = session.len();
        let stream = tokio_stream::iter((0..len).step_by(chunk)).map(move |start| {
            Ok(pb::ReadSessionFramesResponse {
                frames: (start..(start + chunk).min(len))
                    .map(|i| wire::frame_pb(&session, i))
                    .collect(),
            })
        });
        Ok(Response::new(Box::pin(stream)))
    }
}
