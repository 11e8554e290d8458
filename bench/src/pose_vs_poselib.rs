//! lodestar's RANSAC against PoseLib's at high outlier ratios (issue 15,
//! item 4): 500 and 800 correspondences at 75, 80 and 85% outliers on the
//! pose benchmark's scene (640x480, f = 554 px, 1000 m over 300 m of
//! relief, 1 px noise), matches carrying a ratio-test quality
//! ([`lodestar_synthetic::match_ratios`]).
//!
//! Each lodestar variant switches one thing (SPRT, vector lanes, PROSAC) so
//! each is measured alone; PoseLib runs uniform (its default) and with its
//! own PROSAC on the same best-first order. Same threshold, confidence and
//! iteration limits for all. Timing is interleaved: for every problem, every
//! variant runs `reps` times in turn (the order rotating per problem), so
//! the load of a shared machine falls on all alike. A variant's time is the
//! median over problems of its per-problem median; its error is the camera
//! centre's distance from the truth, median and max over problems.

use std::path::PathBuf;
use std::time::Instant;

use lodestar_geometry::{
    estimate_pose_ranked, P3pSolver, PoseOptions, Sampling, Scoring, SprtOptions,
};
use lodestar_synthetic::{generate_scene, match_ratios, rng_for, Scene, SceneSpec};
use serde_json::{json, Value};

use crate::poselib_peer::{PeerError, PeerProblem, PeerRansac, PoseLibPeer};
use crate::timing::median;

/// What to run.
#[derive(Clone, Debug)]
pub struct Config {
    /// Correspondence counts.
    pub sizes: Vec<usize>,
    /// Outlier ratios.
    pub outlier_ratios: Vec<f64>,
    /// Problems (scenes) per case.
    pub problems: usize,
    /// Timed repetitions of each variant on each problem.
    pub reps: usize,
    /// Where the JSON goes (`pose_vs_poselib.json` in it) and the problems file.
    pub out_dir: PathBuf,
    /// Scratch directory for the problems handed to the peer.
    pub scratch_dir: PathBuf,
}

impl Default for Config {
    fn default() -> Self {
        let root = crate::pyvenv::workspace_root();
        Self {
            sizes: vec![500, 800],
            outlier_ratios: vec![0.75, 0.8, 0.85],
            problems: 20,
            reps: 5,
            out_dir: root.join("out/bench"),
            scratch_dir: root.join("target/pose_vs_poselib"),
        }
    }
}

/// Threshold and confidence shared by every variant: 3 px (the 99% point of
/// 1 px noise, see `PoseOptions`) and PoseLib's default success probability.
pub const THRESHOLD_PX: f64 = 3.0;
/// RANSAC confidence of every variant.
pub const CONFIDENCE: f64 = 0.9999;
/// Iteration limits of every variant.
pub const MIN_ITERATIONS: usize = 0;
/// Iteration cap of every variant.
pub const MAX_ITERATIONS: usize = 10_000;

/// A lodestar variant: which of the three switches are on.
#[derive(Clone, Copy, Debug)]
pub struct Variant {
    /// Its name in the table and the JSON.
    pub name: &'static str,
    /// SPRT verification.
    pub sprt: bool,
    /// Scoring lanes.
    pub scoring: Scoring,
    /// PROSAC on the match quality.
    pub prosac: bool,
}

/// The lodestar variants compared: the baseline (the RANSAC before issue
/// 15), each switch alone, and together.
pub const VARIANTS: [Variant; 6] = [
    Variant {
        name: "lodestar_baseline",
        sprt: false,
        scoring: Scoring::Scalar,
        prosac: false,
    },
    Variant {
        name: "lodestar_sprt",
        sprt: true,
        scoring: Scoring::Scalar,
        prosac: false,
    },
    Variant {
        name: "lodestar_f32_lanes",
        sprt: false,
        scoring: Scoring::F32Lanes,
        prosac: false,
    },
    Variant {
        name: "lodestar_f64_lanes",
        sprt: false,
        scoring: Scoring::F64Lanes,
        prosac: false,
    },
    Variant {
        name: "lodestar_sprt_f32",
        sprt: true,
        scoring: Scoring::F32Lanes,
        prosac: false,
    },
    Variant {
        name: "lodestar_sprt_f32_prosac",
        sprt: true,
        scoring: Scoring::F32Lanes,
        prosac: true,
    },
];

/// The PoseLib variants: uniform sampling, and its PROSAC.
pub const PEER_VARIANTS: [(&str, bool); 2] = [("poselib", false), ("poselib_prosac", true)];

/// PoseOptions of a variant.
pub fn options(v: &Variant, seed: u64) -> PoseOptions {
    let mut o = PoseOptions {
        solver: P3pSolver::Fast,
        threshold_px: THRESHOLD_PX,
        scoring: v.scoring,
        ..Default::default()
    };
    o.ransac.confidence = CONFIDENCE;
    o.ransac.min_iterations = MIN_ITERATIONS;
    o.ransac.max_iterations = MAX_ITERATIONS;
    o.ransac.seed = seed;
    o.ransac.sprt = v.sprt.then(SprtOptions::default);
    o.ransac.sampling = if v.prosac {
        Sampling::PROGRESSIVE
    } else {
        Sampling::Uniform
    };
    o
}

struct Case {
    spec: SceneSpec,
    scenes: Vec<Scene>,
    quality: Vec<Vec<f64>>,
    orders: Vec<Vec<usize>>,
}

#[derive(Default)]
struct Tally {
    times_us: Vec<f64>,
    errors_m: Vec<f64>,
    iterations: Vec<f64>,
}

impl Tally {
    fn summary(&self) -> Value {
        let max = self.errors_m.iter().cloned().fold(0.0, f64::max);
        let mean_iter = self.iterations.iter().sum::<f64>() / self.iterations.len().max(1) as f64;
        json!({
            "median_us": median(&self.times_us),
            "centre_error_p50_m": median(&self.errors_m),
            "centre_error_max_m": max,
            "success_rate": self.errors_m.iter().filter(|e| **e < SUCCESS_M).count() as f64
                / self.errors_m.len().max(1) as f64,
            "mean_iterations": mean_iter,
        })
    }
}

/// A fix counts as a success within 10 m of the truth: twice the largest
/// 99.9% Cramér-Rao semi-axis of this scene at 50% outliers (5.0 m, see
/// shared/geometry/tests/ransac_accuracy.rs).
pub const SUCCESS_M: f64 = 10.0;

fn make_case(size: usize, ratio: f64, problems: usize) -> Case {
    let spec = SceneSpec {
        correspondences: size,
        outlier_ratio: ratio,
        ..Default::default()
    };
    let mut rng = rng_for(&format!("pose_vs_poselib_{size}_{ratio}"));
    let scenes: Vec<Scene> = (0..problems)
        .map(|_| generate_scene(&spec, &mut rng))
        .collect();
    let quality: Vec<Vec<f64>> = scenes.iter().map(|s| match_ratios(s, &mut rng)).collect();
    let orders = quality
        .iter()
        .map(|q| {
            let mut o: Vec<usize> = (0..q.len()).collect();
            o.sort_by(|&a, &b| q[a].total_cmp(&q[b]));
            o
        })
        .collect();
    Case {
        spec,
        scenes,
        quality,
        orders,
    }
}

/// Runs the comparison, prints the table, writes `pose_vs_poselib.json`
/// into `config.out_dir` and returns the JSON.
pub fn run(config: &Config) -> Result<Value, PeerError> {
    let mut cases_json = Vec::new();
    println!(
        "{:<6} {:>5} {:<26} {:>10} {:>12} {:>12} {:>8} {:>9} {:>10} {:>10}",
        "n",
        "out",
        "variant",
        "median",
        "err p50",
        "err max",
        "success",
        "iter",
        "t/poselib",
        "e/poselib"
    );
    let mut version = String::new();
    for &size in &config.sizes {
        for &ratio in &config.outlier_ratios {
            let case = make_case(size, ratio, config.problems);
            let peer_problems: Vec<PeerProblem> = case
                .scenes
                .iter()
                .zip(&case.orders)
                .map(|(s, o)| PeerProblem {
                    camera: &s.camera,
                    size: (case.spec.width, case.spec.height),
                    pixels: &s.pixels,
                    points: &s.points,
                    order: o,
                })
                .collect();
            let file = config
                .scratch_dir
                .join(format!("problems_{size}_{}.json", (ratio * 100.0).round()));
            let mut peer = PoseLibPeer::start(
                &peer_problems,
                PeerRansac {
                    threshold_px: THRESHOLD_PX,
                    confidence: CONFIDENCE,
                    min_iterations: MIN_ITERATIONS,
                    max_iterations: MAX_ITERATIONS,
                },
                &file,
            )?;
            version = peer.version.clone();
            let n_variants = VARIANTS.len() + PEER_VARIANTS.len();
            let mut tallies: Vec<Tally> = (0..n_variants).map(|_| Tally::default()).collect();
            for k in 0..config.problems {
                let scene = &case.scenes[k];
                // Rotate which variant goes first, so none always follows the same one.
                for j in 0..n_variants {
                    let v = (j + k) % n_variants;
                    let tally = &mut tallies[v];
                    if v < VARIANTS.len() {
                        let opts = options(&VARIANTS[v], k as u64);
                        let mut times = Vec::with_capacity(config.reps);
                        let mut fix = None;
                        for _ in 0..config.reps {
                            let start = Instant::now();
                            let f = estimate_pose_ranked(
                                &scene.camera,
                                &scene.pixels,
                                &scene.points,
                                Some(&case.quality[k]),
                                &opts,
                                None,
                            );
                            times.push(start.elapsed().as_secs_f64() * 1e6);
                            fix = Some(std::hint::black_box(f));
                        }
                        tally.times_us.push(median(&times));
                        let (err, it) = match fix.expect("reps >= 1") {
                            Ok(f) => (f.pose.centre_distance_to(&scene.truth), f.iterations as f64),
                            Err(_) => (f64::INFINITY, MAX_ITERATIONS as f64),
                        };
                        tally.errors_m.push(err);
                        tally.iterations.push(it);
                    } else {
                        let (_, progressive) = PEER_VARIANTS[v - VARIANTS.len()];
                        let r = peer.run(k, config.reps, progressive)?;
                        tally.times_us.push(median(&r.times_us));
                        tally.errors_m.push((r.centre - scene.truth.centre).norm());
                        tally.iterations.push(r.iterations as f64);
                    }
                }
            }
            drop(peer);
            let names: Vec<&str> = VARIANTS
                .iter()
                .map(|v| v.name)
                .chain(PEER_VARIANTS.iter().map(|p| p.0))
                .collect();
            let peer_time = median(&tallies[VARIANTS.len()].times_us);
            let peer_err = median(&tallies[VARIANTS.len()].errors_m);
            let mut variants = serde_json::Map::new();
            for (name, tally) in names.iter().zip(&tallies) {
                let mut s = tally.summary();
                let t = s["median_us"].as_f64().unwrap_or(f64::NAN);
                let e = s["centre_error_p50_m"].as_f64().unwrap_or(f64::NAN);
                s["time_over_poselib"] = json!(t / peer_time);
                s["error_over_poselib"] = json!(e / peer_err);
                println!(
                    "{:<6} {:>4.0}% {:<26} {:>7.0} µs {:>10.3} m {:>10.3} m {:>7.0}% {:>9.0} {:>10.3} {:>10.3}",
                    size,
                    ratio * 100.0,
                    name,
                    t,
                    e,
                    s["centre_error_max_m"].as_f64().unwrap_or(f64::NAN),
                    100.0 * s["success_rate"].as_f64().unwrap_or(f64::NAN),
                    s["mean_iterations"].as_f64().unwrap_or(f64::NAN),
                    t / peer_time,
                    e / peer_err
                );
                variants.insert(name.to_string(), s);
            }
            cases_json.push(json!({
                "correspondences": size,
                "outlier_ratio": ratio,
                "variants": variants,
            }));
        }
    }
    let out = json!({
        "scene": {"width": 640, "height": 480, "focal_px": 554.0, "altitude_m": 1000.0,
                  "relief_m": 300.0, "pixel_noise_px": 1.0},
        "problems_per_case": config.problems,
        "reps": config.reps,
        "threshold_px": THRESHOLD_PX,
        "confidence": CONFIDENCE,
        "min_iterations": MIN_ITERATIONS,
        "max_iterations": MAX_ITERATIONS,
        "success_within_m": SUCCESS_M,
        "poselib_version": version,
        "timing": "interleaved per problem; median over problems of the per-problem median",
        "cases": cases_json,
    });
    let write_err = |source| PeerError::Write {
        path: config.out_dir.clone(),
        source,
    };
    std::fs::create_dir_all(&config.out_dir).map_err(write_err)?;
    let path = config.out_dir.join("pose_vs_poselib.json");
    std::fs::write(&path, serde_json::to_string_pretty(&out).expect("JSON")).map_err(|source| {
        PeerError::Write {
            path: path.clone(),
            source,
        }
    })?;
    println!("wrote {}", path.display());
    Ok(out)
}
