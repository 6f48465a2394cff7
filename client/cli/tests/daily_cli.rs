//! What misled a new user (issue 12), each checked through the binary
//! against a real server: what `fuse` scored, train vs test in
//! `calibrations list`, and the refusals before anything is queued or sent.

mod common;

use std::path::Path;
use std::time::{Duration, SystemTime};

use common::{TestServer, assert_bit_identical, create_recipient, on_a_terminal, s};
use trunkcal::csv::read_session_path;

/// `src` without its reference and marker columns (a mocap export gone wrong).
fn without_references(src: &Path, dst: &Path) {
    let text = std::fs::read_to_string(src).unwrap();
    let mut keep: Vec<bool> = Vec::new();
    let mut out = String::new();
    for line in text.lines() {
        if line.starts_with('#') {
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let cells: Vec<&str> = line.split(',').collect();
        if keep.is_empty() {
            keep = cells
                .iter()
                .map(|c| {
                    !c.starts_with("ref_")
                        && !["C7", "SACR", "LASI", "RASI"]
                            .iter()
                            .any(|m| c.starts_with(&format!("{m}_")))
                })
                .collect();
        }
        let kept: Vec<&str> = cells
            .iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(c, _)| *c)
            .collect();
        out.push_str(&kept.join(","));
        out.push('\n');
    }
    std::fs::write(dst, out).unwrap();
}

#[test]
fn what_was_scored_and_what_is_refused_before_queueing() {
    let srv = TestServer::start();
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    srv.ok(&["local", "simulate", "--seed", "4", "--out", s(&sim)]);
    let mocap = sim.join("mocap.csv");
    let gonio = sim.join("goniometer.csv");
    let r = srv
        .ok(&[
            "recipients", "create", "--code", "SCI-007", "--name", "R 7", "--sensors",
            "s1:right-chest,s2:left-chest,s3:right-front-abdomen,s4:left-front-abdomen,s5:right-back-abdomen,s6:left-back-abdomen",
        ])
        .trim()
        .to_string();

    // Uploads refused from the file alone, before anything is sent.
    assert_eq!(
        srv.err_line(&[
            "sessions",
            "upload",
            s(&gonio),
            "--recipient",
            "SCI-007",
            "--kind",
            "mocap"
        ]),
        format!(
            "error: {}: line 2: `# kind: goniometer` contradicts --kind mocap; give --kind goniometer or fix the comment",
            gonio.display()
        )
    );
    let bare = dir.path().join("bare.csv");
    without_references(&mocap, &bare);
    assert_eq!(
        srv.err_line(&[
            "sessions",
            "upload",
            s(&bare),
            "--recipient",
            "SCI-007",
            "--kind",
            "mocap"
        ]),
        format!(
            "error: {}: --kind mocap but no row has a reference (ref_pitch/ref_roll, or C7 and SACR markers); a recording without references is --kind wear",
            bare.display()
        )
    );
    // A recording time in the future: the server's clock decides, and the
    // seconds ahead are the only part of the line that varies.
    let ahead = SystemTime::now() + Duration::from_secs(86_400);
    let e = srv.err_line(&[
        "sessions",
        "upload",
        s(&mocap),
        "--recipient",
        "SCI-007",
        "--kind",
        "mocap",
        "--recorded-at",
        &humantime::format_rfc3339_seconds(ahead).to_string(),
    ]);
    let (head, tail) = e
        .split_once(" s in the future; ")
        .unwrap_or_else(|| panic!("{e}"));
    let secs: u64 = head
        .strip_prefix("error: invalid_argument: header.recorded_at: ")
        .unwrap_or_else(|| panic!("{e}"))
        .parse()
        .unwrap_or_else(|_| panic!("{e}"));
    assert!((86_300..=86_400).contains(&secs), "{e}");
    assert_eq!(
        tail,
        "a recording time may be at most 300 s ahead of the server's clock \
         (max_recording_skew_seconds)"
    );
    assert!(
        srv.ok(&["sessions", "list", "--recipient", &r])
            .lines()
            .count()
            <= 2
    );

    // By the recipient's code.
    let m = srv
        .ok(&[
            "sessions",
            "upload",
            s(&mocap),
            "--recipient",
            "SCI-007",
            "--kind",
            "mocap",
        ])
        .trim()
        .to_string();
    let g = srv
        .ok(&[
            "sessions",
            "upload",
            s(&gonio),
            "--recipient",
            "SCI-007",
            "--kind",
            "goniometer",
        ])
        .trim()
        .to_string();

    // Refused before a job is queued, naming the field.
    let calibrate = |rest: &[&str]| {
        let mut args = vec!["calibrate", "--recipient", r.as_str()];
        args.extend_from_slice(rest);
        srv.err_line(&args)
    };
    for (rest, refusal) in [
        (
            &[
                "--train",
                m.as_str(),
                "--trials",
                "0-4",
                "--test",
                m.as_str(),
                "--test-trials",
                "5-12",
                "--method",
                "mocap",
            ][..],
            "spec.test_trials: trials 10-12 not in the session, whose trials are 0-9",
        ),
        (
            &[
                "--train",
                m.as_str(),
                "--trials",
                "0-4,12",
                "--method",
                "mocap",
            ],
            "spec.training_trials: trial 12 not in the session, whose trials are 0-9",
        ),
        (
            &["--train", m.as_str(), "--method", "goniometer"],
            "spec.method: the goniometer method does not fit spec.training_session, a mocap \
             session: use the mocap method",
        ),
        (
            &["--train", g.as_str(), "--method", "mocap"],
            "spec.method: the mocap method does not fit spec.training_session, a goniometer \
             session: use the goniometer method",
        ),
    ] {
        assert_eq!(
            calibrate(rest),
            format!("error: invalid_argument: {refusal}"),
            "{rest:?}"
        );
    }
    // What a goniometer fit leans on (--lean-on), refused before queueing.
    let gonio_on = |v: &str| calibrate(&["--train", &g, "--method", "goniometer", "--lean-on", v]);
    assert_eq!(
        gonio_on("abc"),
        "error: --lean-on: expected a calibration VERSION (e.g. 3) or `none`, got \"abc\""
    );
    assert_eq!(
        gonio_on("7"),
        format!("error: not_found: spec.lean_on_calibration: {r}/calibrations/7 not found")
    );
    assert_eq!(
        calibrate(&["--train", &m, "--method", "mocap", "--lean-on", "1"]),
        "error: invalid_argument: spec.lean_on_calibration: only a goniometer fit leans on an \
         earlier calibration: a motion-capture session shows the soft-tissue gain and lag itself"
    );
    // Codes are accepted wherever a recipient is, and shown in tables.
    let jobs = srv.ok(&["jobs", "list", "--recipient", "SCI-007"]);
    assert_eq!(jobs.lines().count(), 2, "no job was queued: {jobs}");
    assert!(
        srv.ok(&["sessions", "list", "--recipient", "SCI-007"])
            .contains(&g),
        "sessions list by code"
    );
    assert!(
        srv.ok(&["recipients", "list"])
            .contains("s1 right-chest, s2 left-chest"),
        "body sites in the table"
    );

    // Train and test errors in their own columns.
    srv.ok(&[
        "calibrate",
        "--recipient",
        &r,
        "--train",
        &m,
        "--trials",
        "0-4",
        "--test",
        &m,
        "--test-trials",
        "5-9",
        "--method",
        "mocap",
        "--wait",
    ]);
    srv.ok(&[
        "calibrate",
        "--recipient",
        "SCI-007",
        "--train",
        &g,
        "--method",
        "goniometer",
        "--lean-on",
        "1",
        "--wait",
    ]);
    // It says what it leaned on, in text and JSON.
    let shown = srv.ok(&["calibrations", "show", "2", "--recipient", "SCI-007"]);
    let line = shown
        .lines()
        .find(|l| l.starts_with("  leaned on "))
        .unwrap_or_else(|| panic!("{shown}"));
    assert!(line.starts_with("  leaned on v1 (named): s1 "), "{line}");
    let json: serde_json::Value = serde_json::from_str(&srv.ok(&[
        "--json",
        "calibrations",
        "show",
        "2",
        "--recipient",
        "SCI-007",
    ]))
    .unwrap();
    assert_eq!(json["own_prior"]["version"], 1, "{json}");
    assert_eq!(
        json["own_prior"]["sensors"].as_array().map(Vec::len),
        Some(6)
    );
    assert_eq!(json["spec"]["lean_on"], format!("{r}/calibrations/1"));
    assert_eq!(json["spec"]["leaned_on_version"], 1);
    let list = srv.ok(&["calibrations", "list", "--recipient", "SCI-007"]);
    let header = list.lines().next().unwrap();
    for col in [
        "train pitch RMSE°",
        "train roll RMSE°",
        "test pitch RMSE°",
        "test roll RMSE°",
    ] {
        assert!(header.contains(col), "{list}");
    }
    // The goniometer version has no test session: its test cells say so.
    let v2 = list.lines().find(|l| l.starts_with("2 ")).unwrap();
    assert_eq!(
        v2.split_whitespace().filter(|c| *c == "-").count(),
        2,
        "{list}"
    );
    assert!(
        list.contains("train: on the version's own training rows"),
        "{list}"
    );
    let jobs = srv.ok(&["jobs", "list", "--recipient", "SCI-007"]);
    assert_eq!(jobs.lines().count(), 4, "{jobs}");
    assert!(
        jobs.lines().skip(2).all(|l| l.contains(" SCI-007 ")),
        "the recipient's code in the table: {jobs}"
    );

    // Nothing active yet: the server's reason, and the CLI's commands.
    let fused = dir.path().join("fused.csv");
    assert_eq!(
        srv.err_line(&[
            "fuse",
            "--recipient",
            "SCI-007",
            "--input",
            s(&mocap),
            "--out",
            s(&fused)
        ]),
        format!(
            "error: failed_precondition: {r} has no active calibration: run `trunkcal calibrate \
             --recipient R … --wait`, then `trunkcal calibrations activate R/calibrations/N`"
        )
    );

    // fuse says what it scored.
    srv.ok(&["calibrations", "activate", &format!("{r}/calibrations/1")]);
    let all = srv.ok(&[
        "fuse",
        "--recipient",
        "SCI-007",
        "--input",
        s(&mocap),
        "--out",
        s(&fused),
    ]);
    assert!(
        all.contains("scored on all trials (0-9), training trials included:"),
        "{all}"
    );
    let test = srv.ok(&[
        "fuse",
        "--recipient",
        "SCI-007",
        "--input",
        s(&mocap),
        "--trials",
        "5-9",
        "--out",
        s(&fused),
    ]);
    assert!(test.contains("scored on trials 5-9:"), "{test}");
    // The number of rows scored is the table's last column.
    let rows = |out: &str| -> String {
        out.lines()
            .find(|l| l.starts_with("vs reference"))
            .and_then(|l| l.split_whitespace().last())
            .unwrap()
            .to_string()
    };
    assert_ne!(rows(&all), rows(&test), "fewer rows scored:\n{all}\n{test}");

    // The figures, by code: the legend scores each fusion on what is drawn.
    let figs = dir.path().join("figs");
    let m_id = m.rsplit('/').next().unwrap();
    srv.ok(&[
        "plot",
        "--session",
        m_id,
        "--recipient",
        "SCI-007",
        "--out",
        s(&figs),
    ]);
    let pitch = std::fs::read_to_string(figs.join("pitch.svg")).unwrap();
    assert!(pitch.contains("SCI-007: s1 right-chest"), "subtitle");
    // Without --trials: the active version's test trials, said so.
    assert!(
        pitch.contains("trials 5-9 (test trials), calibration v1"),
        "the plotted trials in the subtitle"
    );
    let plotted = srv.json(&["plot", "--session", &m, "--out", s(&figs)]);
    assert_eq!(plotted["trials"], "5-9");
    let plotted = srv.json(&[
        "plot",
        "--session",
        &m,
        "--trials",
        "all",
        "--out",
        s(&figs),
    ]);
    assert_eq!(plotted["trials"], "0-9");
    assert!(
        pitch.contains("RMSE ") && pitch.contains(", r 0."),
        "metrics"
    );
    let weights = std::fs::read_to_string(figs.join("weights.svg")).unwrap();
    assert!(weights.contains("simplex weights"), "weights panel");
    assert!(
        weights.contains("gain model β: free in sign and sum"),
        "the gain coefficients in their own panel"
    );
    // The Fuse streams above were wear evidence too: the drift figure
    // plots what the monitor tested, by code.
    srv.ok(&["plot", "drift", "--recipient", "SCI-007", "--out", s(&figs)]);
    let drift = std::fs::read_to_string(figs.join("drift.svg")).unwrap();
    assert!(drift.contains("rotation since the baseline (°)"), "y axis");
    assert!(drift.contains("SCI-007: s1 right-chest"), "subtitle");
    assert!(drift.contains("threshold"), "threshold in the legend");
    assert_eq!(
        srv.err_line(&[
            "fuse",
            "--recipient",
            "SCI-007",
            "--input",
            s(&mocap),
            "--trials",
            "9-11",
            "--out",
            s(&fused)
        ]),
        format!(
            "error: --trials: 10-11 not in {}, whose trials are 0-9",
            mocap.display()
        )
    );

    // companion shows its live status on a terminal (and nothing on a
    // pipe), and what it recorded is plotted as posture.
    let companion = [
        "--server",
        &srv.url,
        "companion",
        "--recipient",
        "SCI-007",
        "--seed",
        "4",
        "--duration",
        "1s",
    ];
    let tty = on_a_terminal(&companion);
    assert!(
        tty.contains("sensors 6/6") && tty.contains("latency"),
        "the live status line on a terminal: {tty:?}"
    );
    let recorded = SystemTime::now();
    let piped = srv
        .cmd()
        .args(&companion[2..])
        .args(["--record", "--json"])
        .output()
        .unwrap();
    assert!(piped.status.success(), "{piped:?}");
    assert!(
        piped.stderr.is_empty(),
        "nothing drawn on a pipe: {piped:?}"
    );
    let c: serde_json::Value = serde_json::from_slice(&piped.stdout).unwrap();
    let wear = c["recorded_session"].as_str().unwrap();
    let posture = srv.json(&["plot", "--session", wear, "--out", s(&figs)]);
    assert_eq!(posture["trials"], "all (no references: posture)");
    let svg = std::fs::read_to_string(figs.join("posture.svg")).unwrap();
    assert!(svg.contains("SCI-007: s1 right-chest"), "subtitle");
    assert!(svg.contains("sensors used"), "the sensors panel");
    let day = |t: SystemTime| humantime::format_rfc3339_seconds(t).to_string()[..10].to_string();
    assert!(
        [day(recorded), day(SystemTime::now())]
            .iter()
            .any(|d| svg.contains(&format!("recorded {d} ")))
            && svg.contains(" UTC, calibration v1"),
        "when it was recorded, not the session's ID"
    );
}

/// What `sessions export` promises (its --help and the README): frames come
/// back bit for bit, and a re-upload of the export is the same session; an
/// uploaded file's comments and marker columns are not kept.
#[test]
fn export_round_trips_the_frames_and_says_what_it_drops() {
    let srv = TestServer::start();
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    srv.ok(&["local", "simulate", "--seed", "6", "--out", s(&sim)]);
    let original = sim.join("mocap.csv");
    let text = std::fs::read_to_string(&original).unwrap();
    assert!(text.starts_with("# "), "the simulator writes comments");
    assert!(text.contains(",C7_x,"), "… and marker columns");
    let r = create_recipient(&srv, "EXP-1");
    let upload = |file: &Path| {
        srv.ok(&[
            "sessions",
            "upload",
            s(file),
            "--recipient",
            &r,
            "--kind",
            "mocap",
        ])
        .trim()
        .to_string()
    };
    let first = upload(&original);
    let back = dir.path().join("back.csv");
    srv.ok(&["sessions", "export", &first, "--out", s(&back)]);
    // A large upload and export (44k frames) show a bar on a terminal.
    let tty = on_a_terminal(&[
        "--server",
        &srv.url,
        "sessions",
        "upload",
        s(&original),
        "--recipient",
        &r,
        "--kind",
        "mocap",
    ]);
    assert!(tty.contains("uploading ["), "{tty:?}");
    let tty = on_a_terminal(&[
        "--server",
        &srv.url,
        "sessions",
        "export",
        &first,
        "--out",
        s(&dir.path().join("tty.csv")),
    ]);
    assert!(tty.contains("exporting ["), "{tty:?}");
    let exported = std::fs::read_to_string(&back).unwrap();
    assert!(!exported.contains('#'), "no comment lines");
    let header = exported.lines().next().unwrap();
    assert_eq!(
        header,
        "t,trial,label,ref_pitch,ref_roll,s1_x,s1_y,s1_z,s2_x,s2_y,s2_z,s3_x,s3_y,s3_z,\
         s4_x,s4_y,s4_z,s5_x,s5_y,s5_z,s6_x,s6_y,s6_z",
        "no marker columns"
    );
    let frames = |file: &Path| read_session_path(file).unwrap().session;
    assert_bit_identical(&frames(&back), &frames(&original));
    // The export uploaded again exports to the same bytes.
    let second = upload(&back);
    let again = dir.path().join("again.csv");
    srv.ok(&["sessions", "export", &second, "--out", s(&again)]);
    assert_eq!(std::fs::read_to_string(&again).unwrap(), exported);
    // The help says exactly that.
    let help = srv.ok(&["sessions", "export", "--help"]);
    assert!(
        help.contains(
            "What round-trips, bit for bit: sensor names and order, every frame's t, trial, \
             label, ref_pitch/ref_roll and readings (a dropout stays empty). Not stored, so \
             not written: the uploaded file's comment lines and its C7/SACR/LASI/RASI marker \
             columns"
        ),
        "{help}"
    );
}
