//! Each stage alone, fed at the nominal rate: a paced lockstep flight of the
//! default scenario (`lodestar run --mode lockstep --paced`). The source waits
//! for each tick's command and for the tick's wall-clock slot, so each stage
//! serves one input at a time, 10 times a second, with no other stage running
//! beside it; the inputs are the same for every run of the seed (a recording
//! in effect). Writes `stages.json`, the table and `stages.png`.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::{json, Value};

use crate::pipeline::supervisor::STAGES;

/// `lodestar bench stages`
#[derive(Args, Clone, Debug)]
pub struct StagesArgs {
    /// Seconds of flight.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Output folder.
    #[arg(long, default_value = "out/bench")]
    pub out: PathBuf,
}

/// Runs `lodestar run` with `args` and returns its report.
pub fn run_pipeline(args: &[String], out: &std::path::Path) -> Result<Value> {
    let exe = std::env::current_exe()?;
    let status = Command::new(exe)
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .status()
        .context("starting lodestar run")?;
    if !status.success() {
        bail!("lodestar run {} failed ({status})", args.join(" "));
    }
    let text = std::fs::read_to_string(out.join("report.json"))?;
    Ok(serde_json::from_str(&text)?)
}

/// Runs the benchmark.
pub fn run(args: &StagesArgs) -> Result<()> {
    let dir = args.out.join("stages-run");
    let report = run_pipeline(
        &[
            "--mode".into(),
            "lockstep".into(),
            "--paced".into(),
            "--duration".into(),
            args.seconds.to_string(),
            "--run".into(),
            format!("bench-stages-{}", std::process::id()),
        ],
        &dir,
    )?;
    let mut stages = serde_json::Map::new();
    println!(
        "{:<9} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>12}",
        "stage",
        "count",
        "p50 ms",
        "p90 ms",
        "p99 ms",
        "p99.9 ms",
        "max ms",
        "deadline",
        "margin p99.9"
    );
    for s in STAGES {
        let v = &report["stages"][s];
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let deadline = f("deadline_us");
        let entry = json!({
            "p50_us": f("p50_us"), "p90_us": f("p90_us"), "p99_us": f("p99_us"),
            "p999_us": f("p999_us"), "max_us": f("max_us"), "deadline_us": deadline,
            "margin_p99_us": deadline - f("p99_us"), "margin_p999_us": deadline - f("p999_us"),
            "margin_max_us": deadline - f("max_us"), "count": v["count"],
        });
        println!(
            "{:<9} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>8.0}ms {:>10.1}ms",
            s,
            v["count"],
            f("p50_us") / 1e3,
            f("p90_us") / 1e3,
            f("p99_us") / 1e3,
            f("p999_us") / 1e3,
            f("max_us") / 1e3,
            deadline / 1e3,
            (deadline - f("p999_us")) / 1e3
        );
        stages.insert(s.into(), entry);
    }
    let out = json!({
        "stages": stages,
        "method": "paced lockstep flight of the default scenario: one stage at a time, one input per 100 ms tick",
        "seconds": args.seconds,
        "end_to_end": report["end_to_end"],
    });
    std::fs::create_dir_all(&args.out)?;
    let path = args.out.join("stages.json");
    std::fs::write(&path, serde_json::to_string_pretty(&out)?)?;
    std::fs::copy(dir.join("latency.png"), args.out.join("stages.png"))?;
    println!("wrote {} and stages.png", path.display());
    Ok(())
}
