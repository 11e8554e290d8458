//! The fuzz campaign's fast mode: `lodestar fuzz` on every target with a
//! few thousand cases each, as a process. Every case must end in a valid
//! result or an error that names its file or field: no panic, no hang.
//! The long run (>= 10^6 cases) is the same command with more cases
//! (README, "Fuzzing").

use std::path::PathBuf;

use lodestar_tests::lodestar;
use serde_json::Value;

fn seeds() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/fuzz-seeds")
}

/// Runs `cases` cases of `target` and checks the counts.
fn fuzz(target: &str, cases: u64) {
    let out = std::env::temp_dir().join(format!(
        "lodestar-fuzz-test-{}-{target}",
        std::process::id()
    ));
    let run = lodestar(&[
        "fuzz",
        "--target",
        target,
        "--cases",
        &cases.to_string(),
        "--seed",
        "1",
        "--seeds",
        seeds().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    let report: Value = serde_json::from_slice(&run.stdout)
        .unwrap_or_else(|e| panic!("fuzz {target}: no JSON on stdout ({e}):\n{stderr}"));
    let t = &report["targets"][0];
    assert_eq!(t["target"], target);
    assert_eq!(t["cases"].as_u64(), Some(cases), "{stderr}");
    assert_eq!(
        t["panics"].as_u64(),
        Some(0),
        "fuzz {target} panicked:\n{stderr}"
    );
    assert_eq!(
        t["hangs"].as_u64(),
        Some(0),
        "fuzz {target} hung:\n{stderr}"
    );
    assert_eq!(
        t["unnamed_errors"].as_u64(),
        Some(0),
        "fuzz {target}: errors that name neither file nor field:\n{stderr}"
    );
    assert!(run.status.success(), "fuzz {target} failed:\n{stderr}");
    let (valid, errors) = (t["valid"].as_u64().unwrap(), t["errors"].as_u64().unwrap());
    assert_eq!(valid + errors, cases);
    // The unmutated seeds (one case in sixteen) and harmless edits load: a
    // target refusing everything would test nothing past its first check.
    assert!(
        valid >= cases / 32,
        "fuzz {target}: only {valid} valid of {cases}:\n{stderr}"
    );
    // And the mutations reach more than one check.
    let kinds = t["errors_by_kind"].as_object().unwrap();
    assert!(kinds.len() >= 2, "fuzz {target}: error kinds {kinds:?}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn map_files_fuzzed() {
    fuzz("map", 3000);
}

#[test]
fn world_folders_fuzzed() {
    fuzz("world", 300);
}

#[test]
fn camera_yaml_fuzzed() {
    fuzz("camera", 3000);
}

#[test]
fn datasets_fuzzed() {
    fuzz("dataset", 1000);
}

#[test]
fn messages_fuzzed() {
    fuzz("messages", 5000);
}

#[test]
fn scenario_files_fuzzed() {
    fuzz("scenario", 3000);
}

#[test]
fn pose_csv_fuzzed() {
    fuzz("pose", 3000);
}

#[test]
fn an_unknown_target_is_refused_with_the_list() {
    let run = lodestar(&["fuzz", "--target", "nope", "--cases", "1"]);
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("'nope'") && stderr.contains("messages"),
        "{stderr}"
    );
}
