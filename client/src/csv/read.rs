//! The reader: text to a [`SessionFile`], strictly.

use std::fs::File;
use std::io::{BufReader, Read};
use std::ops::Range;
use std::path::Path;

use nalgebra::Vector3;
use trunkcal_engine::session::{MarkerFrame, Posture, RawFrame, Session, SessionError};

use super::cells::{Lines, parse_number, show, split_cells};
use super::error::{CsvError, CsvFileError};
use super::header::{Header, MARKERS, Role};
use super::markers::{fill_references, marker_frame};

/// A session read from a file, with what came along with it.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionFile {
    pub session: Session,
    /// One entry per frame when the file has C7 and SACR columns. A missing
    /// C7 or SACR position (three empty cells) is NaN; missing LASI/RASI is
    /// `None`.
    pub markers: Option<Vec<MarkerFrame>>,
    /// Where the session's reference angles came from.
    pub reference_source: ReferenceSource,
    /// The text of every `#` line, in file order, without the `#` and one
    /// following space.
    pub comments: Vec<String>,
}

/// Where a session's reference angles came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReferenceSource {
    /// The file's `ref_pitch`/`ref_roll` columns (they win over markers).
    Columns,
    /// Computed from the C7/SACR (and LASI/RASI) markers.
    Markers,
    /// Neither: every reference is unknown.
    None,
}

/// Reads a Session CSV v1 file.
///
/// The first line that is neither blank nor a `#` comment is the header;
/// columns may come in any order; `t`, `trial`, `label` and at least one
/// `<sensor>_x/_y/_z` triple are required. Unknown or duplicate columns, cells
/// that are not finite numbers, a half-empty reading and a wrong cell count
/// are errors. Without `ref_pitch`/`ref_roll` columns, references are computed
/// from C7/SACR (LASI/RASI) markers when the file has them.
pub fn read_session<R: Read>(r: R) -> Result<SessionFile, CsvError> {
    let mut lines = Lines {
        reader: BufReader::with_capacity(1 << 16, r),
        number: 0,
    };
    let mut buf = Vec::new();
    let mut spans = Vec::new();
    let mut comments = Vec::new();
    let mut header: Option<Header> = None;

    let mut frames: Vec<RawFrame> = Vec::new();
    let mut markers: Vec<MarkerFrame> = Vec::new();
    // Physical line of each frame, to report errors found after parsing.
    let mut frame_lines: Vec<usize> = Vec::new();

    while lines.next_into(&mut buf)? {
        let line = lines.number;
        if buf.is_empty() {
            continue;
        }
        if buf[0] == b'#' {
            let text = buf[1..].strip_prefix(b" ").unwrap_or(&buf[1..]);
            comments.push(String::from_utf8_lossy(text).into_owned());
            continue;
        }
        split_cells(&mut buf, &mut spans).map_err(|(col, why)| CsvError {
            line,
            column: Some(col + 1),
            column_name: header.as_ref().and_then(|h| h.names.get(col).cloned()),
            message: why.to_string(),
        })?;
        let Some(h) = &header else {
            let cells: Vec<&[u8]> = spans.iter().map(|s| &buf[s.clone()]).collect();
            header = Some(Header::parse(line, &cells)?);
            continue;
        };
        if spans.len() != h.names.len() {
            return Err(CsvError::at_line(
                line,
                format!(
                    "expected {} cells as in the header, found {}",
                    h.names.len(),
                    spans.len()
                ),
            ));
        }
        let (frame, marker) = parse_row(h, line, &buf, &spans)?;
        frames.push(frame);
        if let Some(m) = marker {
            markers.push(m);
        }
        frame_lines.push(line);
    }

    let Some(h) = header else {
        return Err(CsvError::at_line(
            lines.number.max(1),
            if lines.number == 0 {
                "the file is empty"
            } else {
                "no header row (the file has only comments and blank lines)"
            },
        ));
    };
    if frames.is_empty() {
        return Err(CsvError::at_line(h.line, "no data rows after the header"));
    }

    let reference_source = if h.has_ref_columns {
        ReferenceSource::Columns
    } else if h.has_markers() {
        fill_references(&h, &frame_lines, &markers, &mut frames)?;
        ReferenceSource::Markers
    } else {
        ReferenceSource::None
    };

    let session =
        Session::new(h.sensors.clone(), frames).map_err(|e| session_error(&h, &frame_lines, e))?;
    Ok(SessionFile {
        session,
        markers: h.has_markers().then_some(markers),
        reference_source,
        comments,
    })
}

/// Parses one data row whose cell count matches the header.
fn parse_row(
    h: &Header,
    line: usize,
    buf: &[u8],
    spans: &[Range<usize>],
) -> Result<(RawFrame, Option<MarkerFrame>), CsvError> {
    // Every role occurs exactly once (the header is validated), so each slot
    // below is assigned exactly once; NaN marks an empty number cell.
    let mut t = f64::NAN;
    let mut trial = 0;
    let mut label = None;
    let mut ref_pitch = None;
    let mut ref_roll = None;
    let mut readings = vec![Vector3::from_element(f64::NAN); h.sensors.len()];
    let mut marker_pos = [Vector3::from_element(f64::NAN); 4];

    for (col, (span, role)) in spans.iter().zip(&h.roles).enumerate() {
        let cell = &buf[span.clone()];
        let number = || parse_number(cell).map_err(|m| h.cell_error(line, col, m));
        match *role {
            Role::T => {
                t = number()?.ok_or_else(|| {
                    h.cell_error(line, col, "t is empty; every row needs a time".into())
                })?
            }
            Role::Trial => {
                trial = std::str::from_utf8(cell)
                    .ok()
                    .and_then(|s| s.parse::<u32>().ok())
                    .ok_or_else(|| {
                        h.cell_error(
                            line,
                            col,
                            format!(
                                "{} is not a trial index (a non-negative integer)",
                                show(cell)
                            ),
                        )
                    })?
            }
            Role::Label => {
                label = std::str::from_utf8(cell)
                    .map_err(|_| SessionError::UnknownLabel(String::from_utf8_lossy(cell).into()))
                    .and_then(Posture::parse_label)
                    .map_err(|e| h.cell_error(line, col, e.to_string()))?
            }
            Role::RefPitch => ref_pitch = number()?,
            Role::RefRoll => ref_roll = number()?,
            Role::Sensor { k, axis } => {
                if let Some(v) = number()? {
                    readings[k][axis] = v;
                }
            }
            Role::Marker { m, axis } => {
                if let Some(v) = number()? {
                    marker_pos[m][axis] = v;
                }
            }
        }
    }

    // A reading or marker is three numbers or three empty cells. (`what` and
    // `name` are only formatted on error: this runs for every sensor of every
    // row.)
    let check_triple = |v: &Vector3<f64>, cols: &[usize; 3], what: &str, name: &str| {
        let Some(axis) = v.iter().position(|c| c.is_nan()) else {
            return Ok(());
        };
        if v.iter().all(|c| c.is_nan()) {
            return Ok(());
        }
        Err(h.cell_error(
            line,
            cols[axis],
            format!(
                "empty, but the other cells of {what} {name} are not: \
                 leave all three empty for a missing reading"
            ),
        ))
    };
    for (k, r) in readings.iter().enumerate() {
        check_triple(r, &h.sensor_cols[k], "sensor", &h.sensors[k])?;
    }
    let mut marker = None;
    if h.has_markers() {
        for m in 0..4 {
            if let Some(cols) = &h.marker_cols[m] {
                check_triple(&marker_pos[m], cols, "marker", MARKERS[m])?;
            }
        }
        marker = Some(marker_frame(h, &marker_pos));
    }

    Ok((
        RawFrame {
            t,
            trial,
            label,
            ref_pitch,
            ref_roll,
            readings,
        },
        marker,
    ))
}

/// Places a [`Session::new`] error at the line of the frame it names.
fn session_error(h: &Header, frame_lines: &[usize], e: SessionError) -> CsvError {
    let at = |frame: usize| frame_lines[frame];
    match e {
        SessionError::TimeBackwards {
            frame,
            value,
            previous,
        } => h.named_error(
            at(frame),
            "t",
            format!("t = {value} goes back in time (the previous row has t = {previous})"),
        ),
        SessionError::TimeNotFinite { frame, value } => {
            h.named_error(at(frame), "t", format!("t = {value} is not finite"))
        }
        SessionError::ReferenceNotFinite {
            frame,
            field,
            value,
        } => h.named_error(at(frame), field, format!("{value} is not a finite angle")),
        SessionError::WrongSensorCount { frame, .. }
        | SessionError::PartialReading { frame, .. } => CsvError::at_line(at(frame), e.to_string()),
        // Whole-file problems (the header checks make these unreachable,
        // but they must still read well).
        other => CsvError::at_line(h.line, other.to_string()),
    }
}

/// [`read_session`] on a file, naming it in errors.
pub fn read_session_path(path: &Path) -> Result<SessionFile, CsvFileError> {
    let file = File::open(path).map_err(|error| CsvFileError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    read_session(file).map_err(|error| CsvFileError::Csv {
        path: path.to_path_buf(),
        error,
    })
}
