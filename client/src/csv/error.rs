//! Errors of the reader and the writer, placed in the file.

use std::fmt;
use std::io;
use std::path::PathBuf;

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
    pub(super) fn at_line(line: usize, message: impl Into<String>) -> Self {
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
