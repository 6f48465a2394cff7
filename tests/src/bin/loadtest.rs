//! Load test of the Fuse stream: many phones at once, and bulk throughput.
//!
//! ```text
//! cargo run --release -p trunkcal-e2e --bin loadtest -- --streams 200 --seconds 20
//! ```
//!
//! Starts an in-process server on a temporary database (or uses `--server`),
//! simulates and calibrates one recipient, then (1) opens `--streams` Fuse
//! streams that each send one batch of `--batch` frames every
//! `batch / rate` seconds, paced in real time, and reports the round-trip
//! latency of each batch (p50, p99, max) and how many batches missed their
//! slot; (2) pushes `--bulk-frames` frames through one stream in batches of
//! 5000 as fast as the server answers and reports frames per second.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use trunkcal_e2e::load::percentile;
use trunkcal_e2e::{
    TestServer, activate, create_recipient, fuse_batch, fuse_frame, open_fuse, start_calibration,
    upload, wait_for_job,
};
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;

#[derive(Debug)]
struct Args {
    streams: usize,
    rate_hz: f64,
    batch: usize,
    seconds: f64,
    bulk_frames: usize,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        streams: 200,
        rate_hz: 100.0,
        batch: 10,
        seconds: 20.0,
        bulk_frames: 1_000_000,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--streams" => a.streams = value()?.parse()?,
            "--rate" => a.rate_hz = value()?.parse()?,
            "--batch" => a.batch = value()?.parse()?,
            "--seconds" => a.seconds = value()?.parse()?,
            "--bulk-frames" => a.bulk_frames = value()?.parse()?,
            other => bail!("unknown flag {other}"),
        }
    }
    Ok(a)
}

/// Frame `i` of `s`, wrapping around; the caller sets its time.
fn readings(s: &Session, i: usize) -> pb::FuseFrame {
    fuse_frame(s, i % s.len())
}

#[tokio::main]
async fn main() -> Result<()> {
    let args = parse_args()?;
    // Every stream stands for one phone, but without tokens they all come
    // from one caller: lift the per-caller stream limit and frame rate to
    // what the streams asked for need.
    let server = TestServer::setup()
        .config(|c| {
            c.max_fuse_streams_per_token = args.streams.max(8);
            c.max_fuse_streams = (args.streams + 1).max(1024);
            c.max_fuse_frames_per_minute = u64::MAX;
        })
        .start()
        .await;
    let mut c = server.clients().await;
    let sim = simulate(&SimConfig::default())?;
    let r = create_recipient(&mut c, "LOAD-1", sim.mocap.sensors()).await;
    let s = upload(&mut c, &r.name, pb::SessionKind::Mocap, &sim.mocap).await?;
    let spec = pb::CalibrationSpec {
        training_session: s.name.clone(),
        training_trials: "0-4".into(),
        method: pb::CalibrationMethod::Mocap as i32,
        ..Default::default()
    };
    let job = start_calibration(&mut c, &r.name, spec).await;
    let job = wait_for_job(&mut c, &job.name).await;
    activate(&mut c, &job.calibration, "loadtest").await;
    println!(
        "machine: {} cores; server in-process; recipient with {} sensors",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        sim.mocap.sensor_count()
    );

    // (1) Many real-time streams.
    let period = Duration::from_secs_f64(args.batch as f64 / args.rate_hz);
    let batches = (args.seconds / period.as_secs_f64()).round() as usize;
    let session = std::sync::Arc::new(sim.mocap.clone());
    // A connection per 500 streams: the server allows 1024 concurrent
    // streams per HTTP/2 connection (phones each have their own), and a
    // client queues streams past that until others end.
    let mut connections = Vec::new();
    for _ in 0..args.streams.div_ceil(500) {
        connections.push(FuseServiceClient::new(server.channel().await));
    }
    let mut tasks = Vec::new();
    let t0 = Instant::now();
    for k in 0..args.streams {
        let mut fuse = connections[k / 500].clone();
        let session = session.clone();
        let recipient = r.name.clone();
        let batch = args.batch;
        let rate = args.rate_hz;
        tasks.push(tokio::spawn(async move {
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
                    .map(|j| {
                        let i = b * batch + j + k * 997;
                        pb::FuseFrame {
                            t: (b * batch + j) as f64 / rate,
                            ..readings(&session, i)
                        }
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
            Ok::<_, anyhow::Error>((latencies, late))
        }));
    }
    let mut all = Vec::new();
    let mut late = 0;
    for t in tasks {
        let (l, lt) = t.await??;
        all.extend(l);
        late += lt;
    }
    let wall = t0.elapsed();
    all.sort();
    let frames = all.len() * args.batch;
    println!(
        "realtime: {} streams x {} Hz, {} frames/batch, {:.0} s: {} batches, {} frames ({:.0} frames/s), \
         round trip p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms, late slots {}",
        args.streams,
        args.rate_hz,
        args.batch,
        wall.as_secs_f64(),
        all.len(),
        frames,
        frames as f64 / wall.as_secs_f64(),
        percentile(&all, 0.5).as_secs_f64() * 1e3,
        percentile(&all, 0.99).as_secs_f64() * 1e3,
        all.last().copied().unwrap_or_default().as_secs_f64() * 1e3,
        late
    );

    // (2) Bulk throughput through one stream, pipelined.
    let bulk_batch = 5000;
    let n_batches = args.bulk_frames.div_ceil(bulk_batch);
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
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
                            ..readings(&sim.mocap, i)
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
    server.stop().await;
    Ok(())
}
