//! Scenario files for `lodestar run --scenario FILE` (TOML): every field is
//! optional and overrides the built-in default scenario (the Monte Carlo
//! default's route and areas over the default world). Unknown fields are
//! errors, so a typo does not silently fall back to a default.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use lodestar_montecarlo::Scenario;
use lodestar_stage::{CameraConfig, Mode, PipelineConfig};
use serde::Deserialize;

/// A scenario file's contents.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Name in the report.
    pub name: Option<String>,
    /// Tick, s.
    pub dt: Option<f64>,
    /// A frame every this many ticks.
    pub frame_every: Option<u32>,
    /// Cruise speed, m/s.
    pub speed: Option<f64>,
    /// Reference waypoints `[x, y, z]`, m.
    pub waypoints: Option<Vec<[f64; 3]>>,
    /// Observation areas `[x0, y0, x1, y1]`, m.
    pub areas: Option<Vec<[f64; 4]>>,
    /// Wind W per tick, m/s.
    pub perturbation_sigma: Option<f64>,
    /// Horizontal and vertical acceleration limits, m/s².
    pub accel_limits: Option<[f64; 2]>,
    /// Initial estimate's standard deviations.
    pub initial_sigma: Option<[f64; 6]>,
    /// World folder.
    pub world: Option<PathBuf>,
    /// Map file.
    pub map: Option<PathBuf>,
    /// In-flight detector.
    pub detector: Option<String>,
    /// Most feature points a frame.
    pub max_features: Option<usize>,
    /// Detect at the template's ground resolution.
    pub match_resolution: Option<bool>,
    /// Grid the frame's points are spread over, columns and rows.
    pub feature_grid: Option<[usize; 2]>,
    /// Guided matching coarse to fine.
    pub coarse_to_fine: Option<bool>,
    /// Ratio test: candidates this close to the best are one place, px.
    pub match_distinct_px: Option<f64>,
    /// Matches refined by patch correlation against the template.
    pub refine_matches: Option<bool>,
    /// The stages' SCHED_FIFO priorities in realtime runs.
    pub scheduling: Option<lodestar_stage::StagePriorities>,
    /// Pixel noise, px.
    pub pixel_sigma: Option<f64>,
    /// Map landmark errors, m.
    pub landmark_sigma: Option<[f64; 3]>,
    /// Most bearings a fix gives the filter.
    pub max_bearings: Option<usize>,
    /// One update per fix with the bearings' shared attitude error.
    pub shared_attitude_error: Option<bool>,
    /// The fixes' error model (`white_scale`, `persistent_scale`,
    /// `time_constant_s`), as `lodestar fix-noise` prints it.
    pub fix_noise: Option<lodestar_stage::FixNoise>,
    /// Replaced by `fix_noise`: read only to say so.
    pub bearing_sigma_scale: Option<f64>,
    /// PKF elevation form: range or paper.
    pub pkf_form: Option<String>,
    /// Render threads of the source.
    pub render_threads: Option<usize>,
    /// The camera.
    pub camera: Option<CameraConfig>,
    /// Lowest route height above the terrain the pre-flight check accepts, m.
    pub min_height_agl: Option<f64>,
    /// Inputs to import `world` from when it is missing.
    pub world_import: Option<super::bootstrap::WorldImport>,
    /// Options to build `map` with when it is missing.
    pub map_build: Option<super::bootstrap::MapBuild>,
    /// Replay the recorded flight in this dataset folder (README, "Recorded flights").
    pub replay: Option<PathBuf>,
    /// The MAVLink bridge (README, "MAVLink"): `address`, `messages`,
    /// `system_id`, `component_id`, `fix_timeout_s`, `rate_hz`, `queue`.
    pub mavlink: Option<lodestar_stage::MavlinkConfig>,
    /// The Foxglove bridge (README, "Foxglove"): `address`, `image_rate_hz`,
    /// `record`.
    pub foxglove: Option<lodestar_stage::FoxgloveConfig>,
}

impl ScenarioFile {
    /// Reads and parses `path`; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read scenario {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("scenario {} is malformed", path.display()))
    }
}

/// The default scenario as a pipeline config (run name, mode, seed and
/// output folder filled in by the caller).
pub fn default_config() -> PipelineConfig {
    let s = Scenario::default();
    PipelineConfig {
        run: "default".into(),
        scenario: "default".into(),
        mode: Mode::Realtime,
        paced: false,
        seed: 1,
        dt: s.dt,
        frame_every: s.frame_every as u32,
        ticks: s.ticks() as u64,
        speed: s.speed,
        waypoints: s.waypoints.iter().map(|w| [w.x, w.y, w.z]).collect(),
        areas: s
            .areas
            .iter()
            .map(|a| [a.x.0, a.y.0, a.x.1, a.y.1])
            .collect(),
        perturbation_sigma: s.perturbation_sigma,
        accel_limits: [s.limits.max.x, s.limits.max.z],
        initial_sigma: s.initial_sigma.into(),
        world: "out/world".into(),
        map: "out/map.ldmap".into(),
        camera: CameraConfig::default(),
        detector: "orb".into(),
        max_features: 1500,
        match_resolution: true,
        feature_grid: lodestar_stage::config::default_feature_grid(),
        coarse_to_fine: false,
        match_distinct_px: lodestar_stage::config::default_match_distinct_px(),
        refine_matches: true,
        // Refined matches at the true pose: 0.44 px median over seed
        // 8675309's 60 s (0.94 px unrefined; docs/accuracy.md); the fix's
        // own residual RMS is used where it is larger.
        pixel_sigma: 0.5,
        // None of its own: `fix_noise` is measured on the fixes' whole
        // error, the landmarks' included (the fixes are solved from them),
        // so a landmark term in the PKF would count it twice (with refined
        // matches, [2, 2, 3] m gave a vertical NEES of 0.07 at seed 8675309
        // and 0.41-0.47 over the whole route; docs/accuracy.md).
        landmark_sigma: [0.0, 0.0, 0.0],
        max_bearings: 8,
        shared_attitude_error: true,
        fix_noise: default_fix_noise(),
        pkf_form: "range".into(),
        render_threads: 2,
        min_height_agl: lodestar_stage::config::default_min_height_agl(),
        out: "out/run".into(),
        replay: None,
        record: None,
        mavlink: None,
        foxglove: None,
        scheduling: Default::default(),
    }
}

/// The fixes' error model of the default world, measured by `lodestar
/// fix-noise` (2026-12-22: the default route flown in reverse at seeds 7, 8
/// and 9, so not on the flight it is used on, with this model in the
/// filter; the fit reproduces it within its sampling) on the position each
/// frame's bearings give on their own: 6114 fixes, `c²` 2.39 / 2.30 / 0.87,
/// `ρ(1)` 0.35 / 0.37 / 0.13, `τ` 16 / 20 / 7 fixes; the fix centres' own
/// `c²` 2.26 / 2.18 / 2.74 give `check_scale`.
pub fn default_fix_noise() -> lodestar_stage::FixNoise {
    lodestar_stage::FixNoise {
        white_scale: 0.870,
        common_scale: [0.890, 0.832, 0.0],
        persistent_scale: [0.917, 0.922, 0.336],
        time_constant_s: [2.64, 3.17, 2.16],
        check_scale: Some([1.504, 1.477, 1.655]),
    }
}

/// The default config with the file's overrides; `ticks` follows the route
/// unless the caller limits the duration.
pub fn resolve(file: Option<(&Path, ScenarioFile)>) -> Result<PipelineConfig> {
    let mut c = default_config();
    let Some((path, f)) = file else {
        return Ok(c);
    };
    if f.bearing_sigma_scale.is_some() {
        bail!(
            "scenario {}: bearing_sigma_scale was replaced by the fix_noise table \
             (white_scale, persistent_scale, time_constant_s; README, \"The noise model\"), \
             which `lodestar fix-noise` measures",
            path.display()
        );
    }
    c.scenario = f.name.unwrap_or_else(|| {
        path.file_stem()
            .map_or("custom".into(), |s| s.to_string_lossy().into_owned())
    });
    macro_rules! take {
        ($($field:ident),*) => {$( if let Some(v) = f.$field { c.$field = v; } )*};
    }
    take!(
        dt,
        frame_every,
        speed,
        waypoints,
        areas,
        perturbation_sigma,
        accel_limits,
        initial_sigma,
        world,
        map,
        detector,
        max_features,
        match_resolution,
        feature_grid,
        coarse_to_fine,
        match_distinct_px,
        refine_matches,
        pixel_sigma,
        landmark_sigma,
        max_bearings,
        shared_attitude_error,
        fix_noise,
        pkf_form,
        render_threads,
        camera,
        min_height_agl,
        scheduling
    );
    c.validate()
        .with_context(|| format!("scenario {}", path.display()))?;
    // Checked by the caller once `--mavlink ADDR`, `--foxglove`, `--record`
    // have filled them in.
    c.mavlink = f.mavlink;
    c.foxglove = f.foxglove;
    let reference = c
        .reference()
        .with_context(|| format!("scenario {}", path.display()))?;
    c.ticks = (reference.duration() / c.dt).floor() as u64;
    if let Some(dir) = f.replay {
        super::replay::apply(&mut c, &dir)
            .with_context(|| format!("scenario {}", path.display()))?;
    }
    Ok(c)
}
