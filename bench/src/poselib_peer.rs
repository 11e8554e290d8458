//! PoseLib's `estimate_absolute_pose` (the `poselib` Python package, pinned
//! in `tests/python/requirements.txt`) as a peer process.
//!
//! The problems are written once to a JSON file; `bench/python/poselib_peer.py`
//! reads them and then answers one `run` command at a time, so a benchmark
//! can interleave PoseLib's runs with lodestar's and let the machine's load
//! fall on both alike. PoseLib's time is measured inside Python around the
//! call alone; the pipe is not timed.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use lodestar_geometry::PinholeCamera;

use crate::pyvenv::{venv_python, workspace_root};
use nalgebra::{Vector2, Vector3};
use serde_json::{json, Value};

/// Why the peer could not be started or answered.
#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    /// `tests/python/venv.sh` failed (no python3, no network for pip, ...).
    #[error("could not make the Python venv with tests/python/venv.sh: {0}")]
    Venv(String),
    /// A file (the problems, the results) could not be written.
    #[error("could not write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The Python process could not be started or its pipes broke.
    #[error("PoseLib peer process: {0}")]
    Process(#[from] std::io::Error),
    /// The peer answered something that is not the expected JSON.
    #[error("PoseLib peer answered {answer:?}: {reason}")]
    Answer {
        /// The line it printed.
        answer: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// One absolute-pose problem as the peer gets it.
pub struct PeerProblem<'a> {
    /// Intrinsics.
    pub camera: &'a PinholeCamera,
    /// Image size, px (PoseLib's camera wants it).
    pub size: (f64, f64),
    /// Observed pixels.
    pub pixels: &'a [Vector2<f64>],
    /// Matched world points.
    pub points: &'a [Vector3<f64>],
    /// The correspondences sorted best match first (for PROSAC).
    pub order: &'a [usize],
}

/// RANSAC settings passed to PoseLib (its `RansacOptions`).
#[derive(Clone, Copy, Debug)]
pub struct PeerRansac {
    /// `max_reproj_error`, px.
    pub threshold_px: f64,
    /// `success_prob`.
    pub confidence: f64,
    /// `min_iterations`.
    pub min_iterations: usize,
    /// `max_iterations` (and `max_prosac_iterations`).
    pub max_iterations: usize,
}

/// What one `run` command returned.
#[derive(Clone, Debug)]
pub struct PeerRun {
    /// Time of each repetition, µs.
    pub times_us: Vec<f64>,
    /// The camera centre PoseLib found.
    pub centre: Vector3<f64>,
    /// Its inlier count.
    pub inliers: usize,
    /// Its RANSAC iterations.
    pub iterations: usize,
}

/// The running peer process.
pub struct PoseLibPeer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    /// PoseLib's version as the package reports it.
    pub version: String,
}

impl PoseLibPeer {
    /// Writes `problems` to `problems_file` and starts the peer on them.
    pub fn start(
        problems: &[PeerProblem],
        ransac: PeerRansac,
        problems_file: &Path,
    ) -> Result<Self, PeerError> {
        let python = venv_python().map_err(PeerError::Venv)?;
        let doc = json!({
            "ransac": {
                "max_reproj_error": ransac.threshold_px,
                "success_prob": ransac.confidence,
                "min_iterations": ransac.min_iterations,
                "max_iterations": ransac.max_iterations,
            },
            "problems": problems.iter().map(|p| json!({
                "camera": [p.camera.fx, p.camera.fy, p.camera.cx, p.camera.cy],
                "width": p.size.0, "height": p.size.1,
                "pixels": p.pixels.iter().map(|c| [c.x, c.y]).collect::<Vec<_>>(),
                "points": p.points.iter().map(|r| [r.x, r.y, r.z]).collect::<Vec<_>>(),
                "order": p.order,
            })).collect::<Vec<_>>(),
        });
        let write_err = |source| PeerError::Write {
            path: problems_file.to_path_buf(),
            source,
        };
        if let Some(dir) = problems_file.parent() {
            std::fs::create_dir_all(dir).map_err(write_err)?;
        }
        std::fs::write(problems_file, doc.to_string()).map_err(write_err)?;
        let script = workspace_root().join("bench/python/poselib_peer.py");
        let mut child = Command::new(python)
            .arg(script)
            .arg(problems_file)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut peer = Self {
            child,
            stdin,
            stdout,
            version: String::new(),
        };
        let ready = peer.answer()?;
        if ready["ready"].as_u64() != Some(problems.len() as u64) {
            return Err(PeerError::Answer {
                answer: ready.to_string(),
                reason: format!("expected ready with {} problems", problems.len()),
            });
        }
        peer.version = ready["poselib"].as_str().unwrap_or("?").to_string();
        Ok(peer)
    }

    fn answer(&mut self) -> Result<Value, PeerError> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            return Err(PeerError::Answer {
                answer: String::new(),
                reason: "the peer exited (see its stderr above)".into(),
            });
        }
        let v: Value = serde_json::from_str(&line).map_err(|e| PeerError::Answer {
            answer: line.clone(),
            reason: e.to_string(),
        })?;
        if let Some(e) = v.get("error") {
            return Err(PeerError::Answer {
                answer: line,
                reason: e.to_string(),
            });
        }
        Ok(v)
    }

    /// Runs problem `k` `reps` times, best first with PROSAC if `progressive`.
    pub fn run(&mut self, k: usize, reps: usize, progressive: bool) -> Result<PeerRun, PeerError> {
        writeln!(self.stdin, "run {k} {reps} {}", u8::from(progressive))?;
        self.stdin.flush()?;
        let v = self.answer()?;
        let bad = |reason: &str| PeerError::Answer {
            answer: v.to_string(),
            reason: reason.into(),
        };
        let times_us: Vec<f64> = v["times_us"]
            .as_array()
            .ok_or_else(|| bad("no times_us"))?
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        let c = v["centre"].as_array().ok_or_else(|| bad("no centre"))?;
        let c: Vec<f64> = c.iter().filter_map(Value::as_f64).collect();
        if c.len() != 3 || times_us.len() != reps {
            return Err(bad(
                "centre must have 3 numbers and times_us one per repetition",
            ));
        }
        Ok(PeerRun {
            times_us,
            centre: Vector3::new(c[0], c[1], c[2]),
            inliers: v["inliers"].as_u64().unwrap_or(0) as usize,
            iterations: v["iterations"].as_u64().unwrap_or(0) as usize,
        })
    }
}

impl Drop for PoseLibPeer {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.stdin.flush();
        let _ = self.child.wait();
    }
}
