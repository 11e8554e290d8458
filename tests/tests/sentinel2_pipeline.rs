//! The built-in real scenario, `scenarios/sentinel2.toml`, flown closed loop
//! by the five stage processes in lockstep over the first 70 s of its route,
//! then over the whole route (issue 13's 10 m target):
//! the Sentinel-2 pair shipped in `data/`, the world imported and
//! co-registered and its ORB map built by `lodestar run` itself from the
//! scenario's `world_import` and `map_build` keys (kept in `target/` for the
//! next run, keyed by the scenario's text). The first 70 s fly north over
//! farmland west of the clouds.
//!
//! Measured (seed 1, 2026-12-15): 700 of 701 frames outside the clouds gave
//! a fix within 100 m; observed position RMSE 14.2 m; ANEES 0.80. Under a
//! minute on a quiet machine including the import and the map build. With
//! ORB's points at their pixel's centre, spread over the frame, and
//! matched coarse to fine (2026-12-17): all 701 frames fixed, RMSE 6.97 m,
//! ANEES 0.51. With the noise model measured on the default world, not on
//! this one (2026-12-19: the scenario sets no `fix_noise`): RMSE 7.86 m,
//! ANEES 0.55. The fixes of these 70 s are better than the route's as a
//! whole (11-12 m), so a model measured over a route leaves the covariance
//! conservative here (ANEES 0.94 over the whole route). With the matches
//! refined against the template and the model re-measured on the default
//! world (2026-12-22): 698 fixes, RMSE 6.07 m, ANEES 1.51; with the
//! refinement sampling the template through its bilinear (re-measured the
//! same day): 697 fixes, RMSE 6.32 m, ANEES 1.61; with the model measured
//! on the position the bearings give on their own (the same day): 701
//! fixes, RMSE 6.62 m, ANEES 1.22.

use std::path::Path;
use std::process::Command;

use lodestar_tests::binary;
use lodestar_tests::flight::sentinel2_scenario;
use serde_json::Value;

/// Share of cloud pixels (255: clouds are stretched beyond the ground's
/// 99th percentile) in a disc of radius `r` m around local (x, y).
fn cloud_share(
    camera: &[u8],
    w: usize,
    h: usize,
    geo: [f64; 6],
    origin: [f64; 2],
    (x, y, r): (f64, f64, f64),
) -> f64 {
    let (e, n) = (x + origin[0], y + origin[1]);
    let (c0, r0) = ((e - geo[0]) / geo[1], (geo[3] - n) / -geo[5]);
    let rp = r / geo[1];
    let (mut cloud, mut all) = (0usize, 0usize);
    let mut row = (r0 - rp).max(0.0) as usize;
    while row < ((r0 + rp) as usize).min(h) {
        let mut col = (c0 - rp).max(0.0) as usize;
        while col < ((c0 + rp) as usize).min(w) {
            if (col as f64 - c0).hypot(row as f64 - r0) <= rp {
                all += 1;
                cloud += (camera[row * w + col] == 255) as usize;
            }
            col += 4;
        }
        row += 4;
    }
    cloud as f64 / all.max(1) as f64
}

/// `lodestar run` in lockstep at seed 1 over `scenario` into `out`, with
/// `extra` flags; its report.
fn fly(scenario: &Path, out: &Path, name: &str, extra: &[&str]) -> Value {
    let run = Command::new(binary("lodestar"))
        .args(["run", "--mode", "lockstep", "--seed", "1"])
        .args(extra)
        .arg("--scenario")
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .arg("--run")
        .arg(format!("t{}-{name}", std::process::id()))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success(),
        "lodestar run ({name}) failed:\n{stderr}"
    );
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn the_sentinel2_scenario_flies_closed_loop_on_real_imagery() {
    let scratch = std::env::temp_dir().join(format!("lodestar-s2-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).unwrap();
    let (scenario, built) = sentinel2_scenario(&scratch);
    let out = scratch.join("run");
    let report = fly(&scenario, &out, "s2", &["--duration", "70"]);
    assert!(built.join("world/world.json").exists() && built.join("map.ldmap").exists());
    let accuracy = &report["accuracy"];
    println!("{accuracy}");

    // Frames outside the clouds, from the imported camera side: a frame
    // 5.1-5.3 km up sees a 6.0 x 4.5 km footprint; the disc of 2.3 km
    // radius is inside it at any heading.
    let world: Value =
        serde_json::from_str(&std::fs::read_to_string(built.join("world/world.json")).unwrap())
            .unwrap();
    let origin = [
        world["local_origin"][0].as_f64().unwrap(),
        world["local_origin"][1].as_f64().unwrap(),
    ];
    let ds = gdal::Dataset::open(built.join("world/camera.tif")).unwrap();
    let geo = ds.geo_transform().unwrap();
    let band = ds.rasterband(1).unwrap();
    let (w, h) = band.size();
    let camera = band.read_band_as::<u8>().unwrap().into_shape_and_vec().1;
    let trace = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let (mut clear, mut fixed) = (0usize, 0usize);
    for line in trace.lines().skip(1) {
        let f: Vec<f64> = line
            .split(',')
            .map(|v| v.parse().unwrap_or(f64::NAN))
            .collect();
        let (x, y, z) = (f[1], f[2], f[3]);
        // 2%: a few cloud pixels at the edge of the disc still leave the
        // frame most of its ground.
        if cloud_share(&camera, w, h, geo, origin, (x, y, 2300.0)) < 0.02 {
            clear += 1;
            // A fix counts when it is within 100 m (about 10 ground pixels) of the truth.
            let fix_error =
                ((f[20] - x).powi(2) + (f[21] - y).powi(2) + (f[22] - z).powi(2)).sqrt();
            if f[19] == 0.0 && fix_error < 100.0 {
                fixed += 1;
            }
        }
    }
    println!("{fixed} of {clear} frames outside the clouds gave a fix within 100 m");
    // The route's first 70 s are west of the clouds: nearly every frame is clear.
    assert!(clear >= 600, "only {clear} clear frames");
    // The target: fixes in at least 90% of the clear frames.
    assert!(fixed as f64 >= 0.9 * clear as f64, "{fixed} of {clear}");
    let rmse = accuracy["position_rmse_observed_m"].as_f64().unwrap();
    let anees = accuracy["anees"].as_f64().unwrap();
    // The targets: observed RMSE at most 15 m (1.5 ground pixels)
    // and an honest covariance, ANEES within [0.5, 2].
    assert!(rmse <= 15.0, "observed position RMSE {rmse} m");
    assert!((0.5..=2.0).contains(&anees), "ANEES {anees}");

    // The whole route (682 s, over the clouds and back), on the world the
    // flight above built: issue 13's targets for a world the noise model was
    // not measured on, observed RMSE at most 10 m and ANEES within [0.5, 2].
    // Measured (2026-12-22, seed 1): 6781 fixes of 6821 frames, 5.82 m,
    // ANEES 0.76 (with the model on the fix centres: 6764 fixes, 7.21 m,
    // ANEES 1.23). With the whole-fix check on the refinement's covariance
    // alone, a run of biased fixes at 415-440 s took the estimate 40-60 m
    // off and the check then turned the correct fixes away for 20 s:
    // 10.80 m, ANEES 1.50, which fails here.
    let whole = scratch.join("whole");
    let report = fly(&scenario, &whole, "s2-whole", &[]);
    let accuracy = &report["accuracy"];
    println!("whole route: {accuracy}");
    assert_eq!(report["lost_frames"], 0, "{report}");
    let frames = report["frames"].as_f64().unwrap();
    let fixes = accuracy["fixes"].as_f64().unwrap();
    // Clouds cover part of the route; 95% of the frames still fix.
    assert!(fixes >= 0.95 * frames, "{fixes} fixes of {frames} frames");
    let rmse = accuracy["position_rmse_observed_m"].as_f64().unwrap();
    assert!(rmse <= 10.0, "whole route: observed position RMSE {rmse} m");
    let anees = accuracy["anees"].as_f64().unwrap();
    assert!((0.5..=2.0).contains(&anees), "whole route: ANEES {anees}");
    let _ = std::fs::remove_dir_all(&scratch);
}
