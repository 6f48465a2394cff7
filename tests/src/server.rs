//! A real `trunkcal-server` in this process: [`TestServer`] for async
//! tests, [`BlockingServer`] (a server with its own runtime) for blocking
//! tests that drive a binary, [`Setup`] to choose authentication, TLS and
//! the rest of the [`Config`].

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use tempfile::TempDir;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use trunkcal_proto::wire::{ClinicName, RecipientName};
use trunkcal_server::auth::{generate_secret, hash_secret};
use trunkcal_server::config::Config;
use trunkcal_server::service::{BudgetMeter, Server};
use trunkcal_server::store::{Backend, Database, NewToken, Store, TokenScope};

use crate::rpc::Clients;
use crate::tls::{TLS_DOMAIN, TlsFiles};

/// How long a [`BlockingServer`] waits for its server to stop gracefully
/// when dropped, and then for its runtime's tasks.
const DROP_GRACE: Duration = Duration::from_secs(5);

/// A running server, its database file and, with TLS, its certificate.
/// Dropping it cancels the server; [`TestServer::stop`] also waits.
#[derive(Debug)]
pub struct TestServer {
    pub addr: SocketAddr,
    /// The SQLite file; empty on PostgreSQL (see [`TestServer::database`]).
    pub db: PathBuf,
    database: Database,
    tls: Option<PathBuf>,
    store: Store,
    staged: BudgetMeter,
    shutdown: CancellationToken,
    task: Option<JoinHandle<()>>,
    /// The directory a [`Setup`] made; removed when the server is dropped.
    _dir: Option<TempDir>,
}

impl TestServer {
    /// Starts a server on `db` (created and migrated if new) with the
    /// defaults of [`Config::for_database`]: loopback, ephemeral port, no
    /// authentication.
    pub async fn start(db: &Path) -> TestServer {
        Self::start_with(Config::for_database(db.to_path_buf())).await
    }

    /// Starts a server with `config` as given; the caller owns its files.
    pub async fn start_with(config: Config) -> TestServer {
        Self::launch(config, None).await
    }

    /// A server in a temporary directory of its own, configured step by step.
    pub fn setup() -> Setup {
        Setup::new()
    }

    async fn launch(config: Config, dir: Option<TempDir>) -> TestServer {
        let db = config
            .db
            .sqlite_path()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let database = config.db.clone();
        let tls = config.tls_cert.clone();
        let server = Server::build(config).await.expect("server builds");
        let addr = server.local_addr();
        let shutdown = server.shutdown_token();
        let store = server.store().clone();
        let staged = server.staged_meter();
        let task = tokio::spawn(async move { server.run().await.expect("server runs") });
        TestServer {
            addr,
            db,
            database,
            tls,
            store,
            staged,
            shutdown,
            task: Some(task),
            _dir: dir,
        }
    }

    /// `http://127.0.0.1:{port}`, or `https://localhost:{port}` with TLS.
    pub fn url(&self) -> String {
        match self.tls {
            None => format!("http://{}", self.addr),
            Some(_) => format!("https://{TLS_DOMAIN}:{}", self.addr.port()),
        }
    }

    /// The certificate a client must trust to reach a TLS server (`None`
    /// without TLS).
    pub fn ca_file(&self) -> Option<&Path> {
        self.tls.as_deref()
    }

    /// Where the server's store lives: its SQLite file or PostgreSQL URL.
    pub fn database(&self) -> &Database {
        &self.database
    }

    /// Which backend the server runs on.
    pub fn backend(&self) -> Backend {
        self.store.backend()
    }

    /// The server's own store (the same pool it serves from).
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Bytes of frames the server holds for uploads and recordings in
    /// progress, now and at most (bounded by `--max-staged-bytes`).
    pub fn staged(&self) -> &BudgetMeter {
        &self.staged
    }

    /// A connected channel; over TLS trusting [`TestServer::ca_file`].
    pub async fn channel(&self) -> Channel {
        let mut endpoint = Channel::from_shared(self.url()).expect("valid url");
        if let Some(ca) = &self.tls {
            let pem = std::fs::read(ca).expect("the certificate is readable");
            endpoint = endpoint
                .tls_config(
                    ClientTlsConfig::new()
                        .ca_certificate(Certificate::from_pem(pem))
                        .domain_name(TLS_DOMAIN),
                )
                .expect("valid TLS config");
        }
        endpoint
            .connect()
            .await
            .expect("server accepts connections")
    }

    /// One generated client per service, on one channel.
    pub async fn clients(&self) -> Clients {
        Clients::new(self.channel().await)
    }

    /// A new token for `who`, stored in the server's database the way
    /// `trunkcal-server token create` stores it; returns its secret. The
    /// server sees it on the next call.
    pub async fn mint_token(&self, who: TokenFor<'_>) -> String {
        insert_token(&self.store, who.scope(), "test").await
    }

    /// [`TestServer::mint_token`] for an admin.
    pub async fn admin_token(&self) -> String {
        self.mint_token(TokenFor::Admin).await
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

/// Whom a minted token speaks for. Clinics and recipients are named as the
/// API names them (`clinics/{id}`, `recipients/{id}`).
#[derive(Debug, Clone, Copy)]
pub enum TokenFor<'a> {
    Admin,
    Clinician(&'a str),
    Device(&'a str),
}

impl TokenFor<'_> {
    fn scope(self) -> TokenScope {
        match self {
            TokenFor::Admin => TokenScope::Admin,
            TokenFor::Clinician(clinic) => {
                let n: ClinicName = clinic.parse().expect("a clinic name");
                TokenScope::Clinic(n.id)
            }
            TokenFor::Device(recipient) => {
                let n: RecipientName = recipient.parse().expect("a recipient name");
                TokenScope::Recipient(n.id)
            }
        }
    }
}

async fn insert_token(store: &Store, scope: TokenScope, label: &str) -> String {
    let secret = generate_secret();
    store
        .insert_token(
            NewToken {
                scope,
                label: label.into(),
                expires_at: None,
                created_by: "test".into(),
            },
            &hash_secret(&secret),
        )
        .await
        .expect("token stored");
    secret
}

/// The first admin token, made on the database before any server runs, as
/// `trunkcal-server token create --role admin` does; returns its secret.
pub async fn bootstrap_admin(db: &Path) -> String {
    bootstrap_admin_on(&Database::Sqlite(db.to_path_buf())).await
}

/// [`bootstrap_admin`] on either backend (migrating a new database first).
pub async fn bootstrap_admin_on(db: &Database) -> String {
    let store = Store::open_database(db, None, 1)
        .await
        .expect("database opens");
    let secret = insert_token(&store, TokenScope::Admin, "bootstrap").await;
    store.close().await;
    secret
}

/// A fresh, empty, not yet migrated PostgreSQL database on the test
/// process's throwaway cluster (`trunkcal-testpg`; or on
/// `TRUNKCAL_TEST_POSTGRES_URL`'s server).
pub async fn postgres_database() -> Database {
    Database::Postgres(trunkcal_testpg::database().await)
}

/// A server to be, in a temporary directory that lives as long as it:
/// the database is `{dir}/trunkcal.db` (or, after [`Setup::postgres`], a
/// fresh PostgreSQL database), the rest [`Config::for_database`]'s
/// defaults until changed.
///
/// ```no_run
/// # async fn f() {
/// use trunkcal_e2e::TestServer;
/// let server = TestServer::setup()
///     .auth()
///     .tls()
///     .config(|c| c.workers = 1)
///     .start()
///     .await;
/// let admin = server.admin_token().await;
/// # }
/// ```
#[derive(Debug)]
pub struct Setup {
    dir: TempDir,
    config: Config,
    postgres: bool,
}

impl Default for Setup {
    fn default() -> Self {
        Self::new()
    }
}

impl Setup {
    pub fn new() -> Setup {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let config = Config::for_database(dir.path().join("trunkcal.db"));
        Setup {
            dir,
            config,
            postgres: false,
        }
    }

    /// The store on a fresh database of the test cluster's
    /// ([`postgres_database`]), made when the server starts; the
    /// temporary directory still holds the rest (TLS files, backups).
    pub fn postgres(self) -> Setup {
        self.backend(Backend::Postgres)
    }

    /// [`Setup::postgres`] for [`Backend::Postgres`]; SQLite is the default.
    /// For tests that run the same code on both.
    pub fn backend(mut self, backend: Backend) -> Setup {
        self.postgres = backend == Backend::Postgres;
        self
    }

    /// The directory the server's files go in.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// Changes the configuration (limits, workers, retention…).
    pub fn config(mut self, change: impl FnOnce(&mut Config)) -> Setup {
        change(&mut self.config);
        self
    }

    /// Bearer tokens required (`insecure_local` off); make them with
    /// [`TestServer::mint_token`].
    pub fn auth(self) -> Setup {
        self.config(|c| c.insecure_local = false)
    }

    /// TLS with a certificate made here for `localhost` ([`TlsFiles`]).
    pub fn tls(mut self) -> Setup {
        let files = TlsFiles::write(self.dir.path());
        self.config.tls_cert = Some(files.cert);
        self.config.tls_key = Some(files.key);
        self
    }

    pub async fn start(mut self) -> TestServer {
        if self.postgres {
            self.config.db = postgres_database().await;
        }
        TestServer::launch(self.config, Some(self.dir)).await
    }

    /// The server on a runtime of its own, for blocking tests.
    pub fn blocking(self) -> BlockingServer {
        BlockingServer::run(|| self.start())
    }
}

/// A [`TestServer`] on a tokio runtime of its own (two workers), for
/// blocking tests: a `#[test]` that runs a binary against the server and
/// calls async code with [`BlockingServer::block_on`]. Dropping it stops
/// the server (gracefully, for at most a few seconds) and the runtime.
///
/// ```no_run
/// use trunkcal_e2e::{BlockingServer, TestServer};
/// let plain = BlockingServer::start();
/// let secure = TestServer::setup().auth().tls().blocking();
/// let admin = secure.admin_token();
/// // e.g. `trunkcal --server {secure.url()} --ca {ca} --token {admin} …`
/// let ca = secure.ca_file().unwrap();
/// # let _ = (plain, ca);
/// ```
#[derive(Debug)]
pub struct BlockingServer {
    server: Option<TestServer>,
    rt: Option<tokio::runtime::Runtime>,
}

impl BlockingServer {
    /// A default server (no authentication, no TLS) in a temporary directory.
    pub fn start() -> BlockingServer {
        Setup::new().blocking()
    }

    /// A server with `config` as given; the caller owns its files.
    pub fn start_with(config: Config) -> BlockingServer {
        Self::run(|| TestServer::start_with(config))
    }

    fn run<F: Future<Output = TestServer>>(start: impl FnOnce() -> F) -> BlockingServer {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("a tokio runtime");
        let server = rt.block_on(start());
        BlockingServer {
            server: Some(server),
            rt: Some(rt),
        }
    }

    pub fn server(&self) -> &TestServer {
        self.server.as_ref().expect("running")
    }

    pub fn url(&self) -> String {
        self.server().url()
    }

    pub fn db(&self) -> &Path {
        &self.server().db
    }

    pub fn ca_file(&self) -> Option<&Path> {
        self.server().ca_file()
    }

    /// Runs a future on the server's runtime (a typed client, the store).
    pub fn block_on<F: Future>(&self, f: F) -> F::Output {
        self.rt.as_ref().expect("running").block_on(f)
    }

    pub fn mint_token(&self, who: TokenFor<'_>) -> String {
        self.block_on(self.server().mint_token(who))
    }

    pub fn admin_token(&self) -> String {
        self.mint_token(TokenFor::Admin)
    }
}

impl Drop for BlockingServer {
    fn drop(&mut self) {
        let (Some(mut server), Some(rt)) = (self.server.take(), self.rt.take()) else {
            return;
        };
        server.shutdown.cancel();
        if let Some(task) = server.task.take() {
            // No panic here: this may run while a failed test unwinds.
            // The timer is made inside the runtime, which owns the clock.
            let _ = rt.block_on(async { tokio::time::timeout(DROP_GRACE, task).await });
        }
        {
            // The store's pool closes its connections on the runtime.
            let _inside = rt.enter();
            drop(server);
        }
        rt.shutdown_timeout(DROP_GRACE);
    }
}
