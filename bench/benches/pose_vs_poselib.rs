//! lodestar's RANSAC against PoseLib's at 75-85% outliers, 500 and 800
//! correspondences (issue 15, item 4): prints the table and writes
//! `out/bench/pose_vs_poselib.json`. PoseLib runs in the pinned venv that
//! `tests/python/venv.sh` makes in target/pyvenv.
//!
//! `cargo bench -p lodestar-bench --bench pose_vs_poselib [-- --problems N --reps R]`

use lodestar_bench::pose_vs_poselib::{run, Config};

fn main() {
    let mut config = Config::default();
    let args: Vec<String> = std::env::args().collect();
    let mut i = 1;
    while i < args.len() {
        let value = |i: usize| -> usize {
            args.get(i + 1)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| {
                    eprintln!("{} needs a positive integer", args[i]);
                    std::process::exit(2)
                })
        };
        match args[i].as_str() {
            "--problems" => {
                config.problems = value(i);
                i += 1;
            }
            "--reps" => {
                config.reps = value(i);
                i += 1;
            }
            // cargo bench passes --bench; nothing else is ours.
            _ => {}
        }
        i += 1;
    }
    if config.problems == 0 || config.reps == 0 {
        eprintln!("--problems and --reps must be at least 1");
        std::process::exit(2);
    }
    if let Err(e) = run(&config) {
        eprintln!("pose_vs_poselib: {e}");
        std::process::exit(1);
    }
}
