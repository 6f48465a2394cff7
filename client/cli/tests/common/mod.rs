//! The CLI test setup the test binaries share: the real `trunkcal` binary
//! against the shared harness's server, with the environment cleared so a
//! developer's `TRUNKCAL_*` variables cannot leak in.

// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

use std::path::Path;

use assert_cmd::Command;
use serde_json::Value;
use trunkcal_engine::session::Session;

/// A server for CLI tests.
pub(crate) struct TestServer {
    pub(crate) srv: trunkcal_e2e::BlockingServer,
    pub(crate) url: String,
}

impl TestServer {
    pub(crate) fn start() -> TestServer {
        Self::from(trunkcal_e2e::BlockingServer::start())
    }

    pub(crate) fn from(srv: trunkcal_e2e::BlockingServer) -> TestServer {
        TestServer {
            url: srv.url(),
            srv,
        }
    }

    /// `trunkcal --server URL` with a clean environment.
    pub(crate) fn cmd(&self) -> Command {
        let mut c = Command::cargo_bin("trunkcal").expect("binary builds");
        c.env_remove("TRUNKCAL_SERVER")
            .env_remove("TRUNKCAL_TOKEN")
            .env_remove("TRUNKCAL_CA")
            .env_remove("TRUNKCAL_TLS_DOMAIN")
            .env("RUST_BACKTRACE", "0")
            .args(["--server", &self.url]);
        c
    }

    /// stdout of a command that must succeed.
    pub(crate) fn ok(&self, args: &[&str]) -> String {
        let out = self.cmd().args(args).output().unwrap();
        assert!(
            out.status.success(),
            "trunkcal {args:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    }

    /// The one JSON line of `--json ARGS`.
    pub(crate) fn json(&self, args: &[&str]) -> Value {
        let mut all = vec!["--json"];
        all.extend_from_slice(args);
        let out = self.ok(&all);
        assert_eq!(out.trim().lines().count(), 1, "one JSON line: {out}");
        serde_json::from_str(out.trim()).unwrap()
    }

    pub(crate) fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.srv.block_on(f)
    }

    /// stderr of a command that must fail.
    pub(crate) fn err(&self, args: &[&str]) -> String {
        let out = self.cmd().args(args).output().unwrap();
        assert!(!out.status.success(), "trunkcal {args:?} should fail");
        String::from_utf8(out.stderr).unwrap()
    }

    /// The one line of stderr of a command that must fail.
    pub(crate) fn err_line(&self, args: &[&str]) -> String {
        one_line(&self.err(args)).to_string()
    }
}

pub(crate) fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub(crate) fn one_line(stderr: &str) -> &str {
    let t = stderr.trim_end();
    assert_eq!(t.lines().count(), 1, "one line: {stderr:?}");
    t
}

/// Every frame equal bit for bit (NaN dropouts included).
pub(crate) fn assert_bit_identical(a: &Session, b: &Session) {
    assert_eq!(a.sensors(), b.sensors());
    assert_eq!(a.len(), b.len());
    let bits = |v: Option<f64>| v.map(f64::to_bits);
    for i in 0..a.len() {
        assert_eq!(a.t(i).to_bits(), b.t(i).to_bits(), "t of frame {i}");
        assert_eq!(a.trial(i), b.trial(i));
        assert_eq!(a.label(i), b.label(i));
        assert_eq!(bits(a.ref_pitch(i)), bits(b.ref_pitch(i)), "frame {i}");
        assert_eq!(bits(a.ref_roll(i)), bits(b.ref_roll(i)), "frame {i}");
        for (x, y) in a.frame_readings(i).iter().zip(b.frame_readings(i)) {
            for c in 0..3 {
                assert_eq!(x[c].to_bits(), y[c].to_bits(), "frame {i}");
            }
        }
    }
}

/// What `trunkcal ARGS` writes (stdout and stderr together) when run on a
/// terminal, where progress is drawn: util-linux `script` gives it a
/// pseudo-terminal. The command must succeed.
pub(crate) fn on_a_terminal(args: &[&str]) -> String {
    let line = std::iter::once(env!("CARGO_BIN_EXE_trunkcal"))
        .chain(args.iter().copied())
        .collect::<Vec<_>>()
        .join(" ");
    let out = std::process::Command::new("script")
        .args(["-qec", &line, "/dev/null"])
        .env_remove("TRUNKCAL_SERVER")
        .env_remove("TRUNKCAL_TOKEN")
        .stdin(std::process::Stdio::null())
        .output()
        .expect("util-linux `script` runs");
    assert!(out.status.success(), "{line}: {out:?}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A recipient with six sensors s1-s6 and body sites; its name.
pub(crate) fn create_recipient(srv: &TestServer, code: &str) -> String {
    let out = srv.ok(&[
        "recipients",
        "create",
        "--code",
        code,
        "--name",
        "Test Person",
        "--sensors",
        "s1:right chest,s2:left chest,s3:right front abdomen,s4:left front abdomen,s5:right back,s6:left back",
    ]);
    let name = out.trim().to_string();
    assert!(name.starts_with("recipients/"), "{out}");
    name
}
