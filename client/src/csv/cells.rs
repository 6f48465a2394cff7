//! Physical lines, the cells of a line, and number cells.

use std::io::{BufRead, BufReader, Read};
use std::ops::Range;

use super::error::CsvError;

/// Reads one physical line per call, with its line number, without the line
/// terminator.
pub(super) struct Lines<R> {
    pub(super) reader: BufReader<R>,
    pub(super) number: usize,
}

impl<R: Read> Lines<R> {
    pub(super) fn next_into(&mut self, buf: &mut Vec<u8>) -> Result<bool, CsvError> {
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
pub(super) fn split_cells(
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
pub(super) fn show(cell: &[u8]) -> String {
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
pub(super) fn parse_number(cell: &[u8]) -> Result<Option<f64>, String> {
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
