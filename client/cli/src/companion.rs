//! `trunkcal companion`: a wearable's companion app, simulated. It streams a
//! simulated recipient's accelerometers in real time through the Fuse
//! stream and keeps score of what comes back: every frame's latency, frames
//! that came back late or never, and the agreement with the simulated truth.
//!
//! The body (mountings, tissue, sensor errors) is exactly the one
//! `engine::simulate::simulate` builds for the seed, so a recipient
//! calibrated on `local simulate --seed S` data is the same person here. The
//! movement is new: a fresh run of the motion-capture protocol from its own
//! random stream, not a replay of the calibration sessions.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use tokio::time::{Instant, MissedTickBehavior};
use trunkcal::names::recipient_name;
use trunkcal::remote::{FuseEvent, FuseOptions, drive};
use trunkcal::{Client, ClientError, pb};
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{
    PeakAngles, SimConfig, SimulatedBody, Stream, mocap_protocol, stream_rng,
};

use crate::fusing::{Score, score};

/// Random streams of the companion's own movement (beyond every
/// `simulate::Stream`).
const MOVEMENT_STREAM: u64 = 0xC0_0001;
const NOISE_STREAM: u64 = 0xC0_0002;

#[derive(Clone, Debug)]
pub(crate) struct CompanionOptions {
    pub(crate) seed: u64,
    pub(crate) duration: Duration,
    pub(crate) rate_hz: f64,
    /// Pin a calibration version (0: the active one).
    pub(crate) version: i64,
    /// Ask the server to store the stream as a `wear` session.
    pub(crate) record: bool,
    /// A fused frame arriving later than this after its sample time is late.
    pub(crate) late_after: Duration,
}

impl Default for CompanionOptions {
    fn default() -> Self {
        CompanionOptions {
            seed: 1,
            duration: Duration::from_secs(60),
            rate_hz: 100.0,
            version: 0,
            record: false,
            late_after: Duration::from_millis(100),
        }
    }
}

/// What the live line shows.
#[derive(Clone, Debug, Default)]
pub(crate) struct LiveStatus {
    pub(crate) t: f64,
    pub(crate) estimate: Option<(f64, f64)>,
    pub(crate) reference: Option<(f64, f64)>,
    pub(crate) sensors_used: usize,
    pub(crate) sensors: usize,
    pub(crate) latency_ms: f64,
    pub(crate) late: usize,
}

/// How the stream went.
#[derive(Clone, Debug)]
pub(crate) struct CompanionReport {
    pub(crate) recipient: String,
    pub(crate) version: i64,
    pub(crate) fusion: pb::Fusion,
    pub(crate) rate_hz: f64,
    /// Frames the simulation made for the duration.
    pub(crate) frames_planned: usize,
    pub(crate) frames_sent: usize,
    pub(crate) frames_fused: usize,
    /// Sent but never answered, or answered with an error.
    pub(crate) dropped: usize,
    pub(crate) errors: usize,
    /// Answered later than `late_after` after their sample time.
    pub(crate) late: usize,
    /// Handed to the stream more than one sample period after their time
    /// (the sender fell behind).
    pub(crate) sent_behind: usize,
    pub(crate) no_estimate: usize,
    pub(crate) latency_ms_p50: f64,
    pub(crate) latency_ms_p99: f64,
    pub(crate) latency_ms_max: f64,
    pub(crate) late_after_ms: f64,
    /// Agreement with the simulated reference over the fused frames.
    pub(crate) score: Score,
    pub(crate) recorded_session: Option<String>,
    /// Stopped early by Ctrl-C.
    pub(crate) interrupted: bool,
}

/// The companion's movement for a body of `sensors` sensors: at least
/// `duration` of the mocap protocol, recorded with the seed's body.
fn simulate_stream(
    seed: u64,
    sensors: usize,
    duration: Duration,
    rate_hz: f64,
) -> Result<Session, ClientError> {
    let mut trials = ((duration.as_secs_f64() / 40.0).ceil() as u32).max(1);
    loop {
        let cfg = SimConfig {
            seed,
            sensors,
            sample_rate_hz: rate_hz,
            mocap_trials: trials,
            ..SimConfig::default()
        };
        cfg.validate()
            .map_err(|e| ClientError::Invalid(e.to_string()))?;
        let body = SimulatedBody::generate(seed, sensors, &cfg.realism);
        let p = &cfg.protocol;
        let subject = PeakAngles::draw(
            &p.peak_mean,
            &p.peak_sd,
            &mut stream_rng(seed, Stream::Subject),
        );
        let mut movement = ChaCha8Rng::seed_from_u64(seed);
        movement.set_stream(MOVEMENT_STREAM);
        let path = mocap_protocol(&cfg, &subject, &mut movement);
        let mut noise = ChaCha8Rng::seed_from_u64(seed);
        noise.set_stream(NOISE_STREAM);
        let session = body
            .record(&path, &mut noise)
            .map_err(|source| ClientError::Session {
                context: "companion simulation".into(),
                source,
            })?;
        let last = session.times().last().copied().unwrap_or(0.0);
        if last >= duration.as_secs_f64() || trials >= 1000 {
            return Ok(session);
        }
        trials *= 2;
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Streams `opts.duration` of simulated frames in real time. `on_status` is
/// called for fused frames (at most about ten times a second).
pub(crate) async fn run_companion(
    client: &Client,
    recipient: &str,
    opts: &CompanionOptions,
    mut on_status: impl FnMut(&LiveStatus),
) -> Result<CompanionReport, ClientError> {
    if !(opts.rate_hz.is_finite() && (1.0..=1000.0).contains(&opts.rate_hz)) {
        return Err(ClientError::Invalid(
            "the sample rate must be between 1 and 1000 Hz".into(),
        ));
    }
    let recipient = recipient_name(recipient);
    let r = client.get_recipient(&recipient).await?;
    let n = r.sensors.len();
    let expected: Vec<String> = (1..=n).map(|k| format!("s{k}")).collect();
    let names: Vec<String> = r.sensors.iter().map(|s| s.name.clone()).collect();
    if names != expected {
        return Err(ClientError::Invalid(format!(
            "the companion simulates sensors {expected:?} (as `local simulate` names them); {recipient} has {names:?}"
        )));
    }
    let session = simulate_stream(opts.seed, n, opts.duration, opts.rate_hz)?;
    let period = 1.0 / opts.rate_hz;
    let planned = ((opts.duration.as_secs_f64() * opts.rate_hz).round() as usize)
        .min(session.len())
        .max(1);

    let stream = client
        .open_fuse(
            &recipient,
            &FuseOptions {
                version: opts.version,
                record: opts.record,
                sample_rate_hz: opts.rate_hz,
                ..FuseOptions::default()
            },
        )
        .await?;
    let opened = stream.opened.clone();
    let (sender, mut receiver) = stream.split();
    let start = Instant::now();
    let due = move |i: usize| start + Duration::from_secs_f64(i as f64 * period);
    let session_ref = &session;

    // Shared with the report: the sender may be dropped before it ends.
    let sent_count = AtomicUsize::new(0);
    let behind_count = AtomicUsize::new(0);
    let interrupted = AtomicBool::new(false);
    let (sent_ref, behind_ref, interrupted_ref) = (&sent_count, &behind_count, &interrupted);
    let send = async move {
        let mut tick = tokio::time::interval_at(start, Duration::from_secs_f64(period));
        tick.set_missed_tick_behavior(MissedTickBehavior::Burst);
        let mut next = 0usize;
        let ctrl_c = tokio::signal::ctrl_c();
        tokio::pin!(ctrl_c);
        while next < planned {
            tokio::select! {
                _ = tick.tick() => {}
                _ = &mut ctrl_c => {
                    interrupted_ref.store(true, Ordering::Relaxed);
                    break;
                }
            }
            let now = Instant::now();
            let mut frames = Vec::new();
            while next < planned && due(next) <= now {
                if now.duration_since(due(next)).as_secs_f64() > period {
                    behind_ref.fetch_add(1, Ordering::Relaxed);
                }
                frames.push(pb::FuseFrame {
                    t: session_ref.t(next),
                    accel: trunkcal::wire::flat_readings(session_ref.frame_readings(next)),
                });
                next += 1;
            }
            if frames.is_empty() {
                continue;
            }
            if sender.send(frames).await.is_err() {
                break;
            }
            sent_ref.store(next, Ordering::Relaxed);
        }
        drop(sender);
    };

    let late_after = opts.late_after;
    let receive = async move {
        let mut fused: Vec<pb::FusedFrame> = Vec::with_capacity(planned);
        let mut latencies: Vec<f64> = Vec::with_capacity(planned);
        let mut late = 0usize;
        let mut recorded = None;
        let mut last_status = Instant::now() - Duration::from_secs(1);
        let outcome: Result<(), ClientError> = loop {
            match receiver.next().await {
                Ok(Some(FuseEvent::Batch(frames))) => {
                    let now = Instant::now();
                    for f in frames {
                        let i = fused.len();
                        let latency = now.saturating_duration_since(due(i));
                        if latency > late_after {
                            late += 1;
                        }
                        latencies.push(latency.as_secs_f64() * 1000.0);
                        fused.push(f);
                    }
                    if now.duration_since(last_status) >= Duration::from_millis(100) {
                        last_status = now;
                        if let Some(f) = fused.last() {
                            let i = fused.len() - 1;
                            let reference = session_ref.ref_pitch(i).zip(session_ref.ref_roll(i));
                            on_status(&LiveStatus {
                                t: f.t,
                                estimate: f.has_estimate.then_some((f.pitch_deg, f.roll_deg)),
                                reference,
                                sensors_used: f.sensors_used.len(),
                                sensors: n,
                                latency_ms: *latencies.last().unwrap_or(&0.0),
                                late,
                            });
                        }
                    }
                }
                Ok(Some(FuseEvent::Recorded(name))) => recorded = Some(name),
                Ok(None) => break Ok(()),
                Err(e) => break Err(e),
            }
        };
        (fused, latencies, late, recorded, outcome)
    };

    let (_, (fused, mut latencies, late, recorded, outcome)) = drive(send, receive).await;
    outcome?;
    let sent = sent_count.load(Ordering::Relaxed);
    let behind = behind_count.load(Ordering::Relaxed);
    let interrupted = interrupted.load(Ordering::Relaxed);
    latencies.sort_by(f64::total_cmp);
    let errors = fused.iter().filter(|f| !f.error.is_empty()).count();
    let no_estimate = fused
        .iter()
        .filter(|f| f.error.is_empty() && !f.has_estimate)
        .count();
    Ok(CompanionReport {
        recipient,
        version: opened.version,
        fusion: opened.fusion(),
        rate_hz: opts.rate_hz,
        frames_planned: planned,
        frames_sent: sent,
        frames_fused: fused.len(),
        dropped: sent.saturating_sub(fused.len()) + errors,
        errors,
        late,
        sent_behind: behind,
        no_estimate,
        latency_ms_p50: percentile(&latencies, 0.5),
        latency_ms_p99: percentile(&latencies, 0.99),
        latency_ms_max: latencies.last().copied().unwrap_or(f64::NAN),
        late_after_ms: late_after.as_secs_f64() * 1000.0,
        score: score(&session, &fused, |_| true),
        recorded_session: recorded,
        interrupted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use trunkcal_engine::simulate::simulate;

    #[test]
    fn same_body_new_movement() {
        let s = simulate_stream(4, 3, Duration::from_secs(50), 100.0).unwrap();
        assert!(*s.times().last().unwrap() >= 50.0);
        assert_eq!(s.sensors(), ["s1", "s2", "s3"]);
        let sim = simulate(&SimConfig {
            seed: 4,
            sensors: 3,
            ..SimConfig::default()
        })
        .unwrap();
        // New movement: not a replay of the calibration session.
        assert_ne!(s.frame_readings(2000), sim.mocap.frame_readings(2000));
        // The same body: upright at the start, each sensor reads gravity in
        // (nearly) the same direction in both recordings.
        for k in 0..3 {
            let a = s.frame_readings(10)[k].normalize();
            let b = sim.mocap.frame_readings(10)[k].normalize();
            assert!(a.dot(&b) > 0.98, "sensor {k}: {}", a.dot(&b));
        }
    }
}
