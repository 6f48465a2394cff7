//! The admin commands (`clinics`, `tokens`, `audit`) and human identifiers,
//! driven as an operator would: the real binary against a real server with
//! authentication on.

use assert_cmd::Command;
use serde_json::Value;
use trunkcal_e2e::{BlockingServer, TestServer};

struct Admin {
    srv: BlockingServer,
    token: String,
}

impl Admin {
    fn start() -> Admin {
        let srv = TestServer::setup().auth().blocking();
        let token = srv.admin_token();
        Admin { srv, token }
    }

    fn cmd_as(&self, token: &str) -> Command {
        let mut c = Command::cargo_bin("trunkcal").expect("binary builds");
        c.env_remove("TRUNKCAL_SERVER")
            .env_remove("TRUNKCAL_CA")
            .env_remove("TRUNKCAL_TLS_DOMAIN")
            .env("TRUNKCAL_TOKEN", token)
            .env("RUST_BACKTRACE", "0")
            .args(["--server", &self.srv.url()]);
        c
    }

    fn ok_as(&self, token: &str, args: &[&str]) -> String {
        let out = self.cmd_as(token).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "trunkcal {args:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    }

    fn ok(&self, args: &[&str]) -> String {
        self.ok_as(&self.token, args)
    }

    fn json(&self, args: &[&str]) -> Value {
        let mut all = vec!["--json"];
        all.extend_from_slice(args);
        serde_json::from_str(self.ok(&all).trim()).unwrap()
    }

    /// The one line of stderr of a command that must fail.
    fn err_as(&self, token: &str, args: &[&str]) -> String {
        let out = self.cmd_as(token).args(args).output().unwrap();
        assert!(!out.status.success(), "trunkcal {args:?} should fail");
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err:?}");
        err.trim_end().to_string()
    }

    fn err(&self, args: &[&str]) -> String {
        self.err_as(&self.token, args)
    }
}

const SENSORS: &str = "s1:right-chest,s2:left-chest,s3:right-back";

#[test]
fn an_admin_makes_a_clinic_a_clinician_and_a_device_from_the_cli() {
    let a = Admin::start();

    // Clinics, by display name.
    let north = a.ok(&["clinics", "create", "north"]).trim().to_string();
    assert!(north.starts_with("clinics/"), "{north}");
    a.ok(&["clinics", "create", "south"]);
    let list = a.ok(&["clinics", "list"]);
    assert!(list.contains(&north) && list.contains("north") && list.contains("south"));
    let clinics = a.json(&["clinics", "list"]);
    assert_eq!(clinics.as_array().unwrap().len(), 2);
    assert_eq!(
        a.err(&["clinics", "create", "north"]),
        "error: already_exists: display_name: a clinic with this name already exists"
    );

    // A clinician token by the clinic's name; its secret alone on stdout.
    let secret = a.ok(&[
        "tokens",
        "create",
        "--role",
        "clinician",
        "--clinic",
        "north",
        "--label",
        "dr-a",
    ]);
    assert_eq!(secret.lines().count(), 1, "{secret}");
    let clinician = secret.trim().to_string();
    assert!(clinician.starts_with("tcal_"), "{clinician}");
    // … and by clinics/ID.
    let by_id = a.json(&[
        "tokens",
        "create",
        "--role",
        "clinician",
        "--clinic",
        &north,
        "--label",
        "dr-b",
    ]);
    assert_eq!(by_id["clinic"], north.as_str());
    assert!(by_id["secret"].as_str().unwrap().starts_with("tcal_"));
    assert_eq!(
        a.err(&[
            "tokens",
            "create",
            "--role",
            "clinician",
            "--clinic",
            "west"
        ]),
        "error: clinic \"west\" not found (give its name or clinics/ID; `trunkcal clinics list` shows them)"
    );
    assert_eq!(
        a.err(&["tokens", "create", "--role", "clinician"]),
        "error: a clinician token needs --clinic (and no --recipient)"
    );

    // The clinician's recipient lands in north; the code names it.
    let r = a
        .ok_as(
            &clinician,
            &[
                "recipients",
                "create",
                "--code",
                "SCI-003",
                "--name",
                "R 3",
                "--sensors",
                SENSORS,
            ],
        )
        .trim()
        .to_string();
    let shown: Value =
        serde_json::from_str(a.ok(&["--json", "recipients", "show", "SCI-003"]).trim()).unwrap();
    assert_eq!(shown["name"], r.as_str());
    assert_eq!(
        a.err(&["recipients", "show", "SCI-999"]),
        "error: recipient \"SCI-999\" not found (give its code, ID or recipients/ID; `trunkcal recipients list` shows them)"
    );
    // An admin places a recipient in a clinic by its name.
    a.ok(&[
        "recipients",
        "create",
        "--code",
        "SCI-004",
        "--name",
        "R 4",
        "--sensors",
        SENSORS,
        "--clinic",
        "south",
    ]);

    // A device token by the recipient's code.
    let device = a.json(&[
        "tokens",
        "create",
        "--role",
        "device",
        "--recipient",
        "SCI-003",
        "--label",
        "phone",
        "--ttl",
        "30days",
    ]);
    assert_eq!(device["recipient"], r.as_str());
    assert_eq!(device["status"], "valid");
    assert!(device["expire_time"].is_string());
    let device_secret = device["secret"].as_str().unwrap().to_string();

    // Listing never shows a secret; revoking is audited once.
    let tokens = a.ok(&["tokens", "list"]);
    assert!(
        tokens.contains("dr-a") && tokens.contains("phone"),
        "{tokens}"
    );
    assert!(!tokens.contains(&clinician) && !tokens.contains(&device_secret));
    let name = device["name"].as_str().unwrap();
    let revoked = a.ok(&["tokens", "revoke", name]);
    assert!(
        revoked.starts_with(&format!("{name} revoked at ")),
        "{revoked}"
    );
    a.ok(&["tokens", "revoke", name.trim_start_matches("tokens/")]);
    let listed = a.json(&["tokens", "list"]);
    let row = listed
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == name)
        .unwrap();
    assert_eq!(row["status"], "revoked");
    assert!(row.get("secret").is_none());
    assert_eq!(
        a.err_as(&device_secret, &["recipients", "list"]),
        "error: unauthenticated: token revoked"
    );

    // The audit trail, filtered.
    let all = a.json(&["audit", "list"]);
    let actions: Vec<&str> = all
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    assert_eq!(actions.iter().filter(|a| **a == "create_clinic").count(), 2);
    let revokes = a.json(&["audit", "list", "--action", "revoke_token"]);
    assert_eq!(
        revokes.as_array().unwrap().len(),
        1,
        "revoked twice, audited once"
    );
    assert_eq!(revokes[0]["target"], name);
    let under = a.json(&["audit", "list", "--target", &north]);
    assert_eq!(under.as_array().unwrap().len(), 1);
    assert_eq!(
        a.json(&["audit", "list", "--last", "1"])
            .as_array()
            .unwrap()
            .len(),
        1
    );
    assert_eq!(
        a.json(&["audit", "list", "--since", "2999-01-01T00:00:00Z"]),
        Value::Array(vec![])
    );
    // By actor: the admin made the clinics, the clinician its recipient.
    let admin_actor = all[0]["actor"].as_str().unwrap().to_string();
    let by_admin = a.json(&["audit", "list", "--actor", &admin_actor]);
    let by_admin = by_admin.as_array().unwrap();
    assert!(by_admin.iter().all(|e| e["actor"] == admin_actor.as_str()));
    assert_eq!(
        by_admin.len(),
        all.as_array()
            .unwrap()
            .iter()
            .filter(|e| e["actor"] == admin_actor.as_str())
            .count()
    );
    assert!(by_admin.len() < all.as_array().unwrap().len(), "{all}");
    // An age as well as a time.
    assert_eq!(a.json(&["audit", "list", "--since", "7days"]), all);
    let table = a.ok(&["audit", "list", "--action", "create_clinic"]);
    assert!(
        table.starts_with("time") && table.contains("north"),
        "{table}"
    );

    // A clinician may not administer.
    let e = a.err_as(&clinician, &["tokens", "list"]);
    assert!(e.starts_with("error: permission_denied: "), "{e}");
}

/// `trunkcal-server token create --clinic` takes the clinic's name (the
/// binary sits next to `trunkcal`; `cargo test --workspace` builds it).
#[test]
fn the_server_binary_makes_a_clinician_token_by_clinic_name() {
    let a = Admin::start();
    let north = a.ok(&["clinics", "create", "north"]).trim().to_string();
    let bin = trunkcal_server_bin();
    let db = a.srv.db().to_str().unwrap().to_string();
    let run = |clinic: &str| {
        std::process::Command::new(&bin)
            .args(["token", "create", "--role", "clinician", "--clinic", clinic])
            .args(["--label", "cli", "--db", &db])
            .output()
            .unwrap()
    };
    for which in [
        "north",
        north.as_str(),
        north.trim_start_matches("clinics/"),
    ] {
        let out = run(which);
        assert!(out.status.success(), "{which}: {out:?}");
        let secret = String::from_utf8(out.stdout).unwrap();
        let secret = secret.lines().last().unwrap();
        let whoami = a.ok_as(secret, &["recipients", "list"]);
        assert!(whoami.starts_with("name"), "{whoami}");
    }
    let out = run("west");
    assert!(!out.status.success());
    assert_eq!(
        String::from_utf8(out.stderr).unwrap().trim_end(),
        "error: --clinic: no clinic is named \"west\" (give its display name or clinics/ID; \
         `trunkcal clinics list` shows them, `trunkcal clinics create NAME` makes one)"
    );
}

/// `trunkcal-server` beside the `trunkcal` binary under test.
pub fn trunkcal_server_bin() -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_BIN_EXE_trunkcal"))
        .parent()
        .unwrap()
        .to_path_buf();
    let bin = dir.join(format!("trunkcal-server{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} is missing: build it first (cargo build --release -p trunkcal-server)",
        bin.display()
    );
    bin
}

/// `--insecure-local` off loopback is refused before the database file is
/// made, so the mistake leaves nothing behind.
#[test]
fn insecure_local_off_loopback_is_refused_before_the_database_exists() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("never.db");
    let out = std::process::Command::new(trunkcal_server_bin())
        .args(["--insecure-local", "--listen", "0.0.0.0:0", "--db"])
        .arg(&db)
        .env("TRUNKCAL_LOG_FORMAT", "text")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert_eq!(
        err,
        "error: --insecure-local serves without authentication, so it only binds loopback; \
         0.0.0.0:0 is not\n"
    );
    assert!(!db.exists(), "no database file was created");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// The server's log has colour codes on a terminal and none on a pipe (a
/// log file or a collector).
#[test]
fn the_server_log_is_coloured_on_a_terminal_only() {
    use std::io::BufRead as _;
    use std::process::{Command, Stdio};
    let dir = tempfile::tempdir().unwrap();
    // The insecure mode's warning (the first log line of a fresh start),
    // with the server's stderr on a pseudo-terminal (util-linux `script`,
    // which passes its SIGTERM on to the server) or on a pipe.
    let warning = |db: &str, on_a_terminal: bool| {
        let serve = format!(
            "exec {} --insecure-local --listen 127.0.0.1:0 --db {}",
            trunkcal_server_bin().display(),
            dir.path().join(db).display()
        );
        let (mut cmd, shell) = if on_a_terminal {
            (
                Command::new("script"),
                vec!["-qfec", serve.as_str(), "/dev/null"],
            )
        } else {
            (Command::new("sh"), vec!["-c", serve.as_str()])
        };
        let mut child = cmd
            .args(shell)
            .env_remove("RUST_LOG")
            .env_remove("TRUNKCAL_LOG_FORMAT")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let out: Box<dyn std::io::Read> = if on_a_terminal {
            Box::new(child.stdout.take().unwrap())
        } else {
            Box::new(child.stderr.take().unwrap())
        };
        let line = std::io::BufReader::new(out)
            .lines()
            .map(Result::unwrap)
            .find(|l| l.contains("--insecure-local: NO AUTHENTICATION"))
            .unwrap_or_default();
        let stop = Command::new("kill")
            .arg(child.id().to_string())
            .status()
            .unwrap();
        assert!(stop.success());
        child.wait().unwrap();
        line
    };
    let tty = warning("tty.db", true);
    assert!(tty.contains("\u{1b}["), "coloured on a terminal: {tty:?}");
    let piped = warning("pipe.db", false);
    assert!(
        !piped.is_empty() && !piped.contains('\u{1b}'),
        "plain on a pipe: {piped:?}"
    );
}
