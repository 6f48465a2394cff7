use std::pin::Pin;

use futures::Stream;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};
use tracing::{info, instrument};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::session_service_server::SessionService;
use trunkcal_proto::v1::upload_session_request::Part;

use super::ApiState;
use super::access::{Action, caller};
use super::convert::{
    frame_pb, page_size, page_token, parse_recipient, parse_session, raw_frame, session_kind,
    session_pb, unix_ms,
};
use super::error::{internal, invalid, store_status};
use crate::engine::calibration::{DEFAULT_HOLD_SECONDS, Method};
use crate::engine::fit::Solver;
use crate::engine::session::{RawFrame, Session, SessionError};
use crate::jobs::JobSpec;
use crate::monitor;
use crate::store::{NewSession, SessionFollowUp, SessionKind, UnixMs, WearSource};

#[derive(Debug, Clone)]
pub struct SessionsService {
    state: ApiState,
}

impl SessionsService {
    pub fn new(state: ApiState) -> Self {
        Self { state }
    }
}

/// A validation failure of a whole session, as the field it concerns.
pub(crate) fn session_error_status(e: SessionError) -> Status {
    let field = match &e {
        SessionError::NoSensors
        | SessionError::BadSensorName(_)
        | SessionError::DuplicateSensor(_) => "header.sensors".to_string(),
        SessionError::Empty => "chunk".to_string(),
        SessionError::TimeNotFinite { frame, .. } | SessionError::TimeBackwards { frame, .. } => {
            format!("frames[{frame}].t")
        }
        SessionError::ReferenceNotFinite { frame, field, .. } => format!("frames[{frame}].{field}"),
        SessionError::WrongSensorCount { frame, .. }
        | SessionError::PartialReading { frame, .. } => {
            format!("frames[{frame}].accel")
        }
        SessionError::UnknownLabel(_) => "label".to_string(),
    };
    invalid(&field, e)
}

type FrameStream =
    Pin<Box<dyn Stream<Item = Result<pb::ReadSessionFramesResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SessionService for SessionsService {
    /// Reads the whole stream, validates it, then stores it in one
    /// transaction: nothing is written before the client has sent
    /// everything, so a broken stream leaves nothing behind.
    #[instrument(skip_all, fields(rpc = "UploadSession", recipient_id, session_id))]
    async fn upload_session(
        &self,
        req: Request<Streaming<pb::UploadSessionRequest>>,
    ) -> Result<Response<pb::Session>, Status> {
        let p = caller(&req)?;
        let mut stream = req.into_inner();
        let header = match stream.message().await? {
            Some(pb::UploadSessionRequest {
                part: Some(Part::Header(h)),
            }) => h,
            _ => {
                return Err(invalid(
                    "header",
                    "the first message must carry the session header",
                ));
            }
        };
        let recipient_id = parse_recipient("header.parent", &header.parent)?;
        tracing::Span::current().record("recipient_id", recipient_id.as_str());
        let kind = session_kind("header.kind", header.kind)?;
        if !(header.sample_rate_hz.is_finite() && header.sample_rate_hz > 0.0) {
            return Err(invalid(
                "header.sample_rate_hz",
                "must be a positive number of hertz",
            ));
        }
        let recipient = self
            .state
            .recipient_for(&p, &recipient_id, Action::Upload(kind))
            .await?;
        let expected: Vec<&str> = recipient.sensors.iter().map(|s| s.name.as_str()).collect();
        if header.sensors != expected {
            return Err(invalid(
                "header.sensors",
                format!(
                    "{:?} must be the recipient's sensors in order: {:?}",
                    header.sensors, expected
                ),
            ));
        }
        let recorded_at = match &header.recorded_at {
            Some(t) => unix_ms("header.recorded_at", t)?,
            None => UnixMs::now(),
        };
        let n = expected.len();
        let mut frames: Vec<RawFrame> = Vec::new();
        let mut announced: Option<i64> = None;
        while let Some(msg) = stream.message().await? {
            if announced.is_some() {
                return Err(invalid("end", "must be the last message of the upload"));
            }
            match msg.part {
                Some(Part::End(end)) => announced = Some(end.frame_count),
                Some(Part::Chunk(chunk)) => {
                    if frames.len() + chunk.frames.len() > self.state.limits.max_session_frames {
                        return Err(Status::resource_exhausted(format!(
                            "max_session_frames: a session holds at most {} frames",
                            self.state.limits.max_session_frames
                        )));
                    }
                    for f in &chunk.frames {
                        frames.push(raw_frame(frames.len(), f, n)?);
                    }
                }
                Some(Part::Header(_)) => return Err(invalid("header", "sent twice")),
                None => return Err(invalid("part", "empty message")),
            }
        }
        match announced {
            None => {
                return Err(Status::aborted(
                    "end: the upload stream ended without its end message; nothing was stored \
                     (send UploadEnd with the frame count to commit)",
                ));
            }
            Some(n) if n != frames.len() as i64 => {
                return Err(invalid(
                    "end.frame_count",
                    format!(
                        "{n} frames announced, {} received; nothing was stored",
                        frames.len()
                    ),
                ));
            }
            Some(_) => {}
        }
        let session = Session::new(header.sensors.clone(), frames).map_err(session_error_status)?;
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
        // calibration job is queued in the same transaction.
        let answer_open_request = (kind == SessionKind::Goniometer).then(|| {
            Box::new(|session_id: &str| {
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
                })
                .expect("a job spec serialises")
            }) as Box<dyn FnOnce(&str) -> String + Send>
        });
        let (record, answered) = self
            .state
            .store
            .insert_session_with(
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
                },
            )
            .await
            .map_err(store_status)?;
        if let Some(a) = answered {
            info!(request = %a.request_id, job_id = %a.job.id, "goniometer session answers a recalibration request");
            self.state.events.queued(&a.job.id);
        }
        tracing::Span::current().record("session_id", record.id.as_str());
        info!(frames = session.len(), "session stored");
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
        let rec = self
            .state
            .store
            .get_session(&s)
            .await
            .map_err(store_status)?;
        if rec.recipient_id != r {
            return Err(Status::not_found(format!("session {s} not found")));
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
        let after = req
            .recorded_after
            .as_ref()
            .map(|t| unix_ms("recorded_after", t))
            .transpose()?;
        let before = req
            .recorded_before
            .as_ref()
            .map(|t| unix_ms("recorded_before", t))
            .transpose()?;
        let page = self
            .state
            .store
            .list_sessions(
                &r,
                kind,
                after,
                before,
                page_size("page_size", req.page_size)?,
                page_token(&req.page_token),
            )
            .await
            .map_err(store_status)?;
        Ok(Response::new(pb::ListSessionsResponse {
            sessions: page.items.iter().map(session_pb).collect(),
            next_page_token: page.next_page_token.unwrap_or_default(),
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
            return Err(invalid("chunk_frames", "must not be negative"));
        }
        let chunk = if req.chunk_frames == 0 {
            1000
        } else {
            req.chunk_frames as usize
        };
        let rec = self
            .state
            .store
            .get_session(&s)
            .await
            .map_err(store_status)?;
        if rec.recipient_id != r {
            return Err(Status::not_found(format!("session {s} not found")));
        }
        let session = self
            .state
            .store
            .load_session(&s)
            .await
            .map_err(store_status)?;
        let len = session.len();
        let stream = tokio_stream::iter((0..len).step_by(chunk)).map(move |start| {
            Ok(pb::ReadSessionFramesResponse {
                frames: (start..(start + chunk).min(len))
                    .map(|i| frame_pb(&session, i))
                    .collect(),
            })
        });
        Ok(Response::new(Box::pin(stream)))
    }
}
