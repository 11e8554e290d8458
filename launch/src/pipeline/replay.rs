//! The scenario key `replay = "DIR"`: the recorded flight in DIR takes the
//! place of the simulated one. Its world, map, camera, initial estimate and
//! length come from the dataset; the rest of the scenario (route, filter
//! and detector settings) stays, so the control stage computes its commands
//! against the scenario's route, open loop.

use std::path::Path;

use anyhow::{Context, Result};
use lodestar_dataset::Dataset;
use lodestar_stage::{PipelineConfig, ReplayConfig};

/// Loads and checks the dataset in `dir` (tick `config.dt`) and points
/// `config` at it.
pub fn apply(config: &mut PipelineConfig, dir: &Path) -> Result<()> {
    let d = Dataset::load(dir, config.dt).with_context(|| format!("replay {}", dir.display()))?;
    let cal = &d.calibration;
    config.world = d.manifest.world.clone();
    config.map = d.manifest.map.clone();
    // The frames are undistorted to the pinhole camera of camera.yaml.
    config.camera.width = cal.width;
    config.camera.height = cal.height;
    config.camera.fx = cal.camera.fx;
    config.camera.fy = cal.camera.fy;
    config.camera.cx = cal.camera.cx;
    config.camera.cy = cal.camera.cy;
    let i = d.manifest.initial;
    config.initial_sigma = i.sigma;
    config.ticks = d.ticks(config.dt);
    config.frame_every = d.schedule(config.dt, config.ticks).frame_every;
    config.replay = Some(ReplayConfig {
        dir: d.dir.clone(),
        truth: d.truth.is_some(),
        initial: [
            i.position[0],
            i.position[1],
            i.position[2],
            i.velocity[0],
            i.velocity[1],
            i.velocity[2],
        ],
        draw_initial_error: i.draw_error,
    });
    Ok(())
}
