//! The drift figure: what the monitor tests. Per sensor and wear recording,
//! the module's estimated rotation since its baseline, against the
//! threshold the sequential test applies to it, on calendar dates, with the
//! onset and the confirming recording of every flag and the calibration
//! changes marked.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{
    Drawing, FONT, LegendEntry, Mark, PlotError, dashed_hline, date, err, register_font,
    side_legend, split_legend, tick, titled, write_png_and_svg,
};

/// One sensor's drift evidence.
#[derive(Clone, Debug)]
pub(crate) struct DriftSeries {
    pub(crate) sensor: String,
    /// The monitor's verdict, as a word ("stable", "drifted", …).
    pub(crate) state: String,
    /// The rotation since the baseline the sequential test alarms on, °.
    pub(crate) threshold_deg: f64,
    /// (unix s, rotation since the baseline °) per recording with an
    /// estimate.
    pub(crate) points: Vec<(f64, f64)>,
    /// The first recording of the excursion the test confirmed (unix s).
    pub(crate) onset_s: Option<f64>,
    /// The recording at which the test confirmed it (unix s).
    pub(crate) flagged_s: Option<f64>,
}

/// A change of the recipient's calibration (unix s), e.g. "v2 active".
#[derive(Clone, Debug)]
pub(crate) struct CalibrationMark {
    pub(crate) at_s: f64,
    pub(crate) label: String,
}

const SENSOR_COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];
const CALIBRATION: RGBColor = RGBColor(110, 110, 110);
const DAY_S: f64 = 86_400.0;

/// `drift.png` and `drift.svg`.
pub(crate) fn write_drift(
    dir: &Path,
    subtitle: &str,
    series: &[DriftSeries],
    calibrations: &[CalibrationMark],
    recordings: &[f64],
    total_recordings: usize,
) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    if total_recordings == 0 {
        return Err(PlotError::Data(format!(
            "{subtitle}: no wear recordings since the calibration: nothing to plot"
        )));
    }
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let drift = Drift {
        caption: (
            "Drift — each module's rotation since its baseline, against the threshold",
            subtitle,
        ),
        series,
        calibrations,
        recordings,
        total_recordings,
    };
    Ok(write_png_and_svg(dir, "drift", (1500, 640), &drift)?.to_vec())
}

/// The drift figure.
struct Drift<'a> {
    caption: (&'a str, &'a str),
    series: &'a [DriftSeries],
    calibrations: &'a [CalibrationMark],
    /// Every wear recording's time with still periods (unix s).
    recordings: &'a [f64],
    /// Wear recordings since the calibration, with still periods or not.
    total_recordings: usize,
}

impl Drawing for Drift<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        draw_drift(root, self)
    }
}

/// The x range (unix s): every point and mark, a day of room either side.
fn x_range(d: &Drift<'_>) -> (f64, f64) {
    let times = d
        .series
        .iter()
        .flat_map(|s| {
            s.points
                .iter()
                .map(|p| p.0)
                .chain(s.onset_s)
                .chain(s.flagged_s)
        })
        .chain(d.calibrations.iter().map(|c| c.at_s))
        .chain(d.recordings.iter().copied());
    let (lo, hi) = times.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
        (lo.min(t), hi.max(t))
    });
    if !(lo.is_finite() && hi.is_finite()) {
        // Nothing dated to place: the days around now.
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        return (now - 3.0 * DAY_S, now + 3.0 * DAY_S);
    }
    let pad = ((hi - lo) * 0.02).max(DAY_S);
    (lo - pad, hi + pad)
}

fn draw_drift<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    d: &Drift<'_>,
) -> Result<(), String> {
    let area = titled(&root, d.caption)?;
    let (plot_area, legend_area) = split_legend(&area, 330);
    let (x0, x1) = x_range(d);
    let y1 = d
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1).chain([s.threshold_deg]))
        .filter(|v| v.is_finite())
        .fold(1.0_f64, f64::max)
        * 1.15;
    let mut chart = ChartBuilder::on(&plot_area)
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(58)
        .build_cartesian_2d(x0..x1, 0.0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("date of the wear recording (UTC)")
        .y_desc("rotation since the baseline (°)")
        .x_labels(8)
        .x_label_formatter(&|v| date(*v))
        .y_label_formatter(&|v| tick(*v, 1))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    let mut entries = Vec::new();
    // Calibration changes first, under the data.
    for c in d.calibrations {
        vertical(&mut chart, c.at_s, y1, CALIBRATION.stroke_width(2))?;
        label_at_top(&mut chart, c.at_s, y1, &c.label, CALIBRATION)?;
    }
    if !d.calibrations.is_empty() {
        entries.push(LegendEntry::new(
            "calibration change",
            Mark::Vertical(CALIBRATION),
        ));
    }
    let same_threshold = d
        .series
        .windows(2)
        .all(|w| (w[0].threshold_deg - w[1].threshold_deg).abs() < 0.05);
    for (k, s) in d.series.iter().enumerate() {
        let color = SENSOR_COLORS[k % SENSOR_COLORS.len()];
        chart
            .draw_series(LineSeries::new(
                s.points.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(err)?;
        chart
            .draw_series(s.points.iter().map(|&p| Circle::new(p, 3, color.filled())))
            .map_err(err)?;
        let mut entry = LegendEntry::new(format!("{} — {}", s.sensor, s.state), Mark::Line(color));
        if s.threshold_deg.is_finite() && !same_threshold {
            dashed_hline(&mut chart, (x0, x1), s.threshold_deg, color.mix(0.8))?;
            entry.detail = Some(format!("threshold {:.1}° (dashed)", s.threshold_deg));
        }
        if let Some(t) = s.onset_s {
            vertical(&mut chart, t, y1, color.mix(0.6).stroke_width(1))?;
        }
        if let Some(t) = s.flagged_s {
            vertical(&mut chart, t, y1, color.stroke_width(3))?;
            label_at_top(
                &mut chart,
                t,
                y1 * 0.93,
                &format!("{} flagged", s.sensor),
                color,
            )?;
            entry.detail = Some(match (entry.detail.take(), s.onset_s) {
                (Some(th), Some(o)) => format!("{th}; onset {}, flagged {}", date(o), date(t)),
                (Some(th), None) => format!("{th}; flagged {}", date(t)),
                (None, Some(o)) => format!("onset {} (thin), flagged {} (thick)", date(o), date(t)),
                (None, None) => format!("flagged {}", date(t)),
            });
        }
        entries.push(entry);
    }
    if same_threshold {
        if let Some(t) = d
            .series
            .first()
            .map(|s| s.threshold_deg)
            .filter(|t| t.is_finite())
        {
            dashed_hline(&mut chart, (x0, x1), t, BLACK.mix(0.7))?;
            entries.push(LegendEntry::new(
                format!("threshold {t:.1}° (every sensor)"),
                Mark::Dashed(BLACK),
            ));
        }
    }
    if d.series.iter().all(|s| s.points.is_empty()) {
        // Said in the figure, not left for the reader to infer from an
        // empty plot.
        let note = format!(
            "No rotation estimate yet: each sensor's baseline is formed from the first {} \
             recordings with enough still periods after the calibration ({} so far).",
            trunkcal_engine::drift::DriftConfig::default().baseline_sessions,
            d.total_recordings
        );
        let style = TextStyle::from((FONT, 16).into_font())
            .color(&RGBColor(90, 90, 90))
            .pos(Pos::new(HPos::Center, VPos::Center));
        chart
            .draw_series(std::iter::once(Text::new(
                note,
                ((x0 + x1) / 2.0, y1 / 2.0),
                style,
            )))
            .map_err(err)?;
    }
    side_legend(&legend_area, &entries)?;
    root.present().map_err(err)
}

type DriftChart<'a, DB> = ChartContext<
    'a,
    DB,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

fn vertical<DB: DrawingBackend>(
    chart: &mut DriftChart<'_, DB>,
    x: f64,
    y1: f64,
    style: ShapeStyle,
) -> Result<(), String> {
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(x, 0.0), (x, y1)],
            style,
        )))
        .map_err(err)?;
    Ok(())
}

fn label_at_top<DB: DrawingBackend>(
    chart: &mut DriftChart<'_, DB>,
    x: f64,
    y: f64,
    text: &str,
    color: RGBColor,
) -> Result<(), String> {
    let style = TextStyle::from((FONT, 13).into_font())
        .color(&color)
        .pos(Pos::new(HPos::Left, VPos::Top));
    chart
        .draw_series(std::iter::once(Text::new(
            format!(" {text}"),
            (x, y),
            style,
        )))
        .map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_the_rotation_with_flags_and_calibration_changes() {
        let dir = tempfile::tempdir().unwrap();
        let day0 = 1_790_000_000.0;
        let stable = DriftSeries {
            sensor: "s1".into(),
            state: "stable".into(),
            threshold_deg: 3.0,
            points: (0..30)
                .map(|i| (day0 + f64::from(i) * DAY_S, 0.5))
                .collect(),
            onset_s: None,
            flagged_s: None,
        };
        let moved = DriftSeries {
            sensor: "s2".into(),
            state: "drifted".into(),
            threshold_deg: 4.0,
            points: (0..30)
                .map(|i| (day0 + f64::from(i) * DAY_S, if i < 20 { 0.4 } else { 9.0 }))
                .collect(),
            onset_s: Some(day0 + 20.0 * DAY_S),
            flagged_s: Some(day0 + 21.0 * DAY_S),
        };
        let marks = [CalibrationMark {
            at_s: day0 - DAY_S,
            label: "v1 active".into(),
        }];
        let files = write_drift(dir.path(), "test", &[stable, moved], &marks, &[day0], 1).unwrap();
        assert_eq!(files.len(), 2);
        let svg = std::fs::read_to_string(&files[1]).unwrap();
        for text in [
            "s2 flagged",
            "v1 active",
            "threshold 4.0°",
            "2026-09-",
            "s1 — stable",
        ] {
            assert!(svg.contains(text), "{text} missing from the SVG");
        }
    }

    #[test]
    fn no_recordings_is_an_error_and_no_estimate_is_said_in_the_figure() {
        let dir = tempfile::tempdir().unwrap();
        let none = DriftSeries {
            sensor: "s1".into(),
            state: "insufficient data".into(),
            threshold_deg: 3.0,
            points: vec![],
            onset_s: None,
            flagged_s: None,
        };
        let e = write_drift(
            dir.path(),
            "recipients/x/calibrations/1",
            std::slice::from_ref(&none),
            &[],
            &[],
            0,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("no wear recordings since the calibration"),
            "{e}"
        );
        // Recordings, but no baseline yet: the figure says so.
        let files = write_drift(dir.path(), "r", &[none], &[], &[], 1).unwrap();
        let svg = std::fs::read_to_string(&files[1]).unwrap();
        assert!(svg.contains("No rotation estimate yet"), "{svg}");
    }
}
