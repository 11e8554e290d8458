//! `lodestar demo`: pose fixes along a synthetic flight, against ground truth.
//!
//! Until the multi-process pipeline exists this is the most complete thing
//! lodestar runs: a UAV flies a straight 50 m/s pass at 1000 m over 300 m of
//! relief; every 0.1 s frame has 500 matches of which half are wrong; each
//! frame is solved by both P3P solvers, without and with the section 5 gate
//! (the prediction drawn with the covariance it claims, as an honest filter
//! would give it). It prints success rate, errors, iterations and time.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use lodestar_geometry::{estimate_pose, P3pSolver, PoseOptions};
use lodestar_synthetic::{generate_scene_at, noisy_prior, random_scene_pose, rng_for, SceneSpec};
use nalgebra::Vector3;
use serde_json::json;

/// Flags of `lodestar demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Frames of the pass (0.1 s apart).
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Seed of the scene generator.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Standard deviation of the predicted position, m per axis.
    #[arg(long, default_value_t = 15.0)]
    prior_sigma: f64,
    /// Write the summary as JSON to this file.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

#[derive(Default)]
struct Tally {
    fixes: usize,
    errors_m: Vec<f64>,
    rotation_deg: Vec<f64>,
    iterations: Vec<f64>,
    times_us: Vec<f64>,
}

fn percentile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let spec = SceneSpec::default();
    let mut rng = rng_for(&format!("demo-{}", args.seed));
    let variants = [
        (P3pSolver::Fast, false),
        (P3pSolver::Fast, true),
        (P3pSolver::Paper, false),
        (P3pSolver::Paper, true),
    ];
    let mut tallies: Vec<Tally> = variants.iter().map(|_| Tally::default()).collect();
    let velocity = Vector3::new(50.0, 10.0, 0.0);
    println!(
        "lodestar demo: {} frames, {} matches per frame, {:.0}% wrong, {} px noise, {} m over {} m relief",
        args.frames,
        spec.correspondences,
        spec.outlier_ratio * 100.0,
        spec.pixel_noise,
        spec.altitude,
        spec.relief
    );
    for frame in 0..args.frames {
        let position = velocity * (frame as f64 * 0.1);
        let truth = random_scene_pose(&spec, position.x, position.y, &mut rng);
        let scene = generate_scene_at(&spec, &truth, &mut rng);
        let prior = noisy_prior(
            &truth,
            args.prior_sigma,
            0.5f64.to_radians(),
            3.0,
            spec.pixel_noise,
            &mut rng,
        );
        for ((solver, gated), tally) in variants.iter().zip(tallies.iter_mut()) {
            let mut options = PoseOptions {
                solver: *solver,
                ..Default::default()
            };
            options.ransac.seed = frame as u64;
            let start = Instant::now();
            let fix = estimate_pose(
                &scene.camera,
                &scene.pixels,
                &scene.points,
                &options,
                gated.then_some(&prior),
            );
            let elapsed = start.elapsed().as_secs_f64() * 1e6;
            if let Ok(fix) = fix {
                tally.fixes += 1;
                tally.errors_m.push(fix.pose.centre_distance_to(&truth));
                tally
                    .rotation_deg
                    .push(fix.pose.rotation_angle_to(&truth).to_degrees());
                tally.iterations.push(fix.iterations as f64);
                tally.times_us.push(elapsed);
            }
        }
    }
    println!(
        "{:<8} {:<5} {:>7} {:>10} {:>10} {:>10} {:>8} {:>10}",
        "solver", "gate", "fixes", "err p50 m", "err p95 m", "rot p95 °", "iter", "time p50"
    );
    let mut rows = Vec::new();
    for ((solver, gated), t) in variants.iter().zip(&tallies) {
        let mean_iter = t.iterations.iter().sum::<f64>() / t.iterations.len().max(1) as f64;
        println!(
            "{:<8} {:<5} {:>6.1}% {:>10.2} {:>10.2} {:>10.3} {:>8.1} {:>8.0}µs",
            solver.name(),
            if *gated { "on" } else { "off" },
            100.0 * t.fixes as f64 / args.frames as f64,
            percentile(&t.errors_m, 0.5),
            percentile(&t.errors_m, 0.95),
            percentile(&t.rotation_deg, 0.95),
            mean_iter,
            percentile(&t.times_us, 0.5),
        );
        rows.push(json!({
            "solver": solver.name(), "gate": gated,
            "fix_rate": t.fixes as f64 / args.frames as f64,
            "position_error_p50_m": percentile(&t.errors_m, 0.5),
            "position_error_p95_m": percentile(&t.errors_m, 0.95),
            "rotation_error_p95_deg": percentile(&t.rotation_deg, 0.95),
            "mean_iterations": mean_iter,
            "time_p50_us": percentile(&t.times_us, 0.5),
        }));
    }
    if let Some(path) = &args.json {
        std::fs::write(
            path,
            serde_json::to_string_pretty(&json!({"frames": args.frames, "variants": rows}))?,
        )?;
    }
    Ok(())
}
