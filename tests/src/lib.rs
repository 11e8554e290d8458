//! Helpers for tests that start lodestar's real binaries.
#![deny(missing_docs)]

pub mod flight;

use std::path::PathBuf;
use std::process::{Command, Output};

/// Path of a binary built in the same profile as the running test
/// (`target/<profile>/<name>`). Panics with a clear message when it is missing.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --workspace` in the same profile before the tests",
        path.display()
    );
    path
}

/// Runs the `lodestar` binary with `args`.
pub fn lodestar(args: &[&str]) -> Output {
    Command::new(binary("lodestar"))
        .args(args)
        .output()
        .expect("lodestar starts")
}

/// Runs the `lodestar` binary with `args` and panics with its stderr unless it succeeds.
pub fn lodestar_ok(args: &[&str]) -> Output {
    let out = lodestar(args);
    assert!(
        out.status.success(),
        "lodestar {} failed:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The seed of the pipeline flights under test: `LODESTAR_TEST_SEED` when set
/// (so a flight the defaults were not tuned on can be tried with one
/// variable), else 1, the seed whose figures the tests' comments quote.
pub fn flight_seed() -> u64 {
    std::env::var("LODESTAR_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
}
