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
        // iceoryx2 0.10's `ipc::Service` allocates the shared state of each
        // sample it loans; lodestar's service type recycles those blocks
        // (`lodestar_stage::service`), so no loan after warm-up allocates.
        assert_eq!(count(&a, "iceoryx2_max_per_step"), 0, "{stage}: {a}");
        // No step after warm-up allocates: the loops reuse buffers sized at
        // start (for the map, the frame and the message capacities), and the
        // source's render bands are threads started once that share no heap
        // queue. Counted on the stage's thread...
        assert_eq!(count(&a, "total"), 0, "{stage} allocates in its loop: {a}");
        // ...and on every other thread of the process while a step runs
        // (the render helpers; the record writer works beside the loop and
        // is left out). OpenCV's C++ allocations are not seen by Rust's
        // allocator.
        assert_eq!(
            count(&a, "process_total"),
            0,
            "{stage}: another thread allocates during steps: {a}"
        );
    }
}
