//! A typed async client of the trunkcal gRPC service.
//!
//! [`Client`] wraps one [`tonic::transport::Channel`] and the five generated
//! service clients. Every RPC has a method; methods return the protobuf
//! messages of `trunkcal_proto::v1` (re-exported as [`pb`]) or, where a Rust
//! type is more useful (a [`Session`] read back), the engine's types. List
//! methods follow `next_page_token` and return every item.
//!
//! Errors are [`ClientError`]: an unreachable server, a refused TLS
//! handshake, a gRPC status (with its canonical code name), a bad CSV file,
//! or a reply that breaks the protocol.
//!
//! How the channel is opened (TLS, a trusted CA) and the bearer token sent
//! with every request are [`crate::transport`]'s.

use std::future::Future;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use trunkcal_engine::session::{RawFrame, Session, SessionError};
use trunkcal_proto::v1::calibration_service_client::CalibrationServiceClient;
use trunkcal_proto::v1::drift_service_client::DriftServiceClient;
use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;
use trunkcal_proto::v1::job_service_client::JobServiceClient;
use trunkcal_proto::v1::recipient_service_client::RecipientServiceClient;
use trunkcal_proto::v1::session_service_client::SessionServiceClient;

use crate::csv::{CsvFileError, SessionFile};
use crate::transport::{BearerAuth, ConnectOptions, Token, connect_channel};
use trunkcal_proto::wire::{flat_readings, frame_pb};

pub use trunkcal_proto::v1 as pb;
pub use trunkcal_proto::wire;

/// The server's message size limit (16 MiB); the client accepts as much.
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;
/// Frames per uploaded chunk.
pub const UPLOAD_CHUNK_FRAMES: usize = 4096;
/// Frames per Fuse batch the server accepts at most.
pub const MAX_FUSE_BATCH: usize = 10_000;
/// The CLI's default server.
pub const DEFAULT_SERVER: &str = "http://127.0.0.1:50051";

/// What can go wrong talking to the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Nothing answered at the URL (the cause is kept for `--verbose`).
    #[error("server unreachable at {url}")]
    Connect {
        url: String,
        cause: tonic::transport::Error,
    },
    #[error("server unreachable at {url} (no answer within {timeout:?})")]
    Timeout { url: String, timeout: Duration },
    #[error("invalid server URL {url:?}: {message}")]
    BadUrl { url: String, message: String },
    /// The TLS handshake failed (`message` says why and what to try; the
    /// transport error is kept for `--verbose`).
    #[error("TLS handshake with {url} failed: {message}")]
    Tls {
        url: String,
        message: String,
        cause: tonic::transport::Error,
    },
    /// Connection options that cannot work: a bad token, CA file or TLS
    /// setting. Never contains the token.
    #[error("{0}")]
    Options(String),
    /// A gRPC status: `code` is its canonical name (`not_found`, …), then
    /// the server's message if it sent one.
    #[error("{code}{}", if message.is_empty() { String::new() } else { format!(": {message}") })]
    Status {
        code: &'static str,
        message: String,
        status: Box<tonic::Status>,
    },
    #[error(transparent)]
    Csv(#[from] CsvFileError),
    /// Frames (from the server or a file) that do not make a valid session.
    #[error("{context}: {source}")]
    Session {
        context: String,
        #[source]
        source: SessionError,
    },
    /// The server's reply breaks the protocol.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// A request that cannot be sent as given.
    #[error("{0}")]
    Invalid(String),
}

impl ClientError {
    /// What lies under the one-line message, for `--verbose`: the transport
    /// error's causes, or a status's details.
    pub fn detail(&self) -> Option<String> {
        match self {
            ClientError::Connect { cause, .. } | ClientError::Tls { cause, .. } => {
                Some(crate::transport::error_chain(cause))
            }
            ClientError::Status { status, .. } => Some(format!("{status:?}")),
            _ => None,
        }
    }

    /// The gRPC code, for a status error.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            ClientError::Status { status, .. } => Some(status.code()),
            _ => None,
        }
    }
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        ClientError::Status {
            code: code_name(s.code()),
            message: s.message().to_string(),
            status: Box::new(s),
        }
    }
}

/// The canonical snake_case name of a gRPC code (`not_found`).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "ok",
        Cancelled => "cancelled",
        Unknown => "unknown",
        InvalidArgument => "invalid_argument",
        DeadlineExceeded => "deadline_exceeded",
        NotFound => "not_found",
        AlreadyExists => "already_exists",
        PermissionDenied => "permission_denied",
        ResourceExhausted => "resource_exhausted",
        FailedPrecondition => "failed_precondition",
        Aborted => "aborted",
        OutOfRange => "out_of_range",
        Unimplemented => "unimplemented",
        Internal => "internal",
        Unavailable => "unavailable",
        DataLoss => "data_loss",
        Unauthenticated => "unauthenticated",
    }
}

pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// Every item of a paginated list, in order: `fetch` gets a page token ("" for
/// the first page) and returns that page's items and the next token ("" after
/// the last page).
async fn all_pages<T, Fut>(mut fetch: impl FnMut(String) -> Fut) -> Result<Vec<T>>
where
    Fut: Future<Output = Result<(Vec<T>, String)>>,
{
    let mut out = Vec::new();
    let mut token = String::new();
    loop {
        let (items, next) = fetch(token).await?;
        out.extend(items);
        if next.is_empty() {
            return Ok(out);
        }
        token = next;
    }
}

// ---------------------------------------------------------------------------
// Resource names

/// `x` or `recipients/x` → `recipients/x`.
pub fn recipient_name(id_or_name: &str) -> String {
    if id_or_name.starts_with("recipients/") {
        id_or_name.to_string()
    } else {
        format!("recipients/{id_or_name}")
    }
}

/// A session name, or a session id of `recipient`.
pub fn session_name(name: &str, recipient: Option<&str>) -> Result<String> {
    if name.contains('/') {
        return Ok(name.to_string());
    }
    match recipient {
        Some(r) => Ok(format!("{}/sessions/{name}", recipient_name(r))),
        None => Err(ClientError::Invalid(format!(
            "{name:?}: give the full session name (recipients/ID/sessions/ID) or --recipient"
        ))),
    }
}

/// A calibration name, or a version number of `recipient`.
pub fn calibration_name(name: &str, recipient: Option<&str>) -> Result<String> {
    if name.contains('/') {
        return Ok(name.to_string());
    }
    match recipient {
        Some(r) => Ok(format!("{}/calibrations/{name}", recipient_name(r))),
        None => Err(ClientError::Invalid(format!(
            "{name:?}: give the full calibration name (recipients/ID/calibrations/VERSION) or --recipient"
        ))),
    }
}

/// `x` or `jobs/x` → `jobs/x`.
pub fn job_name(id_or_name: &str) -> String {
    if id_or_name.starts_with("jobs/") {
        id_or_name.to_string()
    } else {
        format!("jobs/{id_or_name}")
    }
}

/// The recipient part of a `recipients/{r}/…` name.
pub fn parent_recipient(name: &str) -> Option<String> {
    let mut parts = name.split('/');
    match (parts.next(), parts.next()) {
        (Some("recipients"), Some(id)) if !id.is_empty() => Some(format!("recipients/{id}")),
        _ => None,
    }
}

// ---------------------------------------------------------------------------
// Frames

/// A frame read back from the server.
fn raw_frame(index: usize, f: &pb::Frame, sensors: usize) -> Result<RawFrame> {
    wire::raw_frame(index, f, sensors).map_err(|e| ClientError::Protocol(e.to_string()))
}

/// The session with its sensors in `order` (every sensor exactly once).
/// Values are moved, never recomputed, so they stay bit-identical.
pub fn reorder_sensors(session: &Session, order: &[String]) -> Result<Session> {
    if session.sensors() == order {
        return Ok(session.clone());
    }
    let mut sorted_have: Vec<&String> = session.sensors().iter().collect();
    let mut sorted_want: Vec<&String> = order.iter().collect();
    sorted_have.sort();
    sorted_want.sort();
    if sorted_have != sorted_want {
        return Err(ClientError::Invalid(format!(
            "the file's sensors {:?} are not the recipient's sensors {:?}",
            session.sensors(),
            order
        )));
    }
    let perm: Vec<usize> = order
        .iter()
        .map(|n| {
            session
                .sensors()
                .iter()
                .position(|s| s == n)
                .expect("same set")
        })
        .collect();
    let frames = (0..session.len())
        .map(|i| {
            let mut f = session.raw_frame(i);
            f.readings = perm.iter().map(|&k| f.readings[k]).collect();
            f
        })
        .collect();
    Session::new(order.to_vec(), frames).map_err(|source| ClientError::Session {
        context: "reordered session".into(),
        source,
    })
}

/// The sample rate a session was recorded at: the reciprocal of the median
/// positive time step, rounded to a whole number of hertz when within 0.1%.
pub fn estimate_sample_rate(s: &Session) -> Option<f64> {
    let mut dt: Vec<f64> = s
        .times()
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .collect();
    if dt.is_empty() {
        return None;
    }
    let mid = dt.len() / 2;
    let (_, m, _) = dt.select_nth_unstable_by(mid, f64::total_cmp);
    let hz = 1.0 / *m;
    let rounded = hz.round();
    Some(
        if rounded > 0.0 && ((hz - rounded) / rounded).abs() < 1e-3 {
            rounded
        } else {
            hz
        },
    )
}

// ---------------------------------------------------------------------------
// Requests with several optional parts

/// A recipient to create.
#[derive(Clone, Debug, Default)]
pub struct NewRecipient {
    pub external_code: String,
    pub display_name: String,
    /// (name, site) in order.
    pub sensors: Vec<(String, String)>,
    pub notes: String,
}

/// Options of [`Client::upload_session`].
#[derive(Clone, Debug)]
pub struct UploadOptions {
    pub notes: String,
    /// `None`: estimated from the frame times.
    pub sample_rate_hz: Option<f64>,
    /// `None`: the server's now.
    pub recorded_at: Option<prost_types::Timestamp>,
    pub chunk_frames: usize,
}

impl Default for UploadOptions {
    fn default() -> Self {
        UploadOptions {
            notes: String::new(),
            sample_rate_hz: None,
            recorded_at: None,
            chunk_frames: UPLOAD_CHUNK_FRAMES,
        }
    }
}

/// What [`Client::upload_session`] accepts: a session, or a file read with
/// [`crate::csv::read_session_path`].
pub trait AsSession {
    fn as_session(&self) -> &Session;
}

impl AsSession for Session {
    fn as_session(&self) -> &Session {
        self
    }
}

impl AsSession for SessionFile {
    fn as_session(&self) -> &Session {
        &self.session
    }
}

/// How a Fuse stream is opened.
#[derive(Clone, Debug, Default)]
pub struct FuseOptions {
    /// 0: the active calibration.
    pub version: i64,
    pub fusion: pb::Fusion,
    pub all_fusions: bool,
    pub record: bool,
    pub sample_rate_hz: f64,
}

// ---------------------------------------------------------------------------
// The client

/// The transport under every service stub: the channel, with the bearer
/// token added to each request.
pub type AuthChannel = InterceptedService<Channel, BearerAuth>;

/// A connection to a trunkcal server. Cheap to clone. `Debug` never shows
/// the token.
#[derive(Clone, Debug)]
pub struct Client {
    url: String,
    channel: Channel,
    auth: BearerAuth,
    recipients: RecipientServiceClient<AuthChannel>,
    sessions: SessionServiceClient<AuthChannel>,
    calibrations: CalibrationServiceClient<AuthChannel>,
    jobs: JobServiceClient<AuthChannel>,
    fuse: FuseServiceClient<AuthChannel>,
    drift: DriftServiceClient<AuthChannel>,
}

macro_rules! limited {
    ($client:ident, $channel:expr, $auth:expr) => {
        $client::with_interceptor($channel, $auth.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    };
}

impl Client {
    /// Connects (eagerly: an unreachable server fails here) within
    /// `timeout`, without a token and, for `https://`, trusting the system's
    /// roots.
    pub async fn connect(url: &str, timeout: Duration) -> Result<Client> {
        Self::connect_with(url, &ConnectOptions::new().timeout(timeout)).await
    }

    /// Connects as `opts` say: the token is checked before anything is sent
    /// (a token that cannot be metadata fails here, not on the first call),
    /// then the channel is opened eagerly with [`connect_channel`].
    pub async fn connect_with(url: &str, opts: &ConnectOptions) -> Result<Client> {
        let auth = BearerAuth::new(opts.token.as_ref())?;
        let channel = connect_channel(url, opts).await?;
        Ok(Self::build(url, channel, auth))
    }

    /// A client on an existing channel, without a token.
    pub fn from_channel(url: &str, channel: Channel) -> Client {
        Self::build(url, channel, BearerAuth::default())
    }

    /// The same connection with another token (`None`: none).
    pub fn with_token(&self, token: Option<&Token>) -> Result<Client> {
        Ok(Self::build(
            &self.url,
            self.channel.clone(),
            BearerAuth::new(token)?,
        ))
    }

    fn build(url: &str, channel: Channel, auth: BearerAuth) -> Client {
        Client {
            url: url.to_string(),
            recipients: limited!(RecipientServiceClient, channel.clone(), auth),
            sessions: limited!(SessionServiceClient, channel.clone(), auth),
            calibrations: limited!(CalibrationServiceClient, channel.clone(), auth),
            jobs: limited!(JobServiceClient, channel.clone(), auth),
            fuse: limited!(FuseServiceClient, channel.clone(), auth),
            drift: limited!(DriftServiceClient, channel.clone(), auth),
            channel,
            auth,
        }
    }

    /// The underlying channel (no token on it), e.g. for health checks.
    pub fn channel(&self) -> &Channel {
        &self.channel
    }

    /// Whether requests carry a bearer token.
    pub fn has_token(&self) -> bool {
        self.auth.has_token()
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    // -- recipients ----------------------------------------------------------

    pub async fn create_recipient(&self, r: NewRecipient) -> Result<pb::Recipient> {
        let req = pb::CreateRecipientRequest {
            recipient: Some(pb::Recipient {
                external_code: r.external_code,
                display_name: r.display_name,
                sensors: r
                    .sensors
                    .into_iter()
                    .map(|(name, site)| pb::Sensor { name, site })
                    .collect(),
                notes: r.notes,
                ..Default::default()
            }),
        };
        Ok(self
            .recipients
            .clone()
            .create_recipient(req)
            .await?
            .into_inner())
    }

    /// `name`: `recipients/{id}` or the bare id.
    pub async fn get_recipient(&self, name: &str) -> Result<pb::Recipient> {
        let req = pb::GetRecipientRequest {
            name: recipient_name(name),
        };
        Ok(self
            .recipients
            .clone()
            .get_recipient(req)
            .await?
            .into_inner())
    }

    /// Every recipient (all pages).
    pub async fn list_recipients(&self) -> Result<Vec<pb::Recipient>> {
        all_pages(|page_token| {
            let mut client = self.recipients.clone();
            let req = pb::ListRecipientsRequest {
                page_size: 1000,
                page_token,
            };
            async move {
                let resp = client.list_recipients(req).await?.into_inner();
                Ok((resp.recipients, resp.next_page_token))
            }
        })
        .await
    }

    /// Updates the fields given (`None` leaves a field alone).
    pub async fn update_recipient(
        &self,
        name: &str,
        display_name: Option<String>,
        notes: Option<String>,
    ) -> Result<pb::Recipient> {
        let mut paths = Vec::new();
        if display_name.is_some() {
            paths.push("display_name".to_string());
        }
        if notes.is_some() {
            paths.push("notes".to_string());
        }
        let req = pb::UpdateRecipientRequest {
            recipient: Some(pb::Recipient {
                name: recipient_name(name),
                display_name: display_name.unwrap_or_default(),
                notes: notes.unwrap_or_default(),
                ..Default::default()
            }),
            update_mask: Some(prost_types::FieldMask { paths }),
        };
        Ok(self
            .recipients
            .clone()
            .update_recipient(req)
            .await?
            .into_inner())
    }

    // -- sessions ------------------------------------------------------------

    /// Streams a session to the server: a header, then chunks of
    /// `opts.chunk_frames` frames. The session's sensors must be the
    /// recipient's (in any order: they are put in the recipient's order).
    /// `progress(sent, total)` is called after each chunk is handed to the
    /// transport.
    pub async fn upload_session(
        &self,
        recipient: &str,
        kind: pb::SessionKind,
        session: &impl AsSession,
        opts: &UploadOptions,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<pb::Session> {
        let parent = recipient_name(recipient);
        let r = self.get_recipient(&parent).await?;
        let order: Vec<String> = r.sensors.iter().map(|s| s.name.clone()).collect();
        let given = session.as_session();
        let reordered;
        let session = if given.sensors() == order.as_slice() {
            given
        } else {
            reordered = reorder_sensors(given, &order)?;
            &reordered
        };
        let sample_rate_hz = match opts.sample_rate_hz {
            Some(hz) => hz,
            None => estimate_sample_rate(session).ok_or_else(|| {
                ClientError::Invalid(
                    "cannot tell the sample rate from the frame times: give it".into(),
                )
            })?,
        };
        let chunk = opts.chunk_frames.clamp(1, 100_000);
        let header = pb::UploadSessionRequest {
            part: Some(pb::upload_session_request::Part::Header(
                pb::SessionHeader {
                    parent,
                    kind: kind as i32,
                    sample_rate_hz,
                    sensors: order,
                    recorded_at: opts.recorded_at,
                    notes: opts.notes.clone(),
                },
            )),
        };
        let (tx, rx) = mpsc::channel(2);
        let total = session.len();
        let producer = async move {
            if tx.send(header).await.is_err() {
                return;
            }
            let mut start = 0;
            while start < total {
                let end = (start + chunk).min(total);
                let msg = pb::UploadSessionRequest {
                    part: Some(pb::upload_session_request::Part::Chunk(pb::FrameChunk {
                        frames: (start..end).map(|i| frame_pb(session, i)).collect(),
                    })),
                };
                if tx.send(msg).await.is_err() {
                    // The call ended early; its status says why.
                    return;
                }
                progress(end, total);
                start = end;
            }
            // The explicit commit: without it the server stores nothing.
            let _ = tx
                .send(pb::UploadSessionRequest {
                    part: Some(pb::upload_session_request::Part::End(pb::UploadEnd {
                        frame_count: total as i64,
                    })),
                })
                .await;
        };
        let mut client = self.sessions.clone();
        let call = client.upload_session(ReceiverStream::new(rx));
        // The call's outcome decides; a producer still waiting to send when
        // the server has already answered (an early error) is dropped.
        let (_, resp) = drive(producer, call).await;
        Ok(resp?.into_inner())
    }

    pub async fn get_session(&self, name: &str) -> Result<pb::Session> {
        Ok(self
            .sessions
            .clone()
            .get_session(pb::GetSessionRequest {
                name: name.to_string(),
            })
            .await?
            .into_inner())
    }

    /// Every session of a recipient, optionally of one kind.
    pub async fn list_sessions(
        &self,
        recipient: &str,
        kind: pb::SessionKind,
    ) -> Result<Vec<pb::Session>> {
        all_pages(|page_token| {
            let mut client = self.sessions.clone();
            let req = pb::ListSessionsRequest {
                parent: recipient_name(recipient),
                page_size: 1000,
                page_token,
                kind: kind as i32,
                recorded_after: None,
                recorded_before: None,
            };
            async move {
                let resp = client.list_sessions(req).await?.into_inner();
                Ok((resp.sessions, resp.next_page_token))
            }
        })
        .await
    }

    /// The raw ReadSessionFrames stream.
    pub async fn read_session_frames(
        &self,
        name: &str,
        chunk_frames: i32,
    ) -> Result<tonic::Streaming<pb::ReadSessionFramesResponse>> {
        Ok(self
            .sessions
            .clone()
            .read_session_frames(pb::ReadSessionFramesRequest {
                name: name.to_string(),
                chunk_frames,
            })
            .await?
            .into_inner())
    }

    /// Reads a stored session back, frames bit-identical to the upload.
    pub async fn export_session(&self, name: &str) -> Result<(pb::Session, Session)> {
        let meta = self.get_session(name).await?;
        let n = meta.sensors.len();
        let mut stream = self.read_session_frames(name, 4096).await?;
        let mut frames = Vec::with_capacity(meta.stats.as_ref().map_or(0, |s| s.frames) as usize);
        while let Some(msg) = stream.next().await {
            for f in &msg?.frames {
                frames.push(raw_frame(frames.len(), f, n)?);
            }
        }
        let session =
            Session::new(meta.sensors.clone(), frames).map_err(|source| ClientError::Session {
                context: format!("{name} as read back"),
                source,
            })?;
        Ok((meta, session))
    }

    // -- calibrations --------------------------------------------------------

    /// Queues a fit; returns its job at once.
    pub async fn start_calibration(
        &self,
        recipient: &str,
        spec: pb::CalibrationSpec,
    ) -> Result<pb::Job> {
        Ok(self
            .calibrations
            .clone()
            .start_calibration(pb::StartCalibrationRequest {
                parent: recipient_name(recipient),
                spec: Some(spec),
            })
            .await?
            .into_inner())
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

    pub async fn activate_calibration(&self, name: &str, actor: &str) -> Result<pb::Calibration> {
        Ok(self
            .calibrations
            .clone()
            .activate_calibration(pb::ActivateCalibrationRequest {
                name: name.to_string(),
                actor: actor.to_string(),
            })
            .await?
            .into_inner())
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

    // -- drift ---------------------------------------------------------------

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

    pub async fn reweight_calibration(&self, name: &str, exclude: &[String]) -> Result<pb::Job> {
        Ok(self
            .drift
            .clone()
            .reweight_calibration(pb::ReweightCalibrationRequest {
                name: name.to_string(),
                exclude_sensors: exclude.to_vec(),
            })
            .await?
            .into_inner())
    }

    /// `base` empty: the active version; `sensors` empty: those whose
    /// rotation changed by more than 3°.
    pub async fn refit_moved_sensors(
        &self,
        candidate: &str,
        base: &str,
        sensors: &[String],
    ) -> Result<pb::Job> {
        Ok(self
            .drift
            .clone()
            .refit_moved_sensors(pb::RefitMovedSensorsRequest {
                candidate: candidate.to_string(),
                base: base.to_string(),
                sensors: sensors.to_vec(),
            })
            .await?
            .into_inner())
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

    pub async fn request_recalibration(
        &self,
        recipient: &str,
        reason: &str,
    ) -> Result<pb::RecalibrationRequest> {
        Ok(self
            .drift
            .clone()
            .request_recalibration(pb::RequestRecalibrationRequest {
                recipient: recipient_name(recipient),
                reason: reason.to_string(),
            })
            .await?
            .into_inner())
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

    pub async fn resolve_recalibration_request(
        &self,
        name: &str,
        resolution: &str,
        activate: bool,
    ) -> Result<pb::RecalibrationRequest> {
        Ok(self
            .drift
            .clone()
            .resolve_recalibration_request(pb::ResolveRecalibrationRequestRequest {
                name: name.to_string(),
                resolution: resolution.to_string(),
                activate,
            })
            .await?
            .into_inner())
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

    // -- jobs ----------------------------------------------------------------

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

    // -- fuse ----------------------------------------------------------------

    /// Opens a Fuse stream; returns once the server has answered `opened`.
    pub async fn open_fuse(&self, recipient: &str, opts: &FuseOptions) -> Result<FuseStream> {
        let (tx, rx) = mpsc::channel(4);
        let open = pb::FuseRequest {
            msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
                recipient: recipient_name(recipient),
                version: opts.version,
                fusion: opts.fusion as i32,
                all_fusions: opts.all_fusions,
                record: opts.record,
                sample_rate_hz: opts.sample_rate_hz,
            })),
        };
        tx.send(open)
            .await
            .map_err(|_| ClientError::Protocol("fuse request channel closed".into()))?;
        let mut inbound = self
            .fuse
            .clone()
            .fuse(ReceiverStream::new(rx))
            .await?
            .into_inner();
        let opened = match inbound.next().await {
            Some(Ok(pb::FuseResponse {
                msg: Some(pb::fuse_response::Msg::Opened(o)),
            })) => o,
            Some(Ok(other)) => {
                return Err(ClientError::Protocol(format!(
                    "Fuse answered {other:?} before opened"
                )));
            }
            Some(Err(s)) => return Err(s.into()),
            None => return Err(ClientError::Protocol("Fuse stream ended at once".into())),
        };
        Ok(FuseStream {
            opened,
            sender: FuseSender { tx },
            receiver: FuseReceiver { inbound },
        })
    }

    /// Fuses `frames` through one stream, pipelined: batches of `batch`
    /// frames are sent while earlier results come back. With `pace`, frame
    /// `t` is sent no earlier than `t / pace` seconds after the start (1.0 is
    /// real time). `progress(done, total)` follows the results.
    pub async fn fuse_frames(
        &self,
        recipient: &str,
        opts: &FuseOptions,
        frames: &[pb::FuseFrame],
        batch: usize,
        pace: Option<f64>,
        progress: impl FnMut(usize, usize),
    ) -> Result<FuseResult> {
        let stream = self.open_fuse(recipient, opts).await?;
        let opened = stream.opened.clone();
        let (sender, receiver) = stream.split();
        let batch = batch.clamp(1, MAX_FUSE_BATCH);
        let send = async move {
            let start = tokio::time::Instant::now();
            let t0 = frames.first().map_or(0.0, |f| f.t);
            for chunk in frames.chunks(batch) {
                if let Some(speed) = pace.filter(|s| *s > 0.0) {
                    let due = (chunk[0].t - t0).max(0.0) / speed;
                    tokio::time::sleep_until(start + Duration::from_secs_f64(due)).await;
                }
                sender.send(chunk.to_vec()).await?;
            }
            drop(sender);
            Ok::<(), ClientError>(())
        };
        let total = frames.len();
        let receive = collect_fused(receiver, total, progress);
        let (sent, received) = drive(send, receive).await;
        // The server's own status says more than a closed channel.
        let (fused, recorded_session) = received?;
        if let Some(Err(e)) = sent {
            return Err(e);
        }
        if fused.len() != total {
            return Err(ClientError::Protocol(format!(
                "Fuse returned {} frames for {total}",
                fused.len()
            )));
        }
        Ok(FuseResult {
            opened,
            frames: fused,
            recorded_session,
        })
    }
}

/// Polls `send` and `receive` together until `receive` is done, which
/// decides: the sender (if it has not finished) is dropped then. Returns the
/// sender's output if it finished, and the receiver's.
pub async fn drive<S: Future, R: Future>(send: S, receive: R) -> (Option<S::Output>, R::Output) {
    tokio::pin!(send, receive);
    let mut sent = None;
    loop {
        tokio::select! {
            s = &mut send, if sent.is_none() => sent = Some(s),
            r = &mut receive => return (sent, r),
        }
    }
}

async fn collect_fused(
    mut receiver: FuseReceiver,
    total: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Vec<pb::FusedFrame>, Option<String>)> {
    let mut out = Vec::with_capacity(total);
    let mut recorded = None;
    while let Some(ev) = receiver.next().await? {
        match ev {
            FuseEvent::Batch(frames) => {
                out.extend(frames);
                progress(out.len(), total);
            }
            FuseEvent::Recorded(name) => recorded = Some(name),
        }
    }
    Ok((out, recorded))
}

/// What [`Client::fuse_frames`] returns.
#[derive(Clone, Debug)]
pub struct FuseResult {
    pub opened: pb::FuseOpened,
    /// One per input frame, in order.
    pub frames: Vec<pb::FusedFrame>,
    /// When recording: the stored `wear` session.
    pub recorded_session: Option<String>,
}

/// An open Fuse stream.
#[derive(Debug)]
pub struct FuseStream {
    /// The server's answer to `open`: version, fusion, sensor order.
    pub opened: pb::FuseOpened,
    sender: FuseSender,
    receiver: FuseReceiver,
}

impl FuseStream {
    /// Separate halves, so that sending and receiving can run concurrently.
    pub fn split(self) -> (FuseSender, FuseReceiver) {
        (self.sender, self.receiver)
    }
}

/// The sending half: batches of frames. Dropping it closes the client side.
#[derive(Debug, Clone)]
pub struct FuseSender {
    tx: mpsc::Sender<pb::FuseRequest>,
}

impl FuseSender {
    /// Sends one batch (at most [`MAX_FUSE_BATCH`] frames).
    pub async fn send(&self, frames: Vec<pb::FuseFrame>) -> Result<()> {
        if frames.len() > MAX_FUSE_BATCH {
            return Err(ClientError::Invalid(format!(
                "{} frames in one batch: at most {MAX_FUSE_BATCH}",
                frames.len()
            )));
        }
        self.tx
            .send(pb::FuseRequest {
                msg: Some(pb::fuse_request::Msg::Batch(pb::FuseBatch { frames })),
            })
            .await
            .map_err(|_| ClientError::Protocol("the Fuse stream is closed".into()))
    }
}

/// One response of a Fuse stream after `opened`.
#[derive(Clone, Debug, PartialEq)]
pub enum FuseEvent {
    /// The fused frames of one batch, in order.
    Batch(Vec<pb::FusedFrame>),
    /// The recorded session's name (last, when recording).
    Recorded(String),
}

/// The receiving half.
#[derive(Debug)]
pub struct FuseReceiver {
    inbound: tonic::Streaming<pb::FuseResponse>,
}

impl FuseReceiver {
    /// The next response; `None` once the server has closed the stream.
    pub async fn next(&mut self) -> Result<Option<FuseEvent>> {
        match self.inbound.next().await {
            None => Ok(None),
            Some(Err(s)) => Err(s.into()),
            Some(Ok(pb::FuseResponse { msg })) => match msg {
                Some(pb::fuse_response::Msg::Batch(b)) => Ok(Some(FuseEvent::Batch(b.frames))),
                Some(pb::fuse_response::Msg::RecordedSession(n)) => {
                    Ok(Some(FuseEvent::Recorded(n)))
                }
                Some(pb::fuse_response::Msg::Opened(_)) => {
                    Err(ClientError::Protocol("Fuse sent opened twice".into()))
                }
                None => Err(ClientError::Protocol("empty Fuse response".into())),
            },
        }
    }
}

/// Frames of a session as Fuse input.
pub fn fuse_frames_of(s: &Session) -> Vec<pb::FuseFrame> {
    (0..s.len())
        .map(|i| pb::FuseFrame {
            t: s.t(i),
            accel: flat_readings(s.frame_readings(i)),
        })
        .collect()
}

/// `mocap`, `goniometer`, `wear`.
pub fn session_kind_name(k: pb::SessionKind) -> &'static str {
    match k {
        pb::SessionKind::Unspecified => "unspecified",
        pb::SessionKind::Mocap => "mocap",
        pb::SessionKind::Goniometer => "goniometer",
        pb::SessionKind::Wear => "wear",
    }
}

/// `weighted`, `townsend`, `gain` (`default` when unspecified).
pub fn fusion_name(f: pb::Fusion) -> &'static str {
    match f {
        pb::Fusion::Unspecified => "default",
        pb::Fusion::Weighted => "weighted",
        pb::Fusion::Townsend => "townsend",
        pb::Fusion::Gain => "gain",
    }
}

pub fn method_name(m: pb::CalibrationMethod) -> &'static str {
    match m {
        pb::CalibrationMethod::Unspecified => "unspecified",
        pb::CalibrationMethod::Mocap => "mocap",
        pb::CalibrationMethod::Goniometer => "goniometer",
    }
}

pub fn solver_name(s: pb::Solver) -> &'static str {
    match s {
        pb::Solver::Unspecified | pb::Solver::Exact => "exact",
        pb::Solver::Paper => "paper",
    }
}

pub fn job_state_name(s: pb::JobState) -> &'static str {
    match s {
        pb::JobState::Unspecified => "unspecified",
        pb::JobState::Queued => "queued",
        pb::JobState::Running => "running",
        pb::JobState::Succeeded => "succeeded",
        pb::JobState::Failed => "failed",
        pb::JobState::Cancelled => "cancelled",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn session(sensors: &[&str]) -> Session {
        let frames = (0..5)
            .map(|i| RawFrame {
                t: i as f64 * 0.01,
                trial: 0,
                label: None,
                ref_pitch: Some(i as f64),
                ref_roll: None,
                readings: (0..sensors.len())
                    .map(|k| Vector3::new(k as f64, 0.1 * i as f64, 1.0))
                    .collect(),
            })
            .collect();
        Session::new(sensors.iter().map(|s| s.to_string()).collect(), frames).unwrap()
    }

    #[test]
    fn names_resolve() {
        assert_eq!(recipient_name("ab"), "recipients/ab");
        assert_eq!(recipient_name("recipients/ab"), "recipients/ab");
        assert_eq!(
            session_name("s1", Some("ab")).unwrap(),
            "recipients/ab/sessions/s1"
        );
        assert!(session_name("s1", None).is_err());
        assert_eq!(
            calibration_name("3", Some("recipients/ab")).unwrap(),
            "recipients/ab/calibrations/3"
        );
        assert_eq!(job_name("j"), "jobs/j");
        assert_eq!(
            parent_recipient("recipients/ab/sessions/x").as_deref(),
            Some("recipients/ab")
        );
        assert_eq!(parent_recipient("jobs/x"), None);
    }

    #[test]
    fn frames_round_trip_bit_for_bit() {
        let s = session(&["a", "b"]);
        let back: Vec<RawFrame> = (0..s.len())
            .map(|i| raw_frame(i, &frame_pb(&s, i), 2).unwrap())
            .collect();
        assert_eq!(Session::new(s.sensors().to_vec(), back).unwrap(), s);
    }

    #[test]
    fn reorders_sensors_by_name() {
        let s = session(&["a", "b", "c"]);
        let r = reorder_sensors(&s, &["c".into(), "a".into(), "b".into()]).unwrap();
        assert_eq!(r.sensors(), ["c", "a", "b"]);
        assert_eq!(r.frame_readings(2)[0], s.frame_readings(2)[2]);
        assert_eq!(r.frame_readings(2)[1], s.frame_readings(2)[0]);
        assert!(reorder_sensors(&s, &["a".into(), "b".into()]).is_err());
    }

    #[test]
    fn sample_rate_from_times() {
        assert_eq!(estimate_sample_rate(&session(&["a"])), Some(100.0));
    }

    #[test]
    fn status_errors_name_their_code() {
        let e: ClientError = tonic::Status::not_found("recipient x not found").into();
        assert_eq!(e.to_string(), "not_found: recipient x not found");
        assert_eq!(e.code(), Some(tonic::Code::NotFound));
        let e: ClientError = tonic::Status::unimplemented("").into();
        assert_eq!(e.to_string(), "unimplemented");
    }
}
