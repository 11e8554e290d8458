//! The targets over files: the map file, the world folder, `camera.yaml` and
//! the recorded-flight dataset, each run through the real loader and then
//! through what its first user does with a loaded value.

use std::path::{Path, PathBuf};

use lodestar_calibration::CameraCalibration;
use lodestar_dataset::Dataset;
use lodestar_mapdb::{Area, MapDatabase};
use lodestar_world::World;
use rand::rngs::StdRng;
use rand::Rng;

use crate::mutate::InputKind;
use crate::runner::{kind_of_debug, Rejected, SeedFile, Target};

/// The input kind of a file by its extension.
pub fn kind_of_file(path: &Path) -> InputKind {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv" | "toml" | "yaml" | "yml" | "json" | "txt") => InputKind::Text,
        _ => InputKind::Binary,
    }
}

/// Copies every file of `from` (recursively) into `to`, returning their paths relative to `to` (sorted).
pub fn copy_tree(from: &Path, to: &Path) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    let entries =
        std::fs::read_dir(from).map_err(|e| format!("seed folder {}: {e}", from.display()))?;
    std::fs::create_dir_all(to).map_err(|e| format!("{}: {e}", to.display()))?;
    let mut entries: Vec<_> = entries.filter_map(Result::ok).collect();
    entries.sort_by_key(|e| e.file_name());
    for entry in entries {
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if src.is_dir() {
            for p in copy_tree(&src, &dst)? {
                out.push(PathBuf::from(entry.file_name()).join(p));
            }
        } else {
            std::fs::copy(&src, &dst)
                .map_err(|e| format!("cannot copy seed {}: {e}", src.display()))?;
            out.push(PathBuf::from(entry.file_name()));
        }
    }
    Ok(out)
}

/// Seed files to mutate: `files` (relative to `scratch`) read back from it.
fn seed_files(scratch: &Path, files: &[PathBuf]) -> Result<Vec<SeedFile>, String> {
    files
        .iter()
        .map(|f| {
            let bytes = std::fs::read(scratch.join(f))
                .map_err(|e| format!("seed {}: {e}", scratch.join(f).display()))?;
            Ok(SeedFile {
                name: f.to_string_lossy().into_owned(),
                bytes,
                kind: kind_of_file(f),
            })
        })
        .collect()
}

fn rejected<E: std::fmt::Debug + std::fmt::Display>(e: E) -> Rejected {
    Rejected {
        kind: kind_of_debug(&format!("{e:?}")),
        message: e.to_string(),
    }
}

/// The map file (format versions 1 and 2): [`MapDatabase::load`], then the
/// matcher's queries on the loaded map (candidates of an area, their descriptors).
pub struct MapFile;

impl Target for MapFile {
    fn name(&self) -> &'static str {
        "map"
    }
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String> {
        let files = copy_tree(&seeds.join("map"), scratch)?;
        seed_files(scratch, &files)
    }
    /// Half the cases get a correct CRC, so edits reach the checks behind it.
    fn fix_up(&self, _file: &SeedFile, bytes: &mut Vec<u8>, rng: &mut StdRng) {
        if bytes.len() > 4 && rng.random_bool(0.5) {
            let n = bytes.len() - 4;
            let crc = crc32fast::hash(&bytes[..n]);
            bytes[n..].copy_from_slice(&crc.to_le_bytes());
        }
    }
    fn run(&self, scratch: &Path, file: &SeedFile, _bytes: &[u8]) -> Result<(), Rejected> {
        let map = MapDatabase::load(&scratch.join(&file.name), None).map_err(rejected)?;
        // What the features stage asks of a map: the landmarks under a
        // footprint (here the whole grid, and a window around its centre).
        let (x0, y0) = map.grid_origin;
        let side = map.cell_size * f64::from(map.grid_size.0.max(map.grid_size.1));
        for area in [
            Area {
                x0,
                y0,
                x1: x0 + side,
                y1: y0 + side,
            },
            Area {
                x0: x0 + side * 0.25,
                y0: y0 + side * 0.25,
                x1: x0 + side * 0.5,
                y1: y0 + side * 0.5,
            },
        ] {
            let found = map.candidates(&area);
            let take = &found[..found.len().min(256)];
            map.descriptor_mat(take).map_err(|e| Rejected {
                kind: "descriptor_mat".into(),
                message: format!("map file {}: {e}", file.name),
            })?;
        }
        Ok(())
    }
}

/// The world folder: `world.json` and its three GeoTIFFs through
/// [`World::load`] (GDAL), then the queries the renderer and the map
/// builder make (heights, extent, the WGS 84 frame).
pub struct WorldFolder;

impl Target for WorldFolder {
    fn name(&self) -> &'static str {
        "world"
    }
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String> {
        quiet_gdal();
        let files = copy_tree(&seeds.join("world"), scratch)?;
        seed_files(scratch, &files)
    }
    fn run(&self, scratch: &Path, _file: &SeedFile, _bytes: &[u8]) -> Result<(), Rejected> {
        let world = World::load(scratch).map_err(rejected)?;
        let (x0, y0, x1, y1) = world.local_extent();
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let _ = world.height(cx, cy);
        let _ = world.camera_value(cx, cy);
        let _ = world.template_value(x0, y0);
        let _ = world.height_range();
        if let Ok(frame) = world.geo_frame() {
            let _ = frame.to_wgs84(cx, cy, 0.0);
        }
        Ok(())
    }
}

/// Sends GDAL's error messages nowhere: the loader returns them as errors
/// already, and a corrupt TIFF a case would otherwise print a screenful.
pub fn quiet_gdal() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| gdal::config::set_error_handler(|_, _, _| {}));
}

/// Keeps OpenCV's warnings (an unreadable frame, say) off stderr: the
/// dataset reader returns them as errors already.
pub fn quiet_opencv() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = opencv::core::set_log_level(opencv::core::LogLevel::LOG_LEVEL_SILENT);
    });
}

/// `camera.yaml` through OpenCV's FileStorage ([`CameraCalibration::read`]),
/// then its camera matrix.
pub struct CameraYaml;

impl Target for CameraYaml {
    fn name(&self) -> &'static str {
        "camera"
    }
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String> {
        quiet_opencv();
        let files = copy_tree(&seeds.join("camera"), scratch)?;
        seed_files(scratch, &files)
    }
    fn run(&self, scratch: &Path, file: &SeedFile, _bytes: &[u8]) -> Result<(), Rejected> {
        let c = CameraCalibration::read(&scratch.join(&file.name)).map_err(rejected)?;
        c.camera_matrix().map_err(rejected)?;
        let _ = c.is_distorted();
        Ok(())
    }
}

/// A recorded-flight dataset ([`Dataset::load`]: `dataset.json`,
/// `camera.yaml`, `frames.csv`, `motion.csv`, `truth.csv`, a frame), then
/// what the replaying source does: the tick count, the frame schedule, the
/// first frame read and undistorted, the motion and truth at a few ticks.
/// The dataset's world and map are the seed world and map, not mutated here
/// (their own targets do that).
pub struct DatasetFolder;

/// Tick of the replay, s.
const REPLAY_TICK: f64 = 0.1;

impl Target for DatasetFolder {
    fn name(&self) -> &'static str {
        "dataset"
    }
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String> {
        quiet_gdal();
        quiet_opencv();
        copy_tree(&seeds.join("world"), &scratch.join("world"))?;
        let map = std::fs::read_dir(seeds.join("map"))
            .map_err(|e| format!("seed folder {}: {e}", seeds.join("map").display()))?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "ldmap"))
            .min()
            .ok_or_else(|| format!("no .ldmap seed in {}", seeds.join("map").display()))?;
        std::fs::copy(&map, scratch.join("map.ldmap"))
            .map_err(|e| format!("cannot copy seed {}: {e}", map.display()))?;
        let files = copy_tree(&seeds.join("dataset"), &scratch.join("dataset"))?;
        let files: Vec<PathBuf> = files
            .iter()
            .map(|f| PathBuf::from("dataset").join(f))
            .collect();
        seed_files(scratch, &files)
    }
    fn run(&self, scratch: &Path, _file: &SeedFile, _bytes: &[u8]) -> Result<(), Rejected> {
        let d = Dataset::load(&scratch.join("dataset"), REPLAY_TICK).map_err(rejected)?;
        let ticks = d.ticks(REPLAY_TICK);
        let schedule = d.schedule(REPLAY_TICK, ticks);
        let mut reader = d.reader().map_err(rejected)?;
        let mut frame = vec![0u8; d.pixels()];
        if let Some((_, &index)) = schedule.by_tick.iter().next() {
            // A missing or unreadable frame is counted by the source, not fatal.
            let _ = reader.read(index, &mut frame);
        }
        for k in [0, ticks / 2, ticks.saturating_sub(1)] {
            let t = k as f64 * REPLAY_TICK;
            let _ = d.motion.mean(t, t + REPLAY_TICK);
            if let Some(truth) = &d.truth {
                let _ = truth.at(t);
            }
        }
        Ok(())
    }
}
