//! Fusing whole sessions through the server's Fuse stream, scoring the
//! result against the session's references, and writing it as CSV.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use trunkcal::remote::{FuseOptions, FuseResult};
use trunkcal::{Client, ClientError, pb};
use trunkcal_engine::metrics::{AxisMetrics, Metric, MetricAccumulator};
use trunkcal_engine::session::Session;

use crate::labels::fusion_name;
use crate::output::{fixed, table};
use crate::progress;

/// Fuses `frames` with every fusion of the recipient's calibration
/// `version` (0: the active one), behind a progress bar saying `message`
/// when the input is large.
pub(crate) async fn fuse_every_fusion(
    client: &Client,
    recipient: &str,
    version: i64,
    frames: &[pb::FuseFrame],
    message: &str,
) -> Result<FuseResult, ClientError> {
    let bar = progress::frames_bar_if_large(frames.len(), message);
    let fused = client
        .fuse_frames(
            recipient,
            &FuseOptions {
                version,
                all_fusions: true,
                ..FuseOptions::default()
            },
            frames,
            2000,
            None,
            |done, _| bar.set_position(done as u64),
        )
        .await?;
    bar.finish_and_clear();
    Ok(fused)
}

/// Agreement of fused estimates with the reference.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Score {
    /// Rows (among those selected) with a reference.
    pub(crate) samples: usize,
    /// Rows with a reference but no estimate.
    pub(crate) no_estimate: usize,
    /// `None` when no row had both an estimate and a reference.
    pub(crate) metrics: Option<AxisMetrics>,
}

#[derive(Default)]
struct Acc {
    pitch: MetricAccumulator,
    roll: MetricAccumulator,
    samples: usize,
    no_estimate: usize,
}

impl Acc {
    fn push(&mut self, s: &Session, i: usize, estimate: Option<(f64, f64)>) {
        let (rp, rr) = (s.ref_pitch(i), s.ref_roll(i));
        if rp.is_none() && rr.is_none() {
            return;
        }
        self.samples += 1;
        let Some((p, r)) = estimate else {
            self.no_estimate += 1;
            return;
        };
        if let Some(rp) = rp {
            self.pitch.push(p, rp);
        }
        if let Some(rr) = rr {
            self.roll.push(r, rr);
        }
    }

    fn finish(&self) -> Score {
        let nan = Metric {
            rmse_deg: f64::NAN,
            r: f64::NAN,
        };
        let (p, r) = (self.pitch.finish(), self.roll.finish());
        Score {
            samples: self.samples,
            no_estimate: self.no_estimate,
            metrics: (p.is_some() || r.is_some()).then(|| AxisMetrics {
                pitch: p.unwrap_or(nan),
                roll: r.unwrap_or(nan),
            }),
        }
    }
}

/// Whether any frame has a reference angle.
pub(crate) fn has_references(s: &Session) -> bool {
    (0..s.len()).any(|i| s.ref_pitch(i).is_some() || s.ref_roll(i).is_some())
}

/// Scores the primary estimate of each fused frame (frame `i` of `fused`
/// belongs to frame `i` of `session`) over the rows `select` keeps.
pub(crate) fn score(
    session: &Session,
    fused: &[pb::FusedFrame],
    select: impl Fn(usize) -> bool,
) -> Score {
    let mut acc = Acc::default();
    for (i, f) in fused.iter().enumerate().take(session.len()) {
        if select(i) {
            acc.push(
                session,
                i,
                f.has_estimate.then_some((f.pitch_deg, f.roll_deg)),
            );
        }
    }
    acc.finish()
}

/// Scores every fusion of `all_fusions` frames, keyed by fusion.
pub(crate) fn score_all(
    session: &Session,
    fused: &[pb::FusedFrame],
    select: impl Fn(usize) -> bool,
) -> BTreeMap<i32, Score> {
    let mut accs: BTreeMap<i32, Acc> = BTreeMap::new();
    for k in [pb::Fusion::Weighted, pb::Fusion::Townsend, pb::Fusion::Gain] {
        accs.insert(k as i32, Acc::default());
    }
    for (i, f) in fused.iter().enumerate().take(session.len()) {
        if !select(i) {
            continue;
        }
        for (k, acc) in accs.iter_mut() {
            let e = f
                .all
                .iter()
                .find(|e| e.fusion == *k)
                .map(|e| (e.pitch_deg, e.roll_deg));
            acc.push(session, i, e);
        }
    }
    accs.into_iter()
        .filter(|(_, a)| a.samples > 0)
        .map(|(k, a)| (k, a.finish()))
        .filter(|(_, s)| s.metrics.is_some())
        .collect()
}

/// One line per labelled score: r and RMSE of pitch and roll, as the
/// paper's Tables 2 and 3 give them.
pub(crate) fn score_table(rows: &[(String, &Score)]) -> String {
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|(label, s)| match &s.metrics {
            Some(m) => vec![
                label.clone(),
                fixed(m.pitch.r, 3),
                fixed(m.roll.r, 3),
                fixed(m.pitch.rmse_deg, 2),
                fixed(m.roll.rmse_deg, 2),
                s.samples.to_string(),
            ],
            None => vec![
                label.clone(),
                "-".into(),
                "-".into(),
                "-".into(),
                "-".into(),
                s.samples.to_string(),
            ],
        })
        .collect();
    table(
        &["", "r pitch", "r roll", "RMSE pitch°", "RMSE roll°", "rows"],
        &cells,
    )
}

/// The label of a fusion in tables.
pub(crate) fn fusion_label(k: i32, default: i32) -> String {
    let f = pb::Fusion::try_from(k).unwrap_or_default();
    let base = match f {
        pb::Fusion::Weighted => "weighted (eq. 8)".to_string(),
        pb::Fusion::Townsend => "townsend (eq. 9)".to_string(),
        other => fusion_name(other).to_string(),
    };
    if k == default {
        format!("{base}, default")
    } else {
        base
    }
}

/// Writes `t,pitch,roll,sensors_used` (sensor names separated by spaces;
/// empty angles where there is no estimate).
fn write_fused_csv(w: impl Write, fused: &[pb::FusedFrame]) -> io::Result<()> {
    let mut w = BufWriter::with_capacity(1 << 16, w);
    let mut line = String::with_capacity(128);
    w.write_all(b"t,pitch,roll,sensors_used\n")?;
    for f in fused {
        line.clear();
        let _ = write!(line, "{}", f.t);
        if f.has_estimate {
            let _ = write!(line, ",{},{},", f.pitch_deg, f.roll_deg);
        } else {
            line.push_str(",,,");
        }
        line.push_str(&f.sensors_used.join(" "));
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    w.flush()
}

pub(crate) fn write_fused_csv_path(path: &Path, fused: &[pb::FusedFrame]) -> io::Result<()> {
    let f = std::fs::File::create(path)?;
    write_fused_csv(f, fused)
}

/// Counts of a fused run that a person should hear about.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub(crate) struct FuseCounts {
    pub(crate) frames: usize,
    pub(crate) no_estimate: usize,
    pub(crate) errors: usize,
    /// The first error message, if any.
    pub(crate) first_error: Option<String>,
}

pub(crate) fn counts(fused: &[pb::FusedFrame]) -> FuseCounts {
    let mut c = FuseCounts {
        frames: fused.len(),
        ..FuseCounts::default()
    };
    for f in fused {
        if !f.error.is_empty() {
            c.errors += 1;
            if c.first_error.is_none() {
                c.first_error = Some(format!("t = {}: {}", f.t, f.error));
            }
        } else if !f.has_estimate {
            c.no_estimate += 1;
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use trunkcal_engine::session::RawFrame;

    fn session() -> Session {
        let frames = (0..4)
            .map(|i| RawFrame {
                t: i as f64,
                trial: 0,
                label: None,
                ref_pitch: Some(i as f64),
                ref_roll: Some(-(i as f64)),
                readings: vec![Vector3::new(0.0, 0.0, 1.0)],
            })
            .collect();
        Session::new(vec!["s1".into()], frames).unwrap()
    }

    fn fused(offset: f64) -> Vec<pb::FusedFrame> {
        (0..4)
            .map(|i| pb::FusedFrame {
                t: i as f64,
                has_estimate: i != 3,
                pitch_deg: i as f64 + offset,
                roll_deg: -(i as f64) + offset,
                sensors_used: vec!["s1".into()],
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn scores_rows_with_estimates() {
        let s = score(&session(), &fused(1.0), |_| true);
        assert_eq!(s.samples, 4);
        assert_eq!(s.no_estimate, 1);
        let m = s.metrics.unwrap();
        assert!((m.pitch.rmse_deg - 1.0).abs() < 1e-12);
        assert!((m.pitch.r - 1.0).abs() < 1e-12);
        let only_first = score(&session(), &fused(1.0), |i| i == 0);
        assert_eq!(only_first.samples, 1);
    }

    #[test]
    fn csv_has_empty_cells_without_estimate() {
        let mut out = Vec::new();
        write_fused_csv(&mut out, &fused(0.5)).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "t,pitch,roll,sensors_used");
        assert_eq!(lines[1], "0,0.5,0.5,s1");
        assert_eq!(lines[4], "3,,,s1");
    }
}
