//! A scenario's world and map, built when they are missing: the scenario
//! keys `world_import` (the inputs of `lodestar world import`) and
//! `map_build` (the options of `lodestar map build`), so that a scenario over
//! real imagery flies from a bare checkout without manual steps.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use lodestar_features::DetectorKind;
use lodestar_mapdb::{Area, BuildOptions};
use lodestar_stage::PipelineConfig;
use serde::Deserialize;

use crate::world_cmd::{import_world, ImportSpec, Terrain};

/// `world_import = { ... }`: how to make the scenario's `world` when it is
/// missing. Paths are relative to the scenario file's folder.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldImport {
    /// Map-side orthophoto.
    pub template: PathBuf,
    /// Camera-side orthophoto.
    pub camera: PathBuf,
    /// Height model (exactly one of `dem` and `flat_height`).
    pub dem: Option<PathBuf>,
    /// Flat terrain height, m.
    pub flat_height: Option<f64>,
    /// Co-register the camera side onto the template.
    #[serde(default)]
    pub coregister: bool,
}

/// `map_build = { ... }`: how to make the scenario's `map` when it is missing.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapBuild {
    /// Map detector (default: the scenario's in-flight `detector`).
    pub detector: Option<String>,
    /// Features kept per km².
    pub density: Option<usize>,
    /// Spatial index cell, m.
    pub cell_size: Option<f64>,
    /// Areas `[x0, y0, x1, y1]`, local m (default: the whole world).
    pub areas: Option<Vec<[f64; 4]>>,
}

/// What a scenario file says about building its world and map.
#[derive(Clone, Debug, Default)]
pub struct Bootstrap {
    /// The scenario file's folder (import paths are relative to it).
    pub base: PathBuf,
    /// `world_import`.
    pub world_import: Option<WorldImport>,
    /// `map_build`.
    pub map_build: Option<MapBuild>,
}

impl Bootstrap {
    /// Builds `config.world` and `config.map` where missing and described.
    pub fn ensure(&self, config: &PipelineConfig) -> Result<()> {
        if !config.world.join("world.json").exists() {
            if let Some(w) = &self.world_import {
                let terrain = match (&w.dem, w.flat_height) {
                    (Some(p), None) => Terrain::Dem(self.base.join(p)),
                    (None, Some(h)) => Terrain::Flat(h),
                    _ => bail!("world_import: give exactly one of dem and flat_height"),
                };
                eprintln!(
                    "lodestar: the world {} is missing; importing it (world_import)",
                    config.world.display()
                );
                import_world(&ImportSpec {
                    template: self.base.join(&w.template),
                    camera: self.base.join(&w.camera),
                    terrain,
                    coregister: w.coregister,
                    out: config.world.clone(),
                })?;
            }
        }
        if !config.map.exists() && (self.map_build.is_some() || self.world_import.is_some()) {
            let m = self.map_build.clone().unwrap_or_default();
            let name = m.detector.as_deref().unwrap_or(&config.detector);
            let detector: DetectorKind = name
                .parse()
                .map_err(|e| anyhow::anyhow!("map_build.detector '{name}': {e}"))?;
            let defaults = BuildOptions::default();
            let options = BuildOptions {
                detector,
                features_per_km2: m.density.unwrap_or(defaults.features_per_km2),
                cell_size: m.cell_size.unwrap_or(defaults.cell_size),
            };
            let areas = m.areas.map(|a| {
                a.iter()
                    .map(|a| Area {
                        x0: a[0],
                        y0: a[1],
                        x1: a[2],
                        y1: a[3],
                    })
                    .collect()
            });
            eprintln!(
                "lodestar: the map {} is missing; building it (map_build)",
                config.map.display()
            );
            crate::map_cmd::build_map(&config.world, &config.map, &options, areas)?;
        }
        Ok(())
    }

    /// The keys of `file` (read from `path`).
    pub fn new(
        path: &Path,
        world_import: Option<WorldImport>,
        map_build: Option<MapBuild>,
    ) -> Self {
        Self {
            base: path.parent().map(Path::to_path_buf).unwrap_or_default(),
            world_import,
            map_build,
        }
    }
}
