//! The generated clients on one channel, and the calls most tests make:
//! a recipient, an upload, a job followed to its end, a token in a request.

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Streaming;
use tonic::transport::Channel;
use trunkcal_engine::session::Session;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::admin_service_client::AdminServiceClient;
use trunkcal_proto::v1::calibration_service_client::CalibrationServiceClient;
use trunkcal_proto::v1::drift_service_client::DriftServiceClient;
use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;
use trunkcal_proto::v1::job_service_client::JobServiceClient;
use trunkcal_proto::v1::recipient_service_client::RecipientServiceClient;
use trunkcal_proto::v1::session_service_client::SessionServiceClient;
use trunkcal_proto::wire::{flat_readings, frames_pb};

/// Fuse batches in the tests reach 10 001 frames; the default 4 MB would
/// cut them before the server's own limit could answer.
const FUSE_MESSAGE_BYTES: usize = 64 << 20;

#[derive(Debug, Clone)]
pub struct Clients {
    pub recipients: RecipientServiceClient<Channel>,
    pub sessions: SessionServiceClient<Channel>,
    pub calibrations: CalibrationServiceClient<Channel>,
    pub jobs: JobServiceClient<Channel>,
    pub admin: AdminServiceClient<Channel>,
    pub drift: DriftServiceClient<Channel>,
    pub fuse: FuseServiceClient<Channel>,
    pub channel: Channel,
}

impl Clients {
    pub fn new(ch: Channel) -> Clients {
        Clients {
            recipients: RecipientServiceClient::new(ch.clone()),
            sessions: SessionServiceClient::new(ch.clone()),
            calibrations: CalibrationServiceClient::new(ch.clone()),
            jobs: JobServiceClient::new(ch.clone()),
            admin: AdminServiceClient::new(ch.clone()),
            drift: DriftServiceClient::new(ch.clone()),
            fuse: FuseServiceClient::new(ch.clone())
                .max_decoding_message_size(FUSE_MESSAGE_BYTES)
                .max_encoding_message_size(FUSE_MESSAGE_BYTES),
            channel: ch,
        }
    }
}

/// An upload stream: the header, the frames in chunks of `chunk`, the end.
pub fn upload_messages(
    header: pb::SessionHeader,
    frames: Vec<pb::Frame>,
    chunk: usize,
) -> Vec<pb::UploadSessionRequest> {
    use pb::upload_session_request::Part;
    let mut msgs = vec![pb::UploadSessionRequest {
        part: Some(Part::Header(header)),
    }];
    for c in frames.chunks(chunk) {
        msgs.push(pb::UploadSessionRequest {
            part: Some(Part::Chunk(pb::FrameChunk { frames: c.to_vec() })),
        });
    }
    msgs.push(pb::UploadSessionRequest {
        part: Some(Part::End(pb::UploadEnd {
            frame_count: frames.len() as i64,
        })),
    });
    msgs
}

pub fn header(recipient: &str, kind: pb::SessionKind, session: &Session) -> pb::SessionHeader {
    pb::SessionHeader {
        parent: recipient.to_string(),
        kind: kind as i32,
        sample_rate_hz: 100.0,
        sensors: session.sensors().to_vec(),
        recorded_at: None,
        notes: String::new(),
        request_id: String::new(),
    }
}

/// Creates a recipient whose sensors are the session's, named `code`.
pub async fn create_recipient(c: &mut Clients, code: &str, sensors: &[String]) -> pb::Recipient {
    c.recipients
        .create_recipient(recipient_request(code, sensors))
        .await
        .expect("recipient created")
        .into_inner()
}

/// What [`create_recipient`] sends, for tests that expect a refusal.
pub fn recipient_request(code: &str, sensors: &[String]) -> pb::CreateRecipientRequest {
    pb::CreateRecipientRequest {
        recipient: Some(pb::Recipient {
            external_code: code.to_string(),
            display_name: format!("Recipient {code}"),
            sensors: sensors
                .iter()
                .map(|s| pb::Sensor {
                    name: s.clone(),
                    site: format!("site of {s}"),
                })
                .collect(),
            notes: "e2e".into(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

pub async fn upload(
    c: &mut Clients,
    recipient: &str,
    kind: pb::SessionKind,
    session: &Session,
) -> Result<pb::Session, tonic::Status> {
    let msgs = upload_messages(header(recipient, kind, session), frames_pb(session), 4096);
    c.sessions
        .upload_session(tokio_stream::iter(msgs))
        .await
        .map(|r| r.into_inner())
}

pub async fn start_calibration(
    c: &mut Clients,
    recipient: &str,
    spec: pb::CalibrationSpec,
) -> pb::Job {
    c.calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: recipient.into(),
            spec: Some(spec),
            ..Default::default()
        })
        .await
        .expect("calibration accepted")
        .into_inner()
}

/// Activates `version` in the name of `actor`.
pub async fn activate(c: &mut Clients, version: &str, actor: &str) -> pb::Calibration {
    c.calibrations
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: version.into(),
            actor: actor.into(),
            ..Default::default()
        })
        .await
        .expect("version activated")
        .into_inner()
}

pub async fn get_job(c: &mut Clients, job: &str) -> pb::Job {
    c.jobs
        .get_job(pb::GetJobRequest { name: job.into() })
        .await
        .expect("job found")
        .into_inner()
}

/// Follows WatchJob to the end and returns the final job.
pub async fn wait_for_job(c: &mut Clients, job: &str) -> pb::Job {
    let mut stream = c
        .jobs
        .watch_job(pb::WatchJobRequest { name: job.into() })
        .await
        .expect("watch starts")
        .into_inner();
    let mut last = None;
    while let Some(j) = stream.message().await.expect("watch stream healthy") {
        let done = j.done;
        last = Some(j);
        if done {
            break;
        }
    }
    let last = last.expect("at least one job update");
    assert!(last.done, "watch ended before the job was done: {last:?}");
    last
}

/// A request carrying `token` (or none) in the `authorization` metadata.
pub fn req<T>(msg: T, token: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    if let Some(t) = token {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

/// A Fuse stream left open: `open` sent first, then whatever the test sends
/// on the sender (which buffers `capacity` messages); the responses come on
/// the stream. The error is the call's, before any response.
pub async fn open_fuse(
    fuse: &mut FuseServiceClient<Channel>,
    open: pb::FuseOpen,
    token: Option<&str>,
    capacity: usize,
) -> Result<(mpsc::Sender<pb::FuseRequest>, Streaming<pb::FuseResponse>), tonic::Status> {
    let (tx, rx) = mpsc::channel(capacity);
    tx.send(fuse_open(open))
        .await
        .expect("the channel holds the opening");
    let inbound = fuse
        .fuse(req(ReceiverStream::new(rx), token))
        .await?
        .into_inner();
    Ok((tx, inbound))
}

pub fn fuse_open(open: pb::FuseOpen) -> pb::FuseRequest {
    pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Open(open)),
    }
}

pub fn fuse_batch(frames: Vec<pb::FuseFrame>) -> pb::FuseRequest {
    pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Batch(pb::FuseBatch { frames })),
    }
}

/// Frame `i` of `session` as a phone streams it to Fuse.
pub fn fuse_frame(session: &Session, i: usize) -> pb::FuseFrame {
    pb::FuseFrame {
        t: session.t(i),
        accel: flat_readings(session.frame_readings(i)),
    }
}

/// The frames `rows` of `session` as a phone streams them to Fuse.
pub fn fuse_frames(session: &Session, rows: impl Iterator<Item = usize>) -> Vec<pb::FuseFrame> {
    rows.map(|i| fuse_frame(session, i)).collect()
}

/// Bit-level equality of two f64s, so NaN dropouts compare equal to themselves.
pub fn same_bits(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}
