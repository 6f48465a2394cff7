//! Shared by the load and soak binaries: a `trunkcal-server` process (or a
//! running server given by URL), what `/proc` says about it, a calibrated
//! recipient made through the API, and latency percentiles.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tonic::transport::Channel;
use trunkcal_engine::session::Session;
use trunkcal_proto::v1 as pb;

use crate::{Clients, activate, create_recipient, upload, wait_for_job};

/// The `p` quantile (0..=1) of `sorted`, nearest rank; zero when empty.
pub fn percentile(sorted: &[Duration], p: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// The `trunkcal-server` binary: `explicit`, else the one built next to
/// the running binary (cargo puts every binary of a profile in one folder).
pub fn server_binary(explicit: Option<&Path>) -> Result<PathBuf> {
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => std::env::current_exe()?
            .parent()
            .context("the running binary has a folder")?
            .join("trunkcal-server"),
    };
    if !path.is_file() {
        bail!(
            "{} not found: build it (`cargo build --release -p trunkcal-server`) or pass --server-bin",
            path.display()
        );
    }
    Ok(path)
}

/// A free loopback port (bound, read and released).
pub fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// A `trunkcal-server` process on a loopback port, logging to a file.
/// Dropping it kills the process.
#[derive(Debug)]
pub struct ServerProcess {
    child: Child,
    pub port: u16,
    pub db: PathBuf,
    pub log: PathBuf,
}

impl ServerProcess {
    /// Starts `bin --db db --listen 127.0.0.1:{free} --insecure-local extra…`,
    /// appending its output to `log`.
    pub fn spawn(bin: &Path, db: &Path, log: &Path, extra: &[String]) -> Result<ServerProcess> {
        Self::spawn_on(bin, db, log, free_port()?, extra)
    }

    /// [`ServerProcess::spawn`] on `port` (a restart keeps its address).
    pub fn spawn_on(
        bin: &Path,
        db: &Path,
        log: &Path,
        port: u16,
        extra: &[String],
    ) -> Result<ServerProcess> {
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("log file {}", log.display()))?;
        let child = Command::new(bin)
            .args(["--db".as_ref(), db.as_os_str()])
            .args(["--listen", &format!("127.0.0.1:{port}"), "--insecure-local"])
            .args(extra)
            .env("RUST_LOG", "info")
            .stdout(Stdio::from(out.try_clone()?))
            .stderr(Stdio::from(out))
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok(ServerProcess {
            child,
            port,
            db: db.to_path_buf(),
            log: log.to_path_buf(),
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// A channel once the process accepts connections (30 s at most).
    pub async fn channel(&self) -> Result<Channel> {
        connect(&self.url()).await
    }

    /// SIGTERM (a deploy), and the exit status once it has stopped.
    pub fn terminate(mut self) -> Result<std::process::ExitStatus> {
        let sent = Command::new("kill")
            .args(["-TERM", &self.pid().to_string()])
            .status()?;
        if !sent.success() {
            bail!("kill -TERM {} failed", self.pid());
        }
        Ok(self.child.wait()?)
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// A channel to `url` once it accepts connections (30 s at most).
pub async fn connect(url: &str) -> Result<Channel> {
    // A loop, not `wait_until`: its async closure's borrow keeps a caller's
    // future from being `Send` for `tokio::spawn`.
    let endpoint = Channel::from_shared(url.to_string())?;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        match endpoint.connect().await {
            Ok(ch) => return Ok(ch),
            Err(e) if tokio::time::Instant::now() >= deadline => {
                bail!("{url} accepted no connection within 30 s: {e}")
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    }
}

/// What `/proc` says about a process at one moment.
#[derive(Debug, Clone, Copy, Default)]
pub struct ProcSample {
    pub rss_kib: u64,
    pub threads: u64,
    pub open_fds: u64,
    /// User + system CPU time so far, seconds.
    pub cpu_s: f64,
}

/// Reads `/proc/{pid}/status`, `/proc/{pid}/fd` and `/proc/{pid}/stat`.
pub fn proc_sample(pid: u32) -> Result<ProcSample> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let field = |name: &str| -> Result<u64> {
        let line = status
            .lines()
            .find(|l| l.starts_with(name))
            .with_context(|| format!("{name} in /proc/{pid}/status"))?;
        Ok(line.split_whitespace().nth(1).context("a value")?.parse()?)
    };
    let open_fds = std::fs::read_dir(format!("/proc/{pid}/fd"))?.count() as u64;
    Ok(ProcSample {
        rss_kib: field("VmRSS:")?,
        threads: field("Threads:")?,
        open_fds,
        cpu_s: cpu_seconds(pid)?,
    })
}

/// User + system CPU seconds of `pid` (fields 14 and 15 of
/// `/proc/{pid}/stat`, in clock ticks of 100 Hz on Linux).
pub fn cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // The command name may hold spaces: count fields after its ')'.
    let rest = stat.rsplit_once(')').context("/proc stat format")?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 =
        f.get(11).context("utime")?.parse::<u64>()? + f.get(12).context("stime")?.parse::<u64>()?;
    Ok(ticks as f64 / 100.0)
}

/// Bytes of the SQLite file `db` and of its write-ahead log.
pub fn db_sizes(db: &Path) -> (u64, u64) {
    let size = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
    let mut wal = db.as_os_str().to_owned();
    wal.push("-wal");
    (size(db), size(Path::new(&wal)))
}

/// Makes recipient `code` with `session`'s sensors, uploads `session`
/// (motion capture), fits trials 0-4 with the default solver and activates
/// the version: a recipient a Fuse stream opens on. Returns the recipient
/// and its uploaded session.
pub async fn calibrated_recipient(
    c: &mut Clients,
    code: &str,
    session: &Session,
) -> Result<(pb::Recipient, pb::Session)> {
    let r = create_recipient(c, code, session.sensors()).await;
    let s = upload(c, &r.name, pb::SessionKind::Mocap, session).await?;
    let job = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(fit_spec(&s.name)),
            ..Default::default()
        })
        .await?
        .into_inner();
    let job = wait_for_job(c, &job.name).await;
    if job.state != pb::JobState::Succeeded as i32 {
        bail!("the calibration of {code} did not succeed: {job:?}");
    }
    activate(c, &job.calibration, "load").await;
    Ok((r, s))
}

/// A motion-capture fit of trials 0-4 of `session` with the default solver.
pub fn fit_spec(session: &str) -> pb::CalibrationSpec {
    pb::CalibrationSpec {
        training_session: session.to_string(),
        training_trials: "0-4".into(),
        method: pb::CalibrationMethod::Mocap as i32,
        ..Default::default()
    }
}
