//! The posture figure of a session without references (everyday wear):
//! how the recipient sat over the recording — fused pitch and roll — and
//! how many of the sensors the fusion could use at each moment.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{
    Drawing, FONT, LegendEntry, MAX_POINTS, Mark, PlotError, err, register_font, segments,
    side_legend, split_legend, tick, titled, write_png_and_svg,
};

/// What the posture figure shows.
#[derive(Clone, Debug)]
pub(crate) struct Posture {
    pub(crate) subtitle: String,
    /// Unix seconds of t = 0, when the recording time is known: the x axis
    /// is then the time of day (UTC).
    pub(crate) start_s: Option<f64>,
    /// (t s, pitch °, roll °) per frame; `None` where there is no estimate.
    pub(crate) frames: Vec<(f64, Option<(f64, f64)>)>,
    /// (t s, sensors used) per frame.
    pub(crate) used: Vec<(f64, usize)>,
    /// The calibration's sensors.
    pub(crate) sensors: usize,
    /// Per sensor: its label and the share of frames it contributed to.
    pub(crate) shares: Vec<(String, f64)>,
}

const PITCH: RGBColor = RGBColor(31, 119, 180);
const ROLL: RGBColor = RGBColor(214, 39, 40);
const USED: RGBColor = RGBColor(90, 90, 90);

/// `posture.png` and `posture.svg` in `dir`.
pub(crate) fn write_posture(dir: &Path, p: &Posture) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    if p.frames.iter().all(|f| f.1.is_none()) {
        return Err(PlotError::Data(format!(
            "{}: no frame has an estimate: nothing to plot",
            p.subtitle
        )));
    }
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    Ok(write_png_and_svg(dir, "posture", (1500, 720), &Figure(p))?.to_vec())
}

struct Figure<'a>(&'a Posture);

impl Drawing for Figure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        draw_posture(root, self.0)
    }
}

/// The time of day (UTC) of `t`, "HH:MM", or "HH:MM:SS" when the
/// recording is shorter than an hour (`seconds`); seconds when the start is
/// unknown.
fn clock(start_s: Option<f64>, t: f64, seconds: bool) -> String {
    match start_s {
        Some(s0) => {
            let day_s = (s0 + t).rem_euclid(86_400.0).round() as i64;
            let (h, m, s) = ((day_s / 3600) % 24, (day_s / 60) % 60, day_s % 60);
            if seconds {
                format!("{h:02}:{m:02}:{s:02}")
            } else {
                format!("{h:02}:{m:02}")
            }
        }
        None => tick(t, 0),
    }
}

fn draw_posture<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    p: &Posture,
) -> Result<(), String> {
    let area = titled(
        &root,
        (
            "Posture over the recording — fused trunk pitch and roll",
            &p.subtitle,
        ),
    )?;
    let (area, legend_area) = split_legend(&area, 330);
    let (_, h) = area.dim_in_pixel();
    let (top, bottom) = area.split_vertically(h * 7 / 10);
    let pitch: Vec<(f64, Option<f64>)> = p.frames.iter().map(|f| (f.0, f.1.map(|a| a.0))).collect();
    let roll: Vec<(f64, Option<f64>)> = p.frames.iter().map(|f| (f.0, f.1.map(|a| a.1))).collect();
    let runs = [segments(&pitch, MAX_POINTS), segments(&roll, MAX_POINTS)];
    let (mut t0, mut t1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0.0f64);
    for &(t, v) in runs.iter().flatten().flatten() {
        t0 = t0.min(t);
        t1 = t1.max(t);
        y0 = y0.min(v);
        y1 = y1.max(v);
    }
    for &(t, _) in &p.used {
        t0 = t0.min(t);
        t1 = t1.max(t);
    }
    if t1 <= t0 {
        t1 = t0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.06).max(1.0);
    let x_desc = if p.start_s.is_some() {
        "time of day (UTC)"
    } else {
        "time (s)"
    };
    let start = p.start_s;
    let short = t1 - t0 < 3600.0;
    let mut chart = ChartBuilder::on(&top)
        .margin(14)
        .x_label_area_size(30)
        .y_label_area_size(58)
        .build_cartesian_2d(t0..t1, (y0 - pad)..(y1 + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .y_desc("angle (°)")
        .x_label_formatter(&|v| clock(start, *v, short))
        .y_label_formatter(&|v| tick(*v, 0))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    for (color, runs) in [PITCH, ROLL].into_iter().zip(&runs) {
        for run in runs {
            chart
                .draw_series(LineSeries::new(run.iter().copied(), color.stroke_width(2)))
                .map_err(err)?;
        }
    }
    // Sensors used: a step line, thinned to the changes.
    let mut steps: Vec<(f64, f64)> = Vec::new();
    for &(t, n) in &p.used {
        let n = n as f64;
        match steps.last() {
            Some(&(_, last)) if last == n => {}
            Some(&(_, last)) => {
                steps.push((t, last));
                steps.push((t, n));
            }
            None => steps.push((t, n)),
        }
    }
    if let Some(&(_, last)) = steps.last() {
        steps.push((t1, last));
    }
    let n = p.sensors.max(1) as f64;
    let mut used = ChartBuilder::on(&bottom)
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(58)
        .build_cartesian_2d(t0..t1, 0.0..(n + 0.5))
        .map_err(err)?;
    used.configure_mesh()
        .x_desc(x_desc)
        .y_desc("sensors used")
        .y_labels(p.sensors.clamp(1, 8) + 1)
        .x_label_formatter(&|v| clock(start, *v, short))
        .y_label_formatter(&|v| tick(*v, 0))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    used.draw_series(LineSeries::new(steps, USED.stroke_width(2)))
        .map_err(err)?;
    let scored = p.frames.iter().filter(|f| f.1.is_some()).count();
    let mut entries = vec![
        LegendEntry::new("fused pitch", Mark::Line(PITCH)),
        LegendEntry::new("fused roll", Mark::Line(ROLL)),
        LegendEntry {
            label: format!("sensors used (of {})", p.sensors),
            detail: Some(format!(
                "estimate in {:.1}% of {} frames",
                100.0 * scored as f64 / p.frames.len().max(1) as f64,
                p.frames.len()
            )),
            mark: Mark::Line(USED),
        },
    ];
    for (label, share) in &p.shares {
        entries.push(LegendEntry {
            label: label.clone(),
            detail: Some(format!("used in {:.1}% of frames", 100.0 * share)),
            mark: Mark::Bar(if *share > 0.0 {
                USED
            } else {
                RGBColor(230, 230, 230)
            }),
        });
    }
    side_legend(&legend_area, &entries)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_posture_on_the_clock_with_the_sensors_used() {
        let dir = tempfile::tempdir().unwrap();
        let frames: Vec<(f64, Option<(f64, f64)>)> = (0..3000)
            .map(|i| {
                let t = f64::from(i) * 0.01;
                (t, (i % 700 != 0).then(|| (10.0 * (t * 0.3).sin(), 2.0)))
            })
            .collect();
        let used = frames
            .iter()
            .map(|f| (f.0, if f.0 > 20.0 { 2 } else { 3 }))
            .collect();
        let p = Posture {
            subtitle: "SCI-003: s1 right-chest, s2 left-chest, s3 sternum".into(),
            // 2026-09-21 08:30 UTC.
            start_s: Some(1_789_979_400.0),
            frames,
            used,
            sensors: 3,
            shares: vec![
                ("s1 right-chest".into(), 1.0),
                ("s2 left-chest".into(), 1.0),
                ("s3 sternum".into(), 0.66),
            ],
        };
        assert_eq!(clock(p.start_s, 0.0, false), "08:30");
        assert_eq!(clock(p.start_s, 75.0, true), "08:31:15");
        let files = write_posture(dir.path(), &p).unwrap();
        let svg = std::fs::read_to_string(&files[1]).unwrap();
        for text in [
            "fused pitch",
            "sensors used (of 3)",
            "used in 66.0% of frames",
            "08:30",
        ] {
            assert!(svg.contains(text), "{text} missing from the SVG");
        }
    }
}
