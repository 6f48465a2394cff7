//! The drift figure: each sensor's disagreement with the others over the
//! months of wear, with its threshold.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{
    Drawing, FONT, PlotError, err, legend, register_font, tick, titled, write_png_and_svg,
};

/// One sensor's drift evidence: (unix days, median disagreement °) per wear
/// recording, and the level that counts as drift.
#[derive(Clone, Debug)]
pub(crate) struct DriftSeries {
    pub(crate) sensor: String,
    pub(crate) drifted: bool,
    /// Baseline + threshold, degrees.
    pub(crate) limit_deg: f64,
    pub(crate) points: Vec<(f64, f64)>,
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

/// `drift.png` and `drift.svg`: each sensor's leave-one-out disagreement
/// over time (days since the first recording), its threshold dashed.
pub(crate) fn write_drift(
    dir: &Path,
    subtitle: &str,
    series: &[DriftSeries],
) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    if series.iter().all(|s| s.points.is_empty()) {
        return Err(PlotError::Data(format!(
            "{subtitle} has no wear recordings with still periods yet: nothing to plot"
        )));
    }
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let drift = Drift {
        caption: (
            "Drift — disagreement with the other sensors in still periods",
            subtitle,
        ),
        series,
    };
    Ok(write_png_and_svg(dir, "drift", (1400, 620), &drift)?.to_vec())
}

/// The drift figure.
struct Drift<'a> {
    caption: (&'a str, &'a str),
    series: &'a [DriftSeries],
}

impl Drawing for Drift<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        draw_drift(root, self.caption, self.series)
    }
}

fn draw_drift<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    caption: (&str, &str),
    series: &[DriftSeries],
) -> Result<(), String> {
    let area = titled(&root, caption)?;
    let day0 = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .fold(f64::INFINITY, f64::min);
    let day1 = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .fold(f64::NEG_INFINITY, f64::max);
    let span = (day1 - day0).max(1.0);
    let y1 = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1).chain([s.limit_deg]))
        .filter(|v| v.is_finite())
        .fold(1.0_f64, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(&area)
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(58)
        .build_cartesian_2d(0.0..span, 0.0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("days since the first recording")
        .y_desc("median disagreement (°)")
        .x_label_formatter(&|v| tick(*v, 0))
        .y_label_formatter(&|v| tick(*v, 1))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    for (k, s) in series.iter().enumerate() {
        let color = SENSOR_COLORS[k % SENSOR_COLORS.len()];
        let pts: Vec<(f64, f64)> = s.points.iter().map(|&(d, v)| (d - day0, v)).collect();
        let label = if s.drifted {
            format!("{} (drifted)", s.sensor)
        } else {
            s.sensor.clone()
        };
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
            });
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
            .map_err(err)?;
        if s.limit_deg.is_finite() {
            // Dashed threshold: short segments across the span.
            let dashes = 60;
            let step = span / f64::from(dashes);
            chart
                .draw_series((0..dashes).step_by(2).map(|i| {
                    let x = f64::from(i) * step;
                    PathElement::new(
                        vec![(x, s.limit_deg), (x + step, s.limit_deg)],
                        color.mix(0.7).stroke_width(1),
                    )
                }))
                .map_err(err)?;
        }
    }
    legend(&mut chart, 14, SeriesLabelPosition::UpperLeft)?;
    root.present().map_err(err)
}
