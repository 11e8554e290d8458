//! The stage loops' heap allocations after warm-up (issue 15), counted by
//! the global allocator every stage binary installs
//! (`lodestar_stage::allocations`) and written to each stage's record.

use std::process::{Command, Stdio};

use lodestar_tests::binary;
use lodestar_tests::flight::{default_scenario, run_name, scratch, succeed};

fn allocations(dir: &std::path::Path, stage: &str) -> serde_json::Value {
    let path = dir.join("stages").join(format!("{stage}-0.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: serde_json::Value = serde_json::from_str(&text).expect("stage record is JSON");
    v["extra"]["allocations"].clone()
}

#[test]
fn stage_loops_allocate_what_their_record_says() {
    let dir = scratch("allocations");
    let scenario = default_scenario(&dir);
    let run = run_name("allocations");
    let out = Command::new(binary("lodestar"))
        .args([
            "run",
            "--mode",
            "lockstep",
            "--duration",
            "25",
            "--spares",
            "off",
        ])
        .arg("--scenario")
        .arg(&scenario)
        .arg("--out")
        .arg(&dir)
        .arg("--run")
        .arg(&run)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .expect("lodestar run");
    succeed(out, "lockstep flight, 25 s");
    // The launcher removes the run's wake board when the flight ends.
    let board = lodestar_stage::wake::board_path(&run);
    assert!(!board.exists(), "{} left behind", board.display());
    let count =
        |a: &serde_json::Value, k: &str| a[k].as_u64().unwrap_or_else(|| panic!("{k} in {a}"));
    for stage in ["source", "features", "ransac", "pkf", "control"] {
        let a = allocations(&dir, stage);
        assert_eq!(
            a["counted"], true,
            "{stage}: the counting allocator is not installed: {a}"
        );
        // 251 ticks, 100 warm-up steps: well over 100 steps are counted.
        assert!(count(&a, "steps") >= 100, "{stage}: {a}");
        // iceoryx2 0.10 allocates the shared state of each sample it loans:
        // one allocation per publish, and a step publishes at most three
        // messages (the source: frame, tick, truth).
        assert!(count(&a, "iceoryx2_max_per_step") <= 3, "{stage}: {a}");
    }
    // The command loop allocates nothing of its own.
    let control = allocations(&dir, "control");
    assert_eq!(count(&control, "total"), 0, "control allocates: {control}");
    // The source allocates only when rayon's job queue takes a new block
    // (one in about 63 frames it renders); measured: 1 in 82 steps.
    let source = allocations(&dir, "source");
    assert!(
        count(&source, "steps_allocating") * 30 <= count(&source, "steps"),
        "source allocates in many steps: {source}"
    );
    // Not yet allocation-free (measured 2026-12-18, per step after warm-up):
    // features 184 (keypoints, descriptors, candidate lists), ransac 11 and
    // pkf 16 (dynamic matrices and sample vectors). Bounds that catch a
    // regression, not the target of zero.
    for (stage, most) in [("features", 1000), ("ransac", 60), ("pkf", 80)] {
        let a = allocations(&dir, stage);
        assert!(count(&a, "max_per_step") <= most, "{stage}: {a}");
    }
}
