//! The invariants ARCHITECTURE.md promises, checked by machine so that they
//! cannot erode unnoticed:
//! - the engine is pure: no I/O, async, RPC or database crate anywhere in
//!   its dependency tree;
//! - the client library links without the server: a phone companion or a
//!   lab script that depends on `trunkcal` gets no SQLite, no server-side
//!   tonic stack, and no CLI crates;
//!
//! (That only the api layer's error mapping picks a gRPC status code is
//! checked beside it: `server/src/api/error.rs`, `statuses_are_built_only_here`.)

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace root")
        .to_path_buf()
}

/// Every crate `package` pulls in as a normal (non-dev, non-build)
/// dependency, transitively, for the host platform, with the features
/// enabled on it.
fn normal_dependencies_with_features(package: &str) -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(workspace_root())
        .args([
            "tree",
            "--offline",
            "--locked",
            "-p",
            package,
            "-e",
            "normal",
            "--prefix",
            "none",
            "-f",
            "{p} |{f}|",
        ])
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree -p {package} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut deps: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in String::from_utf8(out.stdout)
        .expect("cargo tree prints UTF-8")
        .lines()
    {
        let Some(name) = line.split_whitespace().next() else {
            continue;
        };
        if name == package {
            continue;
        }
        let features = line.split('|').nth(1).unwrap_or("");
        deps.entry(name.to_string()).or_default().extend(
            features
                .split(',')
                .filter(|f| !f.is_empty())
                .map(str::to_string),
        );
    }
    deps
}

/// The names of [`normal_dependencies_with_features`].
fn normal_dependencies(package: &str) -> BTreeSet<String> {
    normal_dependencies_with_features(package)
        .into_keys()
        .collect()
}

fn forbidden_in(deps: &BTreeSet<String>, forbidden: &[&str]) -> Vec<String> {
    deps.iter()
        .filter(|d| {
            forbidden
                .iter()
                .any(|f| d == f || d.starts_with(&format!("{f}-")))
        })
        .cloned()
        .collect()
}

#[test]
fn the_engine_has_no_io_dependencies() {
    let deps = normal_dependencies("trunkcal-engine");
    let bad = forbidden_in(
        &deps,
        &[
            "tokio",
            "tonic",
            "prost",
            "hyper",
            "h2",
            "sqlx",
            "libsqlite3",
            "tracing",
            "trunkcal",
            "mio",
            "socket2",
        ],
    );
    assert!(
        bad.is_empty(),
        "trunkcal-engine must stay pure mathematics, but depends on {bad:?}"
    );
}

#[test]
fn the_client_library_links_without_the_server() {
    let deps = normal_dependencies("trunkcal");
    let bad = forbidden_in(
        &deps,
        &[
            "trunkcal-server",
            "sqlx",
            "libsqlite3",
            "tracing-subscriber",
            "tonic-health",
            "tonic-reflection",
            "trunkcal-cli",
            "axum",
            "clap",
            "plotters",
            "indicatif",
        ],
    );
    assert!(
        bad.is_empty(),
        "the trunkcal library must link without the server and the CLI, but depends on {bad:?}"
    );
    assert!(
        deps.contains("trunkcal-engine") && deps.contains("trunkcal-proto"),
        "the client library is built on the engine and the proto: {deps:?}"
    );
    // tonic and hyper without their server side (tonic's `server` and
    // `router` features, hyper's `server`).
    let features = normal_dependencies_with_features("trunkcal");
    for (krate, server_side) in [
        ("tonic", ["server", "router"]),
        ("hyper", ["server", "server"]),
    ] {
        let on = &features[krate];
        assert!(
            server_side.iter().all(|f| !on.contains(*f)),
            "the client library links {krate} with its server side: {on:?}"
        );
    }
    // The query sees what it should: the CLI does link the server (for `demo`).
    assert!(normal_dependencies("trunkcal-cli").contains("trunkcal-server"));
}
