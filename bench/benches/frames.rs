//! Frame benchmark (issue: world, camera, map and matching): per-frame time
//! of rendering, feature extraction and matching for each detector at
//! 640x480 on one core (OpenCV limited to one thread, lodestar's code is
//! single-threaded), with the fix success rate over an observation area of
//! the default world at the nominal altitude (1000 m above ground).
//! Rendering is timed on one core and on two threads.
//! Targets: extraction plus matching p99 at or under 60 ms with at least 90%
//! fixes for some configuration; render at or under 20 ms.
//! Prints a table and writes `out/bench/frames.json`.

use std::time::Instant;

use lodestar_features::{Detector, DetectorKind};
use lodestar_geometry::{estimate_pose, CameraPose, PinholeCamera, PoseOptions, PosePrior};
use lodestar_mapdb::{match_frame_guided, Area, BuildOptions, FrameMatchOptions, MapDatabase};
use lodestar_render::FrameRenderer;
use lodestar_synthetic::{normal3, rng_for};
use lodestar_world::generate::{generate_world, WorldSpec};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::Rng;
use serde_json::json;

const FRAMES: usize = 60;

fn percentile(v: &[f64], p: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    opencv::core::set_num_threads(1).expect("OpenCV threads");
    let spec = WorldSpec {
        extent: (1000.0, -1200.0, 4000.0, 1200.0),
        ..Default::default()
    };
    let world = generate_world(&spec, &|_, _| {}).expect("world");
    let area = Area {
        x0: 1700.0,
        y0: -900.0,
        x1: 3300.0,
        y1: 900.0,
    };
    let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
    let renderer = FrameRenderer::new(&world, camera, 640, 480);
    let renderer2 = FrameRenderer::new(&world, camera, 640, 480).with_threads(2);
    let heights = world.height_range();

    // The same frames for every detector.
    let mut rng = rng_for("bench_frames");
    let poses: Vec<(CameraPose, PosePrior)> = (0..FRAMES)
        .map(|_| {
            let (x, y) = (
                rng.random_range(2300.0..2700.0),
                rng.random_range(-200.0..200.0),
            );
            let ground = world.height(x, y).expect("inside");
            let nadir = CameraPose::looking_down(
                Vector3::new(x, y, ground + 1000.0),
                rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            );
            let tilt = Rotation3::new(normal3(&mut rng) * 2f64.to_radians()).into_inner();
            let truth = CameraPose::new(tilt * nadir.rotation, nadir.centre);
            let prior = PosePrior {
                pose: CameraPose::new(truth.rotation, truth.centre + normal3(&mut rng) * 20.0),
                centre_covariance: Matrix3::identity() * 400.0,
                landmark_covariance: Matrix3::identity() * 4.0,
                attitude_sigma: 3f64.to_radians(),
                pixel_sigma: 1.5,
            };
            (truth, prior)
        })
        .collect();
    let mut frames = Vec::with_capacity(FRAMES);
    let mut render_ms = Vec::with_capacity(FRAMES);
    let mut steps = 0usize;
    for (truth, _) in &poses {
        let mut frame = vec![0u8; 640 * 480];
        let start = Instant::now();
        steps += renderer.render(truth, &mut frame).expect("render").steps;
        render_ms.push(start.elapsed().as_secs_f64() * 1e3);
        frames.push(frame);
    }
    let steps_per_ray = steps as f64 / (FRAMES * 640 * 480) as f64;
    let mut render2_ms = Vec::with_capacity(FRAMES);
    for (truth, _) in &poses {
        let mut frame = vec![0u8; 640 * 480];
        let start = Instant::now();
        renderer2.render(truth, &mut frame).expect("render");
        render2_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }

    println!(
        "\nrender: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms, {steps_per_ray:.1} steps per ray",
        percentile(&render_ms, 0.5),
        percentile(&render_ms, 0.99),
        percentile(&render_ms, 1.0)
    );
    println!(
        "render on two threads: p50 {:.1} ms, p99 {:.1} ms",
        percentile(&render2_ms, 0.5),
        percentile(&render2_ms, 0.99)
    );
    println!(
        "{:<10} {:>9} {:>8} {:>9} {:>9} {:>10} {:>10} {:>8} {:>8} {:>8} {:>9}",
        "map",
        "landmarks",
        "frame",
        "extr p50",
        "extr p99",
        "match p50",
        "ex+m p99",
        "matches",
        "inl %",
        "fixes",
        "err p50"
    );
    let mut rows = Vec::new();
    for map_kind in [
        DetectorKind::Orb,
        DetectorKind::AsiftOrb,
        DetectorKind::Akaze,
        DetectorKind::Sift,
        DetectorKind::Asift,
    ] {
        let options = BuildOptions {
            detector: map_kind,
            ..Default::default()
        };
        let build = Instant::now();
        let map = MapDatabase::build(&world, &[area], &options, &|_, _| {}).expect("map");
        let build_s = build.elapsed().as_secs_f64();
        let flight = map_kind.in_flight();
        let mut detector = Detector::new(flight, 1500).expect("detector");
        let (mut extract, mut matching, mut total, mut ransac) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut fixes, mut errors, mut matches, mut inlier_ratio) =
            (0, Vec::new(), Vec::new(), Vec::new());
        for ((truth, prior), frame) in poses.iter().zip(&frames) {
            let t0 = Instant::now();
            let features = detector.detect(frame, 640, 480).expect("features");
            let t1 = Instant::now();
            let corr = match_frame_guided(
                &map,
                &features,
                &camera,
                (640, 480),
                prior,
                heights,
                &FrameMatchOptions::default(),
            )
            .expect("match");
            let t2 = Instant::now();
            let pixels: Vec<_> = corr.iter().map(|c| c.pixel).collect();
            let points: Vec<_> = corr.iter().map(|c| c.landmark).collect();
            let fix = estimate_pose(&camera, &pixels, &points, &PoseOptions::default(), None);
            let t3 = Instant::now();
            extract.push((t1 - t0).as_secs_f64() * 1e3);
            matching.push((t2 - t1).as_secs_f64() * 1e3);
            total.push((t2 - t0).as_secs_f64() * 1e3);
            ransac.push((t3 - t2).as_secs_f64() * 1e3);
            matches.push(corr.len() as f64);
            if let Ok(fix) = fix {
                inlier_ratio.push(fix.inliers.len() as f64 / corr.len().max(1) as f64);
                let e = fix.pose.centre_distance_to(truth);
                if e < 15.0 && fix.pose.rotation_angle_to(truth).to_degrees() < 1.0 {
                    fixes += 1;
                    errors.push(e);
                }
            }
        }
        let rate = fixes as f64 / FRAMES as f64;
        println!(
            "{:<10} {:>9} {:>8} {:>6.1} ms {:>6.1} ms {:>7.1} ms {:>7.1} ms {:>8.0} {:>7.0}% {:>7.0}% {:>7.1} m",
            map_kind.name(),
            map.landmarks.len(),
            flight.name(),
            percentile(&extract, 0.5),
            percentile(&extract, 0.99),
            percentile(&matching, 0.5),
            percentile(&total, 0.99),
            percentile(&matches, 0.5),
            100.0 * percentile(&inlier_ratio, 0.5),
            100.0 * rate,
            percentile(&errors, 0.5)
        );
        rows.push(json!({
            "map_detector": map_kind.name(), "frame_detector": flight.name(),
            "landmarks": map.landmarks.len(), "map_build_s": build_s,
            "extract_p50_ms": percentile(&extract, 0.5), "extract_p99_ms": percentile(&extract, 0.99),
            "match_p50_ms": percentile(&matching, 0.5), "match_p99_ms": percentile(&matching, 0.99),
            "extract_plus_match_p99_ms": percentile(&total, 0.99),
            "ransac_p50_ms": percentile(&ransac, 0.5),
            "matches_p50": percentile(&matches, 0.5), "inlier_ratio_p50": percentile(&inlier_ratio, 0.5),
            "fix_rate": rate, "error_p50_m": percentile(&errors, 0.5),
            "fits_10hz_with_90pct": percentile(&total, 0.99) <= 60.0 && rate >= 0.9,
        }));
    }
    let out = json!({
        "frames": FRAMES, "altitude_above_ground_m": 1000.0, "size": [640, 480],
        "success": "centre within 15 m and attitude within 1 degree",
        "render_p50_ms": percentile(&render_ms, 0.5), "render_2threads_p50_ms": percentile(&render2_ms, 0.5), "render_2threads_p99_ms": percentile(&render2_ms, 0.99), "render_steps_per_ray": steps_per_ray, "render_p99_ms": percentile(&render_ms, 0.99),
        "detectors": rows,
    });
    let path = lodestar_bench::timing::write_json("frames.json", &out);
    println!("wrote {}", path.display());
}
