//! The README's shell blocks, run as written, in order, in one fresh
//! directory, against the binaries under test, so the README cannot rot.
//!
//! The rules (stated in the README's "The README is a test"):
//! - every fenced block is tagged: ```` ```sh ```` runs, ```` ```sh skip: REASON ````
//!   is skipped for that (non-empty) reason, ```` ```text ```` and ```` ```json ````
//!   are not commands; an untagged block or another tag fails this test;
//! - `cargo build --release && ` in front of a line is dropped (this test's
//!   own build made the binaries) and `target/release` is the directory of
//!   the binaries under test;
//! - the port `50051` becomes a free port, so the test never meets a server
//!   someone else is running: in the blocks' text, and as the servers' and
//!   the CLI's default (`TRUNKCAL_LISTEN`, `TRUNKCAL_SERVER` are set to it);
//! - a line starting with `! ` must fail;
//! - all run blocks are one `bash` script (`set -euo pipefail`), so shell
//!   variables carry over; background jobs are killed at the end.

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;
use wait_timeout::ChildExt as _;

/// How long the whole README may take before the test gives up.
const LIMIT: Duration = Duration::from_secs(600);

#[derive(Debug, PartialEq)]
enum Block {
    Run { line: usize, body: Vec<String> },
    Skip { line: usize, reason: String },
    Text,
}

/// The fenced blocks of `md`, or the line of the first one this runner
/// cannot classify.
fn blocks(md: &str) -> Result<Vec<Block>, String> {
    let mut out = Vec::new();
    let mut lines = md.lines().enumerate();
    while let Some((i, l)) = lines.next() {
        let Some(info) = l.strip_prefix("```") else {
            continue;
        };
        let line = i + 1;
        let mut body = Vec::new();
        for (_, l) in lines.by_ref() {
            if l.trim_end() == "```" {
                break;
            }
            body.push(l.to_string());
        }
        let info = info.trim();
        out.push(match info.split_whitespace().next() {
            Some("sh") => match info["sh".len()..].trim().strip_prefix("skip:") {
                None if info == "sh" => Block::Run { line, body },
                Some(reason) if !reason.trim().is_empty() => Block::Skip {
                    line,
                    reason: reason.trim().to_string(),
                },
                _ => {
                    return Err(format!(
                        "README.md line {line}: {l:?}: a skipped block says why (```sh skip: REASON)"
                    ));
                }
            },
            Some("text" | "json") => Block::Text,
            _ => {
                return Err(format!(
                    "README.md line {line}: {l:?}: tag the block ```sh (run by this test), \
                     ```sh skip: REASON, or ```text"
                ));
            }
        });
    }
    Ok(out)
}

/// One bash script of the run blocks, rewritten by the rules above.
fn script(blocks: &[Block], bin_dir: &Path, port: u16) -> String {
    let mut s = String::from(
        "set -euo pipefail\n\
         README_LINE=0\n\
         trap 'echo \"README.md: the block at line $README_LINE failed (exit $?)\" >&2' ERR\n\
         trap 'kill $(jobs -p) 2>/dev/null || true; wait || true' EXIT\n",
    );
    for b in blocks {
        let Block::Run { line, body } = b else {
            continue;
        };
        s.push_str(&format!(
            "README_LINE={line}\necho '## README.md line {line}' >&2\n"
        ));
        let text = body
            .join("\n")
            .replace("cargo build --release && ", "")
            .replace("target/release", bin_dir.to_str().expect("a UTF-8 path"))
            .replace("50051", &port.to_string());
        // `! cmd` must fail; bash's own `!` would never stop the script.
        let mut joined = String::new();
        for l in text.split_inclusive('\n') {
            joined.push_str(l);
        }
        let mut logical: Vec<String> = Vec::new();
        for l in joined.lines() {
            match logical.last_mut() {
                Some(prev) if prev.ends_with('\\') => {
                    prev.push('\n');
                    prev.push_str(l);
                }
                _ => logical.push(l.to_string()),
            }
        }
        for l in logical {
            match l.strip_prefix("! ") {
                Some(cmd) => {
                    let cmd = cmd.split(" #").next().unwrap_or(cmd).trim_end();
                    s.push_str(&format!(
                        "if {cmd}; then echo \"README.md line {line}: expected to fail: {}\" >&2; false; fi\n",
                        cmd.replace('"', "\\\"").replace('$', "\\$")
                    ));
                }
                None => {
                    s.push_str(&l);
                    s.push('\n');
                }
            }
        }
    }
    s
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn bin_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_BIN_EXE_trunkcal"))
        .parent()
        .unwrap()
        .to_path_buf();
    let server = dir.join(format!("trunkcal-server{}", std::env::consts::EXE_SUFFIX));
    assert!(
        server.exists(),
        "{} is missing: build it first (cargo build --release -p trunkcal-server)",
        server.display()
    );
    dir
}

#[test]
fn every_readme_block_runs_as_written() {
    let md = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../README.md"))
        .unwrap();
    let blocks = blocks(&md).unwrap_or_else(|e| panic!("{e}"));
    let run = blocks
        .iter()
        .filter(|b| matches!(b, Block::Run { .. }))
        .count();
    for b in &blocks {
        if let Block::Skip { line, reason } = b {
            println!("README.md line {line}: skipped: {reason}");
        }
    }
    assert!(
        run >= 4,
        "the README's workflows are run blocks: {blocks:?}"
    );
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let sh = script(&blocks, &bin_dir(), port);
    std::fs::write(dir.path().join("readme.sh"), &sh).unwrap();

    let mut cmd = Command::new("bash");
    cmd.arg("readme.sh")
        .current_dir(dir.path())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .env("RUST_BACKTRACE", "0");
    for (k, _) in std::env::vars() {
        if k.starts_with("TRUNKCAL_") {
            cmd.env_remove(k);
        }
    }
    cmd.env("TRUNKCAL_LISTEN", format!("127.0.0.1:{port}"))
        .env("TRUNKCAL_SERVER", format!("http://127.0.0.1:{port}"));
    let mut child = cmd.spawn().expect("bash runs");
    // Read both pipes while waiting, so a chatty block cannot fill one.
    let mut stdout = child.stdout.take().unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let out_t = std::thread::spawn(move || {
        let mut s = String::new();
        stdout.read_to_string(&mut s).map(|_| s)
    });
    let err_t = std::thread::spawn(move || {
        let mut s = String::new();
        stderr.read_to_string(&mut s).map(|_| s)
    });
    // Blocks until the script exits or the limit passes (no polling).
    let status = match child.wait_timeout(LIMIT).unwrap() {
        Some(status) => status,
        None => {
            let _ = child.kill();
            panic!("the README's blocks took over {LIMIT:?}");
        }
    };
    let out = out_t.join().unwrap().unwrap();
    let err = err_t.join().unwrap().unwrap();
    println!("{out}");
    assert!(status.success(), "the README failed:\n{err}");
    // The server's log went to a pipe: no colour codes in it.
    assert!(
        !err.contains('\u{1b}'),
        "colour codes off a terminal:\n{err}"
    );
    assert!(
        err.contains("error: permission_denied: "),
        "the device token's refusal is shown:\n{err}"
    );
    // Every run block was reached, and the files they promise were written.
    for b in &blocks {
        if let Block::Run { line, .. } = b {
            assert!(
                err.contains(&format!("## README.md line {line}\n")),
                "the block at line {line} never ran:\n{err}"
            );
        }
    }
    for file in [
        "fused.csv",
        "back.csv",
        "figures/pitch.png",
        "figures/roll.png",
        "figures/weights.png",
        "drift/drift.png",
        "mocap.json",
        "clinic.json",
        "paper.json",
    ] {
        let len = std::fs::metadata(dir.path().join(file))
            .map(|m| m.len())
            .unwrap_or(0);
        assert!(len > 0, "the README's blocks wrote no {file}");
    }
}

#[test]
fn the_rules_classify_blocks() {
    let md = "a\n```sh\necho 1\n```\n```sh skip: needs x\ny\n```\n```text\nz\n```\n";
    assert_eq!(
        blocks(md).unwrap(),
        vec![
            Block::Run {
                line: 2,
                body: vec!["echo 1".into()]
            },
            Block::Skip {
                line: 5,
                reason: "needs x".into()
            },
            Block::Text
        ]
    );
    assert_eq!(
        blocks("```\nls\n```\n").unwrap_err(),
        "README.md line 1: \"```\": tag the block ```sh (run by this test), ```sh skip: REASON, or ```text"
    );
    assert!(blocks("```sh skip:\nls\n```\n").is_err());
    let sh = script(
        &blocks(
            "```sh\ncargo build --release && B=target/release\n! $B/x --port 50051 # no\n```\n",
        )
        .unwrap(),
        Path::new("/bin"),
        7,
    );
    assert!(sh.contains("\nB=/bin\n"), "{sh}");
    assert!(
        sh.contains("if $B/x --port 7; then echo \"README.md line 1: expected to fail: \\$B/x --port 7\" >&2; false; fi"),
        "{sh}"
    );
}
