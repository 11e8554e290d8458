//! The on-board camera's render time (issue 4's target: at or under 20 ms per
//! 640x480 frame). Renders the frames the source stage renders on the
//! scenario's route (reference trajectory, the stage's attitude noise), on one
//! thread pinned to core 0, and on the stage's thread count; the peer is the
//! scalar reference march (one ray at a time, every pixel), on the same core
//! and frames, with the fraction of pixels on which the two agree. Writes
//! `render.json`, the table and `render.png` (per-frame times along the route).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use lodestar_flight::camera_pose_from_flight;
use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_plots::{write_png, Panel, Series, Style};
use lodestar_render::{FrameRenderer, RenderError, RenderStats};
use lodestar_world::World;
use serde_json::{json, Value};

use super::pin_thread;
use crate::pipeline::scenario::{resolve, ScenarioFile};

/// `lodestar bench render`
#[derive(Args, Clone, Debug)]
pub struct RenderArgs {
    /// Scenario TOML (the built-in default scenario without it).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Render every N-th frame of the route.
    #[arg(long, default_value_t = 4)]
    pub every: usize,
    /// Output folder.
    #[arg(long, default_value = "out/bench")]
    pub out: PathBuf,
}

/// Every how many frames the reference renders one.
const REFERENCE_EVERY: usize = 8;

/// The target, ms per frame.
const TARGET_MS: f64 = 20.0;

/// How the packet renderer's frames compare with the reference's.
#[derive(Default)]
struct Agreement {
    pixels: usize,
    equal: usize,
    within_one: usize,
    largest: u8,
}

impl Agreement {
    fn add(&mut self, difference: u8) {
        self.pixels += 1;
        self.equal += usize::from(difference == 0);
        self.within_one += usize::from(difference <= 1);
        self.largest = self.largest.max(difference);
    }
}

/// Nearest-rank percentile of `v` (sorted in place).
fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * p).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// Times `renderer` over `poses`: per-frame ms and the summed stats.
fn time_all(
    pixels: usize,
    poses: &[CameraPose],
    render: impl Fn(&CameraPose, &mut [u8]) -> Result<RenderStats, RenderError>,
    mut each: impl FnMut(usize, &[u8]),
) -> Result<(Vec<f64>, RenderStats)> {
    let mut frame = vec![0u8; pixels];
    let mut total = RenderStats::default();
    // One untimed frame warms the caches the way a running stage has them.
    render(&poses[0], &mut frame)?;
    let mut ms = Vec::with_capacity(poses.len());
    for (k, pose) in poses.iter().enumerate() {
        let start = Instant::now();
        let s = render(pose, &mut frame)?;
        ms.push(start.elapsed().as_secs_f64() * 1e3);
        each(k, &frame);
        total.hits += s.hits;
        total.misses += s.misses;
        total.steps += s.steps;
        total.scalar += s.scalar;
    }
    Ok((ms, total))
}

/// Runs the benchmark.
pub fn run(args: &RenderArgs) -> Result<()> {
    let file = match &args.scenario {
        Some(path) => Some((path.as_path(), ScenarioFile::load(path)?)),
        None => None,
    };
    let config = resolve(file)?;
    if config.scenario == "default" {
        crate::world_cmd::ensure_default_world(&config.world)?;
    }
    let world =
        World::load(&config.world).with_context(|| format!("world {}", config.world.display()))?;
    let c = &config.camera;
    let camera = PinholeCamera::new(c.fx, c.fy, c.cx, c.cy);
    let (width, height) = (c.width as usize, c.height as usize);
    let reference = config.reference()?;
    let frame_ticks: Vec<u64> = (0..config.ticks)
        .step_by(config.frame_every.max(1) as usize * args.every.max(1))
        .collect();
    let poses: Vec<CameraPose> = frame_ticks
        .iter()
        .map(|&tick| {
            let p = reference.at_tick(tick as usize, config.dt);
            let mut rng = config.rng("attitude", tick);
            camera_pose_from_flight(&p.position, &p.velocity, c.attitude_sigma, &mut rng)
        })
        .collect();
    let threads = config.render_threads.max(1);
    let one = FrameRenderer::new(&world, camera, width, height);
    let many = FrameRenderer::new(&world, camera, width, height).with_threads(threads);
    // On a thread of its own, pinned to core 0; the threaded renderer's
    // threads may use every core.
    // The reference on every `REFERENCE_EVERY`-th frame (it is slow); the
    // packet renderer's frames kept for the comparison.
    let reference_poses: Vec<CameraPose> = poses.iter().step_by(REFERENCE_EVERY).copied().collect();
    let mut kept = Vec::new();
    let (ms_one, stats, ms_reference, agree) = std::thread::scope(|s| {
        s.spawn(|| -> Result<_> {
            pin_thread(0);
            let (ms_one, stats) = time_all(
                width * height,
                &poses,
                |p, f| one.render(p, f),
                |k, f| {
                    if k % REFERENCE_EVERY == 0 {
                        kept.push(f.to_vec());
                    }
                },
            )?;
            let mut agree = Agreement::default();
            let (ms_reference, _) = time_all(
                width * height,
                &reference_poses,
                |p, f| one.render_reference(p, f),
                |k, f| {
                    for (a, b) in f.iter().zip(&kept[k]) {
                        agree.add(a.abs_diff(*b));
                    }
                },
            )?;
            Ok((ms_one, stats, ms_reference, agree))
        })
        .join()
        .expect("render thread")
    })?;
    let (ms_many, _) = time_all(width * height, &poses, |p, f| many.render(p, f), |_, _| {})?;

    let rays = (poses.len() * width * height) as f64;
    let summary = |ms: &[f64]| -> Value {
        let mut v = ms.to_vec();
        json!({
            "p50_ms": percentile(&mut v, 0.5), "p90_ms": percentile(&mut v, 0.9),
            "p99_ms": percentile(&mut v, 0.99), "max_ms": percentile(&mut v, 1.0),
            "mean_ms": ms.iter().sum::<f64>() / ms.len() as f64,
        })
    };
    let (s_one, s_many, s_reference) =
        (summary(&ms_one), summary(&ms_many), summary(&ms_reference));
    let ratio = s_reference["p50_ms"].as_f64().unwrap_or(f64::NAN)
        / s_one["p50_ms"].as_f64().unwrap_or(f64::NAN);
    println!(
        "render {width}x{height}, {} frames of the {} route: {:.2} height lookups per ray, {:.1}% of rays hit, {:.2}% left to the scalar march",
        poses.len(),
        config.scenario,
        stats.steps as f64 / rays,
        100.0 * stats.hits as f64 / rays,
        100.0 * stats.scalar as f64 / rays
    );
    println!(
        "{:<22} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "threads", "p50 ms", "p90 ms", "p99 ms", "max ms", "target"
    );
    for (name, s) in [
        ("1 (pinned to core 0)".to_string(), &s_one),
        (format!("{threads} (the source's)"), &s_many),
        ("reference, 1".to_string(), &s_reference),
    ] {
        let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:<22} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>8}",
            name,
            f("p50_ms"),
            f("p90_ms"),
            f("p99_ms"),
            f("max_ms"),
            if f("p99_ms") <= TARGET_MS {
                "met"
            } else {
                "missed"
            }
        );
    }
    println!(
        "packets against the scalar reference: {ratio:.1}x faster at p50; pixels equal {:.3}%, within one gray level {:.3}%, largest difference {}",
        100.0 * agree.equal as f64 / agree.pixels as f64,
        100.0 * agree.within_one as f64 / agree.pixels as f64,
        agree.largest
    );
    let out = json!({
        "reference_one_thread": s_reference,
        "reference_frames": reference_poses.len(),
        "speedup_over_reference_p50": ratio,
        "pixels_equal": agree.equal as f64 / agree.pixels as f64,
        "pixels_within_1": agree.within_one as f64 / agree.pixels as f64,
        "largest_difference": agree.largest,
        "scenario": config.scenario,
        "width": width, "height": height, "frames": poses.len(),
        "target_ms": TARGET_MS,
        "one_thread": s_one,
        "threads": threads,
        "many_threads": s_many,
        "lookups_per_ray": stats.steps as f64 / rays,
        "hit_fraction": stats.hits as f64 / rays,
        "scalar_fraction": stats.scalar as f64 / rays,
    });
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let path = args.out.join("render.json");
    std::fs::write(&path, serde_json::to_string_pretty(&out)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let seconds: Vec<f64> = frame_ticks.iter().map(|&t| t as f64 * config.dt).collect();
    let series = |label: String, ms: &[f64], color| Series {
        label,
        points: seconds.iter().copied().zip(ms.iter().copied()).collect(),
        color,
        style: Style::Squares,
    };
    let png = args.out.join("render.png");
    write_png(
        &png,
        &[Panel {
            title: format!("render time per {width}x{height} frame along the route"),
            x_label: "flight time (s)".into(),
            y_label: "ms".into(),
            series: vec![
                series("1 thread".into(), &ms_one, (200, 60, 40)),
                series(format!("{threads} threads"), &ms_many, (40, 90, 200)),
                Series {
                    label: "target".into(),
                    points: vec![
                        (0.0, TARGET_MS),
                        (seconds.last().copied().unwrap_or(1.0), TARGET_MS),
                    ],
                    color: (0, 0, 0),
                    style: Style::Line,
                },
            ],
            bands: Vec::new(),
        }],
        900,
        400,
    )?;
    println!("wrote {} and {}", path.display(), png.display());
    Ok(())
}
