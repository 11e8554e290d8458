//! Where a fix's error comes from, frame by frame, on any world and map
//! (issues 11 and 13): frames rendered at the true states of a flight's
//! `trace.csv`, matched against the map with a prior like the features
//! stage's, solved like the ransac stage; per frame the fix's centre and
//! attitude errors, the inliers' residuals at the true pose (their mean is
//! the part of the error all points share), and the centre solved with the
//! true attitude (what the tilt-shift ambiguity adds).
//!
//! `cargo bench -p lodestar-bench --bench fix_study -- --world DIR
//! (--map FILE | --build-map DENSITY) --scenario FILE.toml|pipeline.json
//! [--every N] [--features N] [--grid CxR] [--out FILE.csv]`: prints a row a
//! frame and a summary, and writes the summary to `out/bench/fix_study.json`.

use std::io::Write as _;
use std::path::PathBuf;

use lodestar_features::{Detector, DetectorKind, Grid};
use lodestar_flight::{camera_pose_from_flight, ReferenceTrajectory};
use lodestar_geometry::{estimate_pose, CameraPose, PinholeCamera, PoseOptions, PosePrior};
use lodestar_mapdb::{match_frame_guided, Area, BuildOptions, FrameMatchOptions, MapDatabase};
use lodestar_render::FrameRenderer;
use lodestar_synthetic::{normal3, rng_for};
use lodestar_world::World;
use nalgebra::{Matrix3, Vector2, Vector3};

struct Args {
    world: PathBuf,
    map: PathBuf,
    scenario: PathBuf,
    every: usize,
    features: usize,
    out: Option<PathBuf>,
    /// Spread the frame's points over this grid (`--grid CxR`).
    grid: Option<Grid>,
    /// Build an ORB map of the whole world at this density instead of loading one.
    build_density: Option<usize>,
}

fn args() -> Args {
    let mut a = Args {
        world: PathBuf::new(),
        map: PathBuf::new(),
        scenario: PathBuf::new(),
        every: 50,
        features: 2500,
        out: None,
        build_density: None,
        grid: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().unwrap_or_else(|| panic!("{k} needs a value"));
        match k.as_str() {
            "--world" => a.world = v().into(),
            "--map" => a.map = v().into(),
            "--scenario" => a.scenario = v().into(),
            "--every" => a.every = v().parse().expect("--every N"),
            "--features" => a.features = v().parse().expect("--features N"),
            "--out" => a.out = Some(v().into()),
            "--grid" => {
                let g = v();
                let (c, r) = g.split_once('x').expect("--grid CxR, e.g. 16x12");
                a.grid = Some(Grid {
                    columns: c.parse().expect("--grid columns"),
                    rows: r.parse().expect("--grid rows"),
                });
            }
            "--build-map" => a.build_density = Some(v().parse().expect("--build-map DENSITY")),
            _ => {} // cargo bench's own flags
        }
    }
    a
}

/// Position and velocity every 0.1 s along the reference through the
/// scenario's `waypoints`, at 50 m/s.
fn truth(scenario: &PathBuf) -> Vec<(u64, Vector3<f64>, Vector3<f64>)> {
    let text = std::fs::read_to_string(scenario).expect("scenario");
    // A run's pipeline.json, or a scenario file.
    let waypoints: Vec<[f64; 3]> = match serde_json::from_str::<serde_json::Value>(&text) {
        Ok(json) => serde_json::from_value(json["waypoints"].clone()).expect("waypoints"),
        Err(_) => {
            let value: toml::Value = toml::from_str(&text).expect("scenario TOML");
            value["waypoints"]
                .as_array()
                .expect("waypoints")
                .iter()
                .map(|w| {
                    let c: Vec<f64> = w
                        .as_array()
                        .expect("waypoint")
                        .iter()
                        .map(|x| {
                            x.as_float()
                                .or(x.as_integer().map(|i| i as f64))
                                .expect("number")
                        })
                        .collect();
                    [c[0], c[1], c[2]]
                })
                .collect()
        }
    };
    let waypoints: Vec<Vector3<f64>> = waypoints.iter().map(|w| Vector3::from(*w)).collect();
    let route = ReferenceTrajectory::through_waypoints(&waypoints, 50.0).expect("route");
    let ticks = (route.duration() / 0.1) as usize;
    (0..ticks)
        .map(|k| {
            let p = route.at_tick(k, 0.1);
            (k as u64, p.position, p.velocity)
        })
        .collect()
}

/// Centre from bearings with a known attitude: each inlier's ray through
/// the centre, `(X_i - C) x d_i = 0`, in least squares.
fn centre_with_attitude(
    camera: &PinholeCamera,
    rotation: &Matrix3<f64>,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
) -> Vector3<f64> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for (u, x) in pixels.iter().zip(points) {
        let d = (rotation.transpose() * camera.back_project(u)).normalize();
        let p = Matrix3::identity() - d * d.transpose();
        a += p;
        b += p * x;
    }
    a.try_inverse().map_or(Vector3::repeat(f64::NAN), |i| i * b)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() {
    let a = args();
    opencv::core::set_num_threads(1).expect("OpenCV threads");
    let world = World::load(&a.world).expect("world");
    let map = match a.build_density {
        Some(density) => {
            let (x0, y0, x1, y1) = world.local_extent();
            let options = BuildOptions {
                detector: DetectorKind::Orb,
                features_per_km2: density,
                cell_size: 1000.0,
            };
            MapDatabase::build(&world, &[Area { x0, y0, x1, y1 }], &options, &|_, _| {})
                .expect("map build")
        }
        None => MapDatabase::load(&a.map, None).expect("map"),
    };
    let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
    let renderer = FrameRenderer::new(&world, camera, 640, 480).with_threads(2);
    let heights = world.height_range();
    let mut detector = Detector::new(DetectorKind::Orb, a.features).expect("detector");
    if let Some(grid) = a.grid {
        detector = detector.with_spread(grid).expect("spread");
    }
    let mut rng = rng_for("fix_study");
    let mut out = a
        .out
        .as_ref()
        .map(|p| std::fs::File::create(p).expect("out"));
    let header = "tick,x,y,height,matches,inliers,err_x,err_y,err_z,att_err_deg,\
                  mean_res_u,mean_res_v,rms_res_px,known_att_err_x,known_att_err_y,shared_shift_m";
    println!("{header}");
    if let Some(f) = out.as_mut() {
        writeln!(f, "{header}").expect("write");
    }
    let (mut errs, mut known, mut shared) = (Vec::new(), Vec::new(), Vec::new());
    let (mut times, mut detect_times) = (Vec::new(), Vec::new());
    for (tick, x, v) in truth(&a.scenario).into_iter().step_by(a.every.max(1)) {
        let pose = camera_pose_from_flight(&x, &v, 0.0, &mut rng);
        let mut frame = vec![0u8; 640 * 480];
        renderer.render(&pose, &mut frame).expect("render");
        let ground = world.height(x.x, x.y).unwrap_or(heights.0);
        let gsd = (x.z - ground) / camera.fx;
        let scale = (gsd / world.template.geo.pixel).clamp(0.4, 1.0);
        let started = std::time::Instant::now();
        let features = detector
            .detect_scaled(&frame, 640, 480, scale)
            .expect("detect");
        detect_times.push(started.elapsed().as_secs_f64() * 1e3);
        let prior = PosePrior {
            pose: CameraPose::looking_down(x + normal3(&mut rng) * 10.0, v.y.atan2(v.x)),
            centre_covariance: Matrix3::identity() * 100.0,
            landmark_covariance: Matrix3::from_diagonal(&Vector3::new(16.0, 16.0, 1.0)),
            attitude_sigma: 0.01,
            pixel_sigma: 1.0,
        };
        let corr = match_frame_guided(
            &map,
            &features,
            &camera,
            (640, 480),
            &prior,
            heights,
            &FrameMatchOptions::default(),
        )
        .expect("match");
        times.push(started.elapsed().as_secs_f64() * 1e3);
        let pixels: Vec<_> = corr.iter().map(|c| c.pixel).collect();
        let points: Vec<_> = corr.iter().map(|c| c.landmark).collect();
        let Ok(fix) = estimate_pose(
            &camera,
            &pixels,
            &points,
            &PoseOptions::default(),
            Some(&prior),
        ) else {
            println!("{tick},no fix ({} matches)", corr.len());
            continue;
        };
        let e = fix.pose.centre - x;
        let (mut su, mut sv, mut ss) = (0.0, 0.0, 0.0);
        let (mut ip, mut iq) = (Vec::new(), Vec::new());
        for &i in &fix.inliers {
            if let Some(p) = camera.project(&pose, &points[i]) {
                let r = pixels[i] - p;
                su += r.x;
                sv += r.y;
                ss += r.norm_squared();
            }
            ip.push(pixels[i]);
            iq.push(points[i]);
        }
        let n = fix.inliers.len().max(1) as f64;
        let (mu, mv) = (su / n, sv / n);
        let k = centre_with_attitude(&camera, &pose.rotation, &ip, &iq) - x;
        let shift = mu.hypot(mv) * gsd;
        let row = format!(
            "{tick},{:.0},{:.0},{:.0},{},{},{:.2},{:.2},{:.2},{:.3},{:.3},{:.3},{:.3},{:.2},{:.2},{:.2}",
            x.x,
            x.y,
            x.z - ground,
            corr.len(),
            fix.inliers.len(),
            e.x,
            e.y,
            e.z,
            fix.pose.rotation_angle_to(&pose).to_degrees(),
            mu,
            mv,
            (ss / n).sqrt(),
            k.x,
            k.y,
            shift
        );
        println!("{row}");
        if let Some(f) = out.as_mut() {
            writeln!(f, "{row}").expect("write");
        }
        errs.push(e.xy().norm());
        known.push(k.xy().norm());
        shared.push(shift);
    }
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let summary = serde_json::json!({
        "world": a.world, "frames": errs.len(), "features": a.features,
        "grid": a.grid.map(|g| [g.columns, g.rows]),
        "fix_error_horizontal_rms_m": rms(&errs),
        "fix_error_horizontal_median_m": median(&mut errs.clone()),
        "true_attitude_error_horizontal_median_m": median(&mut known.clone()),
        "shared_residual_shift_median_m": median(&mut shared.clone()),
        "detect_and_match_median_ms": median(&mut times.clone()),
        "detect_median_ms": median(&mut detect_times.clone()),
    });
    std::fs::create_dir_all("out/bench").expect("out/bench");
    std::fs::write("out/bench/fix_study.json", summary.to_string())
        .expect("write out/bench/fix_study.json");
    println!(
        "\nhorizontal fix error RMS {:.1} m; median {:.1} m; with the true attitude {:.1} m; shared residual shift {:.1} m; detection and matching {:.1} ms (detection {:.1} ms)",
        rms(&errs),
        median(&mut errs),
        median(&mut known),
        median(&mut shared),
        median(&mut times),
        median(&mut detect_times)
    );
}
