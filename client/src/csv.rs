//! Reading and writing Session CSV v1 (`session-csv.md`).
//!
//! The reader is strict: anything it cannot account for (an unknown column, a
//! half-missing reading, a stray word in a number cell) is an error naming the
//! physical line and the column, because silently dropping data would give
//! wrong calibrations that look right.
//!
//! Lines are read and split here rather than by the `csv` crate: its record
//! positions do not count skipped comment and blank lines, and the format is
//! line-based anyway (a field never spans lines). Quoted fields are accepted.

use std::collections::HashMap;
use std::fmt::{self, Write as _};
use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Read, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use trunkcal_engine::reference::{ReferenceError, reference_from_markers};
use trunkcal_engine::session::{
    MarkerFrame, Posture, RawFrame, Session, SessionError, is_valid_sensor_name,
};

/// Marker names of the contract, in the order they are written. They are not
/// sensors even though their columns look like `<sensor>_x`.
const MARKERS: [&str; 4] = ["C7", "SACR", "LASI", "RASI"];
const C7: usize = 0;
const SACR: usize = 1;
const LASI: usize = 2;
const RASI: usize = 3;
const AXES: [&str; 3] = ["x", "y", "z"];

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

/// A file that is not valid Session CSV v1, located as precisely as possible.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CsvError {
    /// 1-based physical line in the file, comment and blank lines included.
    pub line: usize,
    /// 1-based column (cell) index, when the error is about one cell.
    pub column: Option<usize>,
    /// The header's name for that column, when it has one.
    pub column_name: Option<String>,
    pub message: String,
}

impl fmt::Display for CsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}", self.line)?;
        if let Some(c) = self.column {
            write!(f, ", column {c}")?;
        }
        if let Some(name) = &self.column_name {
            // A column name is the file's text: escaped if it could do
            // anything but print (an escape sequence, a carriage return).
            if name.chars().any(needs_escape) {
                write!(f, " ({name:?})")?;
            } else {
                write!(f, " ({name})")?;
            }
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for CsvError {}

/// Whether `c` in file text would not print as itself on a terminal, the way
/// `{:?}` sees it (controls, separators, format characters such as
/// bidirectional overrides).
fn needs_escape(c: char) -> bool {
    !matches!(c, '"' | '\'' | '\\') && c.escape_debug().nth(1).is_some()
}

impl CsvError {
    fn at_line(line: usize, message: impl Into<String>) -> Self {
        Self {
            line,
            column: None,
            column_name: None,
            message: message.into(),
        }
    }
}

/// A CSV error or an I/O error, with the file it happened in. The message
/// already contains the inner error, so it is not repeated as a `source`.
#[derive(Debug, thiserror::Error)]
pub enum CsvFileError {
    #[error("{}: {error}", path.display())]
    Io { path: PathBuf, error: io::Error },
    #[error("{}: {error}", path.display())]
    Csv { path: PathBuf, error: CsvError },
}

// ---------------------------------------------------------------------------
// Reading

/// What a header column holds.
#[derive(Clone, Copy, Debug)]
enum Role {
    T,
    Trial,
    Label,
    RefPitch,
    RefRoll,
    Sensor { k: usize, axis: usize },
    Marker { m: usize, axis: usize },
}

/// The validated header: every column's role, and where each sensor's and
/// marker's three axes are (0-based cell indices).
#[derive(Debug)]
struct Header {
    line: usize,
    names: Vec<String>,
    roles: Vec<Role>,
    sensors: Vec<String>,
    sensor_cols: Vec<[usize; 3]>,
    marker_cols: [Option<[usize; 3]>; 4],
    has_ref_columns: bool,
}

impl Header {
    fn parse(line: usize, cells: &[&[u8]]) -> Result<Self, CsvError> {
        let header_err = |col: Option<usize>, name: Option<&str>, message: String| CsvError {
            line,
            column: col.map(|c| c + 1),
            column_name: name.map(str::to_string),
            message,
        };

        let mut names = Vec::with_capacity(cells.len());
        for (col, cell) in cells.iter().enumerate() {
            let name = std::str::from_utf8(cell).map_err(|_| {
                header_err(Some(col), None, "column name is not valid UTF-8".into())
            })?;
            names.push(name.to_string());
        }

        let mut first_seen: HashMap<&str, usize> = HashMap::new();
        let mut roles = Vec::with_capacity(names.len());
        let mut sensors: Vec<String> = Vec::new();
        let mut sensor_axes: Vec<[Option<usize>; 3]> = Vec::new();
        let mut marker_axes: [[Option<usize>; 3]; 4] = [[None; 3]; 4];
        for (col, name) in names.iter().enumerate() {
            if let Some(first) = first_seen.insert(name, col) {
                return Err(header_err(
                    Some(col),
                    Some(name),
                    format!("duplicate column: {name:?} is also column {}", first + 1),
                ));
            }
            let role = match name.as_str() {
                "t" => Role::T,
                "trial" => Role::Trial,
                "label" => Role::Label,
                "ref_pitch" => Role::RefPitch,
                "ref_roll" => Role::RefRoll,
                _ => match split_axis(name) {
                    Some((base, axis)) => {
                        if let Some(m) = MARKERS.iter().position(|&mk| mk == base) {
                            marker_axes[m][axis] = Some(col);
                            Role::Marker { m, axis }
                        } else {
                            let k = match sensors.iter().position(|s| s == base) {
                                Some(k) => k,
                                None => {
                                    sensors.push(base.to_string());
                                    sensor_axes.push([None; 3]);
                                    sensors.len() - 1
                                }
                            };
                            sensor_axes[k][axis] = Some(col);
                            Role::Sensor { k, axis }
                        }
                    }
                    None => {
                        return Err(header_err(
                            Some(col),
                            Some(name),
                            format!(
                                "unknown column {name:?} (expected t, trial, label, ref_pitch, \
                                 ref_roll, <sensor>_x/_y/_z or a C7/SACR/LASI/RASI marker)"
                            ),
                        ));
                    }
                },
            };
            roles.push(role);
        }

        for required in ["t", "trial", "label"] {
            if !first_seen.contains_key(required) {
                return Err(header_err(
                    None,
                    None,
                    format!("missing required column {required:?}"),
                ));
            }
        }
        if sensors.is_empty() {
            return Err(header_err(
                None,
                None,
                "no sensor columns (expected at least one <sensor>_x, <sensor>_y, <sensor>_z)"
                    .into(),
            ));
        }

        // Each sensor and marker needs all three axes.
        let complete = |base: &str, axes: &[Option<usize>; 3]| -> Result<[usize; 3], CsvError> {
            match axes {
                [Some(x), Some(y), Some(z)] => Ok([*x, *y, *z]),
                _ => {
                    let present = axes.iter().flatten().next().copied();
                    let missing: Vec<String> = AXES
                        .iter()
                        .zip(axes)
                        .filter(|(_, c)| c.is_none())
                        .map(|(a, _)| format!("{base}_{a}"))
                        .collect();
                    Err(header_err(
                        present,
                        present.map(|c| names[c].as_str()),
                        format!(
                            "{base} needs all of {base}_x, {base}_y, {base}_z; missing {}",
                            missing.join(", ")
                        ),
                    ))
                }
            }
        };
        let sensor_cols = sensors
            .iter()
            .zip(&sensor_axes)
            .map(|(s, axes)| complete(s, axes))
            .collect::<Result<Vec<_>, _>>()?;
        let mut marker_cols = [None; 4];
        for m in 0..4 {
            if marker_axes[m].iter().any(Option::is_some) {
                marker_cols[m] = Some(complete(MARKERS[m], &marker_axes[m])?);
            }
        }
        // Markers come in pairs; a lone one could not be used and would be
        // dropped without a word, so it is an error.
        for (a, b) in [(C7, SACR), (SACR, C7), (LASI, RASI), (RASI, LASI)] {
            if let (Some(cols), None) = (marker_cols[a], marker_cols[b]) {
                return Err(header_err(
                    Some(cols[0]),
                    Some(&names[cols[0]]),
                    format!("marker {} needs {} columns too", MARKERS[a], MARKERS[b]),
                ));
            }
        }
        if let (Some(cols), None) = (marker_cols[LASI], marker_cols[C7]) {
            return Err(header_err(
                Some(cols[0]),
                Some(&names[cols[0]]),
                "LASI/RASI markers need C7 and SACR columns too".into(),
            ));
        }

        let has_ref_columns =
            first_seen.contains_key("ref_pitch") || first_seen.contains_key("ref_roll");
        Ok(Header {
            line,
            names,
            roles,
            sensors,
            sensor_cols,
            marker_cols,
            has_ref_columns,
        })
    }

    fn has_markers(&self) -> bool {
        self.marker_cols[C7].is_some()
    }

    /// An error about cell `col` (0-based) on `line`.
    fn cell_error(&self, line: usize, col: usize, message: String) -> CsvError {
        CsvError {
            line,
            column: Some(col + 1),
            column_name: self.names.get(col).cloned(),
            message,
        }
    }

    /// An error about the column with this role's name (for errors found
    /// after parsing, e.g. by [`Session::new`]).
    fn named_error(&self, line: usize, name: &str, message: String) -> CsvError {
        match self.names.iter().position(|n| n == name) {
            Some(col) => self.cell_error(line, col, message),
            None => CsvError::at_line(line, message),
        }
    }
}

/// `"s1_x"` → `("s1", 0)` when the base is a valid sensor/marker name.
fn split_axis(name: &str) -> Option<(&str, usize)> {
    let (base, axis) = name.rsplit_once('_')?;
    let axis = AXES.iter().position(|&a| a == axis)?;
    is_valid_sensor_name(base).then_some((base, axis))
}

/// Reads one physical line per call, with its line number, without the line
/// terminator.
struct Lines<R> {
    reader: BufReader<R>,
    number: usize,
}

impl<R: Read> Lines<R> {
    fn next_into(&mut self, buf: &mut Vec<u8>) -> Result<bool, CsvError> {
        buf.clear();
        let n = self.reader.read_until(b'\n', buf).map_err(|e| {
            CsvError::at_line(self.number + 1, format!("cannot read the input: {e}"))
        })?;
        if n == 0 {
            return Ok(false);
        }
        self.number += 1;
        if buf.last() == Some(&b'\n') {
            buf.pop();
        }
        if buf.last() == Some(&b'\r') {
            buf.pop();
        }
        // A UTF-8 byte-order mark (from spreadsheet exports) is not part of
        // the first column's name.
        if self.number == 1 && buf.starts_with(b"\xEF\xBB\xBF") {
            buf.drain(..3);
        }
        Ok(true)
    }
}

/// Splits one line into cells, in place: quoted cells are unquoted (`""` →
/// `"`) by shifting bytes left, which never needs more room than the line.
/// On error returns the 0-based index of the offending cell and why.
fn split_cells(
    line: &mut [u8],
    cells: &mut Vec<Range<usize>>,
) -> Result<(), (usize, &'static str)> {
    cells.clear();
    // Fast path: no quotes, cells are the spans between commas.
    if !line.contains(&b'"') {
        let mut start = 0;
        for (i, &b) in line.iter().enumerate() {
            if b == b',' {
                cells.push(start..i);
                start = i + 1;
            }
        }
        cells.push(start..line.len());
        return Ok(());
    }
    let (mut r, mut w) = (0, 0);
    loop {
        let start = w;
        if line.get(r) == Some(&b'"') {
            r += 1;
            loop {
                match line.get(r) {
                    None => return Err((cells.len(), "unterminated quoted cell")),
                    Some(b'"') if line.get(r + 1) == Some(&b'"') => {
                        line[w] = b'"';
                        w += 1;
                        r += 2;
                    }
                    Some(b'"') => {
                        r += 1;
                        break;
                    }
                    Some(&b) => {
                        line[w] = b;
                        w += 1;
                        r += 1;
                    }
                }
            }
            if r < line.len() && line[r] != b',' {
                return Err((cells.len(), "text after the closing quote of a quoted cell"));
            }
        } else {
            while r < line.len() && line[r] != b',' {
                line[w] = line[r];
                w += 1;
                r += 1;
            }
        }
        cells.push(start..w);
        if r >= line.len() {
            return Ok(());
        }
        r += 1; // the comma
    }
}

/// A cell's text for an error message: quoted and escaped so the message
/// stays on one line, and cut short if long.
fn show(cell: &[u8]) -> String {
    const MAX: usize = 40;
    let text = String::from_utf8_lossy(cell);
    if text.chars().count() > MAX {
        let cut: String = text.chars().take(MAX).collect();
        format!("{cut:?}…")
    } else {
        format!("{text:?}")
    }
}

/// A number cell: `Ok(None)` when empty, an error text unless finite.
fn parse_number(cell: &[u8]) -> Result<Option<f64>, String> {
    if cell.is_empty() {
        return Ok(None);
    }
    match std::str::from_utf8(cell)
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
    {
        Some(v) if v.is_finite() => Ok(Some(v)),
        Some(_) => Err(format!("{} is not a finite number", show(cell))),
        None => Err(format!("{} is not a number", show(cell))),
    }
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
        let labels: Vec<Option<Posture>> = frames.iter().map(|f| f.label).collect();
        let angles = reference_from_markers(&markers, &labels)
            .map_err(|e| reference_error(&h, &frame_lines, e))?;
        for (f, a) in frames.iter_mut().zip(angles) {
            f.ref_pitch = Some(a.pitch.0);
            f.ref_roll = Some(a.roll.0);
        }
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
        let pelvis = |m: usize| {
            let v = marker_pos[m];
            (h.marker_cols[m].is_some() && !v.x.is_nan()).then_some(v)
        };
        marker = Some(MarkerFrame {
            c7: marker_pos[C7],
            sacr: marker_pos[SACR],
            lasi: pelvis(LASI),
            rasi: pelvis(RASI),
        });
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

/// Places an error from [`reference_from_markers`] in the file.
fn reference_error(h: &Header, frame_lines: &[usize], e: ReferenceError) -> CsvError {
    match e {
        ReferenceError::NonFiniteMarker { frame, marker } => {
            let m = MARKERS.iter().position(|&n| n == marker).unwrap_or(C7);
            let line = frame_lines[frame];
            let message = format!(
                "marker {marker} is missing; without ref_pitch/ref_roll columns the references \
                 come from the markers, so every row needs C7 and SACR"
            );
            match h.marker_cols[m] {
                Some(cols) => h.cell_error(line, cols[0], message),
                None => CsvError::at_line(line, message),
            }
        }
        other => {
            let col = h.marker_cols[LASI].map(|c| c[0]);
            CsvError {
                line: h.line,
                column: col.map(|c| c + 1),
                column_name: col.map(|c| h.names[c].clone()),
                message: format!("cannot compute references from the markers: {other}"),
            }
        }
    }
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

// ---------------------------------------------------------------------------
// Writing

/// Writes a session as Session CSV v1: `t,trial,label,ref_pitch,ref_roll`,
/// the sensors' `_x,_y,_z` columns, then the markers' columns if given
/// (LASI/RASI only if some frame has them). Numbers are written in the
/// shortest form that reads back to the same bits; unknown references and
/// missing readings are empty cells. Buffering is the caller's job.
pub fn write_session<W: Write>(
    w: W,
    session: &Session,
    markers: Option<&[MarkerFrame]>,
) -> io::Result<()> {
    write_session_with_comments(w, session, markers, &[])
}

/// [`write_session`] preceded by `# ` comment lines (a comment containing
/// newlines becomes several lines).
pub fn write_session_with_comments<W: Write>(
    mut w: W,
    session: &Session,
    markers: Option<&[MarkerFrame]>,
    comments: &[&str],
) -> io::Result<()> {
    let invalid = |msg: String| io::Error::new(io::ErrorKind::InvalidInput, msg);
    // Validate everything first so that a bad input leaves no half file.
    if let Some(s) = session
        .sensors()
        .iter()
        .find(|s| MARKERS.contains(&s.as_str()))
    {
        return Err(invalid(format!(
            "sensor name {s:?} is reserved for a marker in Session CSV"
        )));
    }
    if let Some(m) = markers {
        if m.len() != session.len() {
            return Err(invalid(format!(
                "{} marker frames for a session of {} frames",
                m.len(),
                session.len()
            )));
        }
        for (i, f) in m.iter().enumerate() {
            let named = [
                ("C7", Some(&f.c7)),
                ("SACR", Some(&f.sacr)),
                ("LASI", f.lasi.as_ref()),
                ("RASI", f.rasi.as_ref()),
            ];
            for (name, v) in named {
                if v.is_some_and(|v| !writable_triple(v)) {
                    return Err(invalid(format!(
                        "frame {i}: marker {name} must be three finite numbers or all NaN"
                    )));
                }
            }
        }
    }
    let pelvis = markers.is_some_and(|m| m.iter().any(|f| f.lasi.is_some() || f.rasi.is_some()));
    let marker_names: &[&str] = match markers {
        None => &[],
        Some(_) if pelvis => &MARKERS,
        Some(_) => &MARKERS[..2],
    };

    let mut buf = String::with_capacity(1024);
    for c in comments {
        for l in c.split('\n') {
            buf.push('#');
            if !l.is_empty() {
                buf.push(' ');
                buf.push_str(l);
            }
            buf.push('\n');
        }
    }
    buf.push_str("t,trial,label,ref_pitch,ref_roll");
    let names = session.sensors().iter().map(String::as_str);
    for name in names.chain(marker_names.iter().copied()) {
        for a in AXES {
            write!(buf, ",{name}_{a}").expect("writing to a String cannot fail");
        }
    }
    buf.push('\n');
    w.write_all(buf.as_bytes())?;

    // One reused row buffer, one write per row.
    for i in 0..session.len() {
        buf.clear();
        push_f64(&mut buf, session.t(i));
        write!(buf, ",{},", session.trial(i)).expect("writing to a String cannot fail");
        buf.push_str(session.label(i).map_or("", Posture::as_str));
        for r in [session.ref_pitch(i), session.ref_roll(i)] {
            buf.push(',');
            if let Some(v) = r {
                push_f64(&mut buf, v);
            }
        }
        for v in session.frame_readings(i) {
            push_triple(&mut buf, Some(v));
        }
        if let Some(m) = markers {
            let f = &m[i];
            push_triple(&mut buf, Some(&f.c7));
            push_triple(&mut buf, Some(&f.sacr));
            if pelvis {
                push_triple(&mut buf, f.lasi.as_ref());
                push_triple(&mut buf, f.rasi.as_ref());
            }
        }
        buf.push('\n');
        w.write_all(buf.as_bytes())?;
    }
    w.flush()
}

/// Three finite numbers, or a missing position (all NaN).
fn writable_triple(v: &Vector3<f64>) -> bool {
    v.iter().all(|c| c.is_finite()) || v.iter().all(|c| c.is_nan())
}

/// `,x,y,z`, or `,,,` for a missing triple.
fn push_triple(buf: &mut String, v: Option<&Vector3<f64>>) {
    for c in 0..3 {
        buf.push(',');
        if let Some(x) = v.map(|v| v[c]).filter(|x| !x.is_nan()) {
            push_f64(buf, x);
        }
    }
}

/// The shortest text that parses back to exactly `x`. Plain `{}` is shortest
/// too but never uses an exponent, so extreme magnitudes (1e-300) would take
/// hundreds of digits; `{:e}` is exact as well and keeps those short.
fn push_f64(buf: &mut String, x: f64) {
    let a = x.abs();
    if a == 0.0 || (1e-5..1e16).contains(&a) {
        write!(buf, "{x}")
    } else {
        write!(buf, "{x:e}")
    }
    .expect("writing to a String cannot fail");
}

/// [`write_session_with_comments`] to a new (or truncated) file, buffered.
pub fn write_session_path(
    path: &Path,
    session: &Session,
    markers: Option<&[MarkerFrame]>,
    comments: &[&str],
) -> Result<(), CsvFileError> {
    let io_err = |error| CsvFileError::Io {
        path: path.to_path_buf(),
        error,
    };
    let file = File::create(path).map_err(io_err)?;
    let mut w = BufWriter::with_capacity(1 << 16, file);
    write_session_with_comments(&mut w, session, markers, comments).map_err(io_err)?;
    // Flush explicitly: a BufWriter dropped with pending data hides errors.
    w.into_inner().map_err(|e| io_err(e.into_error()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::time::Instant;
    use trunkcal_engine::units::TrunkAngles;

    fn read(text: &str) -> Result<SessionFile, CsvError> {
        read_session(text.as_bytes())
    }

    fn write_to_string(s: &Session, m: Option<&[MarkerFrame]>, comments: &[&str]) -> String {
        let mut out = Vec::new();
        write_session_with_comments(&mut out, s, m, comments).unwrap();
        String::from_utf8(out).unwrap()
    }

    fn err(text: &str) -> CsvError {
        read(text).expect_err("the file should be rejected")
    }

    /// Asserts an error's place: line, 1-based column and column name.
    fn assert_at(e: &CsvError, line: usize, column: Option<(usize, &str)>) {
        assert_eq!(e.line, line, "{e}");
        assert_eq!(e.column, column.map(|c| c.0), "{e}");
        assert_eq!(e.column_name.as_deref(), column.map(|c| c.1), "{e}");
    }

    /// Bit equality, with every NaN equal (NaN means "missing").
    fn same(a: f64, b: f64) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }
    fn same_vec(a: &Vector3<f64>, b: &Vector3<f64>) -> bool {
        a.iter().zip(b.iter()).all(|(x, y)| same(*x, *y))
    }
    fn same_opt(a: Option<f64>, b: Option<f64>) -> bool {
        match (a, b) {
            (Some(a), Some(b)) => same(a, b),
            (None, None) => true,
            _ => false,
        }
    }

    /// `Session: PartialEq` cannot see through NaN dropouts, so compare bits.
    fn assert_same_session(a: &Session, b: &Session) {
        assert_eq!(a.sensors(), b.sensors());
        assert_eq!(a.len(), b.len());
        for i in 0..a.len() {
            assert!(
                same(a.t(i), b.t(i)),
                "t of frame {i}: {} vs {}",
                a.t(i),
                b.t(i)
            );
            assert_eq!(a.trial(i), b.trial(i));
            assert_eq!(a.label(i), b.label(i));
            assert!(
                same_opt(a.ref_pitch(i), b.ref_pitch(i)),
                "ref_pitch of frame {i}"
            );
            assert!(
                same_opt(a.ref_roll(i), b.ref_roll(i)),
                "ref_roll of frame {i}"
            );
            for k in 0..a.sensor_count() {
                assert!(
                    same_vec(&a.reading(i, k).0, &b.reading(i, k).0),
                    "frame {i} sensor {k}"
                );
            }
        }
    }

    fn assert_same_markers(a: &[MarkerFrame], b: &[MarkerFrame]) {
        assert_eq!(a.len(), b.len());
        let same_o = |x: &Option<Vector3<f64>>, y: &Option<Vector3<f64>>| match (x, y) {
            (Some(x), Some(y)) => same_vec(x, y),
            (None, None) => true,
            _ => false,
        };
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                same_vec(&x.c7, &y.c7) && same_vec(&x.sacr, &y.sacr),
                "frame {i}"
            );
            assert!(
                same_o(&x.lasi, &y.lasi) && same_o(&x.rasi, &y.rasi),
                "frame {i}"
            );
        }
    }

    const SIMPLE: &str = "\
t,trial,label,s1_x,s1_y,s1_z
0,0,upright,0,0,1
0.01,0,upright,0,0,1
0.02,0,upright,0,abc,1
";

    #[test]
    fn reads_a_simple_file() {
        let f = read(
            "t,trial,label,ref_pitch,ref_roll,s1_x,s1_y,s1_z\n0,3,flexion,30,,0.5,-0.1,0.86\n",
        )
        .unwrap();
        let s = &f.session;
        assert_eq!(s.sensors(), ["s1"]);
        assert_eq!((s.len(), s.t(0), s.trial(0)), (1, 0.0, 3));
        assert_eq!(s.label(0), Some(Posture::Flexion));
        assert_eq!((s.ref_pitch(0), s.ref_roll(0)), (Some(30.0), None));
        assert_eq!(s.reading(0, 0).0, Vector3::new(0.5, -0.1, 0.86));
        assert_eq!(f.reference_source, ReferenceSource::Columns);
        assert_eq!(f.markers, None);
        assert!(f.comments.is_empty());
    }

    #[test]
    fn bad_number_names_its_line_and_column() {
        let e = err(SIMPLE);
        assert_at(&e, 4, Some((5, "s1_y")));
        assert_eq!(
            e.to_string(),
            r#"line 4, column 5 (s1_y): "abc" is not a number"#
        );
    }

    #[test]
    fn non_finite_numbers_are_rejected() {
        for bad in ["NaN", "inf", "-infinity"] {
            let e = err(&format!("t,trial,label,s1_x,s1_y,s1_z\n0,0,,{bad},0,1\n"));
            assert_at(&e, 2, Some((4, "s1_x")));
            assert!(e.message.contains("not a finite number"), "{e}");
        }
        let e = err("t,trial,label,ref_roll,s1_x,s1_y,s1_z\n0,0,,inf,0,0,1\n");
        assert_at(&e, 2, Some((4, "ref_roll")));
    }

    #[test]
    fn column_order_is_free_and_sensors_keep_first_appearance() {
        let canonical = read(
            "t,trial,label,ref_pitch,ref_roll,s2_x,s2_y,s2_z,s1_x,s1_y,s1_z\n\
             0,1,left,1.5,-2,0.1,0.2,0.9,0.3,0.4,0.8\n\
             0.5,1,,,,,,,0.3,0.4,0.8\n",
        )
        .unwrap();
        let shuffled = read(
            "s1_z,ref_roll,s2_y,label,s1_x,t,s2_x,trial,s2_z,ref_pitch,s1_y\n\
             0.8,-2,0.2,left,0.3,0,0.1,1,0.9,1.5,0.4\n\
             0.8,,,,0.3,0.5,,1,,,0.4\n",
        )
        .unwrap();
        // s2's columns come first in the canonical file; in the shuffled one
        // s1_z comes first, so s1 does.
        assert_eq!(canonical.session.sensors(), ["s2", "s1"]);
        assert_eq!(shuffled.session.sensors(), ["s1", "s2"]);
        let s = &shuffled.session;
        assert_eq!(s.reading(0, 0).0, Vector3::new(0.3, 0.4, 0.8));
        assert_eq!(s.reading(0, 1).0, Vector3::new(0.1, 0.2, 0.9));
        assert_eq!(s.reference(0), Some(TrunkAngles::new(1.5, -2.0)));
        assert!(s.reading(1, 1).0.iter().all(|v| v.is_nan()));
        for i in 0..2 {
            assert_eq!(s.t(i), canonical.session.t(i));
            assert_eq!(s.label(i), canonical.session.label(i));
            assert!(same_vec(
                &s.reading(i, 0).0,
                &canonical.session.reading(i, 1).0
            ));
            assert!(same_vec(
                &s.reading(i, 1).0,
                &canonical.session.reading(i, 0).0
            ));
        }
    }

    #[test]
    fn comments_and_blank_lines_are_skipped_but_counted() {
        let text = "# subject: 7\n#protocol mocap\n\nt,trial,label,s1_x,s1_y,s1_z\r\n\
                    0,0,,0,0,1\r\n# mid-file note, with \"quotes\"\n\n0.5,0,,0,0,1\n";
        let f = read(text).unwrap();
        assert_eq!(f.session.len(), 2);
        assert_eq!(
            f.comments,
            [
                "subject: 7",
                "protocol mocap",
                "mid-file note, with \"quotes\""
            ]
        );

        // Time going backwards after comments and blank lines: the error
        // names the physical line of the offending row.
        let text = "# subject 3\nt,trial,label,s1_x,s1_y,s1_z\n0,0,,0,0,1\n\n# note\n\
                    0.5,0,,0,0,1\n0.4,0,,0,0,1\n";
        let e = err(text);
        assert_at(&e, 7, Some((1, "t")));
        assert_eq!(
            e.to_string(),
            "line 7, column 1 (t): t = 0.4 goes back in time (the previous row has t = 0.5)"
        );
    }

    #[test]
    fn header_must_be_exact() {
        // A typo must not silently drop the reference.
        let e = err("t,trial,label,ref_ptch,s1_x,s1_y,s1_z\n0,0,,1,0,0,1\n");
        assert_at(&e, 1, Some((4, "ref_ptch")));
        assert!(e.message.starts_with(r#"unknown column "ref_ptch""#), "{e}");
        // Names are case-sensitive.
        let e = err("t,Trial,label,s1_x,s1_y,s1_z\n");
        assert_at(&e, 1, Some((2, "Trial")));
        // A trailing comma is an unnamed column.
        let e = err("t,trial,label,s1_x,s1_y,s1_z,\n");
        assert_at(&e, 1, Some((7, "")));

        let e = err("t,trial,label,s1_x,s1_y,s1_z,s1_y\n");
        assert_at(&e, 1, Some((7, "s1_y")));
        assert!(e.message.contains("duplicate"), "{e}");

        let e = err("# c\nt,label,s1_x,s1_y,s1_z\n0,,0,0,1\n");
        assert_at(&e, 2, None);
        assert_eq!(e.message, r#"missing required column "trial""#);

        let e = err("t,trial,label,ref_pitch\n0,0,,1\n");
        assert_at(&e, 1, None);
        assert!(e.message.starts_with("no sensor columns"), "{e}");

        let e = err("t,trial,label,s1_x,s1_z,s2_x,s2_y,s2_z\n");
        assert_at(&e, 1, Some((4, "s1_x")));
        assert!(e.message.contains("missing s1_y"), "{e}");
    }

    #[test]
    fn marker_columns_come_in_complete_pairs() {
        let e = err("t,trial,label,s1_x,s1_y,s1_z,C7_x,C7_y,C7_z\n");
        assert_at(&e, 1, Some((7, "C7_x")));
        assert!(e.message.contains("SACR"), "{e}");
        let e = err(
            "t,trial,label,s1_x,s1_y,s1_z,C7_x,C7_y,C7_z,SACR_x,SACR_y,SACR_z,RASI_x,RASI_y,RASI_z\n",
        );
        assert_at(&e, 1, Some((13, "RASI_x")));
        let e = err("t,trial,label,s1_x,s1_y,s1_z,SACR_x,SACR_y,C7_x,C7_y,C7_z\n");
        assert!(e.message.contains("missing SACR_z"), "{e}");
        // Lower case is not a marker but a sensor named `c7`.
        let f = read("t,trial,label,c7_x,c7_y,c7_z\n0,0,,0,0,1\n").unwrap();
        assert_eq!(f.session.sensors(), ["c7"]);
        assert_eq!(f.markers, None);
    }

    #[test]
    fn row_errors_name_line_and_column() {
        let head = "t,trial,label,s1_x,s1_y,s1_z\n0,0,,0,0,1\n";
        let e = err(&format!("{head}0.1,0,sideways,0,0,1\n"));
        assert_at(&e, 3, Some((3, "label")));
        assert!(e.message.starts_with(r#"unknown label "sideways""#), "{e}");
        // Labels are case-sensitive too.
        assert_at(
            &err(&format!("{head}0.1,0,Upright,0,0,1\n")),
            3,
            Some((3, "label")),
        );

        for bad in ["-1", "1.5", "x", ""] {
            let e = err(&format!("{head}0.1,{bad},,0,0,1\n"));
            assert_at(&e, 3, Some((2, "trial")));
        }
        let e = err(&format!("{head},0,,0,0,1\n"));
        assert_at(&e, 3, Some((1, "t")));

        let e = err(&format!("{head}0.1,0,,0,0\n"));
        assert_at(&e, 3, None);
        assert_eq!(e.message, "expected 6 cells as in the header, found 5");
        assert_at(&err(&format!("{head}0.1,0,,0,0,1,7\n")), 3, None);
    }

    #[test]
    fn dropouts_are_three_empty_cells() {
        let f = read("t,trial,label,s1_x,s1_y,s1_z,s2_x,s2_y,s2_z\n0,0,,,,,0,0,1\n").unwrap();
        assert!(f.session.reading(0, 0).0.iter().all(|v| v.is_nan()));
        assert_eq!(f.session.reading(0, 1).0, Vector3::new(0.0, 0.0, 1.0));

        let e = err("t,trial,label,s1_x,s1_y,s1_z\n0,0,,0,0,1\n0.1,0,,0.1,,0.9\n");
        assert_at(&e, 3, Some((5, "s1_y")));
        assert!(e.message.contains("sensor s1"), "{e}");
    }

    #[test]
    fn empty_and_header_only_files() {
        let e = err("");
        assert_at(&e, 1, None);
        assert_eq!(e.message, "the file is empty");
        let e = err("# only a comment\n\n");
        assert_at(&e, 2, None);
        assert!(e.message.starts_with("no header row"), "{e}");
        let e = err("# c\nt,trial,label,s1_x,s1_y,s1_z\n\n");
        assert_at(&e, 2, None);
        assert_eq!(e.message, "no data rows after the header");
    }

    #[test]
    fn accepts_quotes_crlf_and_a_byte_order_mark() {
        let f = read(
            "\u{feff}\"t\",trial,\"label\",s1_x,s1_y,s1_z\r\n\"0.5\",0,\"upright\",0,\"0\",1\r\n",
        )
        .unwrap();
        assert_eq!(f.session.t(0), 0.5);
        assert_eq!(f.session.label(0), Some(Posture::Upright));
        // A quoted cell keeps its content literally: this one is not a number.
        let e = err("t,trial,label,s1_x,s1_y,s1_z\n0,0,,\"1,5\",0,1\n");
        assert_at(&e, 2, Some((4, "s1_x")));
        let e = err("t,trial,label,s1_x,s1_y,s1_z\n0,0,,\"1,0,1\n");
        assert_at(&e, 2, Some((4, "s1_x")));
        assert!(e.message.contains("unterminated"), "{e}");
    }

    /// A subject facing lab +Y (so lab axes would be wrong), trunk leaning at
    /// the given angles.
    fn facing_y(pitch: f64, roll: f64) -> MarkerFrame {
        // Forward is lab +Y, left is lab −X.
        let dir = Vector3::new(-roll.to_radians().tan(), pitch.to_radians().tan(), 1.0);
        let sacr = Vector3::new(100.0, 200.0, 1000.0);
        MarkerFrame {
            c7: sacr + dir.normalize() * 450.0,
            sacr,
            lasi: Some(sacr + Vector3::new(-120.0, 50.0, 0.0)),
            rasi: Some(sacr + Vector3::new(120.0, 50.0, 0.0)),
        }
    }

    fn marker_cells(m: &MarkerFrame) -> String {
        let v = |v: &Vector3<f64>| format!("{},{},{}", v.x, v.y, v.z);
        format!(
            "{},{},{},{}",
            v(&m.c7),
            v(&m.sacr),
            v(&m.lasi.unwrap()),
            v(&m.rasi.unwrap())
        )
    }

    const MARKER_HEAD: &str = "C7_x,C7_y,C7_z,SACR_x,SACR_y,SACR_z,\
                               LASI_x,LASI_y,LASI_z,RASI_x,RASI_y,RASI_z";

    #[test]
    fn references_come_from_markers_without_ref_columns() {
        let truth = [(0.0, 0.0), (30.0, 0.0), (0.0, -20.0), (0.0, 25.0)];
        let labels = ["upright", "flexion", "right", "left"];
        let mut text = format!("t,trial,label,s1_x,s1_y,s1_z,{MARKER_HEAD}\n");
        for (i, (&(p, r), l)) in truth.iter().zip(labels).enumerate() {
            let m = facing_y(p, r);
            text += &format!("{i},0,{l},0,0,1,{}\n", marker_cells(&m));
        }
        let f = read(&text).unwrap();
        assert_eq!(f.reference_source, ReferenceSource::Markers);
        let markers = f.markers.as_ref().unwrap();
        assert_eq!(markers.len(), 4);
        for (i, &(p, r)) in truth.iter().enumerate() {
            let a = f.session.reference(i).unwrap();
            assert!(
                (a.pitch.0 - p).abs() < 1e-9 && (a.roll.0 - r).abs() < 1e-9,
                "{a:?}"
            );
        }
        // Exactly what the engine computes from the markers read.
        let labels: Vec<_> = (0..4).map(|i| f.session.label(i)).collect();
        let expected = reference_from_markers(markers, &labels).unwrap();
        for (i, a) in expected.iter().enumerate() {
            assert_eq!(f.session.reference(i), Some(*a));
        }
    }

    #[test]
    fn ref_columns_win_over_markers() {
        let m = facing_y(30.0, 0.0);
        let text = format!(
            "t,trial,label,ref_pitch,ref_roll,s1_x,s1_y,s1_z,{MARKER_HEAD}\n\
             0,0,flexion,12,,0,0,1,{}\n",
            marker_cells(&m)
        );
        let f = read(&text).unwrap();
        assert_eq!(f.reference_source, ReferenceSource::Columns);
        assert_eq!(
            (f.session.ref_pitch(0), f.session.ref_roll(0)),
            (Some(12.0), None)
        );
        assert_same_markers(f.markers.as_ref().unwrap(), &[m]);

        let f = read("t,trial,label,s1_x,s1_y,s1_z\n0,0,,0,0,1\n").unwrap();
        assert_eq!(f.reference_source, ReferenceSource::None);
        assert_eq!(f.session.reference(0), None);
    }

    #[test]
    fn missing_markers_are_placed_in_the_file() {
        // Without LASI/RASI: lab axes; a row lacking C7 is reported when the
        // references must come from the markers.
        let text = "t,trial,label,s1_x,s1_y,s1_z,C7_x,C7_y,C7_z,SACR_x,SACR_y,SACR_z\n\
                    0,0,upright,0,0,1,0,0,1450,0,0,1000\n\
                    # gap follows\n\
                    0.1,0,upright,0,0,1,,,,0,0,1000\n";
        let e = err(text);
        assert_at(&e, 4, Some((7, "C7_x")));
        // With ref columns the gap is just a missing marker.
        let with_refs = text
            .replace("s1_z,C7_x", "s1_z,ref_pitch,C7_x")
            .replace(",0,0,1,", ",0,0,1,,");
        let f = read(&with_refs).unwrap();
        let m = f.markers.unwrap();
        assert!(m[1].c7.iter().all(|v| v.is_nan()) && m[1].lasi.is_none());
        // A half-empty marker is always an error.
        let e = err(&text.replace(",,,,0,0,1000", ",5,,,0,0,1000"));
        assert_at(&e, 4, Some((8, "C7_y")));
    }

    #[test]
    fn writes_shortest_numbers_and_empty_cells() {
        let frames = vec![
            RawFrame {
                t: 0.1,
                trial: 2,
                label: Some(Posture::Left),
                ref_pitch: None,
                ref_roll: Some(-30.0),
                readings: vec![
                    Vector3::new(1.0, -0.25, 1e-300),
                    Vector3::from_element(f64::NAN),
                ],
            },
            RawFrame {
                t: 12345.678,
                trial: 2,
                label: None,
                ref_pitch: Some(1.0 / 3.0),
                ref_roll: None,
                readings: vec![Vector3::new(-0.0, 2e20, 0.5), Vector3::new(0.0, 0.0, 1.0)],
            },
        ];
        let s = Session::new(vec!["s1".into(), "back-2".into()], frames).unwrap();
        let text = write_to_string(&s, None, &["made by a test", "two\nlines", ""]);
        assert_eq!(
            text,
            "# made by a test\n# two\n# lines\n#\n\
             t,trial,label,ref_pitch,ref_roll,s1_x,s1_y,s1_z,back-2_x,back-2_y,back-2_z\n\
             0.1,2,left,,-30,1,-0.25,1e-300,,,\n\
             12345.678,2,,0.3333333333333333,,-0,2e20,0.5,0,0,1\n"
        );
        let back = read(&text).unwrap();
        assert_same_session(&back.session, &s);
        assert_eq!(back.comments, ["made by a test", "two", "lines", ""]);
    }

    #[test]
    fn writer_rejects_bad_input_before_writing() {
        let raw = |t| RawFrame {
            t,
            trial: 0,
            label: None,
            ref_pitch: None,
            ref_roll: None,
            readings: vec![Vector3::new(0.0, 0.0, 1.0)],
        };
        let s = Session::new(vec!["s1".into()], vec![raw(0.0), raw(1.0)]).unwrap();
        let m = facing_y(0.0, 0.0);
        let mut out = Vec::new();
        let e = write_session(&mut out, &s, Some(&[m])).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        let mut half = m;
        half.sacr.z = f64::NAN;
        let e = write_session(&mut out, &s, Some(&[m, half])).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(out.is_empty());
        let reserved = Session::new(vec!["SACR".into()], vec![raw(0.0)]).unwrap();
        assert!(write_session(&mut out, &reserved, None).is_err());
    }

    #[test]
    fn paths_round_trip_and_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("session.csv");
        let s = read("t,trial,label,s1_x,s1_y,s1_z\n0,0,,0,0,1\n")
            .unwrap()
            .session;
        let m = [facing_y(10.0, 0.0)];
        write_session_path(&path, &s, Some(&m), &["hello"]).unwrap();
        let back = read_session_path(&path).unwrap();
        assert_same_session(&back.session, &s);
        assert_same_markers(back.markers.as_ref().unwrap(), &m);
        assert_eq!(back.comments, ["hello"]);

        std::fs::write(&path, SIMPLE).unwrap();
        let e = read_session_path(&path).unwrap_err();
        assert!(matches!(&e, CsvFileError::Csv { error, .. } if error.line == 4));
        assert_eq!(
            e.to_string(),
            format!(
                r#"{}: line 4, column 5 (s1_y): "abc" is not a number"#,
                path.display()
            )
        );
        let missing = dir.path().join("nope.csv");
        let e = read_session_path(&missing).unwrap_err();
        assert!(matches!(&e, CsvFileError::Io { path, .. } if path == &missing));
        assert!(e.to_string().starts_with(&missing.display().to_string()));
    }

    /// ≈60 000 rows × 41 columns, a mocap-sized session, through the writer
    /// and the reader. The timings are printed (`--nocapture`), not asserted.
    #[test]
    fn large_session_round_trips() {
        let sensors: Vec<String> = (1..=12).map(|k| format!("s{k}")).collect();
        let frames: Vec<RawFrame> = (0..60_000)
            .map(|i| {
                let x = i as f64 * 0.01;
                RawFrame {
                    t: x,
                    trial: (i / 6000) as u32,
                    label: Posture::ALL.get(i % 7).copied(),
                    ref_pitch: Some(30.0 * (x * 0.3).sin()),
                    ref_roll: (i % 5 != 0).then(|| 20.0 * (x * 0.2).cos()),
                    readings: (0..12)
                        .map(|k| {
                            if (i + k) % 997 == 0 {
                                Vector3::from_element(f64::NAN)
                            } else {
                                let a = x * 0.3 + k as f64;
                                Vector3::new(a.sin() * 0.5, a.cos() * 0.2, 0.9 + 1e-3 * a.sin())
                            }
                        })
                        .collect(),
                }
            })
            .collect();
        let s = Session::new(sensors, frames).unwrap();
        let start = Instant::now();
        let mut bytes = Vec::new();
        write_session(&mut bytes, &s, None).unwrap();
        let wrote = start.elapsed();
        let start = Instant::now();
        let back = read_session(&bytes[..]).unwrap();
        let read_time = start.elapsed();
        println!(
            "{} rows, {} MB: write {wrote:?}, read {read_time:?}",
            s.len(),
            bytes.len() / 1_000_000
        );
        assert_same_session(&back.session, &s);
    }

    fn finite() -> impl Strategy<Value = f64> {
        use prop::num::f64::{NEGATIVE, NORMAL, POSITIVE, SUBNORMAL, ZERO};
        prop_oneof![
            -100.0f64..100.0,
            POSITIVE | NEGATIVE | NORMAL | SUBNORMAL | ZERO,
        ]
    }

    fn triple() -> impl Strategy<Value = Vector3<f64>> {
        [finite(), finite(), finite()].prop_map(Vector3::from)
    }

    fn maybe_triple() -> impl Strategy<Value = Vector3<f64>> {
        prop::option::weighted(0.8, triple())
            .prop_map(|v| v.unwrap_or_else(|| Vector3::from_element(f64::NAN)))
    }

    fn marker_frame() -> impl Strategy<Value = MarkerFrame> {
        (
            maybe_triple(),
            maybe_triple(),
            prop::option::of(triple()),
            prop::option::of(triple()),
        )
            .prop_map(|(c7, sacr, lasi, rasi)| MarkerFrame {
                c7,
                sacr,
                lasi,
                rasi,
            })
    }

    prop_compose! {
        fn raw_frame(sensors: usize)(
            t in finite(),
            trial in any::<u32>(),
            label in prop::option::of(prop::sample::select(Posture::ALL.to_vec())),
            ref_pitch in prop::option::of(finite()),
            ref_roll in prop::option::of(finite()),
            readings in prop::collection::vec(maybe_triple(), sensors),
        ) -> RawFrame {
            RawFrame { t, trial, label, ref_pitch, ref_roll, readings }
        }
    }

    fn session_with_markers() -> impl Strategy<Value = (Session, Option<Vec<MarkerFrame>>)> {
        let names = prop::collection::hash_set("[A-Za-z0-9-]{1,6}", 1..4)
            .prop_filter("marker names are not sensors", |s| {
                !s.iter().any(|n| MARKERS.contains(&n.as_str()))
            });
        (names, 1..25usize)
            .prop_flat_map(|(names, n)| {
                let k = names.len();
                (
                    Just(names.into_iter().collect::<Vec<_>>()),
                    prop::collection::vec(raw_frame(k), n),
                    prop::option::of(prop::collection::vec(marker_frame(), n)),
                )
            })
            .prop_map(|(names, mut frames, markers)| {
                // Non-decreasing time: sort the drawn times.
                let mut t: Vec<f64> = frames.iter().map(|f| f.t).collect();
                t.sort_by(f64::total_cmp);
                for (f, t) in frames.iter_mut().zip(t) {
                    f.t = t;
                }
                (Session::new(names, frames).unwrap(), markers)
            })
    }

    proptest! {
        #[test]
        fn round_trip_is_exact(
            (session, markers) in session_with_markers(),
            comments in prop::collection::vec("[^\r\n]{0,12}", 0..3),
        ) {
            let comments: Vec<&str> = comments.iter().map(String::as_str).collect();
            let text = write_to_string(&session, markers.as_deref(), &comments);
            let back = read(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
            assert_same_session(&back.session, &session);
            prop_assert_eq!(back.reference_source, ReferenceSource::Columns);
            prop_assert_eq!(&back.comments, &comments);
            match (&markers, &back.markers) {
                (Some(a), Some(b)) => assert_same_markers(a, b),
                (None, None) => {}
                (a, b) => prop_assert!(false, "markers {:?} came back as {:?}", a, b),
            }
            // Writing again gives the same bytes.
            let again = write_to_string(&back.session, back.markers.as_deref(), &comments);
            prop_assert_eq!(again, text);
        }
    }
}
