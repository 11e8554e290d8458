//! The Python peers' venv: `tests/python/venv.sh` makes `target/pyvenv` once
//! with the pinned `tests/python/requirements.txt`, for the benches and the
//! tests that talk to a real peer (PoseLib, pymavlink, pyproj).

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root (bench/..).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Makes (once) the pinned venv and returns its python, the last line
/// `venv.sh` prints; the error carries the script's stderr.
pub fn venv_python() -> Result<PathBuf, String> {
    let script = workspace_root().join("tests/python/venv.sh");
    let out = Command::new("bash")
        .arg(&script)
        .output()
        .map_err(|e| format!("{}: {e}", script.display()))?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into());
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    match stdout.lines().last().map(str::trim) {
        Some(python) if !python.is_empty() => Ok(PathBuf::from(python)),
        _ => Err("venv.sh printed no python path".into()),
    }
}
