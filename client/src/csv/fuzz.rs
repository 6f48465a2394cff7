//! Fuzzing the Session CSV reader, proptest-driven (no nightly toolchain for
//! cargo-fuzz here).
//!
//! * `mutated_files_never_panic`: valid files (the writer's output for small
//!   random sessions) damaged by random byte flips, truncations, inserted and
//!   deleted bytes, fields and lines, odd text (huge numbers, NaN/inf,
//!   unicode, control characters, quotes), CRLF, a BOM and blank lines. The
//!   reader must not panic; it returns either a session that the writer
//!   writes back to the same session, or a `CsvError` whose line is in the
//!   file, whose column is on that line, and whose message is one line of
//!   printable text.
//! * `round_trip_is_bit_identical`: every valid session written and read back
//!   is the same, bit for bit (f64 bits, NaN dropouts), also with CRLF line
//!   ends, a BOM, comments and blank lines around it.
//!
//! The case counts are small by default so that the file runs in seconds;
//! `PROPTEST_CASES=20000 cargo test --release -p trunkcal --lib csv::fuzz`
//! runs a longer campaign.

use nalgebra::Vector3;
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::Config;
use trunkcal_engine::session::{MarkerFrame, Posture, RawFrame, Session};

use super::header::MARKERS;
use super::{CsvError, SessionFile, read_session, write_session_with_comments};

fn cases(default: u32) -> Config {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    Config {
        cases,
        // A failure is turned into a named regression test below instead.
        failure_persistence: None,
        ..Config::default()
    }
}

// ---------------------------------------------------------------------------
// Sessions

/// Any finite double, weighted towards ordinary magnitudes but covering
/// subnormals, signed zeros and the extremes.
fn finite() -> impl Strategy<Value = f64> {
    use prop::num::f64::{NEGATIVE, NORMAL, POSITIVE, SUBNORMAL, ZERO};
    prop_oneof![
        4 => -2.0f64..2.0,
        2 => -1e4f64..1e4,
        2 => POSITIVE | NEGATIVE | NORMAL | SUBNORMAL | ZERO,
        1 => prop::sample::select(vec![
            0.0,
            -0.0,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
            5e-324,
            -5e-324,
            1e16,
            9_007_199_254_740_993.0,
            0.1,
            1.0 / 3.0,
        ]),
    ]
}

fn triple() -> impl Strategy<Value = Vector3<f64>> {
    [finite(), finite(), finite()].prop_map(Vector3::from)
}

/// A reading, or a dropout (three NaN).
fn reading() -> impl Strategy<Value = Vector3<f64>> {
    prop::option::weighted(0.85, triple())
        .prop_map(|v| v.unwrap_or_else(|| Vector3::from_element(f64::NAN)))
}

fn marker_frame(pelvis: bool) -> impl Strategy<Value = MarkerFrame> {
    let opt = move || {
        if pelvis {
            prop::option::weighted(0.9, triple()).boxed()
        } else {
            Just(None).boxed()
        }
    };
    (reading(), reading(), opt(), opt()).prop_map(|(c7, sacr, lasi, rasi)| MarkerFrame {
        c7,
        sacr,
        lasi,
        rasi,
    })
}

fn raw_frame(sensors: usize) -> impl Strategy<Value = RawFrame> {
    (
        finite(),
        prop_oneof![3 => 0u32..20, 1 => any::<u32>()],
        prop::option::of(prop::sample::select(Posture::ALL.to_vec())),
        prop::option::of(finite()),
        prop::option::of(finite()),
        prop::collection::vec(reading(), sensors),
    )
        .prop_map(
            |(t, trial, label, ref_pitch, ref_roll, readings)| RawFrame {
                t,
                trial,
                label,
                ref_pitch,
                ref_roll,
                readings,
            },
        )
}

/// A valid session (1–3 sensors, 1–`max_frames` frames), maybe with markers.
fn session(max_frames: usize) -> impl Strategy<Value = (Session, Option<Vec<MarkerFrame>>)> {
    let names = prop::collection::btree_set("[A-Za-z0-9-]{1,7}", 1..4)
        .prop_filter("marker names are not sensor names", |s| {
            !s.iter().any(|n| MARKERS.contains(&n.as_str()))
        });
    (names, 1..=max_frames, any::<bool>(), any::<bool>())
        .prop_flat_map(|(names, n, with_markers, pelvis)| {
            let names: Vec<String> = names.into_iter().collect();
            let k = names.len();
            (
                Just(names),
                prop::collection::vec(raw_frame(k), n),
                if with_markers {
                    prop::collection::vec(marker_frame(pelvis), n)
                        .prop_map(Some)
                        .boxed()
                } else {
                    Just(None).boxed()
                },
            )
        })
        .prop_map(|(names, mut frames, markers)| {
            // Times must not go back: sort the drawn ones.
            let mut t: Vec<f64> = frames.iter().map(|f| f.t).collect();
            t.sort_by(f64::total_cmp);
            for (f, t) in frames.iter_mut().zip(t) {
                f.t = t;
            }
            (
                Session::new(names, frames).expect("valid by construction"),
                markers,
            )
        })
}

fn comment() -> impl Strategy<Value = String> {
    // Any text but line breaks (a comment with one becomes two lines).
    "[^\r\n]{0,16}"
}

fn write(session: &Session, markers: Option<&[MarkerFrame]>, comments: &[String]) -> Vec<u8> {
    let comments: Vec<&str> = comments.iter().map(String::as_str).collect();
    let mut out = Vec::new();
    write_session_with_comments(&mut out, session, markers, &comments).expect("writes");
    out
}

// ---------------------------------------------------------------------------
// Comparing

fn bits(v: Option<f64>) -> Option<u64> {
    v.map(f64::to_bits)
}

/// Equal bit for bit; `Err` says where not.
fn same_session(a: &Session, b: &Session) -> Result<(), String> {
    if a.sensors() != b.sensors() {
        return Err(format!("sensors {:?} vs {:?}", a.sensors(), b.sensors()));
    }
    if a.len() != b.len() {
        return Err(format!("{} vs {} frames", a.len(), b.len()));
    }
    for i in 0..a.len() {
        let row = |s: &Session| {
            (
                s.t(i).to_bits(),
                s.trial(i),
                s.label(i),
                bits(s.ref_pitch(i)),
                bits(s.ref_roll(i)),
            )
        };
        if row(a) != row(b) {
            return Err(format!("frame {i}: {:?} vs {:?}", row(a), row(b)));
        }
        for (k, (x, y)) in a
            .frame_readings(i)
            .iter()
            .zip(b.frame_readings(i))
            .enumerate()
        {
            let xb: Vec<u64> = x.iter().map(|v| v.to_bits()).collect();
            let yb: Vec<u64> = y.iter().map(|v| v.to_bits()).collect();
            if xb != yb {
                return Err(format!("frame {i} sensor {k}: {x:?} vs {y:?}"));
            }
        }
    }
    Ok(())
}

fn same_markers(a: &[MarkerFrame], b: &[MarkerFrame]) -> Result<(), String> {
    if a.len() != b.len() {
        return Err(format!("{} vs {} marker frames", a.len(), b.len()));
    }
    let v = |x: &Vector3<f64>| x.iter().map(|c| c.to_bits()).collect::<Vec<_>>();
    let o = |x: &Option<Vector3<f64>>| x.as_ref().map(v);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        if (v(&x.c7), v(&x.sacr), o(&x.lasi), o(&x.rasi))
            != (v(&y.c7), v(&y.sacr), o(&y.lasi), o(&y.rasi))
        {
            return Err(format!("marker frame {i}: {x:?} vs {y:?}"));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// What the reader may answer to any input

/// Physical lines as the reader counts them: every `\n` ends one, and text
/// after the last `\n` is one more.
fn line_count(bytes: &[u8]) -> usize {
    let newlines = bytes.iter().filter(|&&b| b == b'\n').count();
    newlines + usize::from(!bytes.is_empty() && bytes.last() != Some(&b'\n'))
}

/// The bytes of physical line `n` (1-based).
fn line_bytes(bytes: &[u8], n: usize) -> &[u8] {
    bytes.split(|&b| b == b'\n').nth(n - 1).unwrap_or(&[])
}

/// Characters that must not reach a terminal from a file: controls (C0,
/// DEL, C1: escape sequences, carriage returns), line and paragraph
/// separators, and bidirectional overrides.
fn unprintable(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{2028}' | '\u{2029}' | '\u{200e}' | '\u{200f}')
        || ('\u{202a}'..='\u{202e}').contains(&c)
        || ('\u{2066}'..='\u{2069}').contains(&c)
}

fn check_error(bytes: &[u8], e: &CsvError) -> Result<(), String> {
    let lines = line_count(bytes).max(1);
    if e.line < 1 || e.line > lines {
        return Err(format!("line {} outside 1..={lines}: {e}", e.line));
    }
    if let Some(c) = e.column {
        let line = line_bytes(bytes, e.line);
        let cells = line.iter().filter(|&&b| b == b',').count() + 1;
        if c < 1 || c > cells {
            return Err(format!("column {c} outside 1..={cells}: {e}"));
        }
    }
    if e.message.is_empty() {
        return Err(format!("empty message: {e:?}"));
    }
    let text = e.to_string();
    if text.chars().any(unprintable) {
        return Err(format!("control characters in the message: {text:?}"));
    }
    Ok(())
}

/// What was read must be a session the writer can write, and that reads back
/// the same.
fn check_accepted(f: &SessionFile) -> Result<(), String> {
    let s = &f.session;
    if s.is_empty() || s.sensors().is_empty() {
        return Err("an empty session was accepted".into());
    }
    for i in 0..s.len() {
        if !s.t(i).is_finite() || (i > 0 && s.t(i) < s.t(i - 1)) {
            return Err(format!("frame {i}: bad t {}", s.t(i)));
        }
        for r in s.frame_readings(i) {
            let nan = r.iter().filter(|c| c.is_nan()).count();
            if !(nan == 0 || nan == 3) || r.iter().any(|c| c.is_infinite()) {
                return Err(format!("frame {i}: bad reading {r:?}"));
            }
        }
    }
    let mut out = Vec::new();
    write_session_with_comments(&mut out, s, f.markers.as_deref(), &[])
        .map_err(|e| format!("the writer refuses what the reader accepted: {e}"))?;
    let back = read_session(out.as_slice())
        .map_err(|e| format!("the writer's output of an accepted file is rejected: {e}"))?;
    same_session(s, &back.session)?;
    match (&f.markers, &back.markers) {
        (Some(a), Some(b)) => same_markers(a, b),
        (None, None) => Ok(()),
        (a, b) => Err(format!("markers {a:?} came back as {b:?}")),
    }
}

/// Reads `bytes` and checks the outcome; a panic fails the property too.
fn check_any(bytes: &[u8]) -> Result<(), TestCaseError> {
    let outcome = match read_session(bytes) {
        Ok(f) => check_accepted(&f),
        Err(e) => check_error(bytes, &e),
    };
    outcome.map_err(|why| {
        TestCaseError::fail(format!(
            "{why}\ninput: {:?}",
            String::from_utf8_lossy(bytes)
        ))
    })
}

// ---------------------------------------------------------------------------
// Mutations

/// Text that tends to find edge cases in a number or a name cell.
fn nasty_text() -> impl Strategy<Value = String> {
    prop_oneof![
        prop::sample::select(vec![
            "",
            "NaN",
            "nan",
            "-NaN",
            "inf",
            "-inf",
            "+inf",
            "infinity",
            "Infinity",
            "1e309",
            "-1e309",
            "1e-400",
            "1e308",
            "4294967295",
            "4294967296",
            "-1",
            "-0",
            "+0",
            "0x10",
            "1_000",
            "1,5",
            ".",
            "-",
            "+",
            "e5",
            "1e",
            "1.2.3",
            " 1",
            "1 ",
            "\t",
            "\"",
            "\"\"",
            "\"1\"",
            "\"a,b\"",
            "\"unterminated",
            "x\"y",
            "#",
            "# not a comment",
            ",",
            ",,",
            "\r",
            "\r\n",
            "\n",
            "\u{feff}",
            "\u{0}",
            "\u{1b}[31m",
            "\u{7f}",
            "\u{85}",
            "\u{2028}",
            "é",
            "😀",
            "𝟙",
            "t",
            "trial",
            "label",
            "ref_pitch",
            "ref_roll",
            "s1_x",
            "s1_y",
            "s1_z",
            "C7_x",
            "SACR_y",
            "LASI_z",
            "RASI_x",
            "_x",
            "s1_w",
            "s 1_x",
            "upright",
            "flexion",
            "Upright",
            "left ",
            "99999999999999999999999999999999",
            "1e99999999999999999999",
            "0.000000000000000000000000000000000000001",
        ])
        .prop_map(str::to_string),
        "[0-9eE.+-]{1,30}",
        any::<String>(),
        "\\PC{0,12}",
    ]
}

fn nasty_bytes() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        nasty_text().prop_map(String::into_bytes),
        prop::collection::vec(any::<u8>(), 1..8),
        Just(b"\xEF\xBB\xBF".to_vec()),
        Just(b"\xff\xfe".to_vec()),
        Just(vec![0xC3]),
    ]
}

#[derive(Clone, Debug)]
enum Mutation {
    FlipBit(Index, u8),
    SetByte(Index, u8),
    Truncate(Index),
    InsertBytes(Index, Vec<u8>),
    DeleteBytes(Index, usize),
    InsertLine(Index, Vec<u8>),
    DeleteLine(Index),
    DuplicateLine(Index),
    SwapLines(Index, Index),
    InsertField(Index, Index, Vec<u8>),
    DeleteField(Index, Index),
    ReplaceField(Index, Index, Vec<u8>),
    Crlf,
    Bom,
    BlankLines(Index, usize),
    HugeNumber(Index, Index, usize),
    /// Removes one column from every line.
    DropColumn(Index),
    /// Exchanges two columns on every line (column order is free).
    SwapColumns(Index, Index),
    /// Removes `ref_pitch` and `ref_roll` from every line, so that the
    /// references come from the markers if there are any.
    DropReferenceColumns,
}

fn mutation() -> impl Strategy<Value = Mutation> {
    use Mutation::*;
    let i = any::<Index>;
    prop_oneof![
        3 => (i(), 0u8..8).prop_map(|(p, b)| FlipBit(p, b)),
        2 => (i(), any::<u8>()).prop_map(|(p, b)| SetByte(p, b)),
        1 => i().prop_map(Truncate),
        2 => (i(), nasty_bytes()).prop_map(|(p, b)| InsertBytes(p, b)),
        2 => (i(), 1usize..6).prop_map(|(p, n)| DeleteBytes(p, n)),
        2 => (i(), nasty_bytes()).prop_map(|(p, b)| InsertLine(p, b)),
        2 => i().prop_map(DeleteLine),
        1 => i().prop_map(DuplicateLine),
        1 => (i(), i()).prop_map(|(a, b)| SwapLines(a, b)),
        2 => (i(), i(), nasty_bytes()).prop_map(|(l, f, b)| InsertField(l, f, b)),
        2 => (i(), i()).prop_map(|(l, f)| DeleteField(l, f)),
        4 => (i(), i(), nasty_bytes()).prop_map(|(l, f, b)| ReplaceField(l, f, b)),
        1 => Just(Crlf),
        1 => Just(Bom),
        1 => (i(), 1usize..4).prop_map(|(p, n)| BlankLines(p, n)),
        1 => (i(), i(), 300usize..5000).prop_map(|(l, f, n)| HugeNumber(l, f, n)),
        1 => i().prop_map(DropColumn),
        2 => (i(), i()).prop_map(|(a, b)| SwapColumns(a, b)),
        2 => Just(DropReferenceColumns),
    ]
}

fn split_lines(bytes: &[u8]) -> Vec<Vec<u8>> {
    bytes.split(|&b| b == b'\n').map(<[u8]>::to_vec).collect()
}

fn join_lines(lines: &[Vec<u8>]) -> Vec<u8> {
    lines.join(&b'\n')
}

/// Applies `f` to the fields of every line.
fn on_columns(bytes: &mut Vec<u8>, mut f: impl FnMut(&mut Vec<Vec<u8>>)) {
    let mut lines = split_lines(bytes);
    for line in &mut lines {
        let mut fields: Vec<Vec<u8>> = line.split(|&b| b == b',').map(<[u8]>::to_vec).collect();
        f(&mut fields);
        *line = fields.join(&b',');
    }
    *bytes = join_lines(&lines);
}

/// The 0-based index of the header cell `name` (the first line that is
/// neither blank nor a comment is the header).
fn header_column(bytes: &[u8], name: &[u8]) -> Option<usize> {
    let header = bytes
        .split(|&b| b == b'\n')
        .find(|l| !l.is_empty() && l[0] != b'#')?;
    header.split(|&b| b == b',').position(|c| c == name)
}

/// Applies `f` to the fields of one line.
fn on_fields(bytes: &mut Vec<u8>, line: Index, f: impl FnOnce(&mut Vec<Vec<u8>>)) {
    let mut lines = split_lines(bytes);
    let l = line.index(lines.len());
    let mut fields: Vec<Vec<u8>> = lines[l].split(|&b| b == b',').map(<[u8]>::to_vec).collect();
    f(&mut fields);
    lines[l] = fields.join(&b',');
    *bytes = join_lines(&lines);
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    use Mutation::*;
    let len = bytes.len();
    match m {
        FlipBit(p, b) if len > 0 => bytes[p.index(len)] ^= 1 << b,
        SetByte(p, b) if len > 0 => bytes[p.index(len)] = *b,
        Truncate(p) => bytes.truncate(p.index(len + 1)),
        InsertBytes(p, b) => {
            let at = p.index(len + 1);
            bytes.splice(at..at, b.iter().copied());
        }
        DeleteBytes(p, n) if len > 0 => {
            let at = p.index(len);
            bytes.drain(at..(at + n).min(len));
        }
        InsertLine(p, b) => {
            let mut lines = split_lines(bytes);
            let at = p.index(lines.len() + 1);
            lines.insert(at, b.clone());
            *bytes = join_lines(&lines);
        }
        DeleteLine(p) => {
            let mut lines = split_lines(bytes);
            lines.remove(p.index(lines.len()));
            *bytes = join_lines(&lines);
        }
        DuplicateLine(p) => {
            let mut lines = split_lines(bytes);
            let at = p.index(lines.len());
            lines.insert(at, lines[at].clone());
            *bytes = join_lines(&lines);
        }
        SwapLines(a, b) => {
            let mut lines = split_lines(bytes);
            let n = lines.len();
            lines.swap(a.index(n), b.index(n));
            *bytes = join_lines(&lines);
        }
        InsertField(l, f, b) => on_fields(bytes, *l, |fields| {
            let at = f.index(fields.len() + 1);
            fields.insert(at, b.clone());
        }),
        DeleteField(l, f) => on_fields(bytes, *l, |fields| {
            if fields.len() > 1 {
                fields.remove(f.index(fields.len()));
            }
        }),
        ReplaceField(l, f, b) => on_fields(bytes, *l, |fields| {
            let at = f.index(fields.len());
            fields[at] = b.clone();
        }),
        HugeNumber(l, f, n) => on_fields(bytes, *l, |fields| {
            let at = f.index(fields.len());
            let mut digits = b"1".to_vec();
            digits.resize(*n, b'9');
            fields[at] = digits;
        }),
        DropColumn(c) => {
            let width = split_lines(bytes)
                .iter()
                .map(|l| l.iter().filter(|&&b| b == b',').count() + 1)
                .max()
                .unwrap_or(1);
            let c = c.index(width);
            on_columns(bytes, |fields| {
                if c < fields.len() && fields.len() > 1 {
                    fields.remove(c);
                }
            });
        }
        SwapColumns(a, b) => {
            let width = split_lines(bytes)
                .iter()
                .map(|l| l.iter().filter(|&&b| b == b',').count() + 1)
                .min()
                .unwrap_or(1);
            let (a, b) = (a.index(width), b.index(width));
            on_columns(bytes, |fields| fields.swap(a, b));
        }
        DropReferenceColumns => {
            for name in [&b"ref_roll"[..], b"ref_pitch"] {
                if let Some(c) = header_column(bytes, name) {
                    on_columns(bytes, |fields| {
                        if c < fields.len() {
                            fields.remove(c);
                        }
                    });
                }
            }
        }
        Crlf => {
            let mut out = Vec::with_capacity(len + len / 8);
            for &b in bytes.iter() {
                if b == b'\n' {
                    out.push(b'\r');
                }
                out.push(b);
            }
            *bytes = out;
        }
        Bom => {
            bytes.splice(0..0, *b"\xEF\xBB\xBF");
        }
        BlankLines(p, n) => {
            let mut lines = split_lines(bytes);
            let at = p.index(lines.len() + 1);
            for _ in 0..*n {
                lines.insert(at, Vec::new());
            }
            *bytes = join_lines(&lines);
        }
        // Byte mutations of an empty input.
        FlipBit(..) | SetByte(..) | DeleteBytes(..) => {}
    }
}

// ---------------------------------------------------------------------------
// The properties

proptest! {
    #![proptest_config(cases(3000))]

    #[test]
    fn mutated_files_never_panic(
        (session, markers) in session(12),
        comments in prop::collection::vec(comment(), 0..2),
        mutations in prop::collection::vec(mutation(), 1..5),
    ) {
        let mut bytes = write(&session, markers.as_deref(), &comments);
        for m in &mutations {
            apply(&mut bytes, m);
        }
        check_any(&bytes)?;
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        check_any(&bytes)?;
    }
}

proptest! {
    #![proptest_config(cases(1000))]

    #[test]
    fn round_trip_is_bit_identical(
        (session, markers) in session(40),
        comments in prop::collection::vec(comment(), 0..3),
        crlf in any::<bool>(),
        bom in any::<bool>(),
        blank_every in prop::option::of(1usize..5),
    ) {
        let plain = write(&session, markers.as_deref(), &comments);
        let back = read_session(plain.as_slice())
            .map_err(|e| TestCaseError::fail(format!("{e}\n{}", String::from_utf8_lossy(&plain))))?;
        same_session(&session, &back.session).map_err(TestCaseError::fail)?;
        prop_assert_eq!(&back.comments, &comments);
        match (&markers, &back.markers) {
            (Some(a), Some(b)) => same_markers(a, b).map_err(TestCaseError::fail)?,
            (None, None) => {}
            (a, b) => prop_assert!(false, "markers {:?} came back as {:?}", a, b),
        }
        // Written again: the same bytes.
        prop_assert_eq!(&write(&back.session, back.markers.as_deref(), &comments), &plain);

        // The same file as a spreadsheet or another OS might save it.
        let mut lines = split_lines(&plain);
        if let Some(k) = blank_every {
            let mut spaced = Vec::new();
            for (i, l) in lines.into_iter().enumerate() {
                if i > 0 && i % k == 0 {
                    spaced.push(Vec::new());
                    spaced.push(b"# between rows".to_vec());
                }
                spaced.push(l);
            }
            lines = spaced;
        }
        let mut varied = join_lines(&lines);
        if crlf {
            apply(&mut varied, &Mutation::Crlf);
        }
        if bom {
            apply(&mut varied, &Mutation::Bom);
        }
        let again = read_session(varied.as_slice())
            .map_err(|e| TestCaseError::fail(format!("{e}\n{}", String::from_utf8_lossy(&varied))))?;
        same_session(&session, &again.session).map_err(TestCaseError::fail)?;
    }
}

// ---------------------------------------------------------------------------
// Regressions found by the properties above

fn rejects(text: &[u8]) -> CsvError {
    let e = read_session(text).expect_err("rejected");
    check_error(text, &e).unwrap_or_else(|why| panic!("{why}"));
    e
}

/// Found by `arbitrary_bytes_never_panic`: a header cell's raw text was
/// printed as the column name, control characters and all (C1 controls
/// here; an ANSI escape sequence or a bare CR would reach the terminal).
#[test]
fn control_characters_in_a_column_name_are_escaped() {
    let e = rejects(&[0xC2, 0x80, 0, 0xC2, 0x80, 0]);
    assert_eq!((e.line, e.column), (1, Some(1)));
    assert!(
        e.to_string()
            .starts_with(r#"line 1, column 1 ("\u{80}\0\u{80}\0"): "#),
        "{e}"
    );

    let e = rejects(b"t,trial,label,s1_x,s1_y,s1_z,\x1b[2Jgone\rx\n0,0,,1,2,3,4\n");
    assert_eq!((e.line, e.column), (1, Some(7)));
    assert!(e.to_string().contains(r#"("\u{1b}[2Jgone\rx")"#), "{e}");
    // Ordinary names print as they are.
    let e = rejects(b"t,trial,label,s1_x,s1_y,s1_z,\xc3\xa9\n0,0,,1,2,3,4\n");
    assert!(
        e.to_string().starts_with("line 1, column 7 (\u{e9}): "),
        "{e}"
    );
}
