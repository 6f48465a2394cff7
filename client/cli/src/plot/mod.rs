//! The paper's figures, drawn with plotters to PNG and SVG: fused against
//! reference pitch (Figure 5) and roll (Figure 7) over time, and each
//! sensor's fusion weights (Figure 6). `drift` draws the drift monitor's
//! evidence with the same machinery.
//!
//! Text is rendered with an embedded DejaVu Sans (the `dejavu` crate) through
//! plotters' `ab_glyph` backend, so no system font or library is needed.

pub(crate) mod drift;
pub(crate) mod posture;

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use trunkcal::pb;
use trunkcal_engine::calibration::Calibration;
use trunkcal_engine::fusion::townsend_weights;
use trunkcal_engine::metrics::MetricAccumulator;
use trunkcal_engine::session::Session;

use crate::labels::fusion_name;

const FONT: &str = "sans-serif";
/// Points per drawn series at most (min/max per bucket keeps the peaks).
const MAX_POINTS: usize = 4000;

static FONT_ONCE: Once = Once::new();

fn register_font() {
    FONT_ONCE.call_once(|| {
        // The embedded font is valid: failure would be a build problem.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

#[derive(Debug, thiserror::Error)]
pub(crate) enum PlotError {
    #[error("{path}: {message}")]
    Draw { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Data(String),
}

/// One drawn line: (t, value) with `None` breaking the line.
#[derive(Clone, Debug)]
pub(crate) struct Series {
    pub(crate) label: String,
    /// A second legend line, e.g. the series' RMSE and r.
    pub(crate) detail: Option<String>,
    pub(crate) points: Vec<(f64, Option<f64>)>,
    pub(crate) color: RGBColor,
    pub(crate) width: u32,
}

/// Per-sensor weights of one model and axis.
#[derive(Clone, Debug)]
pub(crate) struct WeightSet {
    pub(crate) label: String,
    pub(crate) values: Vec<f64>,
    pub(crate) color: RGBColor,
    /// A gain model coefficient (free), not a simplex weight.
    pub(crate) gain: bool,
}

/// Everything the three figures show.
#[derive(Clone, Debug)]
pub(crate) struct Figures {
    /// e.g. "recipients/x/sessions/y, calibration v2".
    pub(crate) subtitle: String,
    pub(crate) pitch: Vec<Series>,
    pub(crate) roll: Vec<Series>,
    pub(crate) sensors: Vec<String>,
    pub(crate) weights: Vec<WeightSet>,
}

const REFERENCE: RGBColor = RGBColor(0, 0, 0);
const FUSED: RGBColor = RGBColor(31, 119, 180);
const WEIGHTED: RGBColor = RGBColor(255, 127, 14);

/// The figures for `fused` (all fusions requested, frame i of `session` is
/// frame i of `fused`) over the rows `rows`, with the weights of the
/// calibration document.
pub(crate) fn figures(
    subtitle: String,
    session: &Session,
    fused: &[pb::FusedFrame],
    rows: &[usize],
    opened: &pb::FuseOpened,
    document_json: &str,
) -> Result<Figures, PlotError> {
    let cal: Calibration = serde_json::from_str(document_json)
        .map_err(|e| PlotError::Data(format!("calibration document: {e}")))?;
    let primary = fusion_name(opened.fusion());
    let estimate = |i: usize, kind: Option<pb::Fusion>, axis: usize| -> Option<f64> {
        let f = fused.get(i)?;
        let (p, r) = match kind {
            None => f.has_estimate.then_some((f.pitch_deg, f.roll_deg))?,
            Some(k) => f
                .all
                .iter()
                .find(|e| e.fusion == k as i32)
                .map(|e| (e.pitch_deg, e.roll_deg))?,
        };
        Some(if axis == 0 { p } else { r })
    };
    let mut axes: [Vec<Series>; 2] = [Vec::new(), Vec::new()];
    for (axis, out) in axes.iter_mut().enumerate() {
        let reference: Vec<(f64, Option<f64>)> = rows
            .iter()
            .map(|&i| {
                let v = if axis == 0 {
                    session.ref_pitch(i)
                } else {
                    session.ref_roll(i)
                };
                (session.t(i), v)
            })
            .collect();
        out.push(Series {
            label: "reference".into(),
            detail: None,
            points: reference,
            color: REFERENCE,
            width: 3,
        });
        if opened.fusion() != pb::Fusion::Weighted {
            out.push(Series {
                label: "weighted average (eq. 8)".into(),
                detail: None,
                points: rows
                    .iter()
                    .map(|&i| (session.t(i), estimate(i, Some(pb::Fusion::Weighted), axis)))
                    .collect(),
                color: WEIGHTED,
                width: 1,
            });
        }
        out.push(Series {
            label: format!("fused ({primary}, v{})", opened.version),
            detail: None,
            points: rows
                .iter()
                .map(|&i| (session.t(i), estimate(i, None, axis)))
                .collect(),
            color: FUSED,
            width: 2,
        });
    }
    for out in &mut axes {
        let (reference, estimates) = out.split_first_mut().expect("the reference is first");
        for e in estimates {
            e.detail = Some(agreement(&reference.points, &e.points));
        }
    }
    let [pitch, roll] = axes;
    let f = &cal.fusions;
    let mut weights = vec![
        WeightSet {
            label: "weighted, pitch".into(),
            values: f.weighted.pitch.clone(),
            color: RGBColor(31, 119, 180),
            gain: false,
        },
        WeightSet {
            label: "weighted, roll".into(),
            values: f.weighted.roll.clone(),
            color: RGBColor(174, 199, 232),
            gain: false,
        },
    ];
    if let (Some(tp), Some(tr)) = (
        townsend_weights(&f.townsend.pitch),
        townsend_weights(&f.townsend.roll),
    ) {
        weights.push(WeightSet {
            label: "Townsend, pitch".into(),
            values: tp,
            color: RGBColor(44, 160, 44),
            gain: false,
        });
        weights.push(WeightSet {
            label: "Townsend, roll".into(),
            values: tr,
            color: RGBColor(152, 223, 138),
            gain: false,
        });
    }
    if let Some(g) = &f.gain {
        weights.push(WeightSet {
            label: "gain β, pitch".into(),
            values: g.pitch.sensor.clone(),
            color: RGBColor(255, 127, 14),
            gain: true,
        });
        weights.push(WeightSet {
            label: "gain β, roll".into(),
            values: g.roll.sensor.clone(),
            color: RGBColor(255, 187, 120),
            gain: true,
        });
    }
    Ok(Figures {
        subtitle,
        pitch,
        roll,
        sensors: cal.sensor_names(),
        weights,
    })
}

/// "RMSE 1.23°, r 0.987 (n frames)" of `estimate` against `reference`
/// over the frames where both are known (the paper's §2.5 scores).
fn agreement(reference: &[(f64, Option<f64>)], estimate: &[(f64, Option<f64>)]) -> String {
    let mut acc = MetricAccumulator::default();
    let mut n = 0usize;
    for (r, e) in reference.iter().zip(estimate) {
        if let (Some(r), Some(e)) = (r.1, e.1) {
            if r.is_finite() && e.is_finite() {
                acc.push(e, r);
                n += 1;
            }
        }
    }
    match acc.finish() {
        Some(m) if m.r.is_finite() => {
            format!("RMSE {:.2}°, r {:.3} over {n} frames", m.rmse_deg, m.r)
        }
        Some(m) => format!("RMSE {:.2}° over {n} frames", m.rmse_deg),
        None => "no frame to score".into(),
    }
}

/// Writes pitch.{png,svg}, roll.{png,svg} and weights.{png,svg} into `dir`
/// (created if needed); returns the files written.
pub(crate) fn write_figures(dir: &Path, fig: &Figures) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut written = Vec::new();
    for (name, title, series) in [
        (
            "pitch",
            "Figure 5 — trunk pitch: fused vs reference",
            &fig.pitch,
        ),
        (
            "roll",
            "Figure 7 — trunk roll: fused vs reference",
            &fig.roll,
        ),
    ] {
        let y_desc = format!("{name} (°)");
        let angle = Angle {
            caption: (title, &fig.subtitle),
            y_desc: &y_desc,
            series,
        };
        written.extend(write_png_and_svg(dir, name, (1400, 520), &angle)?);
    }
    let weights = Weights {
        caption: (
            "Figure 6 — fusion weights per sensor",
            fig.subtitle.as_str(),
        ),
        fig,
    };
    written.extend(write_png_and_svg(dir, "weights", (1500, 560), &weights)?);
    Ok(written)
}

/// A figure that draws the same on every backend, so that it can be
/// written as PNG and as SVG.
trait Drawing {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Draws `figure` into `dir` as `{name}.png`, then `{name}.svg`; returns
/// both paths in that order.
fn write_png_and_svg(
    dir: &Path,
    name: &str,
    size: (u32, u32),
    figure: &impl Drawing,
) -> Result<[PathBuf; 2], PlotError> {
    let failed = |path: &Path| {
        let path = path.to_path_buf();
        move |message| PlotError::Draw { path, message }
    };
    let png = dir.join(format!("{name}.png"));
    figure
        .draw(BitMapBackend::new(&png, size).into_drawing_area())
        .map_err(failed(&png))?;
    let svg = dir.join(format!("{name}.svg"));
    figure
        .draw(SVGBackend::new(&svg, size).into_drawing_area())
        .map_err(failed(&svg))?;
    Ok([png, svg])
}

/// Figure 5 or 7.
struct Angle<'a> {
    caption: (&'a str, &'a str),
    y_desc: &'a str,
    series: &'a [Series],
}

impl Drawing for Angle<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        draw_angle(root, self.caption, self.y_desc, self.series)
    }
}

/// Figure 6.
struct Weights<'a> {
    caption: (&'a str, &'a str),
    fig: &'a Figures,
}

impl Drawing for Weights<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        draw_weights(root, self.caption, self.fig)
    }
}

/// Polylines of one series.
type Runs = Vec<Vec<(f64, f64)>>;

/// Contiguous runs of known values, each thinned to at most `max` points by
/// keeping the minimum and maximum of each bucket in time order.
fn segments(points: &[(f64, Option<f64>)], max: usize) -> Runs {
    let mut runs: Runs = Vec::new();
    let mut cur = Vec::new();
    for &(t, v) in points {
        match v {
            Some(v) if v.is_finite() => cur.push((t, v)),
            _ => {
                if !cur.is_empty() {
                    runs.push(std::mem::take(&mut cur));
                }
            }
        }
    }
    if !cur.is_empty() {
        runs.push(cur);
    }
    let total: usize = runs.iter().map(Vec::len).sum();
    if total <= max {
        return runs;
    }
    let buckets_total = (max / 2).max(1);
    runs.into_iter()
        .map(|run| {
            let buckets = (buckets_total * run.len()).div_ceil(total).max(1);
            let size = run.len().div_ceil(buckets);
            let mut out = Vec::with_capacity(2 * buckets);
            for b in run.chunks(size) {
                let (mut lo, mut hi) = (0, 0);
                for (j, p) in b.iter().enumerate() {
                    if p.1 < b[lo].1 {
                        lo = j;
                    }
                    if p.1 > b[hi].1 {
                        hi = j;
                    }
                }
                let (a, c) = if lo <= hi { (lo, hi) } else { (hi, lo) };
                out.push(b[a]);
                if c != a {
                    out.push(b[c]);
                }
            }
            out
        })
        .collect()
}

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("{e:?}")
}

/// How a legend entry shows its series.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Mark {
    Line(RGBColor),
    Dashed(RGBColor),
    Bar(RGBColor),
    Vertical(RGBColor),
}

/// One legend row: the label, and optionally a smaller second line.
#[derive(Clone, Debug)]
pub(crate) struct LegendEntry {
    pub(crate) label: String,
    pub(crate) detail: Option<String>,
    pub(crate) mark: Mark,
}

impl LegendEntry {
    pub(crate) fn new(label: impl Into<String>, mark: Mark) -> Self {
        Self {
            label: label.into(),
            detail: None,
            mark,
        }
    }
}

/// The chart's area and, to its right, `width` pixels for the legend: a
/// legend beside the plot can never cover data.
fn split_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    width: u32,
) -> (DrawingArea<DB, Shift>, DrawingArea<DB, Shift>) {
    let (w, _) = area.dim_in_pixel();
    area.split_horizontally(w.saturating_sub(width))
}

/// Draws `entries` top-down in `area` (from `split_legend`).
fn side_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[LegendEntry],
) -> Result<(), String> {
    legend_rows(&area.margin(30, 0, 0, 0), entries)
}

/// `entries` one under the other from the top of `area`.
fn legend_rows<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[LegendEntry],
) -> Result<(), String> {
    let label = TextStyle::from((FONT, 14).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    let detail = TextStyle::from((FONT, 12).into_font())
        .color(&RGBColor(80, 80, 80))
        .pos(Pos::new(HPos::Left, VPos::Center));
    let mut y = 12;
    for e in entries {
        let (x, mid) = (8, y);
        match e.mark {
            Mark::Line(c) => area
                .draw(&PathElement::new(
                    vec![(x, mid), (x + 28, mid)],
                    c.stroke_width(3),
                ))
                .map_err(err)?,
            Mark::Dashed(c) => {
                for k in 0..3 {
                    let x = x + k * 11;
                    area.draw(&PathElement::new(
                        vec![(x, mid), (x + 6, mid)],
                        c.stroke_width(2),
                    ))
                    .map_err(err)?;
                }
            }
            Mark::Bar(c) => area
                .draw(&Rectangle::new(
                    [(x + 6, mid - 7), (x + 22, mid + 7)],
                    c.filled(),
                ))
                .map_err(err)?,
            Mark::Vertical(c) => area
                .draw(&PathElement::new(
                    vec![(x + 14, mid - 9), (x + 14, mid + 9)],
                    c.stroke_width(2),
                ))
                .map_err(err)?,
        }
        area.draw(&Text::new(e.label.clone(), (x + 38, mid), label.clone()))
            .map_err(err)?;
        y += 22;
        if let Some(d) = &e.detail {
            area.draw(&Text::new(d.clone(), (x + 38, y - 4), detail.clone()))
                .map_err(err)?;
            y += 18;
        }
        y += 4;
    }
    Ok(())
}

/// A dashed horizontal line at `y` across `x0..x1`.
fn dashed_hline<DB: DrawingBackend, X, Y>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>,
    (x0, x1): (f64, f64),
    y: f64,
    color: RGBAColor,
) -> Result<(), String>
where
    X: plotters::coord::ranged1d::Ranged<ValueType = f64>,
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64>,
{
    let dashes = 80;
    let step = (x1 - x0) / f64::from(dashes);
    chart
        .draw_series((0..dashes).step_by(2).map(|i| {
            let x = x0 + f64::from(i) * step;
            PathElement::new(vec![(x, y), (x + step, y)], color.stroke_width(2))
        }))
        .map_err(err)?;
    Ok(())
}

/// Unix seconds as a calendar date (UTC), e.g. "2026-11-02".
fn date(unix_s: f64) -> String {
    if !(unix_s.is_finite() && unix_s >= 0.0) {
        return String::new();
    }
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(unix_s);
    humantime::format_rfc3339_seconds(t)
        .to_string()
        .chars()
        .take(10)
        .collect()
}

/// A title line with a smaller subtitle under it; the area below them.
fn titled<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    (title, subtitle): (&str, &str),
) -> Result<DrawingArea<DB, Shift>, String> {
    root.fill(&WHITE).map_err(err)?;
    let area = root.titled(title, (FONT, 21)).map_err(err)?;
    let (w, _) = area.dim_in_pixel();
    area.draw(&Text::new(
        subtitle.to_string(),
        (w as i32 / 2, 0),
        TextStyle::from((FONT, 14).into_font())
            .color(&RGBColor(90, 90, 90))
            .pos(Pos::new(HPos::Center, VPos::Top)),
    ))
    .map_err(err)?;
    Ok(area.margin(22, 0, 0, 0))
}

/// `-0.0` reads oddly on an axis.
fn tick(v: f64, p: usize) -> String {
    let v = if v.abs() < 0.5 * 10f64.powi(-(p as i32)) {
        0.0
    } else {
        v
    };
    format!("{v:.p$}")
}

fn draw_angle<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    caption: (&str, &str),
    y_desc: &str,
    series: &[Series],
) -> Result<(), String> {
    let area = titled(&root, caption)?;
    let (area, legend_area) = split_legend(&area, 330);
    let drawn: Vec<(usize, Runs)> = series
        .iter()
        .enumerate()
        .map(|(k, s)| (k, segments(&s.points, MAX_POINTS)))
        .collect();
    let all = || drawn.iter().flat_map(|(_, r)| r.iter().flatten());
    let (mut t0, mut t1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(t, v) in all() {
        t0 = t0.min(t);
        t1 = t1.max(t);
        y0 = y0.min(v);
        y1 = y1.max(v);
    }
    if !t0.is_finite() {
        return Err("nothing to plot: no reference or estimate in the rows".into());
    }
    if t1 <= t0 {
        t1 = t0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.06).max(1.0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let mut chart = ChartBuilder::on(&area)
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(58)
        .build_cartesian_2d(t0..t1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(y_desc)
        .x_label_formatter(&|v| tick(*v, 0))
        .y_label_formatter(&|v| tick(*v, 0))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    for (k, runs) in &drawn {
        let s = &series[*k];
        let style = s.color.stroke_width(s.width);
        for run in runs {
            chart
                .draw_series(LineSeries::new(run.iter().copied(), style))
                .map_err(err)?;
        }
    }
    let entries: Vec<LegendEntry> = series
        .iter()
        .map(|s| LegendEntry {
            label: s.label.clone(),
            detail: s.detail.clone(),
            mark: Mark::Line(s.color),
        })
        .collect();
    side_legend(&legend_area, &entries)?;
    root.present().map_err(err)
}

/// One weights panel: its area, bars, caption and y axis.
type Panel<'a, DB> = (
    DrawingArea<DB, Shift>,
    Vec<&'a WeightSet>,
    &'static str,
    &'static str,
);

fn draw_weights<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    caption: (&str, &str),
    fig: &Figures,
) -> Result<(), String> {
    let area = titled(&root, caption)?;
    if fig.sensors.is_empty() || fig.weights.is_empty() {
        return Err("no sensors".into());
    }
    // Simplex weights (eqs. 8 and 9: non-negative, summing to 1) and the
    // gain model's free coefficients are different quantities: one panel
    // each, so a negative gain is not read as a weight.
    let (simplex, gains): (Vec<&WeightSet>, Vec<&WeightSet>) =
        fig.weights.iter().partition(|w| !w.gain);
    let (w, _) = area.dim_in_pixel();
    let panels: Vec<Panel<'_, DB>> = if gains.is_empty() {
        vec![(
            area,
            simplex,
            "simplex weights (eqs. 8, 9): each ≥ 0, summing to 1",
            "weight",
        )]
    } else {
        let (l, r) = area.split_horizontally(w / 2);
        vec![
            (
                l,
                simplex,
                "simplex weights (eqs. 8, 9): each ≥ 0, summing to 1",
                "weight",
            ),
            (
                r,
                gains,
                "gain model β: free in sign and sum (β < 0: that sensor's reading is subtracted, to cancel error it shares with the others)",
                "coefficient β",
            ),
        ]
    };
    for (panel, sets, note, y_desc) in panels {
        weight_panel(&panel, &fig.sensors, &sets, note, y_desc)?;
    }
    root.present().map_err(err)
}

/// One panel of grouped bars: `sets` per sensor, the legend under it.
fn weight_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    sensors: &[String],
    sets: &[&WeightSet],
    note: &str,
    y_desc: &str,
) -> Result<(), String> {
    let n = sensors.len();
    let (lo, hi) = sets
        .iter()
        .flat_map(|w| w.values.iter().copied())
        .filter(|v| v.is_finite())
        .fold((0.0f64, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let hi = if hi <= lo { lo + 1.0 } else { hi };
    let pad = (hi - lo) * 0.08;
    let (_, h) = area.dim_in_pixel();
    let rows = sets.len().div_ceil(2) as u32;
    let (plot, legend_area) = area.split_vertically(h.saturating_sub(26 + 22 * rows));
    let names = sensors.to_vec();
    let formatter = move |x: &f64| {
        let k = x.round();
        if (x - k).abs() < 1e-6 && k >= 0.0 && (k as usize) < names.len() {
            names[k as usize].clone()
        } else {
            String::new()
        }
    };
    let mut chart = ChartBuilder::on(&plot)
        .margin(14)
        .caption(note, (FONT, 13))
        .x_label_area_size(36)
        .y_label_area_size(58)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), (lo - pad)..(hi + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&formatter)
        .y_label_formatter(&|v| tick(*v, 1))
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    let m = sets.len() as f64;
    let group = 0.8;
    let bar = group / m;
    for (j, w) in sets.iter().enumerate() {
        let color = w.color;
        let x_of = |k: usize| k as f64 - group / 2.0 + j as f64 * bar;
        chart
            .draw_series(
                w.values
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(k, v)| {
                        Rectangle::new([(x_of(k), 0.0), (x_of(k) + bar * 0.92, *v)], color.filled())
                    }),
            )
            .map_err(err)?;
    }
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(-0.5, 0.0), (n as f64 - 0.5, 0.0)],
            BLACK.stroke_width(1),
        )))
        .map_err(err)?;
    // The legend in two columns under the bars, never over them.
    let (lw, _) = legend_area.dim_in_pixel();
    let (left, right) = legend_area.split_horizontally(lw / 2);
    for (col, area) in [left, right].iter().enumerate() {
        let entries: Vec<LegendEntry> = sets
            .iter()
            .skip(col)
            .step_by(2)
            .map(|w| LegendEntry::new(w.label.clone(), Mark::Bar(w.color)))
            .collect();
        legend_rows(area, &entries)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_break_at_gaps_and_thin() {
        let pts: Vec<(f64, Option<f64>)> = (0..10)
            .map(|i| (i as f64, if i == 4 { None } else { Some(i as f64) }))
            .collect();
        let s = segments(&pts, 100);
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].len(), 4);
        assert_eq!(s[1].len(), 5);

        let long: Vec<(f64, Option<f64>)> = (0..100_000)
            .map(|i| (i as f64, Some(((i as f64) * 0.01).sin())))
            .collect();
        let s = segments(&long, 1000);
        let n: usize = s.iter().map(Vec::len).sum();
        assert!(n <= 1000, "{n}");
        let max = s[0].iter().map(|p| p.1).fold(f64::MIN, f64::max);
        assert!(max > 0.9999, "peaks survive thinning: {max}");
    }

    #[test]
    fn draws_png_and_svg_without_system_fonts() {
        let dir = tempfile::tempdir().unwrap();
        let pts: Vec<(f64, Option<f64>)> = (0..500)
            .map(|i| (i as f64 * 0.01, Some((i as f64 * 0.02).sin() * 30.0)))
            .collect();
        let series = vec![Series {
            label: "reference".into(),
            detail: None,
            points: pts,
            color: REFERENCE,
            width: 2,
        }];
        let fig = Figures {
            subtitle: "test".into(),
            pitch: series.clone(),
            roll: series,
            sensors: vec!["s1".into(), "s2".into()],
            weights: vec![WeightSet {
                label: "weighted, pitch".into(),
                values: vec![0.3, 0.7],
                color: FUSED,
                gain: false,
            }],
        };
        let files = write_figures(dir.path(), &fig).unwrap();
        assert_eq!(files.len(), 6);
        for f in files {
            let bytes = std::fs::read(&f).unwrap();
            if f.extension().unwrap() == "png" {
                assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
            } else {
                assert!(String::from_utf8(bytes).unwrap().contains("<svg"));
            }
        }
    }
}
