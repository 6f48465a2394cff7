//! The reader and the writer on hand-made files, and the round trip on
//! random sessions.

use std::io;
use std::time::Instant;

use nalgebra::Vector3;
use proptest::prelude::*;
use trunkcal_engine::reference::reference_from_markers;
use trunkcal_engine::session::{MarkerFrame, Posture, RawFrame, Session};
use trunkcal_engine::units::TrunkAngles;

use super::header::MARKERS;
use super::*;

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
    let f =
        read("t,trial,label,ref_pitch,ref_roll,s1_x,s1_y,s1_z\n0,3,flexion,30,,0.5,-0.1,0.86\n")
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
    let f =
        read("\u{feff}\"t\",trial,\"label\",s1_x,s1_y,s1_z\r\n\"0.5\",0,\"upright\",0,\"0\",1\r\n")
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
