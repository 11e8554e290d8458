//! Recorded flights, end to end with the real binaries: `lodestar record`
//! writes a simulated lockstep flight as a dataset, and replaying it
//! (`replay = "DIR"`) gives that flight's fixes and estimates again; a lens
//! with strong barrel distortion, undistorted on the way in, keeps the fix
//! accuracy; a missing frame is a dropped frame, and a dataset without
//! truth reports null accuracy with the latency figures intact; swapping or
//! killing the replaying source leaves the flight unchanged.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use lodestar_calibration::CameraCalibration;
use lodestar_tests::binary;
use lodestar_tests::flight::default_world;
use opencv::core::{Mat, Vector, CV_8UC1};
use opencv::imgcodecs;
use opencv::prelude::*;
use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-replay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The default scenario over the test world, replaying `replay` if given.
fn scenario(dir: &Path, name: &str, replay: Option<&Path>) -> PathBuf {
    let (world, map) = default_world();
    let mut text = format!(
        "name = \"default\"\nworld = \"{}\"\nmap = \"{}\"\n",
        world.display(),
        map.display()
    );
    if let Some(r) = replay {
        text += &format!("replay = \"{}\"\n", r.display());
    }
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn run_name(test: &str) -> String {
    format!("r{}-{test}", std::process::id())
}

/// `lodestar run` in lockstep, seed 1.
fn run(scenario: &Path, out: &Path, name: &str, seconds: f64) -> Command {
    let mut cmd = Command::new(binary("lodestar"));
    cmd.args(["run", "--mode", "lockstep", "--seed", "1", "--duration"])
        .arg(seconds.to_string())
        .arg("--scenario")
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .arg("--run")
        .arg(run_name(name));
    cmd
}

fn spawn(mut cmd: Command) -> std::process::Child {
    cmd.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("lodestar starts")
}

fn succeed(out: Output, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{what} failed:\n{stderr}");
}

fn report(out: &Path) -> Value {
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json");
    serde_json::from_str(&text).expect("report.json is JSON")
}

/// `trace.csv` as rows of named fields.
fn trace(out: &Path) -> Vec<std::collections::HashMap<String, String>> {
    let text = std::fs::read_to_string(out.join("trace.csv")).expect("trace.csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect()
}

fn field(row: &std::collections::HashMap<String, String>, k: &str) -> Option<f64> {
    row.get(k)
        .filter(|v| !v.is_empty())
        .map(|v| v.parse().unwrap())
}

/// Copies a dataset folder (frames and all).
fn copy_dataset(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.join("frames")).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let p = entry.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
    for entry in std::fs::read_dir(from.join("frames")).unwrap() {
        let p = entry.unwrap().path();
        std::fs::copy(&p, to.join("frames").join(p.file_name().unwrap())).unwrap();
    }
}

/// Rewrites every frame of `dir` through `camera`'s plumb-bob distortion
/// and writes that camera.yaml.
fn distort_dataset(dir: &Path, camera: &CameraCalibration) {
    let distorter = camera.distorter().unwrap();
    let (w, h) = (camera.width, camera.height);
    for entry in std::fs::read_dir(dir.join("frames")).unwrap() {
        let p = entry.unwrap().path();
        let name = p.to_str().unwrap();
        let image = imgcodecs::imread(name, imgcodecs::IMREAD_GRAYSCALE).unwrap();
        let mut out = Mat::new_rows_cols_with_default(
            h as i32,
            w as i32,
            CV_8UC1,
            opencv::core::Scalar::all(0.0),
        )
        .unwrap();
        distorter
            .undistort(
                image.data_bytes().unwrap(),
                w,
                h,
                out.data_bytes_mut().unwrap(),
            )
            .unwrap();
        assert!(imgcodecs::imwrite(name, &out, &Vector::new()).unwrap());
    }
    camera.write(&dir.join("camera.yaml")).unwrap();
}

#[test]
fn a_recorded_flight_replays_as_the_live_flight_and_through_a_distorted_lens() {
    let dir = scratch("flight");
    let live_scenario = scenario(&dir, "live", None);
    // 30 s, 301 ticks: long enough that the median fix error of a flight
    // is a property of the lens, not of where along the route it happens
    // to stop (at 10 s, 90 fixes, the medians of the same flight through
    // two lenses drifted 15-36% apart with the settings alone).
    let seconds = 30.0;
    let ticks = (seconds * 10.0) as usize + 1;
    let (live, recorded) = (dir.join("live"), dir.join("recorded"));
    // The live flight and its recording at once: lockstep makes each the same whatever the load.
    let live_child = spawn(run(&live_scenario, &live, "live", seconds));
    let mut record = Command::new(binary("lodestar"));
    record
        .args(["record", "--seed", "1", "--duration"])
        .arg(seconds.to_string())
        .arg("--scenario")
        .arg(&live_scenario)
        .arg("--out")
        .arg(&recorded)
        .arg("--run")
        .arg(run_name("record"));
    let record_child = spawn(record);
    succeed(live_child.wait_with_output().unwrap(), "live run");
    succeed(record_child.wait_with_output().unwrap(), "lodestar record");
    for f in [
        "dataset.json",
        "camera.yaml",
        "frames.csv",
        "motion.csv",
        "truth.csv",
    ] {
        assert!(recorded.join(f).exists(), "record wrote no {f}");
    }
    let pngs = std::fs::read_dir(recorded.join("frames")).unwrap().count();
    assert_eq!(pngs, ticks, "a lossless PNG per frame");

    // Three replays at once: as recorded; through a lens with k1 = -0.2;
    // with one frame gone and no truth.
    let distorted = dir.join("distorted-dataset");
    copy_dataset(&recorded, &distorted);
    let mut camera = CameraCalibration::read(&recorded.join("camera.yaml")).unwrap();
    camera.distortion = [-0.2, 0.05, 0.0, 0.0, 0.0];
    distort_dataset(&distorted, &camera);
    let holed = dir.join("holed-dataset");
    copy_dataset(&recorded, &holed);
    std::fs::remove_file(holed.join("frames/000050.png")).unwrap();
    std::fs::remove_file(holed.join("truth.csv")).unwrap();

    let outs = [
        dir.join("replay"),
        dir.join("replay-distorted"),
        dir.join("replay-holed"),
        dir.join("replay-swapped"),
    ];
    let swaps = [
        "--swap-at",
        "source@30",
        "--kill-at",
        "source@60",
        "--kill-at",
        "features@70",
    ];
    let children: Vec<_> = [
        (&recorded, &outs[0], "replay", &[][..]),
        (&distorted, &outs[1], "distorted", &[][..]),
        (&holed, &outs[2], "holed", &[][..]),
        (&recorded, &outs[3], "swapped", &swaps[..]),
    ]
    .into_iter()
    .map(|(data, out, name, extra)| {
        let mut cmd = run(&scenario(&dir, name, Some(data)), out, name, seconds);
        cmd.args(extra);
        spawn(cmd)
    })
    .collect();
    for (c, what) in children.into_iter().zip([
        "replay",
        "distorted replay",
        "replay with a hole",
        "replay with swaps and kills",
    ]) {
        succeed(c.wait_with_output().unwrap(), what);
    }
    let source_log = |out: &Path| {
        std::fs::read_to_string(out.join("logs/source-0.log")).expect("the source's log")
    };

    // As recorded: every tick's fix and estimate as in the live flight.
    // 1 mm: the flight is the same computation on the same pixels; the
    // trace's 4 decimals are the only difference allowed.
    let (a, b) = (trace(&live), trace(&outs[0]));
    assert_eq!(a.len(), ticks);
    assert_eq!(b.len(), a.len(), "replay flew another number of ticks");
    let mut fixes = 0;
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x["fix_status"], y["fix_status"], "tick {}", x["tick"]);
        for k in [
            "est_x", "est_y", "est_z", "est_vx", "est_vy", "est_vz", "fix_x", "fix_y", "fix_z",
            "x", "y", "z",
        ] {
            match (field(x, k), field(y, k)) {
                (Some(p), Some(q)) => assert!(
                    (p - q).abs() <= 1e-3,
                    "tick {} {k}: live {p}, replay {q}",
                    x["tick"]
                ),
                (p, q) => assert_eq!(p, q, "tick {} {k}", x["tick"]),
            }
        }
        fixes += usize::from(x["fix_status"] == "0");
    }
    assert!(fixes >= 50, "the flight has fixes to compare ({fixes})");
    // A swapped and a SIGKILLed replaying source (and a killed features
    // stage) pick the recorded flight up where it was: the same text.
    let s = trace(&outs[3]);
    let columns = [
        "tick",
        "est_x",
        "est_y",
        "est_z",
        "fix_status",
        "fix_x",
        "fix_y",
        "fix_z",
    ];
    for (x, y) in b.iter().zip(&s) {
        for k in columns {
            assert_eq!(x[k], y[k], "tick {} {k} after swaps and kills", x["tick"]);
        }
    }
    assert_eq!(s.len(), b.len());
    let (rl, rr) = (report(&live), report(&outs[0]));
    assert_eq!(rl["accuracy"]["fixes"], rr["accuracy"]["fixes"]);
    assert!(rr["accuracy"]["position_rmse_m"].is_number(), "{rr}");

    // Distorted lens: the fixes within 1.5x the pinhole's median error. The
    // lens (k1 = -0.2, k2 = 0.05; the frame's corners at 0.72 of the focal
    // length) images its edges at 0.70 of a pinhole's pixel density, so
    // points there localise up to 1/0.70 = 1.43x worse once undistorted, and
    // the two bilinear resamplings blur the rest a little. Measured over
    // these 30 s: 11.15 against 8.42 m (1.32x), 273 against 287 fixes; with
    // the 1x1 grid and no `match_distinct_px`, 19.1 against 14.5 m (1.32x).
    // Undistortion left off gives 60-68 m (7x) and a quarter of the fixes.
    // Fewer than 80% of the fixes would mean it lost the lens's edges.
    let rd = report(&outs[1]);
    let median = |r: &Value| {
        r["accuracy"]["fix_error_median_m"]
            .as_f64()
            .expect("fix errors")
    };
    let (plain, dist) = (median(&rr), median(&rd));
    assert!(
        dist <= 1.5 * plain,
        "fix error median {dist:.2} m through the lens, {plain:.2} m without"
    );
    let count = |r: &Value| r["accuracy"]["fixes"].as_f64().unwrap();
    assert!(
        count(&rd) >= 0.8 * count(&rr),
        "fixes {} vs {}",
        count(&rd),
        count(&rr)
    );
    let log = source_log(&outs[1]);
    assert!(log.contains("undistortion on"), "{log}");

    // A frame gone: one dropped frame at the source, the flight completes;
    // no truth: the accuracy figures are null, the latencies are there.
    let rh = report(&outs[2]);
    assert_eq!(rh["stages"]["source"]["dropped_inputs"], 1, "{rh}");
    assert_eq!(rh["frames"], ticks - 1, "{rh}");
    assert_eq!(rh["ticks"], ticks, "{rh}");
    let log = source_log(&outs[2]);
    assert!(
        log.contains("000050.png"),
        "the missing frame is named: {log}"
    );
    for k in [
        "position_rmse_m",
        "position_rmse_observed_m",
        "max_position_error_m",
        "tracking_rmse_m",
        "anees",
        "fix_error_median_m",
    ] {
        assert!(rh["accuracy"][k].is_null(), "{k} without truth: {rh}");
    }
    assert!(
        rh["end_to_end"]["p99_us"].is_number() && rh["stages"]["features"]["p99_us"].is_number()
    );
    let h = trace(&outs[2]);
    assert_eq!(h.len(), ticks);
    assert!(
        h.iter().all(|r| field(r, "est_x").is_some()),
        "an estimate at every tick"
    );
}
