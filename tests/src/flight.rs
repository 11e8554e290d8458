//! Flights of the real pipeline for the tests: the shared test world, a
//! scenario over it, `lodestar run` command lines, and readers of what a run
//! writes (`report.json`, `trace.csv`) and publishes (its truth).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use lodestar_messages::Truth;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::{Bus, Topic};
use serde_json::Value;

/// The five stages, in pipeline order.
pub const STAGES: [&str; 5] = ["source", "features", "ransac", "pkf", "control"];

/// The default world and its ORB map (map format 2, which carries the
/// world's CRS), built once and kept in `target/` for the next test run.
/// Whoever builds them holds an advisory lock on a file beside them, so tests
/// of one binary and test binaries run side by side wait for each other; the
/// OS drops the lock of a test that dies.
pub fn default_world() -> (PathBuf, PathBuf) {
    static BUILT: Mutex<()> = Mutex::new(());
    let _guard = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    let dir = crate::binary("lodestar")
        .parent()
        .and_then(Path::parent)
        .expect("target/")
        .join("lodestar-test-world");
    std::fs::create_dir_all(&dir).expect("target/lodestar-test-world");
    let lock = std::fs::File::create(dir.join(".lock")).expect("the test world's lock file");
    // SAFETY: flock(2) on a descriptor this function owns; released on close.
    let locked = unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX) };
    assert_eq!(locked, 0, "cannot lock the test world");
    let (world, map) = (dir.join("world"), dir.join("map-v2.ldmap"));
    if !world.join("world.json").exists() {
        crate::lodestar_ok(&[
            "world",
            "generate",
            "--seed",
            "1",
            "--out",
            world.to_str().unwrap(),
        ]);
    }
    if !map.exists() {
        crate::lodestar_ok(&[
            "map",
            "build",
            "--world",
            world.to_str().unwrap(),
            "--out",
            map.to_str().unwrap(),
            "--detector",
            "orb",
        ]);
    }
    (world, map)
}

/// A fresh scratch folder for test `name`.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-pipeline-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The default scenario over the shared test world.
pub fn default_scenario(dir: &Path) -> PathBuf {
    default_scenario_with(dir, "")
}

/// [`default_scenario`] with `extra` TOML (tables such as `[mavlink]`) after its keys.
pub fn default_scenario_with(dir: &Path, extra: &str) -> PathBuf {
    let (world, map) = default_world();
    let path = dir.join("scenario.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"default\"\nworld = \"{}\"\nmap = \"{}\"\n{extra}",
            world.display(),
            map.display()
        ),
    )
    .unwrap();
    path
}

/// A unique run name, so that parallel tests never share services.
pub fn run_name(test: &str) -> String {
    format!("t{}-{test}", std::process::id())
}

/// `lodestar run` in lockstep at the test seed for `seconds` over `scenario`,
/// writing into `out`, as run `run`, with `extra` flags.
pub fn run_command(
    scenario: &Path,
    out: &Path,
    run: &str,
    seconds: f64,
    extra: &[&str],
) -> Command {
    let mut cmd = Command::new(crate::binary("lodestar"));
    cmd.args(["run", "--mode", "lockstep", "--seed"])
        .arg(crate::flight_seed().to_string())
        .arg("--duration")
        .arg(seconds.to_string())
        .arg("--scenario")
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .arg("--run")
        .arg(run)
        .args(extra);
    cmd
}

/// One of the flights [`fly_together`] runs.
pub struct Flight<'a> {
    /// Its output folder.
    pub out: &'a Path,
    /// Its run name.
    pub run: String,
    /// Its extra flags.
    pub extra: &'a [&'a str],
    /// What it is, for the message when it fails.
    pub what: &'a str,
}

/// The `flights` over `scenario` for `seconds` each, all at once (lockstep
/// makes each the same whatever the load); waits for all of them and panics,
/// naming it and with its stderr, on the first that failed.
pub fn fly_together(scenario: &Path, seconds: f64, flights: &[Flight]) {
    let children: Vec<_> = flights
        .iter()
        .map(|f| {
            run_command(scenario, f.out, &f.run, seconds, f.extra)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("lodestar run starts")
        })
        .collect();
    let outputs: Vec<Output> = children
        .into_iter()
        .map(|c| c.wait_with_output().expect("lodestar run ends"))
        .collect();
    for (o, f) in outputs.into_iter().zip(flights) {
        succeed(o, f.what);
    }
}

/// The stderr of a run that must have succeeded; panics with it otherwise.
pub fn succeed(out: Output, what: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{what} failed:\n{stderr}");
    stderr
}

/// `out/report.json`.
pub fn report(out: &Path) -> Value {
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json");
    serde_json::from_str(&text).expect("report.json is JSON")
}

/// Per tick, the estimate's columns of `trace.csv` as written (bit-exact text).
pub fn estimates(out: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(out.join("trace.csv")).expect("trace.csv");
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            format!("{},{}", f[0], f[10..19].join(","))
        })
        .collect()
}

/// A JSON number, or a panic that shows the value.
pub fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{v} is not a number"))
}

/// Waits until the run's truth reaches `tick`.
pub fn wait_for_tick(run: &str, tick: u64, child: &mut std::process::Child) {
    let bus = Bus::new(run, "watcher", 9998).expect("bus");
    let truth = bus.input::<Truth>(Topic::Truth, 512).unwrap();
    let mut metrics = Metrics::new("watcher", 0, 1);
    let start = Instant::now();
    loop {
        if truth
            .drain(&mut metrics)
            .iter()
            .any(|t| t.stamp.tick >= tick)
        {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended ({status}) before tick {tick}");
        }
        // A guard against a hung run, not a speed bound: callers wait for
        // tick 30 at most, 3 s of flight, so 10 min holds on any loaded machine.
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "tick {tick} never came"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The shipped `scenarios/sentinel2.toml`, written into `dir` with its world
/// and map in `target/` (keyed by the scenario's text, so an edited scenario
/// never flies a stale map; built by the first run that needs them) and its
/// import paths made absolute. Returns the scenario file and the folder of
/// the built world and map.
pub fn sentinel2_scenario(dir: &Path) -> (PathBuf, PathBuf) {
    use std::hash::{Hash, Hasher};
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(repo.join("scenarios/sentinel2.toml"))
        .expect("scenarios/sentinel2.toml");
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    text.hash(&mut hasher);
    let built = crate::binary("lodestar")
        .parent()
        .and_then(Path::parent)
        .expect("target/")
        .join(format!("lodestar-test-sentinel2-{:016x}", hasher.finish()));
    let data = repo.join("data/");
    let replaced = text
        .replace(
            "\"out/sentinel2/world\"",
            &format!("\"{}\"", built.join("world").display()),
        )
        .replace(
            "\"out/sentinel2/map.ldmap\"",
            &format!("\"{}\"", built.join("map.ldmap").display()),
        )
        .replace("\"../data/", &format!("\"{}", data.display()));
    assert_eq!(
        replaced.matches(&*built.to_string_lossy()).count(),
        2,
        "the scenario's world and map keys moved"
    );
    assert_eq!(
        replaced.matches(&*data.to_string_lossy()).count(),
        2,
        "the scenario's world_import paths moved"
    );
    let path = dir.join("sentinel2.toml");
    std::fs::write(&path, replaced).expect("the Sentinel-2 scenario copy");
    (path, built)
}
