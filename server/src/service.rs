//! Assembles and runs the gRPC server: every service with finite message
//! limits, health checking, reflection, a trace span per RPC, the job
//! workers, and graceful shutdown.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::{info, info_span, warn};
use trunkcal_proto::v1::calibration_service_server::CalibrationServiceServer;
use trunkcal_proto::v1::fuse_service_server::FuseServiceServer;
use trunkcal_proto::v1::job_service_server::JobServiceServer;
use trunkcal_proto::v1::recipient_service_server::RecipientServiceServer;
use trunkcal_proto::v1::session_service_server::SessionServiceServer;

use trunkcal_proto::v1::admin_service_server::AdminServiceServer;
use trunkcal_proto::v1::drift_service_server::DriftServiceServer;

use crate::api::{
    AdminsService, ApiState, AuthLayer, CalibrationsService, DeadlineLayer, DriftsService,
    FuseStreamService, JobsService, Limits, PageTokens, RecipientsService, SessionsService,
    name_message_size_limit,
};
pub use crate::api::{BudgetMeter, staged_frame_bytes};
use crate::auth::AuthMode;
use crate::backup::{self, BackupPlan};
use crate::config::Config;
use crate::jobs::{JobEvents, WorkerConfig, spawn_workers};
use crate::store::{Database, Store, StoreError};
use trunkcal_engine::fusion::MAX_SENSORS;

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("database {path}: {source}")]
    Store {
        path: String,
        #[source]
        source: StoreError,
    },
    #[error(
        "database {path} is locked by another process (another trunkcal-server on the same \
         file, or a tool holding it): stop that process, or give this server its own --db"
    )]
    DatabaseLocked { path: String },
    #[error("{flag} works with a SQLite database only; with PostgreSQL, {instead}")]
    SqliteOnly {
        flag: &'static str,
        instead: &'static str,
    },
    #[error(
        "database {path} cannot be opened: {detail} (it must be a trunkcal database, readable \
         and writable by this user, in a directory it can write)"
    )]
    DatabaseUnreadable { path: String, detail: String },
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error(
        "--insecure-local serves without authentication, so it only binds loopback; {addr} is not"
    )]
    InsecureNotLoopback { addr: SocketAddr },
    #[error("--{flag} {value}: {why}")]
    BadLimit {
        flag: &'static str,
        value: u64,
        why: String,
    },
    #[error("--backup-dir: {0}")]
    BackupDir(#[from] backup::BackupError),
    #[error("TLS: {path}: {source}")]
    TlsFile {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// The configured limits, checked before anything is opened.
/// Why the database did not open at start, in words an operator can act on.
fn opening(db: &Database, source: StoreError) -> ServerError {
    let path = db.to_string();
    match source {
        StoreError::Overloaded(_) => ServerError::DatabaseLocked { path },
        StoreError::Database(e) => ServerError::DatabaseUnreadable {
            path,
            detail: e.to_string(),
        },
        source => ServerError::Store { path, source },
    }
}

fn limits(config: &Config) -> Result<Limits, ServerError> {
    let bad = |flag, value: usize, why: &str| ServerError::BadLimit {
        flag,
        value: value as u64,
        why: why.to_string(),
    };
    if !(1..=MAX_SENSORS).contains(&config.max_sensors_per_recipient) {
        return Err(bad(
            "max-sensors-per-recipient",
            config.max_sensors_per_recipient,
            &format!("must be 1 to {MAX_SENSORS}, the most sensors the engine fuses"),
        ));
    }
    if config.max_uploads_per_token == 0 {
        return Err(bad("max-uploads-per-token", 0, "must be at least 1"));
    }
    if config.max_upload_frames_per_minute == 0 {
        return Err(bad("max-upload-frames-per-minute", 0, "must be at least 1"));
    }
    if config.max_fuse_frames_per_minute == 0 {
        return Err(bad("max-fuse-frames-per-minute", 0, "must be at least 1"));
    }
    if config.max_recorded_frames == 0 {
        return Err(bad("max-recorded-frames", 0, "must be at least 1"));
    }
    if config.max_staged_bytes == 0 {
        return Err(bad("max-staged-bytes", 0, "must be at least 1"));
    }
    if config.max_staged_bytes_per_token == 0 {
        return Err(bad("max-staged-bytes-per-token", 0, "must be at least 1"));
    }
    if config.max_staged_bytes_per_token > config.max_staged_bytes {
        return Err(bad(
            "max-staged-bytes-per-token",
            usize::try_from(config.max_staged_bytes_per_token).unwrap_or(usize::MAX),
            "must not exceed --max-staged-bytes",
        ));
    }
    if config.max_upload_frames_per_minute < config.max_session_frames as u64 {
        warn!(
            max_upload_frames_per_minute = config.max_upload_frames_per_minute,
            max_session_frames = config.max_session_frames,
            "sessions larger than the per-minute upload rate can never be uploaded"
        );
    }
    if config.backup_every < Duration::from_secs(1) {
        return Err(bad("backup-every", 0, "must be at least 1s"));
    }
    if config.backup_keep == 0 {
        return Err(bad("backup-keep", 0, "must be at least 1"));
    }
    Ok(Limits {
        max_session_frames: config.max_session_frames,
        max_fuse_batch: config.max_fuse_batch,
        max_fuse_streams: config.max_fuse_streams,
        max_fuse_streams_per_token: config.max_fuse_streams_per_token,
        max_sensors_per_recipient: config.max_sensors_per_recipient,
        max_upload_frames_per_minute: config.max_upload_frames_per_minute,
        max_uploads_per_token: config.max_uploads_per_token,
        max_message_bytes: config.max_message_bytes,
        max_staged_bytes: config.max_staged_bytes,
        max_staged_bytes_per_token: config.max_staged_bytes_per_token,
        max_recorded_frames: config.max_recorded_frames,
        max_fuse_frames_per_minute: config.max_fuse_frames_per_minute,
        upload_idle: config.upload_idle(),
        wear_checkpoint: config.wear_checkpoint(),
        recording_lease: config.recording_lease(),
        max_recording_skew: Duration::from_secs(config.max_recording_skew_seconds),
    })
}

/// A built server, bound to its port, not yet serving.
#[derive(Debug)]
pub struct Server {
    config: Config,
    listener: TcpListener,
    state: ApiState,
    shutdown: CancellationToken,
}

impl Server {
    /// Opens (creating and migrating) the database, requeues jobs a dead
    /// process left running, and binds the listener.
    pub async fn build(config: Config) -> Result<Server, ServerError> {
        let limits = limits(&config)?;
        // Refused before the database is opened, so a mistyped flag leaves
        // no database file behind.
        if config.insecure_local && !config.listen.ip().is_loopback() {
            return Err(ServerError::InsecureNotLoopback {
                addr: config.listen,
            });
        }
        if config.db.is_postgres() {
            if config.max_db_bytes > 0 {
                return Err(ServerError::SqliteOnly {
                    flag: "--max-db-bytes",
                    instead: "limit the database's size in PostgreSQL itself",
                });
            }
            if config.backup_dir.is_some() {
                return Err(ServerError::SqliteOnly {
                    flag: "--backup-dir",
                    instead: "back it up with pg_dump (see the README)",
                });
            }
        }
        let max_db = (config.max_db_bytes > 0).then_some(config.max_db_bytes);
        let store = Store::open_database(&config.db, max_db, config.db_pool_size)
            .await
            .map_err(|source| opening(&config.db, source))?;
        if let Some(dir) = &config.backup_dir {
            backup::prepare(dir)?;
        }
        let requeued = store
            .requeue_running_jobs()
            .await
            .map_err(|source| ServerError::Store {
                path: config.db.to_string(),
                source,
            })?;
        if requeued > 0 {
            info!(requeued, "requeued jobs left running by a previous process");
        }
        let interrupted =
            store
                .interrupt_recordings()
                .await
                .map_err(|source| ServerError::Store {
                    path: config.db.to_string(),
                    source,
                })?;
        if interrupted > 0 {
            warn!(
                interrupted,
                "Fuse recordings a previous process left open are kept as interrupted sessions"
            );
        }
        let listener =
            TcpListener::bind(config.listen)
                .await
                .map_err(|source| ServerError::Bind {
                    addr: config.listen,
                    source,
                })?;
        let page_tokens = PageTokens::new(&store.page_token_key().await.map_err(|source| {
            ServerError::Store {
                path: config.db.to_string(),
                source,
            }
        })?);
        let shutdown = CancellationToken::new();
        let state = ApiState::new(
            store,
            JobEvents::default(),
            shutdown.clone(),
            limits,
            page_tokens,
        );
        Ok(Server {
            config,
            listener,
            state,
            shutdown,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// Cancel it to shut the server down gracefully.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    pub fn store(&self) -> &Store {
        &self.state.store
    }

    /// Bytes of frames held for uploads and Fuse recordings in progress,
    /// now and at most (`--max-staged-bytes` bounds both).
    pub fn staged_meter(&self) -> BudgetMeter {
        self.state.staged_meter()
    }

    /// Serves until the shutdown token is cancelled, then: health goes
    /// NOT_SERVING, new connections are refused, streams are told to end,
    /// workers stop (a running fit is abandoned, never half-written: its job
    /// is requeued at the next start), all within the grace period.
    pub async fn run(self) -> Result<(), ServerError> {
        let Server {
            config,
            listener,
            state,
            shutdown,
        } = self;
        let addr = listener.local_addr().ok();
        let tracker = TaskTracker::new();
        spawn_workers(
            state.store.clone(),
            state.events.clone(),
            WorkerConfig {
                workers: config.workers,
                lease: config.job_lease(),
                poll: Duration::from_secs(1),
            },
            shutdown.clone(),
            &tracker,
        );
        if let Some(dir) = &config.backup_dir {
            let plan = BackupPlan {
                dir: dir.clone(),
                every: config.backup_every,
                keep: config.backup_keep,
            };
            tracker.spawn(backup::run(state.store.clone(), plan, shutdown.clone()));
        }
        if let Some(keep) = config.wear_retention() {
            tracker.spawn(prune_wear(state.store.clone(), keep, shutdown.clone()));
        }
        tracker.spawn(sweep_recordings(
            state.store.clone(),
            config.recording_lease(),
            shutdown.clone(),
        ));

        let (health_reporter, health_service) = tonic_health::server::health_reporter();
        health_reporter
            .set_serving::<RecipientServiceServer<RecipientsService>>()
            .await;
        health_reporter
            .set_serving::<SessionServiceServer<SessionsService>>()
            .await;
        health_reporter
            .set_serving::<CalibrationServiceServer<CalibrationsService>>()
            .await;
        health_reporter
            .set_serving::<JobServiceServer<JobsService>>()
            .await;
        health_reporter
            .set_serving::<FuseServiceServer<FuseStreamService>>()
            .await;
        health_reporter
            .set_serving::<AdminServiceServer<AdminsService>>()
            .await;
        health_reporter
            .set_serving::<DriftServiceServer<DriftsService>>()
            .await;
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(trunkcal_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()?;

        let max = config.max_message_bytes;
        macro_rules! limited {
            ($server:ident, $svc:expr) => {
                $server::new($svc)
                    .max_decoding_message_size(max)
                    .max_encoding_message_size(max)
            };
        }
        let serving = {
            let shutdown = shutdown.clone();
            let health = health_reporter.clone();
            async move {
                shutdown.cancelled().await;
                info!("shutting down: refusing new calls, ending streams");
                health
                    .set_not_serving::<RecipientServiceServer<RecipientsService>>()
                    .await;
                health
                    .set_not_serving::<FuseServiceServer<FuseStreamService>>()
                    .await;
            }
        };
        let auth = if config.insecure_local {
            warn!(
                "--insecure-local: NO AUTHENTICATION, every caller is an admin; bound to loopback only"
            );
            AuthMode::InsecureLocal
        } else {
            AuthMode::Tokens(state.store.clone())
        };
        // The dashboard: the page and its JSON API on this port, beside gRPC.
        // tonic's default routes answer an unknown gRPC service UNIMPLEMENTED;
        // the dashboard's join them.
        let mut routes = tonic::service::Routes::default();
        let grpc_fallback = std::mem::take(routes.axum_router_mut());
        *routes.axum_router_mut() = grpc_fallback.merge(crate::http::router(
            state.clone(),
            auth.clone(),
            config.request_timeout(),
        ));
        let mut builder = tonic::transport::Server::builder();
        if let (Some(cert), Some(key)) = (&config.tls_cert, &config.tls_key) {
            let read = |p: &std::path::PathBuf| {
                std::fs::read(p).map_err(|source| ServerError::TlsFile {
                    path: p.display().to_string(),
                    source,
                })
            };
            let identity = tonic::transport::Identity::from_pem(read(cert)?, read(key)?);
            builder =
                builder.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))?;
            info!(cert = %cert.display(), "serving TLS");
        }
        info!(addr = ?addr, db = %config.db, workers = config.workers, "serving");
        builder
            // Browsers speak HTTP/1.1 to a plain-text server (no h2c);
            // gRPC clients still use HTTP/2.
            .accept_http1(true)
            .max_concurrent_streams(Some(1024))
            .tcp_nodelay(true)
            .http2_keepalive_interval(Some(Duration::from_secs(30)))
            .trace_fn(|req| info_span!("rpc", path = %req.uri().path()))
            .layer(DeadlineLayer::new(config.request_timeout()))
            .layer(AuthLayer::new(auth))
            .layer(tower::util::MapResponseLayer::new(
                move |res: http::Response<tonic::body::Body>| name_message_size_limit(res, max),
            ))
            .add_routes(routes)
            .add_service(health_service)
            .add_service(reflection)
            .add_service(limited!(
                RecipientServiceServer,
                RecipientsService::new(state.clone())
            ))
            .add_service(limited!(
                SessionServiceServer,
                SessionsService::new(state.clone())
            ))
            .add_service(limited!(
                CalibrationServiceServer,
                CalibrationsService::new(state.clone())
            ))
            .add_service(limited!(JobServiceServer, JobsService::new(state.clone())))
            .add_service(limited!(
                FuseServiceServer,
                FuseStreamService::new(state.clone())
            ))
            .add_service(limited!(
                AdminServiceServer,
                AdminsService::new(state.clone())
            ))
            .add_service(limited!(
                DriftServiceServer,
                DriftsService::new(state.clone())
            ))
            // The builder's `tcp_nodelay` applies only to a listener tonic binds
            // itself; on ours, Nagle's algorithm held small Fuse answers back
            // for the peer's delayed ACK (~40 ms at p99 on an idle machine).
            .serve_with_incoming_shutdown(
                tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
                serving,
            )
            .await?;
        tracker.close();
        if tokio::time::timeout(config.shutdown_grace(), tracker.wait())
            .await
            .is_err()
        {
            warn!("workers did not stop within the grace period");
        }
        info!("stopped");
        Ok(())
    }
}

/// Every half lease, marks `interrupted` the Fuse recordings whose lease
/// lapsed: a replica that died mid-stream leaves its recording to the
/// others (on SQLite the next start does it too). Every replica sweeps; the
/// update is idempotent and runs under the store's write lock.
async fn sweep_recordings(store: Store, lease: Duration, shutdown: CancellationToken) {
    let mut tick = tokio::time::interval(lease / 2);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = shutdown.cancelled() => return,
        }
        match store
            .interrupt_lapsed_recordings(crate::store::UnixMs::now())
            .await
        {
            Ok(0) => {}
            Ok(n) => warn!(
                recordings = n,
                "Fuse recordings whose stream's replica stopped renewing them are kept as \
                 interrupted sessions"
            ),
            Err(e) => warn!(error = %e, "sweeping lapsed recordings failed"),
        }
    }
}

/// Retention of raw wear sessions: at start and then hourly, deletes those
/// older than `keep` (their still-window summaries stay).
async fn prune_wear(store: Store, keep: Duration, shutdown: CancellationToken) {
    let mut tick = tokio::time::interval(Duration::from_secs(3600));
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = shutdown.cancelled() => return,
        }
        let cutoff = crate::store::UnixMs(
            crate::store::UnixMs::now()
                .0
                .saturating_sub(i64::try_from(keep.as_millis()).unwrap_or(i64::MAX)),
        );
        match store.prune_wear_sessions(cutoff).await {
            Ok(0) => {}
            Ok(n) => info!(sessions = n, "retention: deleted raw wear sessions"),
            Err(e) => warn!(error = %e, "retention sweep failed"),
        }
    }
}
