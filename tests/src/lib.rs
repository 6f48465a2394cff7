//! Harness for the end-to-end tests: a real `trunkcal-server` (the library's
//! `Server`, the same one the binary runs) on an ephemeral loopback port with
//! a temporary SQLite file, and the generated gRPC clients talking to it over
//! TCP.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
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
use trunkcal_server::auth::{generate_secret, hash_secret};
use trunkcal_server::config::Config;
use trunkcal_server::service::Server;
use trunkcal_server::store::{NewToken, Store, TokenScope};

/// A running server and its database file.
#[derive(Debug)]
pub struct TestServer {
    pub addr: SocketAddr,
    pub db: PathBuf,
    shutdown: CancellationToken,
    task: Option<JoinHandle<()>>,
}

impl TestServer {
    /// Starts a server on `db` (created and migrated if new).
    pub async fn start(db: &Path) -> TestServer {
        Self::start_with(Config::for_database(db.to_path_buf())).await
    }

    pub async fn start_with(config: Config) -> TestServer {
        let db = config.db.clone();
        let server = Server::build(config).await.expect("server builds");
        let addr = server.local_addr();
        let shutdown = server.shutdown_token();
        let task = tokio::spawn(async move { server.run().await.expect("server runs") });
        TestServer {
            addr,
            db,
            shutdown,
            task: Some(task),
        }
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.url())
            .expect("valid url")
            .connect()
            .await
            .expect("server accepts connections")
    }

    pub async fn clients(&self) -> Clients {
        let ch = self.channel().await;
        Clients {
            recipients: RecipientServiceClient::new(ch.clone()),
            sessions: SessionServiceClient::new(ch.clone()),
            calibrations: CalibrationServiceClient::new(ch.clone()),
            jobs: JobServiceClient::new(ch.clone()),
            admin: AdminServiceClient::new(ch.clone()),
            drift: DriftServiceClient::new(ch.clone()),
            fuse: FuseServiceClient::new(ch.clone())
                .max_decoding_message_size(64 << 20)
                .max_encoding_message_size(64 << 20),
            channel: ch,
        }
    }

    /// Graceful shutdown; waits until the server has stopped.
    pub async fn stop(mut self) {
        self.shutdown.cancel();
        if let Some(task) = self.task.take() {
            task.await.expect("server task ends cleanly");
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.shutdown.cancel();
    }
}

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

pub use trunkcal_proto::wire::frames_pb;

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
    }
}

/// Creates a recipient whose sensors are the session's, named `code`.
pub async fn create_recipient(c: &mut Clients, code: &str, sensors: &[String]) -> pb::Recipient {
    c.recipients
        .create_recipient(pb::CreateRecipientRequest {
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
        })
        .await
        .expect("recipient created")
        .into_inner()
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

/// The first admin token, made on the database as `trunkcal-server token
/// create --role admin` does; returns its secret.
pub async fn bootstrap_admin(db: &Path) -> String {
    let store = Store::open(db).await.unwrap();
    let secret = generate_secret();
    store
        .insert_token(
            NewToken {
                scope: TokenScope::Admin,
                label: "bootstrap".into(),
                expires_at: None,
                created_by: "test".into(),
            },
            &hash_secret(&secret),
        )
        .await
        .unwrap();
    store.close().await;
    secret
}

/// Bit-level equality of two f64s, so NaN dropouts compare equal to themselves.
pub fn same_bits(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}
