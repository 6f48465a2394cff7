//! Soak: a real `trunkcal-server` process through a compressed day of a
//! clinic's traffic, its resources sampled, every acknowledged write checked.
//!
//! ```text
//! cargo build --release -p trunkcal-server -p trunkcal-e2e --bin soak
//! target/release/soak --minutes 25 --out docs/soak/soak.csv
//! ```
//!
//! `--recipients` recipients (50), each calibrated through the API. One phone
//! per recipient streams Fuse in "wear sessions" of `--segment-minutes` of
//! stream time (60), one stream each, with the recipient's simulated frames
//! on a loop; the first `--record-phones` phones (5) record every
//! `--record-every`-th session (`record: true`). Time is compressed by
//! sending faster than real time: frames carry 100 Hz stream time, but each
//! phone sends its next batch of `--batch` frames (500 = 5 s) as soon as the
//! previous one is answered, so the server runs as fast as it can; a phone
//! stops after `--day-hours` of stream time (24) or when `--minutes` of wall
//! time (25) are over, whichever comes first. Meanwhile, round robin over the
//! recipients: a calibration job every `--job-every` seconds (activated when
//! it succeeds), a drift report and recalibration advice every
//! `--drift-every` seconds, and a one-minute wear upload every
//! `--upload-every` seconds, alternately recorded now and 40 days ago (past
//! the 30-day retention). Halfway, the server is stopped with SIGTERM (a
//! deploy) and started again on the same file and port: the phones
//! reconnect, and the start's retention sweep deletes the old wear. Backups
//! run every 10 minutes into the run's folder.
//!
//! Every `--sample-seconds` (10) it writes a CSV row: the server's RSS,
//! threads, open file descriptors and CPU time (`/proc/PID`), the database
//! and WAL sizes, stream hours so far and the counts of calls and errors. At
//! the end every acknowledged write is read back (uploads and recordings by
//! frame count, a recording in full; calibrations; every recipient's drift
//! evidence), the old wear uploaded before the deploy must be gone, the
//! server must stop cleanly, the file must pass `integrity_check`, and the
//! server log must hold no ERROR. The exit status says whether all held.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Context, Result, bail};
use tonic::transport::Channel;
use trunkcal_e2e::load::{
    ServerProcess, calibrated_recipient, connect, db_sizes, fit_spec, free_port, percentile,
    proc_sample, server_binary,
};
use trunkcal_e2e::{Clients, fuse_batch, fuse_frame, header, open_fuse, upload_messages};
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::wire::frames_pb;

#[derive(Debug, Clone)]
struct Args {
    recipients: usize,
    minutes: f64,
    day_hours: f64,
    batch: usize,
    segment_minutes: f64,
    record_phones: usize,
    record_every: usize,
    sample_seconds: f64,
    job_every: f64,
    drift_every: f64,
    upload_every: f64,
    restart: bool,
    out: PathBuf,
    dir: Option<PathBuf>,
    server_bin: Option<PathBuf>,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        recipients: 50,
        minutes: 25.0,
        day_hours: 24.0,
        batch: 500,
        segment_minutes: 60.0,
        record_phones: 5,
        record_every: 4,
        sample_seconds: 10.0,
        job_every: 20.0,
        drift_every: 5.0,
        upload_every: 15.0,
        restart: true,
        out: PathBuf::from("soak.csv"),
        dir: None,
        server_bin: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--no-restart" {
            a.restart = false;
            continue;
        }
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--recipients" => a.recipients = value.parse()?,
            "--minutes" => a.minutes = value.parse()?,
            "--day-hours" => a.day_hours = value.parse()?,
            "--batch" => a.batch = value.parse()?,
            "--segment-minutes" => a.segment_minutes = value.parse()?,
            "--record-phones" => a.record_phones = value.parse()?,
            "--record-every" => a.record_every = value.parse::<usize>()?.max(1),
            "--sample-seconds" => a.sample_seconds = value.parse()?,
            "--job-every" => a.job_every = value.parse()?,
            "--drift-every" => a.drift_every = value.parse()?,
            "--upload-every" => a.upload_every = value.parse()?,
            "--out" => a.out = value.into(),
            "--dir" => a.dir = Some(value.into()),
            "--server-bin" => a.server_bin = Some(value.into()),
            other => bail!("unknown flag {other}"),
        }
    }
    if a.recipients == 0 || a.batch == 0 {
        bail!("--recipients and --batch must be at least 1");
    }
    Ok(a)
}

/// A write the server acknowledged, to be read back at the end.
#[derive(Debug)]
enum Ack {
    /// A wear upload; `old`: recorded 40 days ago; `epoch`: how many
    /// restarts had happened when it was acknowledged.
    Upload {
        name: String,
        frames: i64,
        old: bool,
        epoch: u64,
    },
    Recording {
        name: String,
        frames: i64,
    },
    Calibration {
        name: String,
    },
}

#[derive(Default)]
struct Counters {
    frames: AtomicU64,
    stream_errors: AtomicU64,
    segments: AtomicU64,
    jobs_started: AtomicU64,
    jobs_succeeded: AtomicU64,
    jobs_failed: AtomicU64,
    drift_calls: AtomicU64,
    drift_errors: AtomicU64,
    uploads: AtomicU64,
    upload_errors: AtomicU64,
    restarts: AtomicU64,
}

struct Shared {
    url: String,
    args: Args,
    c: Counters,
    acks: Mutex<Vec<Ack>>,
    /// Round trips of each batch, milliseconds.
    latencies_ms: Mutex<Vec<f32>>,
    stop: AtomicBool,
    deadline: Instant,
    pid: AtomicU32,
}

impl Shared {
    fn stopped(&self) -> bool {
        self.stop.load(Relaxed) || Instant::now() >= self.deadline
    }
    /// How much of the day's stream all phones together have sent, 0 to 1.
    fn day_done(&self) -> f64 {
        let day = self.args.day_hours * 3600.0 * 100.0 * self.args.recipients as f64;
        self.c.frames.load(Relaxed) as f64 / day.max(1.0)
    }
    fn ack(&self, a: Ack) {
        self.acks.lock().unwrap().push(a);
    }
}

/// One recipient's phone: wear sessions one after the other until the day
/// or the wall time is over; after an error (the deploy), reconnects.
async fn phone(k: usize, recipient: String, session: Arc<Session>, sh: Arc<Shared>) -> Result<()> {
    let day_frames = (sh.args.day_hours * 3600.0 * 100.0) as u64;
    let segment_frames = (sh.args.segment_minutes * 60.0 * 100.0).max(1.0) as u64;
    let mut streamed = 0u64;
    let mut segment = 0usize;
    let mut ch = connect(&sh.url).await?;
    let mut latencies = Vec::new();
    while streamed < day_frames && !sh.stopped() {
        let record = k < sh.args.record_phones && segment % sh.args.record_every == 0;
        let len = segment_frames.min(day_frames - streamed);
        let offset = (k * 997 + segment * 7919) % session.len();
        let mut sent = 0;
        let result = wear_segment(
            ch.clone(),
            &recipient,
            &session,
            (offset, len, record),
            &sh,
            &mut sent,
            &mut latencies,
        )
        .await;
        streamed += sent;
        match result {
            Ok(()) => {
                sh.c.segments.fetch_add(1, Relaxed);
            }
            Err(e) => {
                let n = sh.c.stream_errors.fetch_add(1, Relaxed);
                if n < 5 || n % 100 == 0 {
                    eprintln!("phone {k}: stream error {n}: {e:#}");
                }
                // Not straight back while a deploy's old process drains.
                tokio::time::sleep(Duration::from_millis(200)).await;
                ch = connect(&sh.url).await?;
            }
        }
        segment += 1;
    }
    sh.latencies_ms.lock().unwrap().extend(latencies);
    Ok(())
}

/// One Fuse stream of `len` frames from row `offset` of `session` on (fewer
/// when the wall time ends first), recorded when `record`; `sent` counts
/// the frames fused, also when it fails.
async fn wear_segment(
    ch: Channel,
    recipient: &str,
    session: &Session,
    (offset, len, record): (usize, u64, bool),
    sh: &Shared,
    sent: &mut u64,
    latencies: &mut Vec<f32>,
) -> Result<()> {
    let mut fuse = Clients::new(ch).fuse;
    let open = pb::FuseOpen {
        recipient: recipient.to_string(),
        record,
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let (tx, mut inbound) = open_fuse(&mut fuse, open, None, 4).await?;
    match inbound.message().await?.and_then(|m| m.msg) {
        Some(pb::fuse_response::Msg::Opened(_)) => {}
        other => bail!("expected opened, got {other:?}"),
    }
    while *sent < len && !sh.stopped() {
        let n = (len - *sent).min(sh.args.batch as u64);
        let frames = (*sent..*sent + n)
            .map(|i| pb::FuseFrame {
                t: i as f64 / 100.0,
                ..fuse_frame(session, (offset + i as usize) % session.len())
            })
            .collect();
        let t0 = Instant::now();
        tx.send(fuse_batch(frames))
            .await
            .map_err(|_| anyhow::anyhow!("the stream closed"))?;
        match inbound.message().await?.and_then(|m| m.msg) {
            Some(pb::fuse_response::Msg::Batch(b)) if b.frames.len() as u64 == n => {}
            // A server shutting down stores the recording and says so
            // instead: acknowledged with what was fused before.
            Some(pb::fuse_response::Msg::RecordedSession(name)) if record => {
                sh.ack(Ack::Recording {
                    name,
                    frames: *sent as i64,
                });
                bail!("the server ended the recorded stream");
            }
            other => bail!("expected {n} fused frames, got {other:?}"),
        }
        latencies.push(t0.elapsed().as_secs_f32() * 1e3);
        *sent += n;
        sh.c.frames.fetch_add(n, Relaxed);
    }
    drop(tx);
    let mut recorded = None;
    while let Some(m) = inbound.message().await? {
        if let Some(pb::fuse_response::Msg::RecordedSession(name)) = m.msg {
            recorded = Some(name);
        }
    }
    if record {
        let name = recorded.context("a recorded stream names its session at the end")?;
        sh.ack(Ack::Recording {
            name,
            frames: *sent as i64,
        });
    }
    Ok(())
}

/// A tick every `every` seconds until `until` or the end of the run.
struct Every {
    tick: tokio::time::Interval,
    until: Instant,
    i: usize,
}

impl Every {
    fn new(every: f64, until: Instant) -> Every {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(every.max(0.1)));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Every { tick, until, i: 0 }
    }

    /// The next tick's index, or `None` once the time is over.
    async fn next(&mut self, sh: &Shared) -> Option<usize> {
        self.tick.tick().await;
        if sh.stopped() || Instant::now() >= self.until {
            return None;
        }
        self.i += 1;
        Some(self.i - 1)
    }
}

/// Starts a fit for `recipient`, follows it to its end and activates it.
async fn calibration_job(c: &mut Clients, recipient: &str, session: &str, i: usize, sh: &Shared) {
    let started = c
        .calibrations
        .start_calibration(pb::StartCalibrationRequest {
            parent: recipient.to_string(),
            spec: Some(fit_spec(session)),
            request_id: format!("soak-{}-{i}", std::process::id()),
        })
        .await;
    let job = match started {
        Ok(j) => j.into_inner(),
        Err(e) => {
            sh.c.jobs_failed.fetch_add(1, Relaxed);
            eprintln!("StartCalibration refused: {e}");
            return;
        }
    };
    sh.c.jobs_started.fetch_add(1, Relaxed);
    let Some(done) = watch_until_done(c, &job.name, sh).await else {
        return;
    };
    if done.state != pb::JobState::Succeeded as i32 {
        sh.c.jobs_failed.fetch_add(1, Relaxed);
        eprintln!("job failed: {done:?}");
        return;
    }
    sh.c.jobs_succeeded.fetch_add(1, Relaxed);
    sh.ack(Ack::Calibration {
        name: done.calibration.clone(),
    });
    let _ = c
        .calibrations
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: done.calibration,
            actor: "soak".into(),
            ..Default::default()
        })
        .await;
}

/// Follows job `name` with WatchJob to its end. A watch ends with the
/// deploy (the server going away), the job does not: the watch is opened
/// again, after a back-off, until the job is done or the run is 120 s past
/// its deadline (`None`, reported).
async fn watch_until_done(c: &mut Clients, name: &str, sh: &Shared) -> Option<pb::Job> {
    let mut last_error = String::new();
    while Instant::now() < sh.deadline + Duration::from_secs(120) {
        let watch = c
            .jobs
            .watch_job(pb::WatchJobRequest {
                name: name.to_string(),
            })
            .await;
        match watch {
            Ok(stream) => {
                let mut stream = stream.into_inner();
                loop {
                    match stream.message().await {
                        Ok(Some(j)) if j.done => return Some(j),
                        Ok(Some(_)) => {}
                        Ok(None) => {
                            last_error = "the watch ended before the job was done".into();
                            break;
                        }
                        Err(e) => {
                            last_error = e.to_string();
                            break;
                        }
                    }
                }
            }
            Err(e) => last_error = e.to_string(),
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    eprintln!("job {name} never finished: {last_error}");
    None
}

/// One minute of `session` as an uploaded wear recording, 40 days old when
/// `old`.
async fn wear_upload(
    c: &mut Clients,
    recipient: &str,
    session: &Session,
    old: bool,
    sh: &Shared,
) -> Result<()> {
    let frames: Vec<pb::Frame> = frames_pb(session)
        .into_iter()
        .take(6000)
        .map(|f| pb::Frame {
            t: f.t,
            accel: f.accel,
            ..Default::default()
        })
        .collect();
    let n = frames.len() as i64;
    let mut h = header(recipient, pb::SessionKind::Wear, session);
    let age = if old { 40 * 86_400 } else { 0 };
    let at = SystemTime::now() - Duration::from_secs(age);
    h.recorded_at = Some(prost_types::Timestamp::from(at));
    let epoch = sh.c.restarts.load(Relaxed);
    let s = c
        .sessions
        .upload_session(tokio_stream::iter(upload_messages(h, frames, 4096)))
        .await?
        .into_inner();
    sh.ack(Ack::Upload {
        name: s.name,
        frames: n,
        old,
        epoch,
    });
    Ok(())
}

/// Samples the server every `--sample-seconds` into the CSV until the end.
async fn sampler(sh: Arc<Shared>, db: PathBuf, t0: Instant) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::BufWriter::new(std::fs::File::create(&sh.args.out)?);
    writeln!(
        out,
        "wall_s,pid,rss_mib,threads,open_fds,cpu_s,db_mib,wal_mib,stream_hours_per_recipient,\
         frames_per_s,segments,jobs_succeeded,jobs_failed,uploads,drift_calls,errors"
    )?;
    let mut last = (0.0f64, 0u64);
    let mut tick = tokio::time::interval(Duration::from_secs_f64(sh.args.sample_seconds));
    loop {
        tick.tick().await;
        let wall = t0.elapsed().as_secs_f64();
        let pid = sh.pid.load(Relaxed);
        let frames = sh.c.frames.load(Relaxed);
        let rate = (frames - last.1) as f64 / (wall - last.0).max(1e-9);
        last = (wall, frames);
        // Between the deploy's stop and start there is no process to read.
        if let Ok(p) = proc_sample(pid) {
            let (db_b, wal_b) = db_sizes(&db);
            let c = &sh.c;
            let errors = c.stream_errors.load(Relaxed)
                + c.drift_errors.load(Relaxed)
                + c.upload_errors.load(Relaxed);
            let line = format!(
                "{wall:.0},{pid},{:.1},{},{},{:.1},{:.1},{:.1},{:.3},{rate:.0},{},{},{},{},{},{errors}",
                p.rss_kib as f64 / 1024.0,
                p.threads,
                p.open_fds,
                p.cpu_s,
                db_b as f64 / (1 << 20) as f64,
                wal_b as f64 / (1 << 20) as f64,
                frames as f64 / sh.args.recipients as f64 / 360_000.0,
                c.segments.load(Relaxed),
                c.jobs_succeeded.load(Relaxed),
                c.jobs_failed.load(Relaxed),
                c.uploads.load(Relaxed),
                c.drift_calls.load(Relaxed),
            );
            writeln!(out, "{line}")?;
            out.flush()?;
            println!("{line}");
        }
        if sh.stop.load(Relaxed) {
            return Ok(());
        }
    }
}

#[tokio::main]
async fn main() -> Result<()> {
    let args = parse_args()?;
    let bin = server_binary(args.server_bin.as_deref())?;
    let tmp;
    let dir = match &args.dir {
        Some(d) => {
            std::fs::create_dir_all(d)?;
            d.clone()
        }
        None => {
            tmp = tempfile::tempdir()?;
            tmp.path().to_path_buf()
        }
    };
    let db = dir.join("soak.db");
    let log = dir.join("server.log");
    // Without tokens every phone is one caller: the per-token limits are
    // lifted to what 50 phones with a token each would have together.
    let port = free_port()?;
    let backups = dir.join("backups");
    let flags: Vec<String> = [
        "--workers",
        "2",
        "--max-fuse-streams-per-token",
        "1024",
        "--max-fuse-frames-per-minute",
        "18446744073709551615",
        "--max-uploads-per-token",
        "64",
        "--wear-retention-days",
        "30",
        "--backup-dir",
        backups.to_str().context("a UTF-8 folder")?,
        "--backup-every",
        "10m",
        "--backup-keep",
        "2",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    let start = |db: &PathBuf| ServerProcess::spawn_on(&bin, db, &log, port, &flags);
    let mut server = start(&db)?;
    let ch = server.channel().await?;
    let c = Clients::new(ch.clone());
    println!(
        "soak: {} recipients, server {} (pid {}), folder {}",
        args.recipients,
        bin.display(),
        server.pid(),
        dir.display()
    );

    // Recipients: five simulated subjects shared round robin, each
    // recipient calibrated on its own upload.
    let sims: Vec<Arc<Session>> = (0..5)
        .map(|seed| {
            simulate(&SimConfig {
                seed: 100 + seed,
                ..SimConfig::default()
            })
            .map(|s| Arc::new(s.mocap))
        })
        .collect::<Result<_, _>>()?;
    let t_setup = Instant::now();
    let mut setup = Vec::new();
    for k in 0..args.recipients {
        let session = sims[k % sims.len()].clone();
        let mut c = c.clone();
        setup.push(tokio::spawn(async move {
            calibrated_recipient(&mut c, &format!("SOAK-{k:03}"), &session).await
        }));
    }
    let mut recipients = Vec::new();
    for t in setup {
        recipients.push(t.await??);
    }
    println!(
        "setup: {} recipients calibrated in {:.0} s",
        recipients.len(),
        t_setup.elapsed().as_secs_f64()
    );

    let t0 = Instant::now();
    let wall = Duration::from_secs_f64(args.minutes * 60.0);
    let sh = Arc::new(Shared {
        url: server.url(),
        args: args.clone(),
        c: Counters::default(),
        acks: Mutex::new(Vec::new()),
        latencies_ms: Mutex::new(Vec::new()),
        stop: AtomicBool::new(false),
        deadline: t0 + wall,
        pid: AtomicU32::new(server.pid()),
    });
    let sampling = tokio::spawn(sampler(sh.clone(), db.clone(), t0));
    let mut phones = Vec::new();
    for (k, (r, _)) in recipients.iter().enumerate() {
        phones.push(tokio::spawn(phone(
            k,
            r.name.clone(),
            sims[k % sims.len()].clone(),
            sh.clone(),
        )));
    }
    let names: Arc<Vec<(String, String)>> = Arc::new(
        recipients
            .iter()
            .map(|(r, s)| (r.name.clone(), s.name.clone()))
            .collect(),
    );
    let mut background = Vec::new();
    {
        let (sh, names, c) = (sh.clone(), names.clone(), c.clone());
        background.push(tokio::spawn(async move {
            let mut running = Vec::new();
            // No new version in the last fifth of the wall time or of the
            // stream day, whichever comes first: every recipient's active
            // version then has streams after it, whose evidence the end
            // checks (a 24 h run whose phones finished before 80 % of the
            // wall time left 5 active versions without a stream).
            let mut every = Every::new(sh.args.job_every, t0 + wall.mul_f64(0.8));
            while let Some(i) = every.next(&sh).await {
                if sh.day_done() >= 0.8 {
                    break;
                }
                let (r, s) = names[i % names.len()].clone();
                let (sh, mut c) = (sh.clone(), c.clone());
                running.push(tokio::spawn(async move {
                    calibration_job(&mut c, &r, &s, i, &sh).await
                }));
            }
            for j in running {
                let _ = j.await;
            }
        }));
    }
    {
        let (sh, names, mut c) = (sh.clone(), names.clone(), c.clone());
        background.push(tokio::spawn(async move {
            let mut every = Every::new(sh.args.drift_every, sh.deadline);
            while let Some(i) = every.next(&sh).await {
                let r = names[i % names.len()].0.clone();
                sh.c.drift_calls.fetch_add(1, Relaxed);
                let report = c
                    .drift
                    .get_drift_report(pb::GetDriftReportRequest {
                        recipient: r.clone(),
                        ..Default::default()
                    })
                    .await;
                let advice = c
                    .drift
                    .get_recalibration_advice(pb::GetRecalibrationAdviceRequest { recipient: r })
                    .await;
                if let Err(e) = report.map(drop).and(advice.map(drop)) {
                    sh.c.drift_errors.fetch_add(1, Relaxed);
                    eprintln!("drift call failed: {e}");
                }
            }
        }));
    }
    {
        let (sh, names, mut c) = (sh.clone(), names.clone(), c.clone());
        let sims = sims.clone();
        background.push(tokio::spawn(async move {
            let mut every = Every::new(sh.args.upload_every, sh.deadline);
            while let Some(i) = every.next(&sh).await {
                let r = names[i % names.len()].0.clone();
                let session = &sims[i % names.len() % sims.len()];
                match wear_upload(&mut c, &r, session, i % 2 == 0, &sh).await {
                    Ok(()) => drop(sh.c.uploads.fetch_add(1, Relaxed)),
                    Err(e) => {
                        sh.c.upload_errors.fetch_add(1, Relaxed);
                        eprintln!("upload failed: {e:#}");
                    }
                }
            }
        }));
    }

    // The deploy, halfway: SIGTERM, a clean exit, a start on the same file
    // and port.
    if args.restart {
        tokio::time::sleep_until((t0 + wall / 2).into()).await;
        let status = server.terminate()?;
        println!("deploy: server stopped with {status}");
        if !status.success() {
            bail!("the server did not stop cleanly on SIGTERM: {status}");
        }
        server = start(&db)?;
        sh.pid.store(server.pid(), Relaxed);
        sh.c.restarts.fetch_add(1, Relaxed);
        server.channel().await?;
        println!("deploy: server started again (pid {})", server.pid());
    }
    for p in phones {
        p.await??;
    }
    sh.stop.store(true, Relaxed);
    for b in background {
        b.await?;
    }
    sampling.await??;
    let ran = t0.elapsed();

    let checked = sh.acks.lock().unwrap().len();
    let failures = verify(&server, &sh, &names).await?;
    let status = server.terminate()?;
    let mut failures = failures;
    if !status.success() {
        failures.push(format!("the server's final stop: {status}"));
    }
    let store = trunkcal_server::store::Store::open(&db).await?;
    let integrity = store.integrity_check().await?;
    if integrity != "ok" {
        failures.push(format!("integrity_check: {integrity}"));
    }
    let text = std::fs::read_to_string(&log)?;
    let errors: Vec<&str> = text.lines().filter(|l| l.contains("ERROR")).collect();
    let warnings = text.lines().filter(|l| l.contains("WARN")).count();
    for e in errors.iter().take(10) {
        println!("log: {e}");
    }
    if !errors.is_empty() {
        failures.push(format!("{} ERROR lines in the server log", errors.len()));
    }

    let mut lat = std::mem::take(&mut *sh.latencies_ms.lock().unwrap());
    lat.sort_by(f32::total_cmp);
    let lat: Vec<Duration> = lat
        .iter()
        .map(|&ms| Duration::from_secs_f32(ms / 1e3))
        .collect();
    let frames = sh.c.frames.load(Relaxed);
    let hours = frames as f64 / args.recipients as f64 / 360_000.0;
    println!(
        "soak: {:.1} min wall, {} frames = {hours:.2} h of 100 Hz stream per recipient \
         ({:.0}x real time), {:.0} frames/s; batch round trip p50 {:.1} ms, p99 {:.1} ms; \
         {} wear sessions streamed, {} stream errors; jobs {} succeeded, {} failed; \
         {} uploads ({} failed); {} drift calls ({} failed); {} acknowledged writes checked; \
         log: {} ERROR, {warnings} WARN lines",
        ran.as_secs_f64() / 60.0,
        frames,
        hours * 3600.0 / ran.as_secs_f64(),
        frames as f64 / ran.as_secs_f64(),
        percentile(&lat, 0.5).as_secs_f64() * 1e3,
        percentile(&lat, 0.99).as_secs_f64() * 1e3,
        sh.c.segments.load(Relaxed),
        sh.c.stream_errors.load(Relaxed),
        sh.c.jobs_succeeded.load(Relaxed),
        sh.c.jobs_failed.load(Relaxed),
        sh.c.uploads.load(Relaxed),
        sh.c.upload_errors.load(Relaxed),
        sh.c.drift_calls.load(Relaxed),
        sh.c.drift_errors.load(Relaxed),
        checked,
        errors.len(),
    );
    if failures.is_empty() {
        println!("soak: every check held");
        Ok(())
    } else {
        for f in &failures {
            println!("FAILED: {f}");
        }
        bail!("{} checks failed", failures.len())
    }
}

/// Reads back every acknowledged write; returns what did not hold.
async fn verify(
    server: &ServerProcess,
    sh: &Shared,
    recipients: &[(String, String)],
) -> Result<Vec<String>> {
    let mut c = Clients::new(server.channel().await?);
    let mut failures = Vec::new();
    let acks = std::mem::take(&mut *sh.acks.lock().unwrap());
    let (mut pruned, mut kept, mut recordings, mut versions) = (0, 0, 0, 0);
    let mut last_recording = None;
    for a in &acks {
        match a {
            Ack::Upload {
                name,
                frames,
                old,
                epoch,
            } => {
                let got = c
                    .sessions
                    .get_session(pb::GetSessionRequest { name: name.clone() })
                    .await;
                // Old wear acknowledged before the deploy was swept at its
                // start; everything else stays.
                let swept = *old && *epoch < sh.c.restarts.load(Relaxed);
                match (got, swept) {
                    (Err(s), true) if s.code() == tonic::Code::NotFound => pruned += 1,
                    (Ok(s), false)
                        if s.get_ref().stats.as_ref().map(|x| x.frames) == Some(*frames) =>
                    {
                        kept += 1
                    }
                    (got, swept) => failures.push(format!(
                        "upload {name} (old {old}, swept expected {swept}): {got:?}"
                    )),
                }
            }
            Ack::Recording { name, frames } => {
                match c
                    .sessions
                    .get_session(pb::GetSessionRequest { name: name.clone() })
                    .await
                {
                    Ok(s)
                        if s.get_ref().stats.as_ref().map(|x| x.frames) == Some(*frames)
                            && s.get_ref().state == pb::SessionState::Complete as i32 =>
                    {
                        recordings += 1;
                        last_recording = Some((name.clone(), *frames));
                    }
                    other => {
                        failures.push(format!("recording {name} of {frames} frames: {other:?}"))
                    }
                }
            }
            Ack::Calibration { name } => {
                match c
                    .calibrations
                    .get_calibration(pb::GetCalibrationRequest { name: name.clone() })
                    .await
                {
                    Ok(_) => versions += 1,
                    Err(e) => failures.push(format!("calibration {name}: {e}")),
                }
            }
        }
    }
    // One recording read back frame by frame.
    if let Some((name, frames)) = last_recording {
        let mut stream = c
            .sessions
            .read_session_frames(pb::ReadSessionFramesRequest {
                name: name.clone(),
                chunk_frames: 4096,
            })
            .await?
            .into_inner();
        let mut n = 0i64;
        while let Some(m) = stream.message().await? {
            n += m.frames.len() as i64;
        }
        if n != frames {
            failures.push(format!("recording {name}: {n} frames read, {frames} sent"));
        }
    }
    let mut without_evidence = 0;
    for (r, _) in recipients {
        let report = c
            .drift
            .get_drift_report(pb::GetDriftReportRequest {
                recipient: r.clone(),
                ..Default::default()
            })
            .await?
            .into_inner();
        if report.recordings == 0 {
            without_evidence += 1;
        }
    }
    if without_evidence > 0 {
        failures.push(format!(
            "{without_evidence} recipients without committed drift evidence"
        ));
    }
    println!(
        "verify: {kept} uploads kept, {pruned} old ones swept by retention, {recordings} \
         recordings complete, {versions} fitted versions readable, drift evidence for {} of {} \
         recipients",
        recipients.len() - without_evidence,
        recipients.len()
    );
    Ok(failures)
}
