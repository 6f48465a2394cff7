//! Load test of the Fuse stream: many phones at once, its ceiling, and bulk
//! throughput.
//!
//! ```text
//! cargo run --release -p trunkcal-e2e --bin loadtest -- --streams 200 --seconds 20
//! cargo build --release -p trunkcal-server -p trunkcal-e2e --bin loadtest
//! target/release/loadtest --spawn --ramp 50,100,200,400,800 --seconds 10 --job-every 5
//! target/release/loadtest --server http://10.0.0.1:50051,http://10.0.0.2:50051 --ramp 500,1000
//! ```
//!
//! The server under test is, by flag:
//! - none: in this process on a temporary SQLite file (client and server
//!   then share one process, so their CPU cannot be told apart);
//! - `--spawn`: a `trunkcal-server` process (`--server-bin`, else the one
//!   next to this binary) on `--db` (passed through as given: a SQLite path
//!   or, once the backend exists, a `postgres://` URL; default a temporary
//!   SQLite file), its CPU read from `/proc`;
//! - `--server URL[,URL…]`: servers already running (replicas behind one
//!   database: streams are spread over them round robin). They must allow
//!   the streams and frame rate asked for (`--max-fuse-streams`,
//!   `--max-fuse-streams-per-token`, `--max-fuse-frames-per-minute`), and
//!   accept calls without a token (`--insecure-local`).
//!
//! It simulates and calibrates one recipient through the API, then (1) opens
//! `--streams` Fuse streams (or each count of `--ramp` in turn, stopping
//! after the first whose p99 passes `--p99-ms`) that each send one batch of
//! `--batch` frames every `batch / rate` seconds, paced in real time, and
//! reports the round trip of each batch (p50, p99, max), the batches that
//! missed their slot and the CPU of server and client; with `--job-every S`
//! a calibration job starts every S seconds meanwhile and jobs per minute
//! are reported; (2) pushes `--bulk-frames` frames through one stream in
//! batches of 5000 as fast as the server answers and reports frames per
//! second.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use tonic::transport::Channel;
use trunkcal_e2e::load::{
    ServerProcess, calibrated_recipient, connect, cpu_seconds, fit_spec, percentile, server_binary,
};
use trunkcal_e2e::{Clients, TestServer, fuse_batch, fuse_frame, open_fuse};
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;

#[derive(Debug)]
struct Args {
    streams: usize,
    ramp: Vec<usize>,
    p99_ms: f64,
    rate_hz: f64,
    batch: usize,
    seconds: f64,
    bulk_frames: usize,
    job_every: Option<f64>,
    spawn: bool,
    server_bin: Option<PathBuf>,
    db: Option<String>,
    servers: Vec<String>,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        streams: 200,
        ramp: Vec::new(),
        p99_ms: 5.0,
        rate_hz: 100.0,
        batch: 10,
        seconds: 20.0,
        bulk_frames: 1_000_000,
        job_every: None,
        spawn: false,
        server_bin: None,
        db: None,
        servers: Vec::new(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--spawn" {
            a.spawn = true;
            continue;
        }
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--streams" => a.streams = value.parse()?,
            "--ramp" => {
                a.ramp = value
                    .split(',')
                    .map(|n| {
                        n.trim()
                            .parse()
                            .context("--ramp: stream counts, comma-separated")
                    })
                    .collect::<Result<_>>()?
            }
            "--p99-ms" => a.p99_ms = value.parse()?,
            "--rate" => a.rate_hz = value.parse()?,
            "--batch" => a.batch = value.parse()?,
            "--seconds" => a.seconds = value.parse()?,
            "--bulk-frames" => a.bulk_frames = value.parse()?,
            "--job-every" => a.job_every = Some(value.parse()?),
            "--server-bin" => a.server_bin = Some(value.into()),
            "--db" => a.db = Some(value),
            "--server" => a.servers = value.split(',').map(str::to_string).collect(),
            other => bail!("unknown flag {other}"),
        }
    }
    if !a.servers.is_empty() && (a.spawn || a.db.is_some()) {
        bail!("--server uses running servers: --spawn and --db do not apply");
    }
    if a.db.is_some() && !a.spawn {
        bail!("--db is passed to a spawned server: add --spawn");
    }
    Ok(a)
}

/// Where the server under test runs.
enum Target {
    InProcess(TestServer),
    /// The process, and the temporary folder its files live in.
    Process(ServerProcess, #[allow(dead_code)] tempfile::TempDir),
    Remote,
}

impl Target {
    /// The spawned server's process id, whose CPU time `/proc` gives.
    fn pid(&self) -> Option<u32> {
        match self {
            Target::Process(p, _) => Some(p.pid()),
            _ => None,
        }
    }
}

async fn start_target(args: &Args, most_streams: usize) -> Result<(Target, Vec<String>)> {
    if !args.servers.is_empty() {
        return Ok((Target::Remote, args.servers.clone()));
    }
    // Every stream stands for one phone, but without tokens they all come
    // from one caller: lift the per-caller stream limit and frame rate to
    // what the streams asked for need.
    let per_token = most_streams.max(8);
    let total = (most_streams + 1).max(1024);
    if args.spawn {
        let bin = server_binary(args.server_bin.as_deref())?;
        let dir = tempfile::tempdir()?;
        let db = args
            .db
            .clone()
            .unwrap_or_else(|| dir.path().join("load.db").display().to_string());
        let log = dir.path().join("server.log");
        let flags: Vec<String> = [
            "--max-fuse-streams".to_string(),
            total.to_string(),
            "--max-fuse-streams-per-token".into(),
            per_token.to_string(),
            "--max-fuse-frames-per-minute".into(),
            u64::MAX.to_string(),
            "--max-uploads-per-token".into(),
            "64".into(),
        ]
        .into();
        let p = ServerProcess::spawn(&bin, db.as_ref(), &log, &flags)?;
        p.channel().await?;
        let url = p.url();
        println!(
            "server: {} (pid {}) on {db}, log {}",
            bin.display(),
            p.pid(),
            log.display()
        );
        return Ok((Target::Process(p, dir), vec![url]));
    }
    let server = TestServer::setup()
        .config(|c| {
            c.max_fuse_streams_per_token = per_token;
            c.max_fuse_streams = total;
            c.max_fuse_frames_per_minute = u64::MAX;
        })
        .start()
        .await;
    let url = server.url();
    Ok((Target::InProcess(server), vec![url]))
}

/// One step of real-time streams: what the batches' round trips were.
struct Step {
    latencies: Vec<Duration>,
    late: usize,
    wall: Duration,
}

/// `streams` phones at `rate` Hz in batches of `batch`, for `seconds`,
/// spread over `urls` (a connection per 500 streams per server: one HTTP/2
/// connection carries at most 1024 concurrent streams, and a client queues
/// streams past that until others end).
async fn realtime(
    urls: &[String],
    recipient: &str,
    session: &Arc<Session>,
    streams: usize,
    args: &Args,
) -> Result<Step> {
    let period = Duration::from_secs_f64(args.batch as f64 / args.rate_hz);
    let batches = (args.seconds / period.as_secs_f64()).round() as usize;
    let mut connections = Vec::new();
    for k in 0..streams.div_ceil(500).max(urls.len()) {
        let ch = connect(&urls[k % urls.len()]).await?;
        connections.push(Clients::new(ch).fuse);
    }
    let mut tasks = Vec::new();
    let t0 = Instant::now();
    for k in 0..streams {
        let fuse = connections[k % connections.len()].clone();
        let (session, recipient) = (session.clone(), recipient.to_string());
        let (batch, rate) = (args.batch, args.rate_hz);
        tasks.push(tokio::spawn(phone(
            fuse, recipient, session, k, batch, rate, batches, period,
        )));
    }
    let mut latencies = Vec::new();
    let mut late = 0;
    for t in tasks {
        let (l, lt) = t.await??;
        latencies.extend(l);
        late += lt;
    }
    latencies.sort();
    Ok(Step {
        latencies,
        late,
        wall: t0.elapsed(),
    })
}

/// One phone: a batch per `period`, paced in real time; the round trip of
/// each and how many missed their slot.
#[allow(clippy::too_many_arguments)]
async fn phone(
    mut fuse: FuseServiceClient<Channel>,
    recipient: String,
    session: Arc<Session>,
    k: usize,
    batch: usize,
    rate: f64,
    batches: usize,
    period: Duration,
) -> Result<(Vec<Duration>, usize)> {
    let open = pb::FuseOpen {
        recipient,
        ..Default::default()
    };
    let (tx, mut inbound) = open_fuse(&mut fuse, open, None, 64).await?;
    inbound.message().await?.context("opened")?;
    let mut latencies = Vec::with_capacity(batches);
    let mut late = 0usize;
    // Stagger the streams across one period so they do not all tick at once.
    let start = tokio::time::Instant::now() + period.mul_f64(k as f64 / 200.0 % 1.0);
    let mut ticker = tokio::time::interval_at(start, period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    for b in 0..batches {
        let slot = ticker.tick().await;
        if slot.elapsed() > period {
            late += 1;
        }
        let frames = (0..batch)
            .map(|j| pb::FuseFrame {
                t: (b * batch + j) as f64 / rate,
                ..fuse_frame(&session, (b * batch + j + k * 997) % session.len())
            })
            .collect();
        let sent = Instant::now();
        tx.send(fuse_batch(frames)).await?;
        let resp = inbound.message().await?.context("a response per batch")?;
        latencies.push(sent.elapsed());
        match resp.msg {
            Some(pb::fuse_response::Msg::Batch(fb)) if fb.frames.len() == batch => {}
            other => bail!("unexpected response {other:?}"),
        }
    }
    drop(tx);
    Ok((latencies, late))
}

/// A calibration job every `every` seconds on `recipient` until `stop`;
/// counts those that succeeded and their start-to-end times.
async fn job_stream(
    mut c: Clients,
    recipient: String,
    session: String,
    every: f64,
    stop: Arc<AtomicBool>,
    succeeded: Arc<AtomicU64>,
    failed: Arc<AtomicU64>,
) {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(every));
    let mut running = Vec::new();
    while !stop.load(Relaxed) {
        tick.tick().await;
        let started = c
            .calibrations
            .start_calibration(pb::StartCalibrationRequest {
                parent: recipient.clone(),
                spec: Some(fit_spec(&session)),
                ..Default::default()
            })
            .await;
        let Ok(job) = started else {
            failed.fetch_add(1, Relaxed);
            continue;
        };
        let (mut c, name) = (c.clone(), job.into_inner().name);
        let (succeeded, failed) = (succeeded.clone(), failed.clone());
        running.push(tokio::spawn(async move {
            let done = trunkcal_e2e::wait_for_job(&mut c, &name).await;
            if done.state == pb::JobState::Succeeded as i32 {
                succeeded.fetch_add(1, Relaxed);
            } else {
                failed.fetch_add(1, Relaxed);
            }
        }));
    }
    for r in running {
        let _ = r.await;
    }
}

/// CPU seconds this process has used.
fn own_cpu() -> f64 {
    cpu_seconds(std::process::id()).unwrap_or(0.0)
}

#[tokio::main]
async fn main() -> Result<()> {
    let args = parse_args()?;
    let steps = if args.ramp.is_empty() {
        vec![args.streams]
    } else {
        args.ramp.clone()
    };
    let most = steps.iter().copied().max().unwrap_or(1);
    let (target, urls) = start_target(&args, most).await?;
    let mut c = Clients::new(connect(&urls[0]).await?);
    let sim = simulate(&SimConfig::default())?;
    let code = format!("LOAD-{}", std::process::id());
    let (r, training) = calibrated_recipient(&mut c, &code, &sim.mocap).await?;
    println!(
        "machine: {} cores; server {}; {} server(s); recipient with {} sensors",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        match &target {
            Target::InProcess(_) => "in-process",
            Target::Process(..) => "a process",
            Target::Remote => "remote",
        },
        urls.len(),
        sim.mocap.sensor_count()
    );

    // A stream of calibration jobs through every step.
    let stop = Arc::new(AtomicBool::new(false));
    let (succeeded, failed) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let jobs = args.job_every.map(|every| {
        tokio::spawn(job_stream(
            c.clone(),
            r.name.clone(),
            training.name.clone(),
            every,
            stop.clone(),
            succeeded.clone(),
            failed.clone(),
        ))
    });

    // (1) Many real-time streams, step by step.
    let session = Arc::new(sim.mocap.clone());
    for &streams in &steps {
        let server_cpu0 = target.pid().and_then(|p| cpu_seconds(p).ok());
        let client_cpu0 = own_cpu();
        let jobs0 = succeeded.load(Relaxed);
        let step = realtime(&urls, &r.name, &session, streams, &args).await?;
        let wall = step.wall.as_secs_f64();
        let all = &step.latencies;
        let frames = all.len() * args.batch;
        let p99 = percentile(all, 0.99).as_secs_f64() * 1e3;
        let server_cpu = match (server_cpu0, target.pid().and_then(|p| cpu_seconds(p).ok())) {
            (Some(a), Some(b)) => format!("{:.0} %", (b - a) / wall * 100.0),
            _ => "n/a".into(),
        };
        println!(
            "realtime: {streams} streams x {} Hz, {} frames/batch, {wall:.0} s: {} batches, {frames} \
             frames ({:.0} frames/s), round trip p50 {:.2} ms, p99 {p99:.2} ms, max {:.2} ms, \
             late slots {}; CPU server {server_cpu}, client {:.0} % (of one core); jobs {:.1}/min",
            args.rate_hz,
            args.batch,
            all.len(),
            frames as f64 / wall,
            percentile(all, 0.5).as_secs_f64() * 1e3,
            all.last().copied().unwrap_or_default().as_secs_f64() * 1e3,
            step.late,
            (own_cpu() - client_cpu0) / wall * 100.0,
            (succeeded.load(Relaxed) - jobs0) as f64 / wall * 60.0,
        );
        if !args.ramp.is_empty() && p99 > args.p99_ms {
            println!(
                "ceiling: p99 passed {} ms at {streams} streams",
                args.p99_ms
            );
            break;
        }
    }
    stop.store(true, Relaxed);
    if let Some(j) = jobs {
        j.await?;
        println!(
            "jobs: {} succeeded, {} failed",
            succeeded.load(Relaxed),
            failed.load(Relaxed)
        );
    }

    // (2) Bulk throughput through one stream, pipelined.
    if args.bulk_frames > 0 {
        bulk(&mut c, &r.name, &sim.mocap, args.bulk_frames).await?;
    }
    if let Target::InProcess(server) = target {
        server.stop().await;
    }
    Ok(())
}

async fn bulk(c: &mut Clients, recipient: &str, session: &Session, total: usize) -> Result<()> {
    let bulk_batch = 5000;
    let n_batches = total.div_ceil(bulk_batch);
    let open = pb::FuseOpen {
        recipient: recipient.to_string(),
        ..Default::default()
    };
    let (tx, mut inbound) = open_fuse(&mut c.fuse, open, None, 8).await?;
    inbound.message().await?.context("opened")?;
    let prepared: Vec<pb::FuseRequest> = (0..n_batches)
        .map(|b| {
            fuse_batch(
                (0..bulk_batch)
                    .map(|j| {
                        let i = b * bulk_batch + j;
                        pb::FuseFrame {
                            t: i as f64 / 100.0,
                            ..fuse_frame(session, i % session.len())
                        }
                    })
                    .collect(),
            )
        })
        .collect();
    let t0 = Instant::now();
    let sender = tokio::spawn(async move {
        for m in prepared {
            if tx.send(m).await.is_err() {
                break;
            }
        }
    });
    let mut got = 0usize;
    while got < n_batches * bulk_batch {
        match inbound.message().await? {
            Some(pb::FuseResponse {
                msg: Some(pb::fuse_response::Msg::Batch(b)),
            }) => got += b.frames.len(),
            other => bail!("unexpected {other:?}"),
        }
    }
    let wall = t0.elapsed();
    sender.await?;
    println!(
        "bulk: {} frames in batches of {bulk_batch} through one stream in {:.2} s: {:.0} frames/s",
        got,
        wall.as_secs_f64(),
        got as f64 / wall.as_secs_f64()
    );
    Ok(())
}
