//! Recorded flights: a dataset folder that `lodestar run` replays instead of
//! simulating the flight, and that `lodestar record` writes from a
//! simulated one (docs/design.md, "Real-data contracts").
//!
//! | file | content |
//! |---|---|
//! | `dataset.json` | version 1, world and map paths, `camera.yaml`, the initial estimate (position, velocity, sigma) |
//! | `camera.yaml` | OpenCV FileStorage calibration (read by `lodestar-calibration`) |
//! | `frames.csv` | `t,file` (images) or `t,index` (frames of `"video"`) |
//! | `motion.csv` | `t,ax,ay,az`: world-frame acceleration flown, piecewise constant from each row's time to the next |
//! | `truth.csv` | optional: `t,x,y,z[,vx,vy,vz]` local, or `t,lat,lon,alt` WGS 84 |
//!
//! [`Dataset::load`] checks everything it can before the flight starts and
//! returns a named [`DatasetError`] for the first problem, nothing half-read:
//! headers, numbers, NaN (line and column), times that do not increase
//! (line), holes in motion or truth longer than a tick (the times), a
//! calibration OpenCV cannot read, a first frame whose size is not the
//! calibrated one. A frame that is missing or unreadable is the one error
//! left to the flight: [`FrameReader::read`] names it, and the source counts
//! it as a dropped frame and flies on, as a camera that skipped a frame.
//!
//! The acceleration of a tick is the mean of `motion.csv` over the tick
//! (rows hold from their time until the next row's), so an IMU at any rate
//! of at least one row per tick serves; the truth at a tick is interpolated
//! linearly between rows. A frame belongs to the tick nearest its time
//! ([`Dataset::schedule`]); the offset is reported, not hidden.
#![deny(missing_docs)]

mod error;
mod frames;
mod prefetch;
mod table;
mod writer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lodestar_calibration::CameraCalibration;
use serde::{Deserialize, Serialize};

pub use error::DatasetError;
pub use frames::{FrameReader, FrameRef};
pub use prefetch::{decode_on_the_calling_thread, Prefetcher};
pub use writer::DatasetWriter;

use error::io;

/// The initial estimate of `dataset.json`: where the flight starts and how
/// well that is known (local metres, m/s).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// Position, m.
    pub position: [f64; 3],
    /// Velocity, m/s.
    pub velocity: [f64; 3],
    /// Standard deviations of the 3 positions (m) and 3 velocities (m/s).
    pub sigma: [f64; 6],
    /// lodestar's extension: the filter starts at `position, velocity` plus
    /// an error drawn from `sigma` with the run's seed, as a simulated
    /// flight does (`lodestar record` writes `true`, so that a replay with
    /// the recording's seed is that flight). Absent or false: the filter
    /// starts at the estimate as given, which is what a real flight wants.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub draw_error: bool,
}

/// `dataset.json` as written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Format version: 1.
    pub version: u32,
    /// World folder (relative to the dataset folder or absolute).
    pub world: PathBuf,
    /// Map database file.
    pub map: PathBuf,
    /// Calibration file, normally `camera.yaml`.
    pub camera: PathBuf,
    /// A video whose frames `frames.csv` (`t,index`) names.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video: Option<PathBuf>,
    /// The initial estimate.
    pub initial: Initial,
}

/// The acceleration flown: `(t, a)` rows, each holding until the next.
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    rows: Vec<(f64, [f64; 3])>,
}

/// Times closer than this are the same time, s (a nanosecond).
const SAME_TIME: f64 = 1e-9;

impl Motion {
    /// The rows.
    pub fn rows(&self) -> &[(f64, [f64; 3])] {
        &self.rows
    }

    /// Time up to which the motion is known: the last row's time plus a
    /// tick (the last row holds for one tick).
    pub fn end(&self, tick: f64) -> f64 {
        self.rows.last().map_or(0.0, |r| r.0) + tick
    }

    /// Mean acceleration over `[t0, t1)`: each row holds from its time
    /// until the next row's (the first one also before its time). One row
    /// covering the whole interval is returned exactly.
    pub fn mean(&self, t0: f64, t1: f64) -> [f64; 3] {
        let rows = &self.rows;
        let first = rows
            .partition_point(|r| r.0 <= t0 + SAME_TIME)
            .saturating_sub(1);
        let mut segments: Vec<(f64, [f64; 3])> = Vec::new();
        let mut from = t0;
        let mut value = rows[first].1;
        for r in &rows[first + 1..] {
            if r.0 >= t1 - SAME_TIME {
                break;
            }
            segments.push((r.0 - from, value));
            from = r.0;
            value = r.1;
        }
        if segments.is_empty() {
            return value;
        }
        segments.push((t1 - from, value));
        let total: f64 = segments.iter().map(|s| s.0).sum();
        std::array::from_fn(|i| segments.iter().map(|s| s.0 * s.1[i]).sum::<f64>() / total)
    }
}

/// The true flight: local positions and, when recorded, velocities.
#[derive(Clone, Debug, PartialEq)]
pub struct TruthTrack {
    rows: Vec<(f64, [f64; 3], Option<[f64; 3]>)>,
}

impl TruthTrack {
    /// Position and velocity at `t`, interpolated linearly between rows (a
    /// row at `t` is returned exactly); velocities not recorded are the
    /// slope between the rows around `t`. `None` outside the rows' times.
    pub fn at(&self, t: f64) -> Option<[f64; 6]> {
        let rows = &self.rows;
        let i = rows.partition_point(|r| r.0 < t - SAME_TIME);
        let slope = |a: usize, b: usize| -> [f64; 3] {
            let dt = rows[b].0 - rows[a].0;
            std::array::from_fn(|k| (rows[b].1[k] - rows[a].1[k]) / dt)
        };
        let join = |p: [f64; 3], v: [f64; 3]| [p[0], p[1], p[2], v[0], v[1], v[2]];
        let row = rows.get(i)?;
        if (row.0 - t).abs() <= SAME_TIME {
            let v = row.2.unwrap_or_else(|| match rows.len() {
                1 => [0.0; 3],
                _ if i + 1 < rows.len() => slope(i, i + 1),
                _ => slope(i - 1, i),
            });
            return Some(join(row.1, v));
        }
        if i == 0 {
            return None;
        }
        let (a, b) = (&rows[i - 1], row);
        let w = (t - a.0) / (b.0 - a.0);
        let lerp = |x: [f64; 3], y: [f64; 3]| std::array::from_fn(|k| x[k] + w * (y[k] - x[k]));
        let v = match (a.2, b.2) {
            (Some(va), Some(vb)) => lerp(va, vb),
            _ => slope(i - 1, i),
        };
        Some(join(lerp(a.1, b.1), v))
    }
}

/// One frame of `frames.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEntry {
    /// Capture time, s from the start.
    pub t: f64,
    /// The image file or the video frame.
    pub frame: FrameRef,
    /// Line in `frames.csv`.
    pub line: usize,
}

/// Which frame is sent at which tick.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameSchedule {
    /// Tick -> index into [`Dataset::frames`].
    pub by_tick: BTreeMap<u64, usize>,
    /// Frames not sent: another frame was nearer their tick, or they fall
    /// outside the flight.
    pub skipped: usize,
    /// Frames whose time is more than a millisecond off their tick's.
    pub off_tick: usize,
    /// The largest offset between a sent frame's time and its tick's, s.
    pub max_offset_s: f64,
    /// Ticks between sent frames, the most common value (at least 1).
    pub frame_every: u32,
}

/// A loaded and checked dataset.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The dataset folder.
    pub dir: PathBuf,
    /// `dataset.json`, its paths made absolute.
    pub manifest: Manifest,
    /// The camera.
    pub calibration: CameraCalibration,
    /// The frames, in time order.
    pub frames: Vec<FrameEntry>,
    /// The acceleration flown.
    pub motion: Motion,
    /// The true flight, when recorded.
    pub truth: Option<TruthTrack>,
}

/// `path` relative to `dir` unless absolute.
fn resolve(dir: &Path, path: &Path) -> PathBuf {
    if path.is_absolute() {
        path.into()
    } else {
        dir.join(path)
    }
}

impl Dataset {
    /// Reads and checks the dataset in `dir` for a flight with tick `tick`
    /// seconds (holes in motion and truth are measured against it).
    pub fn load(dir: &Path, tick: f64) -> Result<Self, DatasetError> {
        let dir = std::path::absolute(dir).map_err(io(dir))?;
        let manifest = Self::read_manifest(&dir)?;
        let calibration = CameraCalibration::read(&manifest.camera)?;

        let frames_path = dir.join("frames.csv");
        let table = table::read(&frames_path, &["t,file", "t,index"], &["file"])?;
        let by_index = table.form == 1;
        if by_index != manifest.video.is_some() {
            return Err(DatasetError::Manifest {
                path: dir.join("dataset.json"),
                reason: if by_index {
                    "frames.csv is `t,index` but dataset.json names no `video`".into()
                } else {
                    "dataset.json names a `video` but frames.csv is `t,file`".into()
                },
            });
        }
        let mut frames = Vec::with_capacity(table.rows.len());
        for r in &table.rows {
            let frame = if by_index {
                let i = r.numbers[1];
                if i < 0.0 || i.fract() != 0.0 {
                    return Err(DatasetError::Field {
                        path: frames_path.clone(),
                        line: r.line,
                        column: "index".into(),
                        reason: format!("{i} is not a frame index (0, 1, 2, ...)"),
                    });
                }
                FrameRef::Video(i as u64)
            } else {
                FrameRef::File(dir.join(&r.text[1]))
            };
            frames.push(FrameEntry {
                t: r.numbers[0],
                frame,
                line: r.line,
            });
        }

        let motion_path = dir.join("motion.csv");
        let table = table::read(&motion_path, &["t,ax,ay,az"], &[])?;
        table.check_holes(tick)?;
        let motion = Motion {
            rows: table
                .rows
                .iter()
                .map(|r| (r.numbers[0], [r.numbers[1], r.numbers[2], r.numbers[3]]))
                .collect(),
        };

        let truth_path = dir.join("truth.csv");
        let truth = if truth_path.exists() {
            Some(Self::read_truth(&truth_path, &manifest.world, tick)?)
        } else {
            None
        };

        let dataset = Self {
            dir,
            manifest,
            calibration,
            frames,
            motion,
            truth,
        };
        // The first frame that is there says whether camera.yaml fits the frames.
        let mut reader = dataset.reader()?;
        let mut scratch = vec![0u8; dataset.pixels()];
        for i in 0..dataset.frames.len() {
            match reader.read(i, &mut scratch) {
                Ok(()) => break,
                Err(e @ DatasetError::FrameSize { .. }) => return Err(e),
                Err(DatasetError::FrameMissing { .. } | DatasetError::FrameUnreadable { .. }) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(dataset)
    }

    fn read_manifest(dir: &Path) -> Result<Manifest, DatasetError> {
        let path = dir.join("dataset.json");
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        let bad = |reason: String| DatasetError::Manifest {
            path: path.clone(),
            reason,
        };
        let mut m: Manifest = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if m.version != 1 {
            return Err(bad(format!("version {}, expected 1", m.version)));
        }
        let i = &m.initial;
        let numbers = i.position.iter().chain(&i.velocity).chain(&i.sigma);
        if numbers.clone().any(|v| !v.is_finite()) {
            return Err(bad("initial: every number must be finite".into()));
        }
        if i.sigma.iter().any(|s| *s <= 0.0) {
            return Err(bad(
                "initial.sigma: every standard deviation must be positive".into(),
            ));
        }
        m.world = resolve(dir, &m.world);
        m.map = resolve(dir, &m.map);
        m.camera = resolve(dir, &m.camera);
        m.video = m.video.map(|v| resolve(dir, &v));
        if !m.world.join("world.json").exists() {
            return Err(bad(format!(
                "world: {} has no world.json",
                m.world.display()
            )));
        }
        if !m.map.exists() {
            return Err(bad(format!("map: {} does not exist", m.map.display())));
        }
        if let Some(v) = &m.video {
            if !v.exists() {
                return Err(DatasetError::Missing { path: v.clone() });
            }
        }
        Ok(m)
    }

    fn read_truth(path: &Path, world: &Path, tick: f64) -> Result<TruthTrack, DatasetError> {
        let table = table::read(path, &["t,x,y,z", "t,x,y,z,vx,vy,vz", "t,lat,lon,alt"], &[])?;
        table.check_holes(tick)?;
        let n = &table.rows;
        let rows = match table.form {
            0 | 1 => n
                .iter()
                .map(|r| {
                    let v = &r.numbers;
                    let vel = (table.form == 1).then(|| [v[4], v[5], v[6]]);
                    (v[0], [v[1], v[2], v[3]], vel)
                })
                .collect(),
            _ => {
                let geo = |reason: String| DatasetError::Geo {
                    path: path.into(),
                    reason,
                };
                let world = lodestar_world::World::load(world)
                    .map_err(|e| geo(format!("world {}: {e}", world.display())))?;
                let frame = world.geo_frame().map_err(|e| geo(e.to_string()))?;
                n.iter()
                    .map(|r| {
                        let v = &r.numbers;
                        let (x, y, z) = frame
                            .from_wgs84(v[1], v[2], v[3])
                            .map_err(|e| geo(format!("line {}: {e}", r.line)))?;
                        Ok((v[0], [x, y, z], None))
                    })
                    .collect::<Result<_, DatasetError>>()?
            }
        };
        Ok(TruthTrack { rows })
    }

    /// Pixels of a frame (`width * height` of the calibration).
    pub fn pixels(&self) -> usize {
        self.calibration.width as usize * self.calibration.height as usize
    }

    /// A reader of this dataset's frames (undistorting when the calibration
    /// has distortion).
    pub fn reader(&self) -> Result<FrameReader, DatasetError> {
        FrameReader::new(self)
    }

    /// Ticks of the flight the motion covers (tick 0 at t = 0).
    pub fn ticks(&self, tick: f64) -> u64 {
        (self.motion.end(tick) / tick + 1e-6).floor() as u64 + 1
    }

    /// Assigns each frame to the tick nearest its time; of two frames at one
    /// tick the nearer is sent. Frames outside `0..ticks` are skipped.
    pub fn schedule(&self, tick: f64, ticks: u64) -> FrameSchedule {
        let mut s = FrameSchedule::default();
        let mut offset: BTreeMap<u64, f64> = BTreeMap::new();
        for (i, f) in self.frames.iter().enumerate() {
            let k = (f.t / tick).round();
            if k < 0.0 || k >= ticks as f64 {
                s.skipped += 1;
                continue;
            }
            let k = k as u64;
            let off = (f.t - k as f64 * tick).abs();
            match offset.get(&k) {
                Some(o) if *o <= off => s.skipped += 1,
                Some(_) => {
                    s.skipped += 1;
                    offset.insert(k, off);
                    s.by_tick.insert(k, i);
                }
                None => {
                    offset.insert(k, off);
                    s.by_tick.insert(k, i);
                }
            }
        }
        for off in offset.values() {
            s.max_offset_s = s.max_offset_s.max(*off);
            if *off > 1e-3 {
                s.off_tick += 1;
            }
        }
        let mut gaps: BTreeMap<u64, usize> = BTreeMap::new();
        let ks: Vec<u64> = s.by_tick.keys().copied().collect();
        for w in ks.windows(2) {
            *gaps.entry(w[1] - w[0]).or_default() += 1;
        }
        s.frame_every = gaps
            .iter()
            .max_by_key(|(gap, n)| (**n, std::cmp::Reverse(**gap)))
            .map_or(1, |(gap, _)| (*gap).clamp(1, u32::MAX as u64) as u32);
        s
    }
}
