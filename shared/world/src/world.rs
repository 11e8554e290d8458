//! A world on disk: `world.json` and three GeoTIFFs.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::io::{read_geotiff, same_crs, write_geotiff, RasterFileError};
use crate::raster::Raster;

/// `world.json`: which rasters make the world and where its local frame is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldManifest {
    /// Format version (1).
    pub version: u32,
    /// The world's CRS: `EPSG:NNNN` where it has an EPSG code, WKT otherwise.
    /// Older manifests without it take the height model's CRS on load.
    #[serde(default)]
    pub crs: String,
    /// Easting and northing of the local frame's origin in the rasters' CRS.
    pub local_origin: [f64; 2],
    /// Height model (heights in metres), relative to this file.
    pub dem: String,
    /// Template orthophoto (the map side).
    pub template: String,
    /// Camera-side orthophoto.
    pub camera: String,
    /// The generator's seed, for a generated world.
    #[serde(default)]
    pub seed: Option<u64>,
    /// What this world is.
    #[serde(default)]
    pub description: String,
}

/// Why a world could not be loaded or saved.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// `world.json` is missing or malformed.
    #[error("world manifest {path}: {reason}")]
    Manifest {
        /// The manifest path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// One of the rasters.
    #[error(transparent)]
    Raster(#[from] RasterFileError),
    /// Two rasters use different CRSs.
    #[error("{a} and {b} use different coordinate reference systems")]
    CrsMismatch {
        /// One raster.
        a: PathBuf,
        /// The other.
        b: PathBuf,
    },
    /// The manifest's CRS is not one GDAL understands.
    #[error("world manifest {path}: its crs")]
    Crs {
        /// The manifest path.
        path: PathBuf,
        /// GDAL's complaint.
        source: crate::geo::GeoError,
    },
    /// The rasters do not cover the same ground.
    #[error("extents do not match: {reason}")]
    ExtentMismatch {
        /// Which and how.
        reason: String,
    },
}

/// A loaded world.
#[derive(Clone, Debug)]
pub struct World {
    /// Its manifest.
    pub manifest: WorldManifest,
    /// Heights, m.
    pub dem: Raster<f32>,
    /// The map-side orthophoto, 8-bit gray.
    pub template: Raster<u8>,
    /// The camera-side orthophoto, 8-bit gray.
    pub camera: Raster<u8>,
}

impl World {
    /// Local `(x, y)` of CRS `(e, n)`.
    #[inline]
    pub fn to_local(&self, e: f64, n: f64) -> (f64, f64) {
        (
            e - self.manifest.local_origin[0],
            n - self.manifest.local_origin[1],
        )
    }

    /// CRS `(e, n)` of local `(x, y)`.
    #[inline]
    pub fn to_crs(&self, x: f64, y: f64) -> (f64, f64) {
        (
            x + self.manifest.local_origin[0],
            y + self.manifest.local_origin[1],
        )
    }

    /// Terrain height at local `(x, y)`, bilinear; `None` off the model.
    #[inline]
    pub fn height(&self, x: f64, y: f64) -> Option<f64> {
        let (e, n) = self.to_crs(x, y);
        self.dem.sample(e, n)
    }

    /// Camera-side orthophoto at local `(x, y)`, bilinear.
    #[inline]
    pub fn camera_value(&self, x: f64, y: f64) -> Option<f64> {
        let (e, n) = self.to_crs(x, y);
        self.camera.sample(e, n)
    }

    /// Template orthophoto at local `(x, y)`, bilinear.
    #[inline]
    pub fn template_value(&self, x: f64, y: f64) -> Option<f64> {
        let (e, n) = self.to_crs(x, y);
        self.template.sample(e, n)
    }

    /// Local extent where all three rasters are defined: `(x0, y0, x1, y1)`.
    pub fn local_extent(&self) -> (f64, f64, f64, f64) {
        let (a, b) = (self.dem.centre_extent(), self.camera.centre_extent());
        let t = self.template.centre_extent();
        let (e0, n0) = (a.0.max(b.0).max(t.0), a.1.max(b.1).max(t.1));
        let (e1, n1) = (a.2.min(b.2).min(t.2), a.3.min(b.3).min(t.3));
        let (x0, y0) = self.to_local(e0, n0);
        let (x1, y1) = self.to_local(e1, n1);
        (x0, y0, x1, y1)
    }

    /// Local metres to the world's CRS and WGS 84 (GDAL OSR).
    pub fn geo_frame(&self) -> Result<crate::geo::GeoFrame, crate::geo::GeoError> {
        crate::geo::GeoFrame::new(&self.manifest.crs, self.manifest.local_origin)
    }

    /// The geo frame of the world in `dir` from its `world.json` alone,
    /// without reading the rasters (what a bridge needs to report lat/lon);
    /// an older manifest without `crs` takes the height model's on a full
    /// load.
    pub fn geo_frame_of(dir: &Path) -> Result<crate::geo::GeoFrame, WorldError> {
        let path = dir.join("world.json");
        let manifest = read_manifest(&path)?;
        if manifest.crs.is_empty() {
            return Self::load(dir)?
                .geo_frame()
                .map_err(|source| WorldError::Crs { path, source });
        }
        crate::geo::GeoFrame::new(&manifest.crs, manifest.local_origin)
            .map_err(|source| WorldError::Crs { path, source })
    }

    /// Lowest and highest terrain height, m.
    pub fn height_range(&self) -> (f64, f64) {
        self.dem
            .data
            .iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v as f64), hi.max(v as f64))
            })
    }

    /// Loads `dir/world.json` and its rasters, checking that they agree.
    pub fn load(dir: &Path) -> Result<Self, WorldError> {
        let path = dir.join("world.json");
        let manifest = read_manifest(&path)?;
        if manifest.version != 1 {
            return Err(WorldError::Manifest {
                path,
                reason: format!("version {} is not supported (expected 1)", manifest.version),
            });
        }
        let (dem_path, template_path, camera_path) = (
            dir.join(&manifest.dem),
            dir.join(&manifest.template),
            dir.join(&manifest.camera),
        );
        let dem = read_geotiff::<f32>(&dem_path)?;
        let template = read_geotiff::<u8>(&template_path)?;
        let camera = read_geotiff::<u8>(&camera_path)?;
        for (p, r) in [
            (&template_path, &template.crs_wkt),
            (&camera_path, &camera.crs_wkt),
        ] {
            if !same_crs(&dem.crs_wkt, r) {
                return Err(WorldError::CrsMismatch {
                    a: dem_path.clone(),
                    b: p.clone(),
                });
            }
        }
        let mut manifest = manifest;
        if manifest.crs.is_empty() {
            manifest.crs = crate::geo::crs_label(&dem.crs_wkt);
        }
        let world = Self {
            manifest,
            dem,
            template,
            camera,
        };
        // Name the folder: the extents come from three files and world.json.
        world.check_extents().map_err(|e| match e {
            WorldError::ExtentMismatch { reason } => WorldError::ExtentMismatch {
                reason: format!("{reason}, in {}", path.display()),
            },
            e => e,
        })?;
        Ok(world)
    }

    fn check_extents(&self) -> Result<(), WorldError> {
        let (t, c, d) = (
            self.template.centre_extent(),
            self.camera.centre_extent(),
            self.dem.centre_extent(),
        );
        let tol = self.template.geo.pixel.max(self.camera.geo.pixel);
        let same = (t.0 - c.0).abs() <= tol
            && (t.1 - c.1).abs() <= tol
            && (t.2 - c.2).abs() <= tol
            && (t.3 - c.3).abs() <= tol;
        if !same {
            return Err(WorldError::ExtentMismatch {
                reason: format!(
                    "template covers {t:?} but camera-side orthophoto covers {c:?} (CRS units)"
                ),
            });
        }
        let dem_tol = self.dem.geo.pixel;
        let covers = d.0 <= t.0 + dem_tol
            && d.1 <= t.1 + dem_tol
            && d.2 >= t.2 - dem_tol
            && d.3 >= t.3 - dem_tol;
        if !covers {
            return Err(WorldError::ExtentMismatch {
                reason: format!(
                    "height model covers {d:?}, not the orthophotos' {t:?} (CRS units)"
                ),
            });
        }
        Ok(())
    }

    /// A world from two orthophotos of the same grid (any numeric type, e.g.
    /// raw satellite counts) over flat terrain at `height` metres. Each
    /// orthophoto is stretched to 8 bits between its own 1st and 99th
    /// percentile of valid ground values (clouds left out, see below); 0 is
    /// no-data and stays 0. The local origin
    /// is the orthophotos' south-west corner.
    pub fn from_orthophotos(
        template: &Raster<f32>,
        camera: &Raster<f32>,
        height: f64,
        description: &str,
    ) -> Result<Self, WorldError> {
        // Flat height model at 10 pixels per post, one post beyond every edge.
        let post = template.geo.pixel * 10.0;
        let (w, h) = (template.width / 10 + 3, template.height / 10 + 3);
        let dem = Raster {
            width: w,
            height: h,
            data: vec![height as f32; w * h],
            geo: crate::raster::GeoTransform {
                origin_e: template.geo.origin_e - post,
                origin_n: template.geo.origin_n + post,
                pixel: post,
            },
            crs_wkt: template.crs_wkt.clone(),
        };
        Self::from_orthophotos_and_dem(template, camera, dem, description)
    }

    /// The local origin [`World::from_orthophotos`] gives a world over
    /// `template`: its south-west corner.
    pub fn orthophoto_origin(template: &Raster<f32>) -> [f64; 2] {
        let south = template.geo.origin_n - template.height as f64 * template.geo.pixel;
        [template.geo.origin_e, south]
    }

    /// As [`World::from_orthophotos`], over a height model already on the
    /// orthophotos' CRS and covering them (see [`crate::dem::import_dem`]).
    pub fn from_orthophotos_and_dem(
        template: &Raster<f32>,
        camera: &Raster<f32>,
        dem: Raster<f32>,
        description: &str,
    ) -> Result<Self, WorldError> {
        if template.geo != camera.geo
            || template.width != camera.width
            || template.height != camera.height
        {
            return Err(WorldError::ExtentMismatch {
                reason: format!(
                    "the orthophotos are on different grids: {}x{} at {:?} and {}x{} at {:?}",
                    template.width,
                    template.height,
                    template.geo,
                    camera.width,
                    camera.height,
                    camera.geo
                ),
            });
        }
        if !crate::io::same_crs(&template.crs_wkt, &camera.crs_wkt) {
            return Err(WorldError::ExtentMismatch {
                reason: "the orthophotos use different coordinate reference systems".into(),
            });
        }
        let stretch = |r: &Raster<f32>| -> Raster<u8> {
            let mut valid: Vec<f32> = r
                .data
                .iter()
                .copied()
                .filter(|v| *v > 0.0 && v.is_finite())
                .collect();
            valid.sort_by(f32::total_cmp);
            let q = |v: &[f32], p: f64| {
                v.get(((v.len().max(1) - 1) as f64 * p) as usize)
                    .copied()
                    .unwrap_or(0.0) as f64
            };
            // Clouds are outliers to the ground's brightness: leave out values
            // beyond the median plus 8 robust standard deviations (MAD) before
            // taking the 99th percentile, or the ground loses its contrast.
            let median = q(&valid, 0.5);
            let mut deviations: Vec<f32> = valid
                .iter()
                .map(|v| (*v as f64 - median).abs() as f32)
                .collect();
            deviations.sort_by(f32::total_cmp);
            let cutoff = median + 8.0 * 1.4826 * q(&deviations, 0.5);
            let ground = &valid[..valid.partition_point(|v| (*v as f64) <= cutoff)];
            let (lo, hi) = (q(ground, 0.01), q(ground, 0.99).max(q(ground, 0.01) + 1.0));
            let data = r
                .data
                .iter()
                .map(|&v| {
                    if v > 0.0 {
                        (1.0 + 254.0 * ((v as f64 - lo) / (hi - lo)))
                            .round()
                            .clamp(1.0, 255.0) as u8
                    } else {
                        0
                    }
                })
                .collect();
            Raster {
                width: r.width,
                height: r.height,
                data,
                geo: r.geo,
                crs_wkt: r.crs_wkt.clone(),
            }
        };
        let world = Self {
            manifest: WorldManifest {
                version: 1,
                crs: crate::geo::crs_label(&template.crs_wkt),
                local_origin: Self::orthophoto_origin(template),
                dem: "dem.tif".into(),
                template: "template.tif".into(),
                camera: "camera.tif".into(),
                seed: None,
                description: description.into(),
            },
            dem,
            template: stretch(template),
            camera: stretch(camera),
        };
        world.check_extents()?;
        Ok(world)
    }

    /// Writes the rasters and `world.json` into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), WorldError> {
        std::fs::create_dir_all(dir).map_err(|e| WorldError::Manifest {
            path: dir.into(),
            reason: e.to_string(),
        })?;
        write_geotiff(&dir.join(&self.manifest.dem), &self.dem)?;
        write_geotiff(&dir.join(&self.manifest.template), &self.template)?;
        write_geotiff(&dir.join(&self.manifest.camera), &self.camera)?;
        let path = dir.join("world.json");
        let text = serde_json::to_string_pretty(&self.manifest).expect("manifest serialises");
        std::fs::write(&path, text).map_err(|e| WorldError::Manifest {
            path,
            reason: e.to_string(),
        })
    }
}

/// Reads and parses a `world.json`.
fn read_manifest(path: &Path) -> Result<WorldManifest, WorldError> {
    let malformed = |reason: String| WorldError::Manifest {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(path).map_err(|e| malformed(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| malformed(e.to_string()))
}
