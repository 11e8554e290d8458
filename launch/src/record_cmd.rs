//! `lodestar record --scenario S [--duration D] --out DIR`: flies the
//! scenario's simulated flight through the whole pipeline in lockstep (so
//! it is the very flight `lodestar run --mode lockstep` flies with that
//! seed) and writes it as a recorded-flight dataset: every frame as a
//! lossless PNG, the acceleration flown each tick, the local truth, the
//! camera as `camera.yaml` and `dataset.json`. The run's own report and
//! trace go to `DIR/run/`. Replaying the dataset (`replay = "DIR"`) with the
//! same seed gives that flight again.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use lodestar_calibration::CameraCalibration;
use lodestar_dataset::{DatasetWriter, Initial, Manifest};
use lodestar_geometry::PinholeCamera;

use crate::pipeline::launcher::launch;
use crate::pipeline::run_cmd::{prepare, RunArgs};

/// `lodestar record`
#[derive(Args, Clone, Debug)]
pub struct RecordArgs {
    /// Scenario file (TOML); default: the built-in default scenario.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Seconds of flight; default: the whole route.
    #[arg(long)]
    pub duration: Option<f64>,
    /// The dataset folder to write (must not hold a dataset already).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of wind, camera jitter, initial error and RANSAC.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// CPUs to pin the stage processes to, e.g. 0,1; default: every CPU this
    /// process may use.
    #[arg(long, value_delimiter = ',')]
    pub cores: Vec<usize>,
    /// Name of the run (prefixes its services).
    #[arg(long, default_value = "record")]
    pub run: String,
}

/// Runs the command.
pub fn run(args: &RecordArgs) -> Result<()> {
    let out =
        std::path::absolute(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    for name in ["dataset.json", "frames.csv", "motion.csv", "truth.csv"] {
        if out.join(name).exists() {
            bail!(
                "--out {}: holds a dataset already ({name}); remove it or choose another folder",
                out.display()
            );
        }
    }
    let run_args = RunArgs {
        duration: args.duration,
        cores: if args.cores.is_empty() {
            crate::pipeline::process::available_cores()
        } else {
            args.cores.clone()
        },
        spares: true,
        ..RunArgs::lockstep(
            args.scenario.clone(),
            args.seed,
            out.join("run"),
            args.run.clone(),
        )
    };
    let mut config = prepare(&run_args)?;
    if config.replay.is_some() {
        bail!("the scenario replays a recorded flight; record flies a simulated one");
    }
    crate::pipeline::preflight::run(&config)?.require(&config)?;
    config.record = Some(out.clone());
    let path = config.out.join("pipeline.json");
    std::fs::write(&path, serde_json::to_string_pretty(&config)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let summary = launch(&run_args.launch_options(&config), &config)?;

    let start = config.launch_state()?;
    let manifest = Manifest {
        version: 1,
        world: config.world.clone(),
        map: config.map.clone(),
        camera: "camera.yaml".into(),
        video: None,
        initial: Initial {
            position: [start[0], start[1], start[2]],
            velocity: [start[3], start[4], start[5]],
            sigma: config.initial_sigma,
            // The filter's initial error was drawn with the seed: a replay draws it again.
            draw_error: true,
        },
    };
    let c = &config.camera;
    let calibration = CameraCalibration::pinhole(
        c.width,
        c.height,
        PinholeCamera::new(c.fx, c.fy, c.cx, c.cy),
    );
    DatasetWriter::finish(&out, &manifest, &calibration)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("{summary}");
    println!(
        "lodestar: recorded {} ticks of '{}' (seed {}) into {}",
        config.ticks,
        config.scenario,
        config.seed,
        out.display()
    );
    Ok(())
}
