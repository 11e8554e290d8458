//! `lodestar fuzz`: the fuzz campaign over every parser and message
//! (README, "Fuzzing"). The library targets come from `lodestar-fuzzing`;
//! the scenario TOML and the `lodestar pose` CSV, whose parsers live in the
//! launcher, are targets here.
//!
//! `lodestar fuzz [--cases N] [--seed S] [--target T|all] [--timeout-ms MS]
//! [--seeds DIR] [--out DIR]` prints a table on stderr and one JSON object
//! on stdout (cases, errors by kind, panics and hangs per target), saves
//! each crashing or hanging input under `OUT/crashes/` or `OUT/hangs/`, and
//! exits 1 on any panic or hang.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;
use lodestar_fuzzing::files::{copy_tree, kind_of_file};
use lodestar_fuzzing::runner::kind_of_message;
use lodestar_fuzzing::{Options, Rejected, SeedFile, Target};
use lodestar_geometry::{estimate_pose, PinholeCamera, PoseOptions};

use crate::correspondences_csv;
use crate::pipeline::scenario::{resolve, ScenarioFile};

/// Flags of `lodestar fuzz`.
#[derive(Args)]
pub struct FuzzArgs {
    /// Cases per target.
    #[arg(long, default_value_t = 10_000)]
    cases: u64,
    /// Campaign seed: the same seed runs the same cases.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// One target (map, world, camera, dataset, messages, scenario, pose) or `all`.
    #[arg(long, default_value = "all")]
    target: String,
    /// A case taking longer than this is a hang, ms.
    #[arg(long, default_value_t = 5000)]
    timeout_ms: u64,
    /// Folder of the seed files.
    #[arg(long, default_value = "tests/data/fuzz-seeds")]
    seeds: PathBuf,
    /// Where crashing and hanging inputs are saved.
    #[arg(long, default_value = "out/fuzz")]
    out: PathBuf,
}

/// The error with its causes, as `lodestar` prints it.
fn rejected(e: anyhow::Error) -> Rejected {
    Rejected {
        kind: kind_of_message(&e.root_cause().to_string()),
        message: format!("{e:#}"),
    }
}

/// Seed files of `sub` copied into the scratch folder.
fn copied(seeds: &Path, sub: &str, scratch: &Path) -> Result<Vec<SeedFile>, String> {
    copy_tree(&seeds.join(sub), scratch)?
        .into_iter()
        .map(|f| {
            let bytes = std::fs::read(scratch.join(&f))
                .map_err(|e| format!("seed {}: {e}", scratch.join(&f).display()))?;
            Ok(SeedFile {
                name: f.to_string_lossy().into_owned(),
                kind: kind_of_file(&f),
                bytes,
            })
        })
        .collect()
}

/// A scenario file: parsed (unknown keys refused) and resolved into a
/// validated pipeline config with its reference trajectory, as `lodestar run --scenario` does.
struct ScenarioToml;

impl Target for ScenarioToml {
    fn name(&self) -> &'static str {
        "scenario"
    }
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String> {
        copied(seeds, "scenario", scratch)
    }
    fn run(&self, scratch: &Path, file: &SeedFile, _bytes: &[u8]) -> Result<(), Rejected> {
        let path = scratch.join(&file.name);
        let parsed = ScenarioFile::load(&path).map_err(rejected)?;
        let config = resolve(Some((&path, parsed))).map_err(rejected)?;
        config.reference().map_err(rejected)?;
        config.launch_state().map_err(rejected)?;
        Ok(())
    }
}

/// The `lodestar pose` CSV: parsed, then P3P-RANSAC on it with the seeds' camera.
struct PoseCsv;

impl Target for PoseCsv {
    fn name(&self) -> &'static str {
        "pose"
    }
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String> {
        copied(seeds, "pose", scratch)
    }
    fn run(&self, scratch: &Path, file: &SeedFile, _bytes: &[u8]) -> Result<(), Rejected> {
        let path = scratch.join(&file.name);
        let data = correspondences_csv::read(&path).map_err(rejected)?;
        // The camera of the seeds (tests/data/fuzz-seeds/pose/README).
        let camera = PinholeCamera::new(800.0, 800.0, 320.0, 240.0);
        let fix = estimate_pose(
            &camera,
            &data.pixels,
            &data.points,
            &PoseOptions::default(),
            None,
        )
        .map_err(|e| Rejected {
            kind: lodestar_fuzzing::runner::kind_of_debug(&format!("{e:?}")),
            message: format!("no pose from {}: {e}", path.display()),
        })?;
        assert!(
            fix.pose.centre.iter().all(|v| v.is_finite()),
            "a pose from a parsed CSV is not finite: {:?}",
            fix.pose
        );
        Ok(())
    }
}

/// Every target, in the order they run.
fn targets() -> Vec<Arc<dyn Target>> {
    let mut all = lodestar_fuzzing::library_targets();
    all.push(Arc::new(ScenarioToml));
    all.push(Arc::new(PoseCsv));
    all
}

/// Runs the command.
pub fn run(args: &FuzzArgs) -> Result<()> {
    let all = targets();
    let chosen: Vec<Arc<dyn Target>> = if args.target == "all" {
        all
    } else {
        let names: Vec<&str> = all.iter().map(|t| t.name()).collect();
        match all.iter().find(|t| t.name() == args.target) {
            Some(t) => vec![t.clone()],
            None => bail!(
                "--target '{}': expected all or one of {}",
                args.target,
                names.join(", ")
            ),
        }
    };
    if args.cases == 0 {
        bail!("--cases must be at least 1");
    }
    if args.timeout_ms == 0 {
        bail!("--timeout-ms must be at least 1");
    }
    if !args.seeds.is_dir() {
        bail!(
            "--seeds {}: no such folder (run from the repository root, or pass the seed folder)",
            args.seeds.display()
        );
    }
    let options = Options {
        cases: args.cases,
        seed: args.seed,
        timeout: Duration::from_millis(args.timeout_ms),
        seeds: args.seeds.clone(),
        out: args.out.clone(),
        max_hangs: 5,
    };
    let report = lodestar_fuzzing::run_all(&chosen, &options, &|target, done| {
        if done % 10_000 == 0 {
            eprintln!("fuzz {target}: {done} cases");
        }
    })
    .map_err(anyhow::Error::msg)?;
    eprint!("{}", report.table());
    println!("{}", serde_json::to_string_pretty(&report)?);
    if report.panics > 0 || report.hangs > 0 {
        bail!(
            "{} panics and {} hangs in {} cases (inputs saved under {})",
            report.panics,
            report.hangs,
            report.cases,
            args.out.display()
        );
    }
    Ok(())
}
