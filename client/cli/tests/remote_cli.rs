//! The server commands of `trunkcal`, driven as a user would: the real
//! binary against a real server started in this process on an ephemeral
//! port with its own SQLite database.

mod common;

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use assert_cmd::Command;
use common::{TestServer, assert_bit_identical, create_recipient, one_line, s};
use serde_json::Value;
use trunkcal::csv::{read_session_path, write_session_path};
use trunkcal_engine::session::Session;

#[test]
fn full_workflow_through_the_cli() {
    let srv = TestServer::start();
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    Command::cargo_bin("trunkcal")
        .unwrap()
        .args(["local", "simulate", "--seed", "5", "--out", s(&sim)])
        .assert()
        .success();
    let mocap_csv = sim.join("mocap.csv");
    let gonio_csv = sim.join("goniometer.csv");
    // The same session, written by write_session alone (no marker columns,
    // no comments), so that an export can match it byte for byte.
    let original = read_session_path(&mocap_csv).unwrap();
    let upload_csv = dir.path().join("upload.csv");
    write_session_path(&upload_csv, &original.session, None, &[]).unwrap();

    // Recipient.
    let r = create_recipient(&srv, "WF-1");
    let shown = srv.json(&["recipients", "show", &r]);
    assert_eq!(shown["name"], r.as_str());
    assert_eq!(shown["sensors"].as_array().unwrap().len(), 6);
    assert_eq!(shown["sensors"][0]["site"], "right chest");
    assert_eq!(shown["active_calibration_version"], 0);
    let id = r.trim_start_matches("recipients/");
    assert!(srv.ok(&["recipients", "list"]).contains(&r));
    assert_eq!(srv.json(&["recipients", "show", id])["name"], r.as_str());

    // Sessions.
    let m = srv
        .ok(&[
            "sessions",
            "upload",
            s(&upload_csv),
            "--recipient",
            &r,
            "--kind",
            "mocap",
        ])
        .trim()
        .to_string();
    assert!(m.starts_with(&format!("{r}/sessions/")), "{m}");
    let g = srv.json(&[
        "sessions",
        "upload",
        s(&gonio_csv),
        "--recipient",
        id,
        "--kind",
        "goniometer",
        "--notes",
        "clinic visit",
    ]);
    let g = g["name"].as_str().unwrap().to_string();
    let listed = srv.json(&["sessions", "list", "--recipient", &r]);
    assert_eq!(listed.as_array().unwrap().len(), 2);
    let shown = srv.json(&["sessions", "show", &m]);
    assert_eq!(shown["kind"], "mocap");
    assert_eq!(shown["sample_rate_hz"], 100.0);
    assert_eq!(
        shown["stats"]["frames"].as_u64().unwrap() as usize,
        original.session.len()
    );
    assert_eq!(shown["stats"]["trials"], 10);

    // Export round-trips: the same bits, and the same bytes when both files
    // come from write_session.
    let exported = dir.path().join("exported.csv");
    srv.ok(&["sessions", "export", &m, "--out", s(&exported)]);
    assert!(
        std::fs::read(&exported).unwrap() == std::fs::read(&upload_csv).unwrap(),
        "exported CSV differs from the uploaded one"
    );
    assert_bit_identical(
        &read_session_path(&exported).unwrap().session,
        &original.session,
    );
    let gonio_back = dir.path().join("gonio-back.csv");
    let gid = g.rsplit('/').next().unwrap();
    srv.ok(&[
        "sessions",
        "export",
        gid,
        "--recipient",
        &r,
        "--out",
        s(&gonio_back),
    ]);
    assert_bit_identical(
        &read_session_path(&gonio_back).unwrap().session,
        &read_session_path(&gonio_csv).unwrap().session,
    );

    // Calibrate and wait: the new version with its held-out metrics.
    let cal = srv.json(&[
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
    assert_eq!(cal["name"], format!("{r}/calibrations/1"));
    assert_eq!(cal["spec"]["method"], "mocap");
    assert_eq!(cal["active"], false);
    let test = &cal["test_metrics"];
    assert!(test["samples"].as_u64().unwrap() > 10_000);
    let default = test["default_fusion"].as_str().unwrap();
    let rmse = test["fusion"][default]["pitch"]["rmse_deg"]
        .as_f64()
        .unwrap();
    assert!(rmse > 0.0 && rmse < 4.0, "test pitch RMSE {rmse}");
    // The human form of --wait prints the metrics table.
    let text = srv.ok(&[
        "calibrate",
        "--recipient",
        &r,
        "--train",
        g.rsplit('/').next().unwrap(),
        "--test",
        &m,
        "--method",
        "goniometer",
        "--wait",
    ]);
    assert!(text.contains("/calibrations/2"), "{text}");
    assert!(text.contains("fusion weighted"), "{text}");
    // Without --wait: a job name at once.
    let job = srv
        .ok(&[
            "calibrate",
            "--recipient",
            &r,
            "--train",
            &g,
            "--method",
            "goniometer",
        ])
        .trim()
        .to_string();
    assert!(job.starts_with("jobs/"), "{job}");
    let j = srv.json(&["jobs", "show", &job]);
    assert_eq!(j["recipient"], r.as_str());
    assert_eq!(j["cancel_requested"], false, "{j}");
    let jobs = srv.json(&["jobs", "list", "--recipient", &r]);
    assert_eq!(jobs.as_array().unwrap().len(), 3);
    // Cancelling a job returns it once it is done (unchanged when it
    // already finished; a running fit stops at its next progress report).
    let cancelled = srv.json(&["jobs", "cancel", &job]);
    assert_eq!(cancelled["done"], true, "{cancelled}");
    let again = srv.json(&["jobs", "cancel", "--no-wait", &job]);
    assert_eq!(again["state"], cancelled["state"], "{again}");
    assert!(
        ["cancelled", "succeeded"].contains(&cancelled["state"].as_str().unwrap()),
        "{cancelled}"
    );
    // Flagged unless it had finished before the cancel (then: unchanged).
    assert_eq!(again["cancel_requested"], cancelled["cancel_requested"]);
    if cancelled["state"] == "cancelled" {
        assert_eq!(cancelled["cancel_requested"], true, "{cancelled}");
    }

    // Activate, list, show, evaluate.
    assert!(
        srv.ok(&[
            "calibrations",
            "activate",
            "1",
            "--recipient",
            &r,
            "--reason",
            "first lab fit"
        ])
        .contains(&format!("activated {r}/calibrations/1"))
    );
    assert_eq!(
        srv.json(&["recipients", "show", &r])["active_calibration_version"],
        1
    );
    let list = srv.json(&["calibrations", "list", "--recipient", &r]);
    assert!(list.as_array().unwrap().len() >= 2);
    let shown = srv.json(&[
        "calibrations",
        "show",
        &format!("{r}/calibrations/1"),
        "--document",
    ]);
    assert_eq!(shown["active"], true);
    assert_eq!(shown["document"]["format"], "trunkcal.calibration.v1");
    // The activation with its reason, in JSON and in the text.
    assert_eq!(
        shown["activations"][0]["reason"], "first lab fit",
        "{shown}"
    );
    let text = srv.ok(&["calibrations", "show", &format!("{r}/calibrations/1")]);
    assert!(text.contains(" by "), "{text}");
    assert!(text.contains(": first lab fit\n"), "{text}");
    let eval = srv.json(&[
        "calibrations",
        "evaluate",
        "1",
        "--recipient",
        &r,
        "--session",
        &m,
        "--trials",
        "5-9",
    ]);
    assert_eq!(eval, cal["test_metrics"]);

    // Fuse the file through the stream (the active version by default).
    let fused = dir.path().join("fused.csv");
    let f = srv.json(&[
        "fuse",
        "--recipient",
        &r,
        "--input",
        s(&mocap_csv),
        "--out",
        s(&fused),
    ]);
    assert_eq!(f["version"], 1);
    assert_eq!(
        f["frames"].as_u64().unwrap() as usize,
        original.session.len()
    );
    assert_eq!(f["errors"], 0);
    let fused_rmse = f["metrics"]["pitch"]["rmse_deg"].as_f64().unwrap();
    assert!(fused_rmse < 4.0, "{fused_rmse}");
    assert!(f["metrics"]["roll"]["r"].as_f64().unwrap() > 0.95);
    let text = std::fs::read_to_string(&fused).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t,pitch,roll,sensors_used"));
    assert_eq!(
        lines.next().unwrap().split(',').nth(3),
        Some("s1 s2 s3 s4 s5 s6")
    );
    assert_eq!(text.lines().count(), original.session.len() + 1);
    let table = srv.ok(&[
        "fuse",
        "--recipient",
        &r,
        "--input",
        s(&gonio_csv),
        "--version",
        "2",
        "--fusion",
        "weighted",
        "--out",
        s(&fused),
    ]);
    assert!(table.contains("v2 (weighted fusion)"), "{table}");
    assert!(table.contains("RMSE pitch"), "{table}");

    // --realtime paces the frames by their timestamps (here one second).
    let short = dir.path().join("short.csv");
    let head = Session::new(
        original.session.sensors().to_vec(),
        (0..101).map(|i| original.session.raw_frame(i)).collect(),
    )
    .unwrap();
    write_session_path(&short, &head, None, &[]).unwrap();
    let started = std::time::Instant::now();
    let f = srv.json(&[
        "fuse",
        "--recipient",
        &r,
        "--input",
        s(&short),
        "--out",
        s(&fused),
        "--realtime",
    ]);
    assert!(started.elapsed() >= Duration::from_millis(950));
    assert_eq!(f["frames"], 101);

    // Figures 5-7 as PNG and SVG.
    let plots = dir.path().join("plots");
    let out = srv.ok(&[
        "plot",
        "--session",
        &m,
        "--version",
        "1",
        "--trials",
        "6",
        "--out",
        s(&plots),
    ]);
    assert_eq!(out.lines().count(), 6, "{out}");
    for name in ["pitch", "roll", "weights"] {
        let png = std::fs::read(plots.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}.png");
        assert!(png.len() > 10_000, "{name}.png has content");
        let svg = std::fs::read_to_string(plots.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{name}.svg");
        assert!(svg.trim_end().ends_with("</svg>"), "{name}.svg");
        assert!(
            svg.contains("<polyline") || svg.contains("<rect"),
            "{name}.svg"
        );
    }

    // A short live companion stream, recorded as a wear session.
    let c = srv.json(&[
        "companion",
        "--recipient",
        &r,
        "--seed",
        "5",
        "--duration",
        "1s",
        "--record",
    ]);
    assert_eq!(c["frames_planned"], 100);
    assert_eq!(c["frames_fused"], 100);
    assert_eq!(c["dropped"], 0);
    assert_eq!(c["version"], 1);
    let rec = c["recorded_session"].as_str().unwrap();
    assert_eq!(srv.json(&["sessions", "show", rec])["kind"], "wear");
    assert_eq!(srv.json(&["sessions", "show", rec])["stats"]["frames"], 100);
}

#[test]
fn errors_are_one_clear_line() {
    let srv = TestServer::start();
    let dir = tempfile::tempdir().unwrap();

    // Unknown recipient: by code (what a person types) it is looked up
    // and the error says how to name one; by full name it is the server's
    // not_found.
    let e = srv.err(&["recipients", "show", "nosuchid"]);
    assert_eq!(
        one_line(&e),
        "error: recipient \"nosuchid\" not found (give its code, ID or recipients/ID; `trunkcal recipients list` shows them)"
    );
    let e = srv.err(&["recipients", "show", "recipients/nosuchid"]);
    assert!(one_line(&e).starts_with("error: not_found: "), "{e}");
    let e = srv.err(&["sessions", "list", "--recipient", "nosuchid"]);
    assert!(
        one_line(&e).starts_with("error: recipient \"nosuchid\" not found"),
        "{e}"
    );
    let e = srv.err(&["sessions", "list", "--recipient", "recipients/nosuchid"]);
    assert!(one_line(&e).starts_with("error: not_found: "), "{e}");

    // A bad CSV names the file, line and column, before any upload.
    let r = create_recipient(&srv, "ERR-1");
    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        "# comment\nt,trial,label,s1_x,s1_y,s1_z\n0,0,upright,0,0,1\n0.01,0,upright,0,abc,1\n",
    )
    .unwrap();
    let e = srv.err(&[
        "sessions",
        "upload",
        s(&bad),
        "--recipient",
        &r,
        "--kind",
        "mocap",
    ]);
    let line = one_line(&e);
    assert!(line.starts_with("error: "), "{e}");
    assert!(line.contains("bad.csv: line 4, column 5 (s1_y)"), "{e}");
    let e = srv.err(&[
        "fuse",
        "--recipient",
        &r,
        "--input",
        s(&bad),
        "--out",
        s(&dir.path().join("x.csv")),
    ]);
    assert!(one_line(&e).contains("line 4, column 5"), "{e}");

    // A file with other sensors than the recipient's.
    let other = dir.path().join("other.csv");
    std::fs::write(&other, "t,trial,label,q1_x,q1_y,q1_z\n0,0,,0,0,1\n").unwrap();
    let e = srv.err(&[
        "sessions",
        "upload",
        s(&other),
        "--recipient",
        &r,
        "--kind",
        "wear",
    ]);
    assert!(one_line(&e).contains("not the recipient's sensors"), "{e}");

    // Fuse before any calibration: failed_precondition.
    let ok = dir.path().join("ok.csv");
    std::fs::write(
        &ok,
        "t,trial,label,s1_x,s1_y,s1_z,s2_x,s2_y,s2_z,s3_x,s3_y,s3_z,s4_x,s4_y,s4_z,s5_x,s5_y,s5_z,s6_x,s6_y,s6_z\n\
         0,0,,0,0,1,0,0,1,0,0,1,0,0,1,0,0,1,0,0,1\n",
    )
    .unwrap();
    let e = srv.err(&[
        "fuse",
        "--recipient",
        &r,
        "--input",
        s(&ok),
        "--out",
        s(&dir.path().join("x.csv")),
    ]);
    assert!(
        one_line(&e).starts_with("error: failed_precondition: "),
        "{e}"
    );

    // A duplicate code, a bad trial list, a calibration without a recipient.
    let e = srv.err(&[
        "recipients",
        "create",
        "--code",
        "ERR-1",
        "--name",
        "x",
        "--sensors",
        "s1",
    ]);
    assert_eq!(
        one_line(&e),
        "error: already_exists: external_code: this clinic already has a recipient with this \
         external code"
    );
    let e = srv.err(&["calibrations", "show", "7"]);
    assert!(one_line(&e).contains("--recipient"), "{e}");
    let e = srv.err(&["calibrations", "show", "7", "--recipient", &r]);
    assert!(one_line(&e).starts_with("error: not_found: "), "{e}");
    let e = srv.err(&["jobs", "show", "nosuchjob"]);
    assert!(one_line(&e).starts_with("error: not_found: "), "{e}");

    // Nothing listening.
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let url = format!("http://127.0.0.1:{port}");
    let out = Command::cargo_bin("trunkcal")
        .unwrap()
        .env("TRUNKCAL_SERVER", &url)
        .args(["recipients", "list"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8(out.stderr).unwrap();
    assert_eq!(one_line(&e), format!("error: server unreachable at {url}"));
}

#[test]
fn demo_runs_end_to_end_and_names_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let figs = dir.path().join("figs");
    let started = std::time::Instant::now();
    let out = Command::cargo_bin("trunkcal")
        .unwrap()
        .current_dir(dir.path())
        .env_remove("TRUNKCAL_SERVER")
        .args(["demo", "--seed", "3", "--out", s(&figs)])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(started.elapsed() < Duration::from_secs(60));
    let text = String::from_utf8(out.stdout).unwrap();
    for step in 1..=8 {
        assert!(
            text.contains(&format!("[{step}/8] ")),
            "step {step}: {text}"
        );
    }
    assert!(text.contains("Table 2 style"), "{text}");
    assert!(text.contains("Table 3 style"), "{text}");
    assert!(text.contains("weighted (eq. 8)"), "{text}");
    assert!(text.contains(s(&figs)), "names its folder: {text}");
    for f in [
        "pitch.png",
        "pitch.svg",
        "roll.png",
        "roll.svg",
        "weights.png",
        "weights.svg",
    ] {
        assert!(figs.join(f).is_file(), "{f}");
    }
    let png = std::fs::read(figs.join("weights.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // --json: the steps go to stderr, one summary object to stdout; the
    // default folder is named after the seed, in the working directory.
    let out = Command::cargo_bin("trunkcal")
        .unwrap()
        .current_dir(dir.path())
        .args(["--json", "demo", "--seed", "4", "--sensors", "3"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["figures_dir"], "trunkcal-demo-seed4");
    assert!(dir.path().join("trunkcal-demo-seed4/pitch.png").is_file());
    let g = &v["tables"]["mocap"]["fusion"]["gain"]["pitch"]["rmse_deg"];
    assert!(g.as_f64().unwrap() > 0.0, "{v}");
}

/// `demo --serve`: after its run the server stays up with tokens required,
/// the printed admin token opens the dashboard's API (and nothing else
/// does), and Ctrl-C (SIGINT) stops it cleanly.
#[test]
fn demo_serve_keeps_the_dashboard_up_with_an_admin_token() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_trunkcal");
    let mut child = std::process::Command::new(bin)
        .current_dir(dir.path())
        .env_remove("TRUNKCAL_SERVER")
        .args(["demo", "--seed", "3", "--sensors", "3", "--serve"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let (mut url, mut token) = (None, None);
    for line in lines.by_ref() {
        let line = line.unwrap();
        if let Some(rest) = line.strip_prefix("dashboard: ") {
            url = rest.split_whitespace().next().map(str::to_string);
        }
        if let Some(t) = line.strip_prefix("admin token: ") {
            token = Some(t.trim().to_string());
            break;
        }
    }
    let url = url.expect("the dashboard's URL printed");
    let token = token.expect("an admin token printed");
    let addr: std::net::SocketAddr = url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .parse()
        .expect("an address in the URL");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let get = |path: &str, t: &str| {
        let auth = format!("Bearer {t}");
        rt.block_on(trunkcal_e2e::http(
            addr,
            "GET",
            path,
            &[("Authorization", &auth)],
            None,
        ))
        .unwrap()
    };
    let me = get("/api/v1/me", &token);
    assert_eq!(me.status, 200, "{}", me.text());
    assert_eq!(me.json()["role"], "ROLE_ADMIN");
    let rows = get("/api/v1/recipients", &token).json();
    assert_eq!(rows["recipients"].as_array().unwrap().len(), 1, "{rows}");
    assert_eq!(
        get("/api/v1/me", "tcal_made-up").status,
        401,
        "tokens are required"
    );
    let page = rt
        .block_on(trunkcal_e2e::http(addr, "GET", "/", &[], None))
        .unwrap();
    assert!(page.text().contains("clinic dashboard"));
    // Ctrl-C, as a user stops it.
    let status = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    for line in lines.by_ref() {
        let _ = line;
    }
    let exit = child.wait().unwrap();
    assert!(exit.success(), "demo --serve stopped with {exit}");
}

/// The real server with authentication and TLS on, driven through the CLI's
/// `--token` and `--ca`: the token opens it, its absence or a made-up one is
/// refused on one line, and the secret is printed nowhere.
#[test]
fn tokens_and_tls_against_the_real_server() {
    let srv = TestServer::from(trunkcal_e2e::TestServer::setup().auth().tls().blocking());
    let secret = srv.srv.admin_token();
    let cert_file = srv.srv.ca_file().unwrap().to_path_buf();
    let ca = s(&cert_file).to_string();

    // With the token and the CA: the call goes through.
    let out = srv
        .cmd()
        .env("TRUNKCAL_TOKEN", &secret)
        .args(["--ca", &ca, "--json", "recipients", "list"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "[]");
    let name = srv
        .cmd()
        .args(["--ca", &ca, "--token", &secret, "recipients", "create"])
        .args(["--code", "T1", "--name", "Tess", "--sensors", "s1,s2"])
        .output()
        .unwrap();
    assert!(
        name.status.success(),
        "{}",
        String::from_utf8_lossy(&name.stderr)
    );

    // Without a token, with a made-up one: one line, the server's reason.
    let line = srv.err(&["--ca", &ca, "recipients", "list"]);
    assert_eq!(one_line(&line), "error: unauthenticated: no bearer token");
    let fake = format!("{secret}0");
    for args in [
        vec!["--ca", &ca, "--token", &fake, "recipients", "list"],
        vec![
            "--ca",
            &ca,
            "--token",
            &fake,
            "--verbose",
            "recipients",
            "list",
        ],
    ] {
        let err = srv.err(&args);
        assert!(err.starts_with("error: unauthenticated"), "{err}");
        assert!(!err.contains(&secret), "the secret leaked: {err}");
    }

    // Without the CA the handshake is refused, and says what to do.
    let line = srv.err(&["--token", &secret, "recipients", "list"]);
    let line = one_line(&line);
    assert!(
        line.starts_with("error: TLS handshake with https://localhost:"),
        "{line}"
    );
    assert!(
        line.contains("--ca FILE") && !line.contains(&secret),
        "{line}"
    );
}

fn rfc3339(t: SystemTime) -> String {
    humantime::format_rfc3339_seconds(t).to_string()
}

fn sensor<'a>(report: &'a Value, name: &str) -> &'a Value {
    report["sensors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["sensor"] == name)
        .unwrap_or_else(|| panic!("{name} in {report}"))
}

/// Two months of simulated wear (the long-term scenario, shortened), most of
/// it through the typed client and the last days and the lab session
/// through `sessions upload --recorded-at`; then every drift command as a
/// user types it.
#[test]
fn drift_commands_on_two_months_of_wear() {
    use trunkcal::remote::UploadOptions;
    use trunkcal::{Client, pb};
    use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim};

    let started = std::time::Instant::now();
    // The simulated months lie ahead of today (wear counts only after the
    // version it is judged against), so recording times may be 100 days ahead.
    let srv = TestServer::from(
        trunkcal_e2e::TestServer::setup()
            .config(|c| c.max_recording_skew_seconds = 100 * 86_400)
            .blocking(),
    );
    let dir = tempfile::tempdir().unwrap();
    let lt = LongTermConfig {
        days: 60,
        ..LongTermConfig::default()
    };
    let sim = LongTermSim::new(lt.clone()).unwrap();
    let r = create_recipient(&srv, "DRIFT-CLI");
    assert_eq!(
        sim.body.sensor_names(),
        ["s1", "s2", "s3", "s4", "s5", "s6"],
        "the recipient's sensors are the simulator's"
    );

    // Nothing to monitor yet: one line each, the server's reason.
    for args in [
        vec!["drift", "--recipient", r.as_str()],
        vec!["recalibration", "advice", "--recipient", r.as_str()],
        vec!["plot", "drift", "--recipient", r.as_str(), "--out", "x"],
    ] {
        let e = srv.err(&args);
        let line = one_line(&e);
        assert!(line.starts_with("error: failed_precondition: "), "{e}");
        assert!(line.contains("no active calibration"), "{e}");
    }

    // The lab session, dated yesterday with --recorded-at.
    let yesterday = SystemTime::now() - Duration::from_secs(86_400);
    let lab = dir.path().join("initial_mocap.csv");
    write_session_path(&lab, &sim.initial_session().unwrap(), None, &[]).unwrap();
    let m = srv.json(&[
        "sessions",
        "upload",
        s(&lab),
        "--recipient",
        &r,
        "--kind",
        "mocap",
        "--recorded-at",
        &rfc3339(yesterday),
    ]);
    let recorded = humantime::parse_rfc3339(m["recorded_at"].as_str().unwrap()).unwrap();
    assert_eq!(
        recorded.duration_since(UNIX_EPOCH).unwrap().as_secs(),
        yesterday.duration_since(UNIX_EPOCH).unwrap().as_secs(),
        "{m}"
    );
    let m = m["name"].as_str().unwrap().to_string();
    let cal = srv.json(&[
        "calibrate",
        "--recipient",
        &r,
        "--train",
        &m,
        "--trials",
        "0-2",
        "--test",
        &m,
        "--test-trials",
        "3-5",
        "--method",
        "mocap",
        "--wait",
    ]);
    assert_eq!(cal["name"], format!("{r}/calibrations/1"));
    srv.ok(&["calibrations", "activate", "1", "--recipient", &r]);
    // Calibrated, but no wear yet: nothing to draw, said on one line.
    let e = srv.err(&[
        "plot",
        "drift",
        "--recipient",
        &r,
        "--out",
        s(&dir.path().join("empty")),
    ]);
    assert!(one_line(&e).contains("no wear recordings"), "{e}");

    // Wear day d is recorded d days after the calibration was made (the
    // monitor reads only wear newer than the version it judges).
    let t0 = SystemTime::now();
    let day_at = |day: u32| t0 + Duration::from_secs(u64::from(day) * 86_400);
    let client = srv
        .block_on(Client::connect(&srv.url, Duration::from_secs(5)))
        .unwrap();
    let by_cli = 3;
    for day in 1..=lt.days - by_cli {
        let wear = sim.wear_session(day).unwrap();
        let opts = UploadOptions {
            recorded_at: Some(day_at(day).into()),
            ..UploadOptions::default()
        };
        srv.block_on(client.upload_session(&r, pb::SessionKind::Wear, &wear, &opts, |_, _| {}))
            .unwrap();
    }
    let wear_csv = dir.path().join("wear.csv");
    for day in lt.days - by_cli + 1..=lt.days {
        write_session_path(&wear_csv, &sim.wear_session(day).unwrap(), None, &[]).unwrap();
        srv.ok(&[
            "sessions",
            "upload",
            s(&wear_csv),
            "--recipient",
            &r,
            "--kind",
            "wear",
            "--recorded-at",
            &rfc3339(day_at(day)),
        ]);
    }

    // The verdict: the jumping s5 and the slowly turning s3 drifted, the
    // others did not; every day counted.
    let v = srv.json(&["drift", "--recipient", &r]);
    assert_eq!(
        srv.json(&["drift", "--recipient", "DRIFT-CLI"]),
        v,
        "by code"
    );
    let report = &v["report"];
    assert_eq!(report["recordings"], lt.days, "{report}");
    assert_eq!(report["calibration"], format!("{r}/calibrations/1"));
    assert_eq!(report["recommend_recalibration"], true, "{report}");
    assert_eq!(sensor(report, "s5")["state"], "DRIFTED", "{report}");
    assert_eq!(sensor(report, "s3")["state"], "DRIFTED", "{report}");
    for stable in ["s1", "s2", "s4", "s6"] {
        assert_eq!(sensor(report, stable)["state"], "stable", "{report}");
    }
    let s5 = sensor(report, "s5");
    // One point per recording in which s5 had enough still windows: most days.
    let points = s5["points"].as_array().unwrap().len();
    assert!(
        (lt.days as usize * 9 / 10..=lt.days as usize).contains(&points),
        "{points} points for {} days",
        lt.days
    );
    let moved = s5["estimated_rotation_change_deg"].as_f64().unwrap();
    assert!(
        (6.0..18.0).contains(&moved),
        "s5 moved 12°, estimated {moved}°"
    );
    let since = humantime::parse_rfc3339(s5["since"].as_str().unwrap()).unwrap();
    assert!(since >= day_at(44), "s5 drifted since {since:?}");
    assert_eq!(v["history"].as_array().unwrap().len(), 1);
    assert_eq!(v["history"][0]["active"], true);

    // The same as text: the history, a row per sensor, the verdict.
    let text = srv.ok(&["drift", "--recipient", &r]);
    assert!(text.contains("calibration history of"), "{text}");
    assert!(text.contains("verdict"), "{text}");
    for (name, state) in [("s1", "stable"), ("s3", "DRIFTED"), ("s5", "DRIFTED")] {
        assert!(
            text.lines()
                .any(|l| l.starts_with(name) && l.contains(state)),
            "{name} {state}: {text}"
        );
    }
    let verdict = text.lines().last().unwrap();
    assert!(verdict.starts_with("RECALIBRATE: "), "{text}");
    assert!(verdict.contains("s5"), "{verdict}");
    // A stricter threshold of our own is passed on; a negative one refused here.
    let strict = srv.json(&["drift", "--recipient", &r, "--threshold", "50"]);
    assert_eq!(sensor(&strict["report"], "s5")["threshold_deg"], 50.0);
    assert_eq!(sensor(&strict["report"], "s5")["state"], "stable");
    let e = srv.err(&["drift", "--recipient", &r, "--threshold", "-1"]);
    assert_eq!(
        one_line(&e),
        "error: --threshold: -1 is not a positive number of degrees"
    );

    // The figure.
    let plots = dir.path().join("plots");
    let files = srv.json(&["plot", "drift", "--recipient", &r, "--out", s(&plots)]);
    assert_eq!(files["files"].as_array().unwrap().len(), 2, "{files}");
    let png = std::fs::read(plots.join("drift.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(png.len() > 10_000, "drift.png has content");
    let svg = std::fs::read_to_string(plots.join("drift.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    // What the monitor tests: the rotation since the baseline, s5 flagged.
    assert!(svg.contains("rotation since the baseline (°)"), "y axis");
    assert!(svg.contains("s5 — DRIFTED"), "the legend marks s5");
    assert!(svg.contains("s5 flagged"), "the flag is marked on the plot");

    // Advice, then a request; a second one while it is open is refused.
    let advice = srv.json(&["recalibration", "advice", "--recipient", &r]);
    assert_eq!(
        srv.json(&["recalibration", "advice", "--recipient", "DRIFT-CLI"]),
        advice,
        "by code"
    );
    assert_eq!(advice["recommended"], true, "{advice}");
    assert_ne!(advice["action"], "none", "{advice}");
    assert!(
        advice["reason"].as_str().unwrap().contains("s5"),
        "{advice}"
    );
    assert_eq!(advice["open_request"], "");
    let text = srv.ok(&["recalibration", "advice", "--recipient", &r]);
    assert!(text.starts_with("recalibrate ("), "{text}");
    assert!(text.contains("calibrations reweight"), "{text}");
    // Since when the output was affected, what was recorded after, the next check.
    assert!(advice["affected_total"].as_i64().unwrap() > 0, "{advice}");
    assert!(text.contains("affected since "), "{text}");
    assert!(text.contains("next check due "), "{text}");
    let q = srv
        .ok(&[
            "recalibration",
            "request",
            "--recipient",
            &r,
            "--reason",
            "s5 moved",
        ])
        .trim()
        .to_string();
    assert!(q.starts_with(&format!("{r}/recalibrationRequests/")), "{q}");
    let e = srv.err(&["recalibration", "request", "--recipient", &r]);
    assert!(one_line(&e).starts_with("error: already_exists: "), "{e}");
    let open = srv.json(&["recalibration", "list", "--recipient", &r, "--open"]);
    assert_eq!(open.as_array().unwrap().len(), 1, "{open}");
    assert_eq!(open[0]["name"], q.as_str());
    assert_eq!(open[0]["state"], "open");
    assert_eq!(open[0]["reason"], "s5 moved");
    assert!(srv.ok(&["recalibration", "list"]).contains(&q));
    assert_eq!(
        srv.json(&["recalibration", "advice", "--recipient", &r])["open_request"],
        q.as_str()
    );

    // Meanwhile: v1 without s5, a new version marked as such.
    let out = srv.ok(&[
        "calibrations",
        "reweight",
        "1",
        "--recipient",
        &r,
        "--exclude",
        "s5",
        "--wait",
    ]);
    assert!(
        out.starts_with(&format!(
            "{r}/calibrations/2 (re-weighted from {r}/calibrations/1 without s5)"
        )),
        "{out}"
    );
    let e = srv.err(&[
        "calibrations",
        "reweight",
        "1",
        "--recipient",
        &r,
        "--exclude",
        "s9",
    ]);
    let line = one_line(&e);
    assert!(
        line.starts_with("error: invalid_argument: exclude_sensors[0]: "),
        "{e}"
    );
    let history = srv.ok(&["calibrations", "history", "--recipient", &r]);
    let rows: Vec<&str> = history.lines().skip(2).collect();
    assert_eq!(rows.len(), 2, "{history}");
    assert!(
        rows[0].starts_with('1') && !rows[0].contains("without"),
        "{history}"
    );
    assert!(
        rows[1].starts_with('2') && rows[1].contains("v1 without s5"),
        "{history}"
    );
    let h = srv.json(&["calibrations", "history", "--recipient", &r]);
    assert_eq!(h[1]["reweighted_from_version"], 1);
    assert_eq!(h[1]["excluded_sensors"], serde_json::json!(["s5"]));

    // The comparison: no rotation changed (v2 keeps s5's, unused).
    let text = srv.ok(&["calibrations", "compare", "1", "2", "--recipient", &r]);
    assert!(
        text.lines()
            .any(|l| l.starts_with("s5") && l.trim_end().ends_with("excluded in B")),
        "{text}"
    );
    for name in ["s1", "s2", "s3", "s4", "s5", "s6"] {
        let row = text
            .lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_else(|| panic!("{name}: {text}"));
        assert_eq!(row.split_whitespace().nth(1), Some("0.00"), "{row}");
    }
    let c = srv.json(&["calibrations", "compare", "1", "2", "--recipient", &r]);
    for sc in c["sensors"].as_array().unwrap() {
        assert_eq!(sc["excluded_in_a"], false, "{sc}");
        assert_eq!(sc["excluded_in_b"], sc["sensor"] == "s5", "{sc}");
        if sc["in_both"] == true {
            assert!(sc["rotation_change_deg"].as_f64().unwrap() < 1e-6, "{sc}");
        }
    }
    assert!(c["cross_evaluation"].is_object(), "{c}");
    let e = srv.err(&["calibrations", "compare", "1", "9", "--recipient", &r]);
    assert!(one_line(&e).starts_with("error: not_found: "), "{e}");

    // The review of v2 against the active v1, on the same still windows.
    let review = srv.json(&["calibrations", "review", "2", "--recipient", &r]);
    assert_eq!(review["candidate"], format!("{r}/calibrations/2"));
    assert_eq!(review["active"], format!("{r}/calibrations/1"));
    assert!(review["still_windows"].as_i64().unwrap() > 0, "{review}");
    let verdict = review["verdict"].as_str().unwrap().to_string();
    let text = srv.ok(&["calibrations", "review", "2", "--recipient", &r]);
    assert!(text.starts_with(&format!("{verdict}: ")), "{text}");

    // The clinic closes the request.
    let out = srv.ok(&[
        "recalibration",
        "resolve",
        &q,
        "--resolution",
        "re-weighted without s5 until the lab visit",
    ]);
    assert_eq!(out.trim(), format!("resolved {q}"));
    let all = srv.json(&["recalibration", "list", "--recipient", &r]);
    assert_eq!(all[0]["state"], "resolved", "{all}");
    assert!(
        srv.json(&["recalibration", "list", "--recipient", &r, "--open"])
            .as_array()
            .unwrap()
            .is_empty()
    );
    let e = srv.err(&["recalibration", "resolve", &q]);
    assert!(one_line(&e).starts_with("error: "), "{e}");
    // Request closed: a home goniometer fit, then only s5's rotation taken from it; the
    // rest stays the active v1's.
    let gonio = dir.path().join("goniometer.csv");
    write_session_path(&gonio, &sim.goniometer_session(lt.days).unwrap(), None, &[]).unwrap();
    let g = srv
        .ok(&[
            "sessions",
            "upload",
            s(&gonio),
            "--recipient",
            &r,
            "--kind",
            "goniometer",
            "--recorded-at",
            &rfc3339(day_at(lt.days)),
        ])
        .trim()
        .to_string();
    let v3 = srv.json(&[
        "calibrate",
        "--recipient",
        &r,
        "--train",
        &g,
        "--method",
        "goniometer",
        "--wait",
    ]);
    assert_eq!(v3["name"], format!("{r}/calibrations/3"), "{v3}");
    let e = srv.err(&[
        "calibrations",
        "refit-moved",
        "3",
        "--recipient",
        &r,
        "--sensors",
        "s9",
    ]);
    assert!(
        one_line(&e).starts_with("error: invalid_argument: sensors[0]: "),
        "{e}"
    );
    let out = srv.ok(&[
        "calibrations",
        "refit-moved",
        "3",
        "--recipient",
        &r,
        "--sensors",
        "s5",
        "--wait",
    ]);
    assert!(
        out.starts_with(&format!(
            "{r}/calibrations/4 (rotations of s5 from {r}/calibrations/3, the rest from the active version)"
        )),
        "{out}"
    );
    let h = srv.json(&["calibrations", "history", "--recipient", &r]);
    assert_eq!(h[3]["merged_base_version"], 1, "{h}");
    assert_eq!(h[3]["merged_candidate_version"], 3, "{h}");
    assert_eq!(h[3]["merged_sensors"], serde_json::json!(["s5"]));
    let history = srv.ok(&["calibrations", "history", "--recipient", &r]);
    assert!(history.contains("v1 with s5 from v3"), "{history}");
    let c = srv.json(&["calibrations", "compare", "1", "4", "--recipient", &r]);
    for sc in c["sensors"].as_array().unwrap() {
        let change = sc["rotation_change_deg"].as_f64().unwrap();
        if sc["sensor"] == "s5" {
            assert!(change > 3.0, "s5 takes the fresh rotation: {sc}");
        } else {
            assert!(change < 1e-9, "the others keep v1's: {sc}");
        }
    }

    eprintln!("drift CLI scenario: {:?}", started.elapsed());
}
