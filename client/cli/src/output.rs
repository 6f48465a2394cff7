//! What every command's output shares: `--json` (one value on one line),
//! plain-text tables, and numbers that may be missing.

use std::fmt::{Display, Write as _};
use std::io::Write as _;

use anyhow::Result;
use serde_json::Value;

/// Output choices of the whole invocation.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Output {
    pub(crate) json: bool,
}

/// `--json`: one value on one line.
pub(crate) fn print_json(v: &Value) -> Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer(&mut out, v)?;
    writeln!(out)?;
    Ok(())
}

/// `v` with `p` decimals, or `-` when it is not finite (no data).
pub(crate) fn fixed(v: f64, p: usize) -> String {
    if v.is_finite() {
        format!("{v:.p$}")
    } else {
        "-".into()
    }
}

/// A plain text table with right-aligned columns.
pub(crate) fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let cols = header.len();
    let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for r in rows {
        for (w, c) in widths.iter_mut().zip(r) {
            *w = (*w).max(c.chars().count());
        }
    }
    let mut out = String::new();
    let line = |out: &mut String, cells: Vec<&str>| {
        for (i, c) in cells.iter().enumerate() {
            let pad = widths[i] - c.chars().count();
            if i == 0 {
                out.push_str(c);
                out.push_str(&" ".repeat(pad));
            } else {
                out.push_str("  ");
                out.push_str(&" ".repeat(pad));
                out.push_str(c);
            }
        }
        out.push('\n');
    };
    line(&mut out, header.to_vec());
    let rule: Vec<String> = widths.iter().map(|w| "-".repeat(*w)).collect();
    line(&mut out, rule.iter().map(String::as_str).collect());
    for r in rows {
        let mut cells: Vec<&str> = r.iter().map(String::as_str).collect();
        cells.resize(cols, "");
        line(&mut out, cells);
    }
    out
}

/// Metrics per fusion and per sensor (rows of label, pitch RMSE and r, roll
/// RMSE and r) under a line counting the rows they were computed on.
pub(crate) fn scores_table<N: Display + PartialOrd + Default>(
    samples: N,
    no_estimate: N,
    rows: &[Vec<String>],
) -> String {
    let mut out = format!("{samples} rows with a reference");
    if no_estimate > N::default() {
        let _ = write!(
            out,
            "; {no_estimate} without an estimate (no usable sensor)"
        );
    }
    out.push('\n');
    out + &table(
        &["", "pitch RMSE°", "pitch r", "roll RMSE°", "roll r"],
        rows,
    )
}
