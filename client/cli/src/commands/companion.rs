//! `trunkcal companion`: a simulated recipient streamed live through Fuse.

use std::time::Duration;

use anyhow::Result;
use clap::Args;
use serde_json::json;
use trunkcal::Client;

use crate::companion::{CompanionOptions, run_companion};
use crate::labels::fusion_name;
use crate::output::{Output, print_json};
use crate::progress;

#[derive(Args, Debug)]
pub(crate) struct CompanionArgs {
    /// The recipient: code (SCI-003), ID or recipients/ID.
    #[arg(long)]
    recipient: String,
    /// Simulation seed: the body is `local simulate --seed S`'s.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "60s", value_parser = humantime::parse_duration)]
    duration: Duration,
    /// Store the stream as a wear session.
    #[arg(long)]
    record: bool,
    /// Calibration version (default: the active one).
    #[arg(long, default_value_t = 0)]
    version: i64,
    /// A frame answered later than this after its sample time is late.
    #[arg(long, default_value = "100ms", value_parser = humantime::parse_duration)]
    late_after: Duration,
}

fn signed(v: f64) -> String {
    format!("{v:+6.1}°")
}

pub(crate) async fn run(client: &Client, out: Output, mut a: CompanionArgs) -> Result<()> {
    a.recipient = client.recipient_ref(&a.recipient).await?;
    let opts = CompanionOptions {
        seed: a.seed,
        duration: a.duration,
        version: a.version,
        record: a.record,
        late_after: a.late_after,
        ..CompanionOptions::default()
    };
    let line = progress::status_line();
    let report = run_companion(client, &a.recipient, &opts, |s| {
        let est = match s.estimate {
            Some((p, r)) => format!("pitch {} roll {}", signed(p), signed(r)),
            None => "no estimate".to_string(),
        };
        let reference = match s.reference {
            Some((p, r)) => format!("  (truth {} {})", signed(p), signed(r)),
            None => String::new(),
        };
        line.set_message(format!(
            "t {:6.2} s  {est}{reference}  sensors {}/{}  latency {:.1} ms  late {}",
            s.t, s.sensors_used, s.sensors, s.latency_ms, s.late
        ));
    })
    .await;
    line.finish_and_clear();
    let r = report?;
    let metrics = r.score.metrics.as_ref();
    if out.json {
        print_json(&json!({
            "recipient": r.recipient,
            "version": r.version,
            "fusion": fusion_name(r.fusion),
            "rate_hz": r.rate_hz,
            "frames_planned": r.frames_planned,
            "frames_sent": r.frames_sent,
            "frames_fused": r.frames_fused,
            "dropped": r.dropped,
            "errors": r.errors,
            "late": r.late,
            "late_after_ms": r.late_after_ms,
            "sent_behind_schedule": r.sent_behind,
            "no_estimate": r.no_estimate,
            "latency_ms": {"p50": r.latency_ms_p50, "p99": r.latency_ms_p99, "max": r.latency_ms_max},
            "metrics": metrics.map(serde_json::to_value).transpose()?,
            "recorded_session": r.recorded_session,
            "interrupted": r.interrupted,
        }))?;
    } else {
        println!(
            "streamed {} of {} frames at {} Hz through {} calibration v{} ({} fusion){}",
            r.frames_sent,
            r.frames_planned,
            r.rate_hz,
            r.recipient,
            r.version,
            fusion_name(r.fusion),
            if r.interrupted { ", interrupted" } else { "" }
        );
        println!(
            "fused {}, dropped {}, late {} (answered > {:.0} ms after the sample), sent behind schedule {}, no estimate {}",
            r.frames_fused, r.dropped, r.late, r.late_after_ms, r.sent_behind, r.no_estimate
        );
        println!(
            "latency: median {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            r.latency_ms_p50, r.latency_ms_p99, r.latency_ms_max
        );
        if let Some(m) = metrics {
            println!(
                "vs the simulated reference: pitch RMSE {:.2}° r {:.3}, roll RMSE {:.2}° r {:.3}",
                m.pitch.rmse_deg, m.pitch.r, m.roll.rmse_deg, m.roll.r
            );
        }
        if let Some(s) = &r.recorded_session {
            println!("recorded {s}");
        }
    }
    Ok(())
}
