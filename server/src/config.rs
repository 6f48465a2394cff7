//! Server configuration: every flag also reads an environment variable.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

use trunkcal_engine::fusion::MAX_SENSORS;

use crate::store::{DEFAULT_PG_POOL_SIZE, Database};

/// The default of `--max-recording-skew-seconds`: five minutes, more than
/// a phone's clock drifts between syncs.
pub const DEFAULT_RECORDING_SKEW_SECONDS: u64 = 300;

#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

/// `trunkcal-server`: the calibration service.
#[derive(Parser, Debug, Clone)]
#[command(name = "trunkcal-server", version, about)]
pub struct Config {
    /// The database: a SQLite file (created with its migrations on first
    /// start), or a `postgres://` / `postgresql://` URL shared by replicas
    /// (migrated on start too; see `trunkcal-server migrate`).
    #[arg(long, env = "TRUNKCAL_DB", default_value = "./trunkcal.db")]
    pub db: Database,
    /// Connections this server keeps to PostgreSQL (SQLite uses its own few).
    #[arg(long, env = "TRUNKCAL_DB_POOL_SIZE", default_value_t = DEFAULT_PG_POOL_SIZE,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub db_pool_size: u32,
    /// Address to listen on (port 0 picks a free one).
    #[arg(long, env = "TRUNKCAL_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Background fit workers.
    #[arg(long, env = "TRUNKCAL_WORKERS", default_value_t = 2)]
    pub workers: usize,
    /// Log format (filter with RUST_LOG).
    #[arg(long, env = "TRUNKCAL_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Largest gRPC message accepted or sent, bytes.
    #[arg(long, env = "TRUNKCAL_MAX_MESSAGE_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// How long a worker's claim on a job lasts without a heartbeat, seconds.
    #[arg(long, env = "TRUNKCAL_JOB_LEASE_SECONDS", default_value_t = 30)]
    pub job_lease_seconds: u64,
    /// How long a Fuse recording's claim lasts without a renewal from its
    /// stream, seconds: past it any replica marks the recording interrupted
    /// (its stored chunks kept). Open streams renew it every third of this.
    #[arg(long, env = "TRUNKCAL_RECORDING_LEASE_SECONDS", default_value_t = 30)]
    pub recording_lease_seconds: u64,
    /// How long shutdown waits for streams and jobs before giving up, seconds.
    #[arg(long, env = "TRUNKCAL_SHUTDOWN_GRACE_SECONDS", default_value_t = 10)]
    pub shutdown_grace_seconds: u64,
    /// No authentication, for local development and the demo: every caller
    /// is an admin. Refused unless --listen is a loopback address.
    #[arg(long, env = "TRUNKCAL_INSECURE_LOCAL")]
    pub insecure_local: bool,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, env = "TRUNKCAL_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "TRUNKCAL_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Frames in one uploaded session.
    #[arg(long, env = "TRUNKCAL_MAX_SESSION_FRAMES", default_value_t = 5_000_000)]
    pub max_session_frames: usize,
    /// Frames in one Fuse batch.
    #[arg(long, env = "TRUNKCAL_MAX_FUSE_BATCH", default_value_t = 10_000)]
    pub max_fuse_batch: usize,
    /// Open Fuse streams, all callers together.
    #[arg(long, env = "TRUNKCAL_MAX_FUSE_STREAMS", default_value_t = 1024)]
    pub max_fuse_streams: usize,
    /// Open Fuse streams per token.
    #[arg(long, env = "TRUNKCAL_MAX_FUSE_STREAMS_PER_TOKEN", default_value_t = 8)]
    pub max_fuse_streams_per_token: usize,
    /// Days raw `wear` sessions are kept (their still-window summaries, which
    /// drift analysis reads, are kept for good); 0 keeps them forever.
    #[arg(long, env = "TRUNKCAL_WEAR_RETENTION_DAYS", default_value_t = 30)]
    pub wear_retention_days: u64,
    /// Sensors a recipient may have, 1 to 16 (the engine's limit).
    #[arg(long, env = "TRUNKCAL_MAX_SENSORS_PER_RECIPIENT", default_value_t = MAX_SENSORS)]
    pub max_sensors_per_recipient: usize,
    /// Frames one token may upload per minute (a token bucket holding a
    /// minute's worth): at least --max-session-frames, or the largest
    /// sessions could never be uploaded.
    #[arg(
        long,
        env = "TRUNKCAL_MAX_UPLOAD_FRAMES_PER_MINUTE",
        default_value_t = 6_000_000
    )]
    pub max_upload_frames_per_minute: u64,
    /// Uploads in progress per token.
    #[arg(long, env = "TRUNKCAL_MAX_UPLOADS_PER_TOKEN", default_value_t = 4)]
    pub max_uploads_per_token: usize,
    /// How far ahead of the server's clock an upload's `recorded_at` may be,
    /// in seconds (clock skew); later is INVALID_ARGUMENT. Raise it only to
    /// replay simulated months ahead of today.
    #[arg(long, env = "TRUNKCAL_MAX_RECORDING_SKEW_SECONDS", default_value_t = DEFAULT_RECORDING_SKEW_SECONDS)]
    pub max_recording_skew_seconds: u64,
    /// Bytes of frames the server holds for uploads and Fuse recordings in
    /// progress, all callers together (each frame is charged for its staged
    /// form and its copy at commit; see the README's limits table).
    #[arg(long, env = "TRUNKCAL_MAX_STAGED_BYTES", default_value_t = 2 * 1024 * 1024 * 1024)]
    pub max_staged_bytes: u64,
    /// Of `--max-staged-bytes`, the most one token holds at once (all its
    /// uploads and recordings together), so one caller can never take the
    /// whole budget from the others.
    #[arg(
        long,
        env = "TRUNKCAL_MAX_STAGED_BYTES_PER_TOKEN",
        default_value_t = 1024 * 1024 * 1024
    )]
    pub max_staged_bytes_per_token: u64,
    /// Frames one Fuse stream with `record: true` records; past it the
    /// recording is stored and the stream ends.
    #[arg(
        long,
        env = "TRUNKCAL_MAX_RECORDED_FRAMES",
        default_value_t = 2_000_000
    )]
    pub max_recorded_frames: usize,
    /// Frames one token may send through Fuse per minute (a token bucket
    /// holding a minute's worth).
    #[arg(
        long,
        env = "TRUNKCAL_MAX_FUSE_FRAMES_PER_MINUTE",
        default_value_t = 600_000
    )]
    pub max_fuse_frames_per_minute: u64,
    /// Longest wait for an upload's next message, seconds: an upload may take
    /// as long as it needs while it keeps sending.
    #[arg(long, env = "TRUNKCAL_UPLOAD_IDLE_SECONDS", default_value_t = 60)]
    pub upload_idle_seconds: u64,
    /// How often a Fuse stream commits its still-window summary (the drift
    /// monitor's evidence), seconds of stream time or of wall time, whichever
    /// comes first: a crash loses at most this much of a stream's evidence.
    #[arg(long, env = "TRUNKCAL_WEAR_CHECKPOINT_SECONDS", default_value_t = 300)]
    pub wear_checkpoint_seconds: u64,
    /// Largest the database file may grow, bytes (0: as far as the disk
    /// allows). Past it writes fail whole with RESOURCE_EXHAUSTED, as on a
    /// full disk, while reads and Fuse go on.
    #[arg(long, env = "TRUNKCAL_MAX_DB_BYTES", default_value_t = 0)]
    pub max_db_bytes: u64,
    /// Directory for scheduled online backups (made if missing); none: no
    /// scheduled backups. A backup is written at start and every
    /// --backup-every, checked, and renamed into place only when whole.
    #[arg(long, env = "TRUNKCAL_BACKUP_DIR")]
    pub backup_dir: Option<PathBuf>,
    /// How often to back up into --backup-dir, e.g. `6h`, `1day`.
    #[arg(long, env = "TRUNKCAL_BACKUP_EVERY", value_parser = humantime::parse_duration, default_value = "1day")]
    pub backup_every: Duration,
    /// Backups kept in --backup-dir (the newest); older ones are deleted.
    #[arg(long, env = "TRUNKCAL_BACKUP_KEEP", default_value_t = 7)]
    pub backup_keep: usize,
    /// Longest a call other than an upload or a stream may take, seconds.
    #[arg(long, env = "TRUNKCAL_REQUEST_TIMEOUT_SECONDS", default_value_t = 300)]
    pub request_timeout_seconds: u64,
}

impl Config {
    /// Defaults for tests and the in-process demo: a given database, an
    /// ephemeral loopback port, no authentication (`insecure_local`).
    pub fn for_database(db: impl Into<Database>) -> Self {
        Config {
            db: db.into(),
            db_pool_size: DEFAULT_PG_POOL_SIZE,
            listen: "127.0.0.1:0".parse().expect("valid address"),
            workers: 2,
            log_format: LogFormat::Text,
            max_message_bytes: 16 * 1024 * 1024,
            job_lease_seconds: 30,
            recording_lease_seconds: 30,
            shutdown_grace_seconds: 10,
            insecure_local: true,
            tls_cert: None,
            tls_key: None,
            max_session_frames: 5_000_000,
            max_fuse_batch: 10_000,
            max_fuse_streams: 1024,
            max_fuse_streams_per_token: 8,
            wear_retention_days: 30,
            max_sensors_per_recipient: MAX_SENSORS,
            max_upload_frames_per_minute: 6_000_000,
            max_uploads_per_token: 4,
            max_recording_skew_seconds: DEFAULT_RECORDING_SKEW_SECONDS,
            max_staged_bytes: 2 * 1024 * 1024 * 1024,
            max_staged_bytes_per_token: 1024 * 1024 * 1024,
            max_recorded_frames: 2_000_000,
            max_fuse_frames_per_minute: 600_000,
            upload_idle_seconds: 60,
            request_timeout_seconds: 300,
            wear_checkpoint_seconds: 300,
            max_db_bytes: 0,
            backup_dir: None,
            backup_every: Duration::from_secs(86_400),
            backup_keep: 7,
        }
    }

    /// At least a second: a zero idle limit would refuse every upload.
    pub fn upload_idle(&self) -> Duration {
        Duration::from_secs(self.upload_idle_seconds.max(1))
    }

    pub fn request_timeout(&self) -> Duration {
        Duration::from_secs(self.request_timeout_seconds.max(1))
    }

    /// At least a second: checkpointing on every batch would make every
    /// stream a stream of writes.
    pub fn wear_checkpoint(&self) -> Duration {
        Duration::from_secs(self.wear_checkpoint_seconds.max(1))
    }

    pub fn job_lease(&self) -> Duration {
        Duration::from_secs(self.job_lease_seconds.max(1))
    }

    pub fn recording_lease(&self) -> Duration {
        Duration::from_secs(self.recording_lease_seconds.max(1))
    }

    /// `None`: keep raw wear forever.
    pub fn wear_retention(&self) -> Option<Duration> {
        (self.wear_retention_days > 0)
            .then(|| Duration::from_secs(self.wear_retention_days.saturating_mul(86_400)))
    }

    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs(self.shutdown_grace_seconds)
    }
}
