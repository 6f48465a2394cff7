//! Progress bars on stderr (indicatif). They draw only on a terminal, so
//! scripts and tests see none of them.

use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::remote::{job_state_name, pb};

/// Below this many frames an upload or fuse shows no bar.
pub const LARGE_FRAMES: usize = 20_000;

/// A bar counting frames.
pub fn frames_bar(total: usize, message: &str) -> ProgressBar {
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
pub fn frames_bar_if_large(total: usize, message: &str) -> ProgressBar {
    if total >= LARGE_FRAMES {
        frames_bar(total, message)
    } else {
        ProgressBar::hidden()
    }
}

/// A bar following a job's 0..1 progress and stage.
pub fn job_bar(multi: Option<&MultiProgress>, label: &str) -> ProgressBar {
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
pub fn show_job(pb: &ProgressBar, j: &pb::Job) {
    pb.set_position((j.progress.clamp(0.0, 1.0) * 1000.0) as u64);
    let state = job_state_name(j.state());
    if j.stage.is_empty() || j.stage == state {
        pb.set_message(state.to_string());
    } else {
        pb.set_message(format!("{state}: {}", j.stage));
    }
}

/// A one-line live status (spinner and message).
pub fn status_line() -> ProgressBar {
    let pb = ProgressBar::new_spinner();
    pb.set_style(ProgressStyle::with_template("{spinner} {msg}").expect("valid template"));
    pb.enable_steady_tick(Duration::from_millis(100));
    pb
}
