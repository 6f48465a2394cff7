//! The library must link without the server: a phone companion or a lab
//! script that depends on `trunkcal` gets no database, no server and no
//! command-line crates. Checked with `cargo tree` on what the library links
//! (its normal dependencies, every feature).

use std::process::Command;

/// What the CLI (trunkcal-cli) or the server may use and the library may not.
const FORBIDDEN: [&str; 8] = [
    "trunkcal-server",
    "trunkcal-cli",
    "sqlx",
    "libsqlite3-sys",
    "tracing-subscriber",
    "clap",
    "plotters",
    "indicatif",
];

/// The packages `package` links, one per line as `cargo tree` names them.
fn linked(package: &str) -> Vec<String> {
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/../Cargo.toml");
    let out = Command::new(env!("CARGO"))
        .args(["tree", "--offline", "--locked", "--manifest-path", manifest])
        .args(["-p", package, "-e", "normal", "--all-features"])
        .args(["--prefix", "none", "--format", "{p}"])
        .output()
        .expect("cargo runs");
    assert!(
        out.status.success(),
        "cargo tree: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .expect("UTF-8")
        .lines()
        .filter_map(|l| l.split(' ').next())
        .map(str::to_string)
        .collect()
}

#[test]
fn the_library_links_without_the_server() {
    // The check sees what it should: the CLI does link the server (for
    // `demo`), the library the engine and the proto crate.
    assert!(
        linked("trunkcal-cli")
            .iter()
            .any(|p| p == "trunkcal-server")
    );
    let lib = linked("trunkcal");
    for needed in ["trunkcal-engine", "trunkcal-proto"] {
        assert!(lib.iter().any(|p| p == needed), "{needed}: {lib:?}");
    }
    let found: Vec<&str> = FORBIDDEN
        .into_iter()
        .filter(|f| lib.iter().any(|p| p == f))
        .collect();
    assert!(
        found.is_empty(),
        "the client library must not depend on {found:?} (see `cargo tree -p trunkcal -i NAME`)"
    );
}
