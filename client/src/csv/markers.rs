//! Marker columns: which they are, and the reference angles derived from
//! them when a file has no `ref_pitch`/`ref_roll` columns.

use nalgebra::Vector3;
use trunkcal_engine::reference::{ReferenceError, reference_from_markers};
use trunkcal_engine::session::{MarkerFrame, Posture, RawFrame};

use super::error::CsvError;
use super::header::{C7, Header, LASI, MARKERS, RASI, SACR};

/// A row's marker positions as a frame: C7 and SACR always (NaN when
/// missing), LASI and RASI when the file has their columns and the row
/// their values.
pub(super) fn marker_frame(h: &Header, pos: &[Vector3<f64>; 4]) -> MarkerFrame {
    let pelvis = |m: usize| {
        let v = pos[m];
        (h.marker_cols[m].is_some() && !v.x.is_nan()).then_some(v)
    };
    MarkerFrame {
        c7: pos[C7],
        sacr: pos[SACR],
        lasi: pelvis(LASI),
        rasi: pelvis(RASI),
    }
}

/// Sets every frame's reference angles from its markers (the file has no
/// reference columns). `frame_lines` places an error in the file.
pub(super) fn fill_references(
    h: &Header,
    frame_lines: &[usize],
    markers: &[MarkerFrame],
    frames: &mut [RawFrame],
) -> Result<(), CsvError> {
    let labels: Vec<Option<Posture>> = frames.iter().map(|f| f.label).collect();
    let angles =
        reference_from_markers(markers, &labels).map_err(|e| reference_error(h, frame_lines, e))?;
    for (f, a) in frames.iter_mut().zip(angles) {
        f.ref_pitch = Some(a.pitch.0);
        f.ref_roll = Some(a.roll.0);
    }
    Ok(())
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
