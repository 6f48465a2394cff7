//! Reading and writing Session CSV v1 (`docs/session-csv.md`).
//!
//! The reader is strict: anything it cannot account for (an unknown column, a
//! half-missing reading, a stray word in a number cell) is an error naming the
//! physical line and the column, because silently dropping data would give
//! wrong calibrations that look right.
//!
//! Lines are read and split here rather than by the `csv` crate: its record
//! positions do not count skipped comment and blank lines, and the format is
//! line-based anyway (a field never spans lines). Quoted fields are accepted.
//!
//! `read` turns text into a [`SessionFile`] through `cells` (physical lines,
//! cells, numbers) and `header` (what each column holds); `markers` derives
//! references from marker positions; `write` is the inverse; `error` places
//! every failure in the file. `fuzz` (tests only) damages valid files and
//! checks that the reader never panics.

mod cells;
mod error;
mod header;
mod markers;
mod read;
mod write;

#[cfg(test)]
mod fuzz;
#[cfg(test)]
mod tests;

pub use error::{CsvError, CsvFileError};
pub use read::{ReferenceSource, SessionFile, read_session, read_session_path};
pub use write::{write_session, write_session_path, write_session_with_comments};
