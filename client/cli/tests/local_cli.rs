//! `trunkcal local …` driven as a user would: the real binary on real files.

mod common;

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use common::s;
use serde_json::Value;

fn trunkcal() -> Command {
    Command::cargo_bin("trunkcal").expect("binary builds")
}

fn run_ok(args: &[&str]) -> String {
    let out = trunkcal().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "trunkcal {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn run_err(args: &[&str]) -> String {
    let out = trunkcal().args(args).output().unwrap();
    assert!(!out.status.success(), "trunkcal {args:?} should fail");
    String::from_utf8(out.stderr).unwrap()
}

#[test]
fn simulate_fit_evaluate_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    run_ok(&["local", "simulate", "--seed", "5", "--out", s(&sim)]);
    for f in ["mocap.csv", "goniometer.csv", "truth.json"] {
        assert!(sim.join(f).is_file(), "{f}");
    }
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(sim.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["sensors"].as_array().unwrap().len(), 6);

    let cal = dir.path().join("cal.json");
    let table = run_ok(&[
        "local",
        "fit",
        "--train",
        s(&sim.join("mocap.csv")),
        "--method",
        "mocap",
        "--out",
        s(&cal),
    ]);
    assert!(table.contains("trained on trials 0-4"), "{table}");
    // A selection the fit cannot use: said once, on one line.
    let e = run_err(&[
        "local",
        "fit",
        "--train",
        s(&sim.join("mocap.csv")),
        "--trials",
        "99",
        "--method",
        "mocap",
        "--out",
        s(&dir.path().join("never.json")),
    ]);
    assert_eq!(e, "error: trials: 99 not in the session (it has 0-9)\n");
    assert!(!dir.path().join("never.json").exists());
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(doc["format"], "trunkcal.calibration.v1");
    assert_eq!(doc["method"], "mocap");
    assert_eq!(doc["solver"]["name"], "exact");
    assert_eq!(doc["sensors"].as_array().unwrap().len(), 6);
    for k in ["weighted", "townsend", "gain"] {
        assert!(
            doc["fusions"]["cv_rmse_deg"][k]["pitch"].as_f64().unwrap() > 0.0,
            "{k}"
        );
    }

    // --json prints exactly one object with the documented shape.
    let out = run_ok(&[
        "local",
        "evaluate",
        "--calibration",
        s(&cal),
        "--test",
        s(&sim.join("mocap.csv")),
        "--json",
    ]);
    assert_eq!(out.trim().lines().count(), 1);
    let e: Value = serde_json::from_str(out.trim()).unwrap();
    let samples = e["samples"].as_u64().unwrap();
    assert!(samples > 20_000, "{samples}");
    let default = e["default_fusion"].as_str().unwrap();
    assert!(e["fusion"][default].is_object());
    for k in ["weighted", "townsend", "gain"] {
        for axis in ["pitch", "roll"] {
            let m = &e["fusion"][k][axis];
            assert!(m["rmse_deg"].as_f64().unwrap() < 10.0);
            assert!(m["r"].as_f64().unwrap() > 0.9);
        }
    }
    let sensors = e["sensors"].as_array().unwrap();
    assert_eq!(sensors.len(), 6);
    assert_eq!(sensors[0]["name"], "s1");
    assert!(sensors[0]["pitch"]["rmse_deg"].is_number());

    // The goniometer calibration on the clinical session, tested on mocap.
    let gcal = dir.path().join("gonio.json");
    fit_goniometer(&sim, &gcal, &["--hold-seconds", "2.5"]);
    let out = run_ok(&[
        "local",
        "evaluate",
        "--calibration",
        s(&gcal),
        "--test",
        s(&sim.join("mocap.csv")),
        "--trials",
        "5-9",
    ]);
    assert!(out.contains("fusion weighted"), "{out}");

    // Accelerometer offsets only when asked for (docs/accuracy.md §10).
    assert!(doc.get("bias").is_none() && doc["sensors"][0].get("bias_g").is_none());
    let bcal = dir.path().join("gonio-bias.json");
    let table = fit_goniometer(&sim, &bcal, &["--bias", "cv"]);
    let b: Value = serde_json::from_str(&std::fs::read_to_string(&bcal).unwrap()).unwrap();
    assert_eq!(b["bias"]["search"], "cross_validated");
    assert_eq!(b["bias"]["cv"].as_array().unwrap().len(), 5);
    let lambda = b["bias"]["lambda"]
        .as_f64()
        .expect("five holds pick a bias here");
    assert!(
        table.contains(&format!("accelerometer offsets: ridge weight {lambda}")),
        "{table}"
    );
    assert_eq!(b["sensors"][0]["bias_g"].as_array().unwrap().len(), 3);
    let e = run_err(&[
        "local",
        "fit",
        "--train",
        s(&sim.join("goniometer.csv")),
        "--method",
        "goniometer",
        "--bias=-1",
        "--out",
        s(&dir.path().join("never.json")),
    ]);
    assert!(
        e.contains("expected off, cv, joint or a ridge weight (a number ≥ 0), got \"-1\""),
        "{e}"
    );
    lean_on_the_mocap_calibration(&sim, &cal, &gcal);
}

/// `local fit --method goniometer` on `sim`'s goniometer session; returns
/// stdout.
fn fit_goniometer(sim: &Path, out: &Path, extra: &[&str]) -> String {
    let train = sim.join("goniometer.csv");
    let mut args = vec![
        "local",
        "fit",
        "--train",
        s(&train),
        "--method",
        "goniometer",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    run_ok(&args)
}

/// `local fit --lean-on`: the follow-up goniometer fit on the recipient's
/// own motion-capture document equals, bit for bit, the engine call the
/// server's worker makes (`jobs/run.rs`: `OwnPrior::from_calibration`, then
/// `calibrate_with`); each refusal names the flag and the file and writes
/// nothing.
fn lean_on_the_mocap_calibration(sim: &Path, mocap_cal: &Path, gonio_cal: &Path) {
    use trunkcal_engine::calibration::{
        Calibration, CalibrationOptions, Method, OwnPrior, calibrate,
    };
    let dir = mocap_cal.parent().unwrap();
    let leaned = dir.join("leaned.json");
    let text = fit_goniometer(sim, &leaned, &["--lean-on", s(mocap_cal)]);
    let line = format!("leaned on {}: s1 ", mocap_cal.display());
    assert!(text.contains(&line), "{text}");
    assert!(!text.contains("fitted alone"), "{text}");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&leaned).unwrap()).unwrap();
    let sensors = doc["own_prior"]["sensors"].as_array().unwrap();
    assert_eq!(sensors.len(), 6);
    for sensor in sensors {
        assert_eq!(sensor["leaned"], true, "{sensor}");
        let change = sensor["rotation_change_deg"].as_f64().unwrap();
        assert!(change < 3.0, "{sensor}");
    }

    // The engine call the server makes, on the same session and document.
    let session = trunkcal::csv::read_session_path(&sim.join("goniometer.csv"))
        .unwrap()
        .session;
    let earlier: Calibration =
        serde_json::from_str(&std::fs::read_to_string(mocap_cal).unwrap()).unwrap();
    let opts = CalibrationOptions {
        method: Method::Goniometer,
        own_prior: Some(OwnPrior::from_calibration(&earlier, session.sensors()).unwrap()),
        created_at: doc["created_at"].as_str().unwrap().to_string(),
        ..CalibrationOptions::default()
    };
    // `calibrate` is `calibrate_with` without progress or cancellation.
    let engine = calibrate(&session, &opts).unwrap();
    assert_eq!(serde_json::to_value(&engine).unwrap(), doc);
    // And it is not the fit without the prior.
    let plain: Value = serde_json::from_str(&std::fs::read_to_string(gonio_cal).unwrap()).unwrap();
    assert!(plain.get("own_prior").is_none());

    // --json: one object holding the document.
    let again = dir.join("again.json");
    let out = fit_goniometer(sim, &again, &["--lean-on", s(mocap_cal), "--json"]);
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["lean_on"], s(mocap_cal));
    assert_eq!(v["calibration"]["own_prior"], doc["own_prior"]);

    // Refusals: each names the flag and the file, and writes nothing.
    let mut renamed: Value =
        serde_json::from_str(&std::fs::read_to_string(mocap_cal).unwrap()).unwrap();
    for sensor in renamed["sensors"].as_array_mut().unwrap() {
        let name = format!("x{}", sensor["name"].as_str().unwrap());
        sensor["name"] = name.into();
    }
    let renamed_path = dir.join("renamed.json");
    std::fs::write(&renamed_path, renamed.to_string()).unwrap();
    let missing = dir.join("missing.json");
    let csv = sim.join("mocap.csv");
    let never = dir.join("never.json");
    for (prior, method, why) in [
        (&missing, "goniometer", "No such file"),
        (&csv, "goniometer", "not a calibration document"),
        (
            &renamed_path,
            "goniometer",
            "has none of this session's sensors",
        ),
        (
            &gonio_cal.to_path_buf(),
            "goniometer",
            "is a goniometer calibration",
        ),
        (
            &mocap_cal.to_path_buf(),
            "mocap",
            "only a goniometer fit leans on",
        ),
    ] {
        let e = run_err(&[
            "local",
            "fit",
            "--train",
            s(&sim.join(format!("{method}.csv"))),
            "--method",
            method,
            "--lean-on",
            s(prior),
            "--out",
            s(&never),
        ]);
        let head = format!("error: --lean-on {}: ", prior.display());
        assert!(e.starts_with(&head) && e.contains(why), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
        assert!(!never.exists(), "{e}");
    }
}

/// Two rounds of goniometer holds: ten holds in the CSV, and the fit
/// trains on each of them as its own cross-validation group.
#[test]
fn a_goniometer_session_with_two_rounds_of_holds_fits_on_all_ten() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    run_ok(&[
        "local",
        "simulate",
        "--seed",
        "4",
        "--goniometer-rounds",
        "2",
        "--out",
        s(&sim),
    ]);
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(sim.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["goniometer_holds"].as_array().unwrap().len(), 10);
    assert_eq!(truth["config"]["protocol"]["goniometer_rounds"], 2);
    let cal = dir.path().join("cal.json");
    fit_goniometer(&sim, &cal, &[]);
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(doc["fusions"]["cv_folds"], 10);
    // Ten holds × 2.5 s × 100 Hz.
    let rows = doc["training"]["rows"].as_u64().unwrap();
    assert!((2490..=2510).contains(&rows), "{rows}");
    assert_eq!(doc["fusions"]["default"], "weighted");
    let err = run_err(&[
        "local",
        "simulate",
        "--goniometer-rounds",
        "0",
        "--out",
        s(&dir.path().join("never")),
    ]);
    assert!(err.contains("--goniometer-rounds"), "{err}");
}

#[test]
fn malformed_files_name_the_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        "# a comment\nt,trial,label,ref_pitch,ref_roll,s1_x,s1_y,s1_z\n0,0,upright,0,0,0,0,1\n0.01,0,upright,0,0,0,abc,1\n",
    )
    .unwrap();
    let err = run_err(&[
        "local",
        "fit",
        "--train",
        s(&bad),
        "--method",
        "mocap",
        "--out",
        s(&dir.path().join("c.json")),
    ]);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.starts_with("error: "), "{err}");
    assert!(err.contains("line 4, column 7 (s1_y)"), "{err}");
    assert!(!dir.path().join("c.json").exists(), "nothing half-written");

    let err = run_err(&[
        "local",
        "fit",
        "--train",
        s(&dir.path().join("missing.csv")),
        "--method",
        "mocap",
        "--out",
        "x.json",
    ]);
    assert!(err.contains("missing.csv"), "{err}");

    // A trial list that does not parse.
    let err = run_err(&[
        "local",
        "evaluate",
        "--calibration",
        "x.json",
        "--test",
        s(&bad),
        "--trials",
        "9-5",
    ]);
    assert!(err.contains("--trials"), "{err}");
}

#[test]
fn replicate_prints_the_paper_tables() {
    let out = run_ok(&["local", "replicate", "--subjects", "1", "--starts", "3"]);
    assert!(out.contains("Table 2"), "{out}");
    assert!(out.contains("Table 3"), "{out}");
    assert!(out.contains("S1"), "{out}");
    assert!(
        out.contains("exact solver test RMSE <= paper solver"),
        "{out}"
    );
}

/// `local replicate --variant`: one subject of one variant, exact solver;
/// the table names the variant, both methods and the worst subject, and an
/// unknown variant is refused with the list of names.
#[test]
fn replicate_sweeps_a_tissue_variant() {
    let out = run_ok(&[
        "local",
        "replicate",
        "--variant",
        "hysteresis",
        "--subjects",
        "1",
    ]);
    assert!(out.contains("hysteresis"), "{out}");
    assert!(out.contains("mocap") && out.contains("goniometer"), "{out}");
    assert!(out.contains("worst subject"), "{out}");
    assert!(out.contains("seed 1:"), "{out}");
    // The follow-up column: on the goniometer row only.
    assert!(out.contains("follow-up/weighted"), "{out}");
    let row = |method: &str| {
        out.lines()
            .find(|l| l.contains("hysteresis") && l.contains(method))
            .unwrap_or_else(|| panic!("no {method} row: {out}"))
    };
    assert_eq!(row("goniometer").matches("seed 1:").count(), 2, "{out}");
    assert_eq!(row("mocap").matches("seed 1:").count(), 1, "{out}");
    let err = run_err(&["local", "replicate", "--variant", "jelly"]);
    assert!(
        err.contains("unknown variant") && err.contains("slow_creep"),
        "{err}"
    );
}

/// The public BROAD recordings (`../shared/real`, see its README): fit on the
/// first half of each file's trials, evaluate on the rest, unchanged.
#[test]
fn real_recordings_fit_and_evaluate() {
    let dir = std::env::var_os("TRUNKCAL_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/real"));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| {
            panic!(
                "real recordings expected in {} ({e}); set TRUNKCAL_REAL_DATA",
                dir.display()
            )
        })
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    files.sort();
    assert!(files.len() >= 3, "{files:?}");
    let tmp = tempfile::tempdir().unwrap();
    for f in &files {
        let cal = tmp.path().join("cal.json");
        let out = trunkcal()
            .args([
                "local",
                "fit",
                "--train",
                s(f),
                "--method",
                "mocap",
                "--out",
                s(&cal),
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}: {}",
            f.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        let doc: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
        let conditioning = doc["sensors"][0]["wahba"]["conditioning"].as_f64().unwrap();
        let name = f.file_name().unwrap().to_string_lossy();
        if name.starts_with("broad_10") {
            // Translation only: the rotation about gravity is undetermined, and we say so.
            assert!(conditioning < 0.01, "{name}: {conditioning}");
            assert!(stderr.contains("poorly determined"), "{name}: {stderr}");
            assert!(!doc["warnings"].as_array().unwrap().is_empty());
        } else {
            assert!(conditioning > 0.05, "{name}: {conditioning}");
            assert!(!stderr.contains("poorly determined"), "{name}: {stderr}");
        }
        let e: Value = serde_json::from_str(
            run_ok(&[
                "local",
                "evaluate",
                "--calibration",
                s(&cal),
                "--test",
                s(f),
                "--json",
            ])
            .trim(),
        )
        .unwrap();
        assert!(e["samples"].as_u64().unwrap() > 500, "{name}");
        let d = e["default_fusion"].as_str().unwrap();
        for axis in ["pitch", "roll"] {
            let rmse = e["fusion"][d][axis]["rmse_deg"].as_f64().unwrap();
            assert!(rmse < 3.0, "{name} {axis}: {rmse}");
        }
    }
}

/// The geodesic angle between two row-major rotations, degrees.
fn angle_between(a: &Value, b: &Value) -> f64 {
    let m = |v: &Value, i: usize, j: usize| v[i][j].as_f64().unwrap();
    // trace(Aᵀ B) = Σ a_ij b_ij
    let tr: f64 = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| m(a, i, j) * m(b, i, j))
        .sum();
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn long_term_simulation_writes_every_day_and_its_truth() {
    use trunkcal::csv::read_session_path;

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lt");
    let v: Value = serde_json::from_str(
        run_ok(&[
            "--json",
            "local",
            "simulate",
            "--long-term",
            "--days",
            "46",
            "--wear",
            "12s",
            "--seed",
            "3",
            "--out",
            s(&out),
        ])
        .trim(),
    )
    .unwrap();
    // Day 0 mocap, 46 wear days, the goniometer on day 30, the truth.
    let files = v["files"].as_array().unwrap();
    assert_eq!(files.len(), 1 + 46 + 1 + 1, "{v}");
    assert_eq!(v["migrating_sensors"], serde_json::json!(["s3", "s5"]));
    for f in [
        "initial_mocap.csv",
        "wear_day001.csv",
        "wear_day046.csv",
        "goniometer_day030.csv",
        "truth.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
        assert!(
            files.iter().any(|p| p.as_str().unwrap().ends_with(f)),
            "{f}"
        );
    }
    assert!(!out.join("wear_day047.csv").exists());
    assert!(!out.join("goniometer_day031.csv").exists());

    // Every file parses back with the Session CSV reader.
    let names: Vec<String> = (1..=6).map(|k| format!("s{k}")).collect();
    let initial = read_session_path(&out.join("initial_mocap.csv")).unwrap();
    assert_eq!(initial.session.sensors(), names.as_slice());
    assert!((0..initial.session.len()).all(|i| initial.session.ref_pitch(i).is_some()));
    assert_eq!(initial.session.trial(initial.session.len() - 1), 5);
    for day in [1, 45, 46] {
        let wear = read_session_path(&out.join(format!("wear_day{day:03}.csv"))).unwrap();
        let w = &wear.session;
        assert_eq!(w.sensors(), names.as_slice());
        assert!(w.len() >= 1200, "day {day}: {} frames", w.len());
        assert!((0..w.len()).all(|i| w.ref_pitch(i).is_none() && w.label(i).is_none()));
        assert!(
            wear.comments
                .iter()
                .any(|c| c.contains(&format!("day: {day}")))
        );
    }
    let gonio = read_session_path(&out.join("goniometer_day030.csv")).unwrap();
    assert!((0..gonio.session.len()).any(|i| gonio.session.ref_pitch(i).is_some()));

    // The truth: day 0 to 46 by sensor name; s5 jumps 12° on day 45, s3
    // turns 0.3°/day from day 20, the rest never move.
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("truth.json")).unwrap()).unwrap();
    let moving: Vec<&str> = truth["migrations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["sensor"].as_str().unwrap())
        .collect();
    assert_eq!(moving, ["s3", "s5"]);
    let days = truth["truth"].as_array().unwrap();
    assert_eq!(days.len(), 47);
    let sensor = |day: usize, name: &str| -> &Value {
        assert_eq!(days[day]["day"], day);
        days[day]["sensors"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap()
    };
    let migration = |day: usize, name: &str| sensor(day, name)["migration_deg"].as_f64().unwrap();
    assert_eq!(migration(44, "s5"), 0.0);
    assert!((migration(45, "s5") - 12.0).abs() < 1e-9);
    let jump = angle_between(&sensor(44, "s5")["rotation"], &sensor(45, "s5")["rotation"]);
    assert!((jump - 12.0).abs() < 1e-6, "s5 turned {jump}° on day 45");
    assert_eq!(migration(20, "s3"), 0.0);
    assert!((migration(30, "s3") - 3.0).abs() < 1e-9);
    for name in ["s1", "s2", "s4", "s6"] {
        assert!(days.iter().all(|d| {
            d["sensors"]
                .as_array()
                .unwrap()
                .iter()
                .all(|s| s["name"] != name || s["migration_deg"] == 0.0)
        }));
        let still = angle_between(&sensor(0, name)["rotation"], &sensor(46, name)["rotation"]);
        assert!(still < 1e-4, "{name} moved {still}°");
    }

    // The human form names each file as it is written.
    let text = run_ok(&[
        "local",
        "simulate",
        "--long-term",
        "--days",
        "1",
        "--wear",
        "10s",
        "--out",
        s(&dir.path().join("one")),
    ]);
    assert_eq!(text.lines().count(), 3, "{text}");
    assert!(text.lines().all(|l| l.starts_with("wrote ")), "{text}");
    // --days belongs to --long-term.
    let err = run_err(&["local", "simulate", "--days", "3", "--out", "x"]);
    assert!(err.contains("--long-term"), "{err}");
}

#[test]
fn local_help_offers_no_server_options_and_server_commands_group_them() {
    for args in [&["local", "--help"][..], &["local", "fit", "--help"]] {
        let help = run_ok(args);
        for flag in ["--server", "--token", "--ca", "--tls-domain", "--retries"] {
            assert!(!help.contains(flag), "{args:?} offers {flag}: {help}");
        }
        assert!(help.contains("--json"), "{help}");
    }
    let help = run_ok(&["jobs", "list", "--help"]);
    assert!(
        help.contains("Server options (every command but `local`):"),
        "{help}"
    );
    assert!(help.contains("--server"), "{help}");
    // Given anyway (e.g. from a shell alias), they change nothing locally.
    let dir = tempfile::tempdir().unwrap();
    run_ok(&[
        "--server",
        "http://127.0.0.1:1",
        "local",
        "simulate",
        "--out",
        s(dir.path()),
    ]);
}

/// The paper solver takes seconds per sensor: on a terminal a bar follows
/// it; on a pipe (scripts, this test's other runs) nothing is drawn.
#[test]
fn the_paper_solver_shows_its_progress_on_a_terminal_only() {
    let dir = tempfile::tempdir().unwrap();
    run_ok(&["local", "simulate", "--seed", "3", "--out", s(dir.path())]);
    let train = dir.path().join("mocap.csv");
    let out = dir.path().join("paper.json");
    let args = [
        "local",
        "fit",
        "--train",
        s(&train),
        "--method",
        "mocap",
        "--solver",
        "paper",
        "--starts",
        "3",
        "--out",
        s(&out),
    ];
    let tty = common::on_a_terminal(&args);
    assert!(
        tty.contains("fitting [") && tty.contains("% rotations"),
        "the bar and its stage: {tty:?}"
    );
    assert!(
        tty.contains("solver paper, trained on trials 0-4"),
        "{tty:?}"
    );
    let piped = trunkcal().args(args).output().unwrap();
    assert!(piped.status.success());
    let err = String::from_utf8(piped.stderr).unwrap();
    assert!(!err.contains("fitting"), "no bar off a terminal: {err:?}");
}
