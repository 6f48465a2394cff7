//! The header row: every column's role, checked once so that the rows can
//! be read without looking names up.

use std::collections::HashMap;

use trunkcal_engine::session::is_valid_sensor_name;

use super::error::CsvError;

/// Marker names of the contract, in the order they are written. They are not
/// sensors even though their columns look like `<sensor>_x`.
pub(super) const MARKERS: [&str; 4] = ["C7", "SACR", "LASI", "RASI"];
pub(super) const C7: usize = 0;
pub(super) const SACR: usize = 1;
pub(super) const LASI: usize = 2;
pub(super) const RASI: usize = 3;

/// The axis suffixes of a sensor's or marker's three columns.
pub(super) const AXES: [&str; 3] = ["x", "y", "z"];

/// What a header column holds.
#[derive(Clone, Copy, Debug)]
pub(super) enum Role {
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
pub(super) struct Header {
    pub(super) line: usize,
    pub(super) names: Vec<String>,
    pub(super) roles: Vec<Role>,
    pub(super) sensors: Vec<String>,
    pub(super) sensor_cols: Vec<[usize; 3]>,
    pub(super) marker_cols: [Option<[usize; 3]>; 4],
    pub(super) has_ref_columns: bool,
}

impl Header {
    pub(super) fn parse(line: usize, cells: &[&[u8]]) -> Result<Self, CsvError> {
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

    pub(super) fn has_markers(&self) -> bool {
        self.marker_cols[C7].is_some()
    }

    /// An error about cell `col` (0-based) on `line`.
    pub(super) fn cell_error(&self, line: usize, col: usize, message: String) -> CsvError {
        CsvError {
            line,
            column: Some(col + 1),
            column_name: self.names.get(col).cloned(),
            message,
        }
    }

    /// An error about the column with this role's name (for errors found
    /// after parsing, e.g. by [`Session::new`]).
    pub(super) fn named_error(&self, line: usize, name: &str, message: String) -> CsvError {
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
