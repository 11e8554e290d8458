//! Pose benchmark (issue: absolute-pose core).
//!
//! Scene: 640x480 camera, f = 554 px, 1000 m above ground with 300 m of
//! relief, 500 correspondences, 50% outliers, 1 px noise. In one run:
//! - ns per P3P solve: lodestar's fast (Lambda Twist) and paper solvers, and
//!   OpenCV's `solveP3P` (Gao) for reference, on triples of the scene's inliers;
//! - RANSAC time and position error: lodestar (fast and paper solvers, with
//!   and without the prediction gate) against OpenCV `solvePnPRansac` with
//!   `SOLVEPNP_P3P` and `USAC_MAGSAC`, same data, threshold and confidence,
//!   OpenCV limited to one thread like lodestar.
//!
//! Timing is criterion's (`iter_custom`, so we keep each sample's mean);
//! accuracy is measured in a separate pass. The table is printed and written
//! with the ratios to `out/bench/pose.json`.

use std::collections::BTreeMap;
use std::hint::black_box;
use std::time::Duration;

use criterion::Criterion;
use lodestar_bench::opencv_peer::{self, OpenCvProblem, OpenCvRansac};
use lodestar_bench::timing::{median, median_ns, samples, timed, write_json};
use lodestar_geometry::{estimate_pose, CameraPose, P3pSolver, PoseOptions, PosePrior};
use lodestar_synthetic::{generate_scene, noisy_prior, rng_for, Scene, SceneSpec};
use nalgebra::Vector3;
use rand::Rng;
use serde_json::json;

const SCENES: usize = 24;
const TRIPLES: usize = 4096;
/// Both RANSACs run at OpenCV's default confidence and a 3 px threshold
/// (the 99% point of 1 px Gaussian noise, see PoseOptions).
const CONFIDENCE: f64 = 0.99;
const THRESHOLD_PX: f64 = 3.0;

/// A minimal problem as the solvers take it: unit bearings and world points.
type Triple = ([Vector3<f64>; 3], [Vector3<f64>; 3]);

struct Problem {
    scene: Scene,
    opencv: OpenCvProblem,
    prior: PosePrior,
}

fn lodestar_options(solver: P3pSolver) -> PoseOptions {
    let mut o = PoseOptions {
        solver,
        threshold_px: THRESHOLD_PX,
        ..Default::default()
    };
    o.ransac.confidence = CONFIDENCE;
    o
}

fn main() {
    opencv::core::set_num_threads(1).expect("OpenCV threads");
    let spec = SceneSpec::default();
    let mut rng = rng_for("bench_pose");
    let problems: Vec<Problem> = (0..SCENES)
        .map(|_| {
            let scene = generate_scene(&spec, &mut rng);
            let opencv = OpenCvProblem::new(&scene.camera, &scene.pixels, &scene.points)
                .expect("OpenCV input");
            let prior = noisy_prior(
                &scene.truth,
                15.0,
                0.5f64.to_radians(),
                3.0,
                spec.pixel_noise,
                &mut rng,
            );
            Problem {
                scene,
                opencv,
                prior,
            }
        })
        .collect();
    // Minimal problems: triples of correct matches seen without noise, from
    // scenes like the RANSAC ones, so the truth can be checked exactly. Solver
    // inputs are kept compact (the timing loop walks them); OpenCV's apart.
    let exact = SceneSpec {
        outlier_ratio: 0.0,
        pixel_noise: 0.0,
        ..spec.clone()
    };
    let exact_scenes: Vec<Scene> = (0..SCENES)
        .map(|_| generate_scene(&exact, &mut rng))
        .collect();
    let mut triples: Vec<Triple> = Vec::with_capacity(TRIPLES);
    let mut cv_triples = Vec::with_capacity(TRIPLES);
    let mut triple_truth = Vec::with_capacity(TRIPLES);
    while triples.len() < TRIPLES {
        let s = &exact_scenes[triples.len() % SCENES];
        let idx = [0, 1, 2].map(|_| rng.random_range(0..s.pixels.len()));
        if idx[0] == idx[1] || idx[0] == idx[2] || idx[1] == idx[2] {
            continue;
        }
        let px: Vec<_> = idx.iter().map(|&i| s.pixels[i]).collect();
        let points = idx.map(|i| s.points[i]);
        triples.push((idx.map(|i| s.camera.unit_bearing(&s.pixels[i])), points));
        cv_triples.push(OpenCvProblem::new(&s.camera, &px, &points).expect("OpenCV input"));
        triple_truth.push(s.truth);
    }

    let samples = samples();
    let mut c = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();

    let mut buf = Vec::with_capacity(4);
    for solver in [P3pSolver::Fast, P3pSolver::Paper] {
        timed(&mut c, &samples, &format!("p3p/{}", solver.name()), |k| {
            let (b, p) = &triples[k % TRIPLES];
            black_box(solver.solve(black_box(b), black_box(p), &mut buf));
        });
    }
    timed(&mut c, &samples, "p3p/opencv_gao", |k| {
        black_box(opencv_peer::solve_p3p(&cv_triples[k % TRIPLES]).unwrap());
    });

    let variants: [(&str, P3pSolver, bool); 4] = [
        ("ransac/lodestar_fast", P3pSolver::Fast, false),
        ("ransac/lodestar_fast_gated", P3pSolver::Fast, true),
        ("ransac/lodestar_paper", P3pSolver::Paper, false),
        ("ransac/lodestar_paper_gated", P3pSolver::Paper, true),
    ];
    for (id, solver, gated) in variants {
        let options = lodestar_options(solver);
        timed(&mut c, &samples, id, |k| {
            let p = &problems[k % SCENES];
            let prior = gated.then_some(&p.prior);
            black_box(
                estimate_pose(
                    &p.scene.camera,
                    &p.scene.pixels,
                    &p.scene.points,
                    &options,
                    prior,
                )
                .ok(),
            );
        });
    }
    for (id, method) in [
        ("ransac/opencv_p3p", OpenCvRansac::P3p),
        ("ransac/opencv_magsac", OpenCvRansac::Magsac),
    ] {
        timed(&mut c, &samples, id, |k| {
            let p = &problems[k % SCENES];
            black_box(
                opencv_peer::solve_pnp_ransac(&p.opencv, method, THRESHOLD_PX, CONFIDENCE, 10_000)
                    .unwrap(),
            );
        });
    }

    // Accuracy pass: truth found by the minimal solvers (within 1 mm and 1 µrad:
    // exact input, so only the solver's own rounding remains), solutions per
    // problem; then RANSAC errors per scene.
    let found_in = |poses: &[CameraPose], truth: &CameraPose| {
        poses
            .iter()
            .any(|s| s.centre_distance_to(truth) < 1e-3 && s.rotation_angle_to(truth) < 1e-6)
    };
    let mut truth_found = BTreeMap::new();
    let mut solutions = BTreeMap::new();
    for solver in [P3pSolver::Fast, P3pSolver::Paper] {
        let (mut found, mut count) = (0, 0);
        for ((b, p), truth) in triples.iter().zip(&triple_truth) {
            count += solver.solve(b, p, &mut buf);
            found += usize::from(found_in(&buf, truth));
        }
        truth_found.insert(
            format!("p3p/{}", solver.name()),
            found as f64 / TRIPLES as f64,
        );
        solutions.insert(
            format!("p3p/{}", solver.name()),
            count as f64 / TRIPLES as f64,
        );
    }
    let (mut found, mut count) = (0, 0);
    for (cv, truth) in cv_triples.iter().zip(&triple_truth) {
        let poses = opencv_peer::solve_p3p(cv).unwrap();
        count += poses.len();
        found += usize::from(found_in(&poses, truth));
    }
    truth_found.insert("p3p/opencv_gao".into(), found as f64 / TRIPLES as f64);
    solutions.insert("p3p/opencv_gao".into(), count as f64 / TRIPLES as f64);

    let mut errors: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut iterations: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for p in &problems {
        for (id, solver, gated) in variants {
            let prior = gated.then_some(&p.prior);
            let fix = estimate_pose(
                &p.scene.camera,
                &p.scene.pixels,
                &p.scene.points,
                &lodestar_options(solver),
                prior,
            );
            let (err, iters) = match fix {
                Ok(f) => (
                    f.pose.centre_distance_to(&p.scene.truth),
                    f.iterations as f64,
                ),
                Err(_) => (f64::INFINITY, f64::NAN),
            };
            errors.entry(id.into()).or_default().push(err);
            iterations.entry(id.into()).or_default().push(iters);
        }
        for (id, method) in [
            ("ransac/opencv_p3p", OpenCvRansac::P3p),
            ("ransac/opencv_magsac", OpenCvRansac::Magsac),
        ] {
            let fix =
                opencv_peer::solve_pnp_ransac(&p.opencv, method, THRESHOLD_PX, CONFIDENCE, 10_000)
                    .unwrap();
            let err = fix.pose.map_or(f64::INFINITY, |pose| {
                pose.centre_distance_to(&p.scene.truth)
            });
            errors.entry(id.into()).or_default().push(err);
        }
    }

    let time_ns = |id: &str| median_ns(&samples, id);
    let samples = samples.borrow();
    println!(
        "\n{:<30} {:>12} {:>12} {:>12} {:>10}",
        "case", "median time", "pos err p50", "pos err max", "iter mean"
    );
    let mut cases = serde_json::Map::new();
    for (id, t) in samples.iter() {
        let t = median(t);
        let err = errors
            .get(id)
            .map(|e| (median(e), e.iter().cloned().fold(0.0, f64::max)));
        let iters = iterations
            .get(id)
            .map(|v| v.iter().filter(|x| x.is_finite()).sum::<f64>() / v.len() as f64);
        let time = if t < 10_000.0 {
            format!("{t:.0} ns")
        } else {
            format!("{:.0} µs", t / 1000.0)
        };
        println!(
            "{:<30} {:>12} {:>12} {:>12} {:>10}",
            id,
            time,
            err.map_or("".into(), |e| format!("{:.3} m", e.0)),
            err.map_or("".into(), |e| format!("{:.3} m", e.1)),
            iters.map_or("".into(), |i| format!("{i:.1}"))
        );
        cases.insert(
            id.clone(),
            json!({
                "median_ns": t,
                "position_error_p50_m": err.map(|e| e.0),
                "position_error_max_m": err.map(|e| e.1),
                "mean_iterations": iters,
                "truth_found_rate": truth_found.get(id),
                "solutions_per_problem": solutions.get(id),
            }),
        );
    }
    let ratio = |a: &str, b: &str| time_ns(a) / time_ns(b);
    let it = |id: &str| iterations[id].iter().sum::<f64>() / iterations[id].len() as f64;
    let ratios = json!({
        "opencv_p3p_over_lodestar_fast": ratio("ransac/opencv_p3p", "ransac/lodestar_fast"),
        "opencv_magsac_over_lodestar_fast": ratio("ransac/opencv_magsac", "ransac/lodestar_fast"),
        "opencv_p3p_over_lodestar_paper": ratio("ransac/opencv_p3p", "ransac/lodestar_paper"),
        "opencv_gao_over_lodestar_fast_solver": ratio("p3p/opencv_gao", "p3p/fast"),
        "gate_iteration_cut_fast": it("ransac/lodestar_fast") / it("ransac/lodestar_fast_gated"),
        "gate_iteration_cut_paper": it("ransac/lodestar_paper") / it("ransac/lodestar_paper_gated"),
    });
    println!("\ntruth found by the minimal solvers on exact triples: {truth_found:?}");
    println!("solutions per problem: {solutions:?}");
    println!("ratios: {}", serde_json::to_string_pretty(&ratios).unwrap());
    let out = json!({
        "scene": {"width": spec.width, "height": spec.height, "focal_px": spec.focal, "altitude_m": spec.altitude,
                  "relief_m": spec.relief, "correspondences": spec.correspondences,
                  "outlier_ratio": spec.outlier_ratio, "pixel_noise_px": spec.pixel_noise,
                  "scenes": SCENES, "confidence": CONFIDENCE, "threshold_px": THRESHOLD_PX},
        "cases": cases,
        "ratios": ratios,
    });
    let path = write_json("pose.json", &out);
    println!("wrote {}", path.display());
}
