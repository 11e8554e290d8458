//! `lodestar map build`: the map database over the scenario's observation areas.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use lodestar_features::DetectorKind;
use lodestar_mapdb::{Area, BuildOptions, MapDatabase};
use lodestar_montecarlo::Scenario;
use lodestar_world::World;

/// `lodestar map ...`
#[derive(Args)]
pub struct MapArgs {
    #[command(subcommand)]
    command: MapCommand,
}

#[derive(Subcommand)]
enum MapCommand {
    /// Detect template features over the observation areas, lift them onto the
    /// height model and write the map file.
    Build {
        /// The world folder.
        #[arg(long, default_value = "out/world")]
        world: PathBuf,
        /// The map file to write.
        #[arg(long, default_value = "out/map.ldmap")]
        out: PathBuf,
        /// Detector: asift (default), sift, orb, akaze or asift-orb.
        #[arg(long, default_value = "asift")]
        detector: DetectorKind,
        /// Areas `x0,y0,x1,y1` (local metres), repeatable; default: the default
        /// scenario's observation areas grown by a camera footprint (700 m).
        #[arg(long = "area", value_parser = parse_area)]
        areas: Vec<Area>,
        /// Features kept per square kilometre.
        #[arg(long, default_value_t = BuildOptions::default().features_per_km2)]
        density: usize,
    },
}

fn parse_area(text: &str) -> Result<Area, String> {
    let v: Vec<f64> = text
        .split(',')
        .map(|f| {
            f.trim()
                .parse::<f64>()
                .map_err(|_| format!("--area '{text}': '{f}' is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match v[..] {
        [x0, y0, x1, y1] if x1 > x0 && y1 > y0 => Ok(Area { x0, y0, x1, y1 }),
        [_, _, _, _] => Err(format!("--area '{text}': needs x0 < x1 and y0 < y1")),
        _ => Err(format!("--area '{text}': expected x0,y0,x1,y1")),
    }
}

/// The default scenario's observation areas, grown by a camera footprint.
pub fn default_map_areas() -> Vec<Area> {
    Scenario::default()
        .areas
        .iter()
        .map(|a| Area {
            x0: a.x.0 - 700.0,
            y0: a.y.0 - 700.0,
            x1: a.x.1 + 700.0,
            y1: a.y.1 + 700.0,
        })
        .collect()
}

/// Runs the command.
pub fn run(args: &MapArgs) -> Result<()> {
    match &args.command {
        MapCommand::Build {
            world,
            out,
            detector,
            areas,
            density,
        } => {
            let options = BuildOptions {
                detector: *detector,
                features_per_km2: *density,
                ..Default::default()
            };
            let areas = if areas.is_empty() {
                default_map_areas()
            } else {
                areas.clone()
            };
            build_map(world, out, &options, Some(areas))
        }
    }
}

/// Builds the map of the world in `world_dir` over `areas` (`None`: the
/// whole world) and writes it to `out`.
pub fn build_map(
    world_dir: &std::path::Path,
    out: &std::path::Path,
    options: &BuildOptions,
    areas: Option<Vec<Area>>,
) -> Result<()> {
    let world = World::load(world_dir)
        .with_context(|| format!("loading the world in {}", world_dir.display()))?;
    let (x0, y0, x1, y1) = world.local_extent();
    let areas = areas.unwrap_or_else(|| vec![Area { x0, y0, x1, y1 }]);
    for a in &areas {
        if a.x0 < x0 || a.y0 < y0 || a.x1 > x1 || a.y1 > y1 {
            bail!(
                "area {:?} is outside the world in {} (local extent {x0:.0},{y0:.0} to {x1:.0},{y1:.0})",
                a,
                world_dir.display()
            );
        }
    }
    let bar = ProgressBar::new(areas.len() as u64).with_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} areas {elapsed}")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("map ({})", options.detector.name()));
    let map = MapDatabase::build(&world, &areas, options, &|done, _| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    map.save(out)?;
    eprintln!(
        "wrote {} landmarks ({}) to {}",
        map.landmarks.len(),
        options.detector.name(),
        out.display()
    );
    Ok(())
}

/// Builds the default ORB map of the world in `world` into `map` unless it is there already.
pub fn ensure_default_map(world: &std::path::Path, map: &std::path::Path) -> Result<()> {
    if map.exists() {
        return Ok(());
    }
    eprintln!(
        "lodestar: the map {} is missing; building the default ORB map",
        map.display()
    );
    run(&MapArgs {
        command: MapCommand::Build {
            world: world.to_path_buf(),
            out: map.to_path_buf(),
            detector: DetectorKind::Orb,
            areas: Vec::new(),
            density: BuildOptions::default().features_per_km2,
        },
    })
}
