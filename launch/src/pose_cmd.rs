//! `lodestar pose`: the offline contract of docs/design.md.
//!
//! `lodestar pose --camera fx,fy,cx,cy --input FILE.csv [--threshold PX]
//! [--confidence P] [--solver paper|fast]` prints one JSON object
//! `{"R", "b", "inliers", "iterations", "time_us"}`, `R` being the paper's `A`
//! row-major. Extra fields: `solver`, `rms_px`, `models_scored`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use lodestar_geometry::{estimate_pose, P3pSolver, PinholeCamera, PoseOptions};
use serde_json::json;

use crate::correspondences_csv;

/// Flags of `lodestar pose`.
#[derive(Args)]
pub struct PoseArgs {
    /// Intrinsics `fx,fy,cx,cy` in pixels.
    #[arg(long)]
    camera: String,
    /// CSV with the header `u,v,x,y,z` (pixel, world point).
    #[arg(long)]
    input: PathBuf,
    /// Reprojection threshold of an inlier, pixels.
    #[arg(long, default_value_t = PoseOptions::default().threshold_px)]
    threshold: f64,
    /// RANSAC confidence p in N(p) = log(1-p) / log(1-w³).
    #[arg(long, default_value_t = PoseOptions::default().ransac.confidence)]
    confidence: f64,
    /// Minimal solver: `paper` (bisection, sec. 2) or `fast` (Lambda Twist).
    #[arg(long, default_value = "fast")]
    solver: P3pSolver,
    /// Seed of the RANSAC sampler.
    #[arg(long, default_value_t = PoseOptions::default().ransac.seed)]
    seed: u64,
}

/// Parses `fx,fy,cx,cy`.
fn parse_camera(text: &str) -> Result<PinholeCamera> {
    let values: Vec<f64> = text
        .split(',')
        .map(|f| f.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--camera '{text}': expected four numbers fx,fy,cx,cy"))?;
    let [fx, fy, cx, cy] = values[..] else {
        bail!(
            "--camera '{text}': expected four numbers fx,fy,cx,cy, got {}",
            values.len()
        );
    };
    let camera = PinholeCamera::new(fx, fy, cx, cy);
    if !camera.is_valid() {
        bail!("--camera '{text}': focal lengths must be positive and all values finite");
    }
    Ok(camera)
}

/// Runs the command.
pub fn run(args: &PoseArgs) -> Result<()> {
    let camera = parse_camera(&args.camera)?;
    let data = correspondences_csv::read(&args.input)?;
    let mut options = PoseOptions {
        threshold_px: args.threshold,
        solver: args.solver,
        ..Default::default()
    };
    options.ransac.confidence = args.confidence;
    options.ransac.seed = args.seed;

    let start = Instant::now();
    let fix = estimate_pose(&camera, &data.pixels, &data.points, &options, None)
        .with_context(|| format!("no pose from {}", args.input.display()))?;
    let time_us = start.elapsed().as_secs_f64() * 1e6;

    let a = fix.pose.rotation;
    let rows: Vec<[f64; 3]> = (0..3).map(|r| [a[(r, 0)], a[(r, 1)], a[(r, 2)]]).collect();
    let b = fix.pose.centre;
    let out = json!({
        "R": rows,
        "b": [b.x, b.y, b.z],
        "inliers": fix.inliers,
        "iterations": fix.iterations,
        "time_us": time_us,
        "solver": args.solver.name(),
        "rms_px": fix.rms_px,
        "models_scored": fix.models_scored,
    });
    println!("{out}");
    Ok(())
}
