//! Writing a dataset as a flight goes: lossless PNG frames, the acceleration
//! flown, the local truth; `dataset.json` and `camera.yaml` at the end.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use lodestar_calibration::CameraCalibration;
use opencv::core::{Mat, Vector, CV_8UC1};
use opencv::imgcodecs;

use crate::error::io;
use crate::{DatasetError, Manifest};

/// Appends a flight to a dataset folder (a successor process appends to the
/// same files).
pub struct DatasetWriter {
    dir: PathBuf,
    frames: BufWriter<File>,
    motion: BufWriter<File>,
    truth: BufWriter<File>,
}

fn append(path: &Path, header: &str) -> Result<BufWriter<File>, DatasetError> {
    let fresh = !path.exists();
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io(path))?;
    let mut w = BufWriter::new(file);
    if fresh {
        // Out at once: another process may open the file next and append
        // (a warm spare of the source opens it before the source does).
        writeln!(w, "{header}").map_err(io(path))?;
        w.flush().map_err(io(path))?;
    }
    Ok(w)
}

impl DatasetWriter {
    /// Opens (creating) `dir`, `dir/frames/` and the three CSV files.
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        let frames_dir = dir.join("frames");
        std::fs::create_dir_all(&frames_dir).map_err(io(&frames_dir))?;
        Ok(Self {
            dir: dir.into(),
            frames: append(&dir.join("frames.csv"), "t,file")?,
            motion: append(&dir.join("motion.csv"), "t,ax,ay,az")?,
            truth: append(&dir.join("truth.csv"), "t,x,y,z,vx,vy,vz")?,
        })
    }

    /// Writes the frame of tick `tick` at time `t` as `frames/TICK.png`
    /// (lossless) and its row.
    pub fn frame(
        &mut self,
        t: f64,
        tick: u64,
        pixels: &[u8],
        width: u32,
        height: u32,
    ) -> Result<(), DatasetError> {
        let name = format!("frames/{tick:06}.png");
        let path = self.dir.join(&name);
        assert!(
            pixels.len() >= width as usize * height as usize,
            "frame buffer too small"
        );
        // SAFETY: the Mat borrows `pixels`, which outlives it, read only.
        let image = unsafe {
            Mat::new_rows_cols_with_data_unsafe_def(
                height as i32,
                width as i32,
                CV_8UC1,
                pixels.as_ptr() as *mut _,
            )
        }?;
        let fail = |reason: String| DatasetError::Io {
            path: path.clone(),
            source: std::io::Error::other(reason),
        };
        let file = path
            .to_str()
            .ok_or_else(|| fail("path is not UTF-8".into()))?;
        // Fastest zlib level: the PNG stays lossless, the flight stays on time.
        let params = Vector::from_slice(&[imgcodecs::IMWRITE_PNG_COMPRESSION, 1]);
        if !imgcodecs::imwrite(file, &image, &params).map_err(|e| fail(e.message))? {
            return Err(fail("OpenCV could not write the PNG".into()));
        }
        let p = self.dir.join("frames.csv");
        writeln!(self.frames, "{t},{name}").map_err(io(&p))
    }

    /// The acceleration flown from `t` until the next row.
    pub fn motion(&mut self, t: f64, accel: [f64; 3]) -> Result<(), DatasetError> {
        let p = self.dir.join("motion.csv");
        writeln!(self.motion, "{t},{},{},{}", accel[0], accel[1], accel[2]).map_err(io(&p))
    }

    /// The true position and velocity at `t` (local frame).
    pub fn truth(&mut self, t: f64, state: [f64; 6]) -> Result<(), DatasetError> {
        let p = self.dir.join("truth.csv");
        let s = state;
        writeln!(
            self.truth,
            "{t},{},{},{},{},{},{}",
            s[0], s[1], s[2], s[3], s[4], s[5]
        )
        .map_err(io(&p))
    }

    /// Puts the rows written so far on disk.
    pub fn flush(&mut self) -> Result<(), DatasetError> {
        for (w, name) in [
            (&mut self.frames, "frames.csv"),
            (&mut self.motion, "motion.csv"),
            (&mut self.truth, "truth.csv"),
        ] {
            w.flush().map_err(io(&self.dir.join(name)))?;
        }
        Ok(())
    }

    /// Writes `dir/dataset.json` and the calibration it names.
    pub fn finish(
        dir: &Path,
        manifest: &Manifest,
        calibration: &CameraCalibration,
    ) -> Result<(), DatasetError> {
        calibration.write(&dir.join(&manifest.camera))?;
        let path = dir.join("dataset.json");
        let text = serde_json::to_string_pretty(manifest).expect("a manifest serializes");
        std::fs::write(&path, text).map_err(io(&path))
    }
}
