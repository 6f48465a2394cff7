//! A PostgreSQL for tests, without manual steps.
//!
//! [`database`] returns the URL of a fresh, empty database. The server is
//! `TRUNKCAL_TEST_POSTGRES_URL` when that is set (any role allowed to
//! `CREATE DATABASE`); otherwise one throwaway cluster per test process,
//! started on first use from the system's binaries (`initdb`, `pg_ctl`: Debian's
//! `postgresql` package) in a temporary directory on a free port, and stopped
//! (its directory removed) when the process exits. Without the binaries the
//! call panics with what to install: a PostgreSQL test never skips.
//!
//! A test that stops and restarts its PostgreSQL (connection loss) takes a
//! [`Cluster`] of its own instead, so the shared one never goes away under
//! the other tests.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use sqlx::{Connection, Executor, PgConnection};

/// Overrides the throwaway cluster: a server URL whose role may create databases.
pub const URL_VAR: &str = "TRUNKCAL_TEST_POSTGRES_URL";

/// Where Debian puts the server binaries (`initdb` is not on PATH there).
const BIN_DIRS: &[&str] = &[
    "/usr/lib/postgresql/17/bin",
    "/usr/lib/postgresql/16/bin",
    "/usr/lib/postgresql/15/bin",
    "/usr/lib/postgresql/14/bin",
    "/usr/lib/postgresql/13/bin",
];

/// The URL of a new, empty database of its own (named `t_<uuid>`).
pub async fn database() -> String {
    create_database(&server_url()).await
}

async fn create_database(server: &str) -> String {
    let name = format!("t_{}", uuid::Uuid::new_v4().simple());
    let mut admin = PgConnection::connect(&format!("{server}/postgres"))
        .await
        .unwrap_or_else(|e| panic!("connecting to the test PostgreSQL at {server}: {e}"));
    // The name is ours (hex), not input: safe to splice.
    admin
        .execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .await
        .unwrap_or_else(|e| panic!("CREATE DATABASE on the test PostgreSQL: {e}"));
    admin.close().await.ok();
    format!("{server}/{name}")
}

/// `postgres://user@host:port`, without a database.
fn server_url() -> String {
    static URL: OnceLock<String> = OnceLock::new();
    URL.get_or_init(|| match std::env::var(URL_VAR) {
        Ok(url) if !url.is_empty() => strip_database(&url),
        _ => Cluster::start().url(),
    })
    .clone()
}

/// `postgres://u@h:5432/db?x` → `postgres://u@h:5432` (tests name their own database).
fn strip_database(url: &str) -> String {
    let after_scheme = url.find("://").map_or(0, |i| i + 3);
    match url[after_scheme..].find(['/', '?']) {
        Some(i) => url[..after_scheme + i].to_string(),
        None => url.to_string(),
    }
}

fn bin_dir() -> PathBuf {
    if let Some(dir) = BIN_DIRS
        .iter()
        .map(Path::new)
        .find(|d| d.join("initdb").exists())
    {
        return dir.to_path_buf();
    }
    if let Some(dir) = which("initdb") {
        return dir;
    }
    panic!(
        "the PostgreSQL tests need a PostgreSQL server: install Debian's `postgresql` package \
         (apt-get install postgresql; .ci/run does), or set {URL_VAR} to a server whose role \
         may CREATE DATABASE"
    );
}

fn which(program: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).find(|d| d.join(program).exists())
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free local port")
}

/// Runs a PostgreSQL binary, as the `postgres` user when we are root
/// (initdb and the server refuse to run as root).
fn pg_command(bin: &Path, program: &str, as_postgres: bool) -> Command {
    if as_postgres {
        let mut c = Command::new("runuser");
        c.args(["-u", "postgres", "--"]).arg(bin.join(program));
        c
    } else {
        Command::new(bin.join(program))
    }
}

fn run(mut cmd: Command, what: &str) {
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot run: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A throwaway PostgreSQL cluster of the caller's own (always started from
/// the system's binaries, whatever [`URL_VAR`] says), which it may stop and
/// start again on the same port. It is stopped and its directory removed
/// when the test process exits.
#[derive(Debug)]
pub struct Cluster {
    bin: PathBuf,
    dir: PathBuf,
    port: u16,
    as_postgres: bool,
}

impl Cluster {
    /// `initdb` in a temporary directory, then the server on a free port.
    pub fn start() -> Cluster {
        let bin = bin_dir();
        let as_postgres = is_root();
        let dir = tempfile::Builder::new()
            .prefix("trunkcal-pg-")
            .tempdir()
            .expect("a temporary directory")
            // Removed by the watchdog below, after the server stopped.
            .keep();
        if as_postgres {
            run(
                {
                    let mut c = Command::new("chown");
                    c.arg("postgres:").arg(&dir);
                    c
                },
                "chown of the test cluster's directory",
            );
        }
        let cluster = Cluster {
            bin,
            dir,
            port: free_port(),
            as_postgres,
        };
        let mut initdb = cluster.command("initdb");
        initdb.arg("-D").arg(cluster.data()).args([
            "-A",
            "trust",
            "-U",
            "postgres",
            "--locale=C",
            "-E",
            "UTF8",
            "--no-sync",
        ]);
        run(initdb, "initdb of the test cluster");
        cluster.resume();
        spawn_watchdog(&cluster.bin, &cluster.data(), &cluster.dir, as_postgres);
        cluster
    }

    /// `postgres://postgres@127.0.0.1:{port}`, without a database.
    pub fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}", self.port)
    }

    /// The URL of a new, empty database on this cluster.
    pub async fn database(&self) -> String {
        create_database(&self.url()).await
    }

    /// `pg_ctl stop -m fast`: open connections are terminated (clients see
    /// `57P01`, then a closed socket), new ones are refused. Returns once
    /// the server is down.
    pub fn stop(&self) {
        let mut stop = self.command("pg_ctl");
        stop.arg("-D")
            .arg(self.data())
            .args(["-m", "fast", "-w", "stop"]);
        run(stop, "pg_ctl stop of the test cluster");
    }

    /// Starts the stopped server again, on the same port; returns once it
    /// accepts connections.
    pub fn resume(&self) {
        // Durability is not what these tests check: fsync off keeps them fast.
        let options = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off \
             -c full_page_writes=off -c max_connections=300",
            self.port,
            self.dir.display()
        );
        let mut start = self.command("pg_ctl");
        start
            .arg("-D")
            .arg(self.data())
            .args(["-o", &options, "-l"])
            .arg(self.dir.join("log"))
            .args(["-w", "start"]);
        run(start, "pg_ctl start of the test cluster");
    }

    fn data(&self) -> PathBuf {
        self.dir.join("data")
    }

    fn command(&self, program: &str) -> Command {
        pg_command(&self.bin, program, self.as_postgres)
    }
}

/// Stops the cluster and removes its directory once this process is gone
/// (Rust runs no destructors of statics at exit): a shell that polls for
/// its parent, this process, once a second.
// The watchdog outlives this process by design (it runs until we are gone),
// so it is never waited for; init reaps it.
#[allow(clippy::zombie_processes)]
fn spawn_watchdog(bin: &Path, data: &Path, dir: &Path, as_postgres: bool) {
    let pg_ctl = bin.join("pg_ctl");
    let stop = if as_postgres {
        format!(
            "runuser -u postgres -- {} -D {} -m immediate stop",
            pg_ctl.display(),
            data.display()
        )
    } else {
        format!(
            "{} -D {} -m immediate stop",
            pg_ctl.display(),
            data.display()
        )
    };
    let script = format!(
        "while kill -0 {pid} 2>/dev/null; do sleep 1; done; {stop} >/dev/null 2>&1; rm -rf {dir}",
        pid = std::process::id(),
        dir = dir.display()
    );
    Command::new("sh")
        .args(["-c", &script])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starting the test cluster's watchdog");
}

#[cfg(test)]
mod tests {
    use super::strip_database;

    #[test]
    fn the_database_is_cut_from_a_given_url() {
        assert_eq!(
            strip_database("postgres://u:p@h:5432/db?sslmode=disable"),
            "postgres://u:p@h:5432"
        );
        assert_eq!(strip_database("postgres://h"), "postgres://h");
    }
}
