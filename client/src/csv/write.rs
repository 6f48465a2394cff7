//! The writer: a session (and its markers) as Session CSV v1, numbers
//! exact to the bit.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use nalgebra::Vector3;
use trunkcal_engine::session::{MarkerFrame, Posture, Session};

use super::error::CsvFileError;
use super::header::{AXES, MARKERS};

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
