//! Progress bars on stderr (indicatif). They draw only on a terminal, so
//! scripts and tests see none of them.

use std::time::Duration;

use anyhow::{Result, bail};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use trunkcal::{Client, pb};

use crate::labels::job_state_name;

/// Below this many frames an upload or fuse shows no bar.
const LARGE_FRAMES: usize = 20_000;

/// A bar counting frames.
pub(crate) fn frames_bar(total: usize, message: &str) -> ProgressBar {
    let pb = ProgressBar::new(total as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:>10} [{bar:36.cyan/blue}] {human_pos}/{human_len} frames ({per_sec}, {eta} left)",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_message(message.to_string());
    pb
}

/// A bar for a frames count, or a hidden one for small inputs.
pub(crate) fn frames_bar_if_large(total: usize, message: &str) -> ProgressBar {
    if total >= LARGE_FRAMES {
        frames_bar(total, message)
    } else {
        ProgressBar::hidden()
    }
}

/// A bar following a job's 0..1 progress and stage.
pub(crate) fn job_bar(multi: Option<&MultiProgress>, label: &str) -> ProgressBar {
    let pb = ProgressBar::new(1000);
    pb.set_style(
        ProgressStyle::with_template("{prefix:>12} [{bar:30.green/white}] {percent:>3}% {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_prefix(label.to_string());
    pb.enable_steady_tick(Duration::from_millis(200));
    match multi {
        Some(m) => m.add(pb),
        None => pb,
    }
}

/// Shows a job update on its bar.
pub(crate) fn show_job(pb: &ProgressBar, j: &pb::Job) {
    pb.set_position((j.progress.clamp(0.0, 1.0) * 1000.0) as u64);
    let state = crate::render::job_state_text(j);
    if !j.wait_reason.is_empty() {
        pb.set_message(format!("{state}, waiting: {}", j.wait_reason));
    } else if j.stage.is_empty() || j.stage == job_state_name(j.state()) {
        pb.set_message(state);
    } else {
        pb.set_message(format!("{state}: {}", j.stage));
    }
}

/// A one-line live status (spinner and message).
pub(crate) fn status_line() -> ProgressBar {
    let pb = ProgressBar::new_spinner();
    pb.set_style(ProgressStyle::with_template("{spinner} {msg}").expect("valid template"));
    pb.enable_steady_tick(Duration::from_millis(100));
    pb
}

/// Follows a job with a progress bar; the calibration it made, or an error
/// saying how it ended.
pub(crate) async fn wait_for_calibration(client: &Client, job: &str) -> Result<pb::Calibration> {
    let bar = job_bar(None, "calibrating");
    let done = client.watch_job(job, |j| show_job(&bar, j)).await;
    bar.finish_and_clear();
    let job = done?;
    match job.state() {
        pb::JobState::Succeeded => Ok(client.get_calibration(&job.calibration).await?),
        state => bail!(
            "{} {}{}",
            job.name,
            job_state_name(state),
            if job.error.is_empty() {
                String::new()
            } else {
                format!(": {}", job.error)
            }
        ),
    }
}
