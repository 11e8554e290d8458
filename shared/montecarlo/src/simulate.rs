//! The Monte Carlo loop: runs in parallel, statistics merged in run order.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use lodestar_control::TrackingController;
use lodestar_filter::ekf::Ekf;
use lodestar_filter::ukf::Ukf;
use lodestar_filter::{Bearing, BearingFilter, ElevationForm, Estimate, Pkf};
use lodestar_flight::{ReferencePoint, State, TrueUav};
use nalgebra::{Matrix6, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde_json::json;

use crate::scenario::Scenario;
use crate::statistics::{anees_bounds95, mean_with_ci95};

/// The filters compared, in report order; the first one drives the controller.
pub const FILTER_NAMES: [&str; 4] = ["pkf", "pkf_range", "ekf", "ukf"];
const NF: usize = FILTER_NAMES.len();

/// What to run and where to write.
#[derive(Clone, Debug)]
pub struct MonteCarloOptions {
    /// Number of flights.
    pub runs: usize,
    /// Seed; run `r` uses a generator derived from it and `r`.
    pub seed: u64,
    /// Worker threads.
    pub threads: usize,
    /// The scenario.
    pub scenario: Scenario,
    /// Write `truth.csv`, `measurements.csv`, `estimates.csv`, `config.json` here.
    pub dump: Option<PathBuf>,
}

/// The statistics of one filter over all runs (docs/design.md's contract).
#[derive(Clone, Debug)]
pub struct FilterStats {
    /// Mean position error at the ends of the observation periods, m.
    pub bias_m: Vector3<f64>,
    /// Its 95% interval per axis, m.
    pub bias_ci95_m: [(f64, f64); 3],
    /// RMS of the position error over whole flights, m.
    pub rmse_m: f64,
    /// RMS of the position error inside the observation areas, m.
    pub rmse_observed_m: f64,
    /// Average normalised estimation error squared of the position (expected 1).
    pub anees: f64,
    /// 95% bounds of the per-tick ANEES for this many runs.
    pub anees_bounds95: (f64, f64),
    /// Fraction of ticks whose ANEES lies inside the bounds (expected about 0.95).
    pub anees_in_bounds_fraction: f64,
    /// Mean over runs of `sqrt(Pxx + Pyy + Pzz)` per tick (the paper's fig. 10).
    pub sigma_profile: Vec<f64>,
    /// Mean over runs of the position error norm per tick.
    pub error_profile: Vec<f64>,
}

/// One run kept whole, for the plots.
#[derive(Clone, Debug, Default)]
pub struct RunTrace {
    /// Time of each tick, s.
    pub t: Vec<f64>,
    /// Reference position per tick.
    pub reference: Vec<Vector3<f64>>,
    /// True position per tick.
    pub truth: Vec<Vector3<f64>>,
    /// Estimates per filter per tick.
    pub estimates: Vec<Vec<Estimate>>,
    /// Whether a frame with landmarks was taken at each tick.
    pub observed: Vec<bool>,
}

/// Everything a Monte Carlo call produced.
#[derive(Clone, Debug)]
pub struct MonteCarloReport {
    /// Flights.
    pub runs: usize,
    /// Seed.
    pub seed: u64,
    /// Per filter, in [`FILTER_NAMES`] order.
    pub filters: Vec<(&'static str, FilterStats)>,
    /// RMS of the true position against the reference (PKF-driven control), m.
    pub tracking_rmse_m: f64,
    /// Fraction of ticks, over all runs, with a frame of landmarks.
    pub observed_fraction: f64,
    /// Whether the reference is over an observation area at each tick.
    pub reference_observed: Vec<bool>,
    /// Run 0, whole.
    pub trace: RunTrace,
    /// Wall time, s.
    pub elapsed_s: f64,
}

impl MonteCarloReport {
    /// The contract's JSON object, with a few extra fields.
    pub fn to_json(&self) -> serde_json::Value {
        let filters: serde_json::Map<String, serde_json::Value> = self
            .filters
            .iter()
            .map(|(name, s)| {
                (
                    name.to_string(),
                    json!({
                        "bias_m": [s.bias_m.x, s.bias_m.y, s.bias_m.z],
                        "bias_ci95_m": s.bias_ci95_m.iter().map(|(lo, hi)| [*lo, *hi]).collect::<Vec<_>>(),
                        "rmse_m": s.rmse_m,
                        "rmse_observed_m": s.rmse_observed_m,
                        "anees": s.anees,
                        "anees_bounds95": [s.anees_bounds95.0, s.anees_bounds95.1],
                        "anees_in_bounds_fraction": s.anees_in_bounds_fraction,
                    }),
                )
            })
            .collect();
        json!({
            "runs": self.runs,
            "seed": self.seed,
            "filters": filters,
            "tracking_rmse_m": self.tracking_rmse_m,
            "observed_fraction": self.observed_fraction,
            "elapsed_s": self.elapsed_s,
        })
    }
}

/// Per-run sums, merged across runs.
struct RunOutput {
    run: usize,
    sq_err: [f64; NF],
    sq_err_observed: [f64; NF],
    ticks: usize,
    observed_ticks: usize,
    nees: [Vec<f64>; NF],
    sigma: [Vec<f64>; NF],
    error_norm: [Vec<f64>; NF],
    period_end_mean: [Option<Vector3<f64>>; NF],
    tracking_sq: f64,
    dump: Option<[String; 3]>,
    trace: Option<RunTrace>,
}

enum AnyFilter {
    Pkf(Pkf),
    Ekf(Ekf),
    Ukf(Ukf),
}

impl AnyFilter {
    fn get(&self) -> &dyn BearingFilter {
        match self {
            AnyFilter::Pkf(f) => f,
            AnyFilter::Ekf(f) => f,
            AnyFilter::Ukf(f) => f,
        }
    }
}

fn filters(s: &Scenario) -> [AnyFilter; NF] {
    let (model, noise) = (s.model(), s.noise);
    [
        AnyFilter::Pkf(Pkf {
            model,
            noise,
            elevation: ElevationForm::Paper,
        }),
        AnyFilter::Pkf(Pkf {
            model,
            noise,
            elevation: ElevationForm::Range,
        }),
        AnyFilter::Ekf(Ekf { model, noise }),
        AnyFilter::Ukf(Ukf { model, noise }),
    ]
}

fn normal(rng: &mut impl Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// The bearings of one frame seen from `truth` (eq. 3): landmarks on the
/// terrain inside the nadir footprint, map positions off by the landmark
/// error, tangents of the angles off by their own error.
pub fn draw_bearings(s: &Scenario, truth: &Vector3<f64>, rng: &mut impl Rng) -> Vec<Bearing> {
    let ground = lodestar_synthetic::terrain_height(truth.x, truth.y, s.relief);
    let radius = (truth.z - ground).max(10.0) * s.half_fov_deg.to_radians().tan();
    (0..s.landmarks_per_frame)
        .map(|_| {
            let r = radius * rng.random::<f64>().sqrt();
            let theta = rng.random_range(0.0..std::f64::consts::TAU);
            let (x, y) = (truth.x + r * theta.cos(), truth.y + r * theta.sin());
            let landmark_true =
                Vector3::new(x, y, lodestar_synthetic::terrain_height(x, y, s.relief));
            let error = Vector3::new(normal(rng), normal(rng), normal(rng))
                .component_mul(&s.noise.landmark_sigma);
            let d = landmark_true - truth;
            let rho = d.x.hypot(d.y);
            let e_phi = normal(rng) * s.noise.tan_phi_sigma;
            let e_lambda = normal(rng) * s.noise.tan_lambda_sigma;
            Bearing {
                landmark: landmark_true - error,
                phi: (d.y - e_phi * d.x).atan2(d.x),
                lambda: (d.z - e_lambda * rho).atan2(rho),
                tan_sigma: None,
            }
        })
        .collect()
}

fn initial_estimate(s: &Scenario, truth: &State, rng: &mut impl Rng) -> Estimate {
    let mut x = *truth;
    for i in 0..6 {
        x[i] += normal(rng) * s.initial_sigma[i];
    }
    Estimate {
        x,
        p: Matrix6::from_diagonal(&s.initial_sigma.component_mul(&s.initial_sigma)),
    }
}

fn run_seed(seed: u64, run: usize) -> u64 {
    seed ^ (run as u64)
        .wrapping_add(1)
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

fn simulate_run(
    s: &Scenario,
    reference: &[ReferencePoint],
    run: usize,
    seed: u64,
    dump: bool,
    keep_trace: bool,
) -> RunOutput {
    let mut rng = StdRng::seed_from_u64(run_seed(seed, run));
    let ticks = reference.len() - 1;
    let filters = filters(s);
    let controller = TrackingController {
        dt: s.dt,
        limits: s.limits,
    };
    let mut start = State::zeros();
    start
        .fixed_rows_mut::<3>(0)
        .copy_from(&reference[0].position);
    start
        .fixed_rows_mut::<3>(3)
        .copy_from(&reference[0].velocity);
    let mut uav = TrueUav::new(start, s.model(), s.limits);
    let init = initial_estimate(s, &uav.state, &mut rng);
    let mut est = [init; NF];

    let mut out = RunOutput {
        run,
        sq_err: [0.0; NF],
        sq_err_observed: [0.0; NF],
        ticks,
        observed_ticks: 0,
        nees: std::array::from_fn(|_| Vec::with_capacity(ticks)),
        sigma: std::array::from_fn(|_| Vec::with_capacity(ticks)),
        error_norm: std::array::from_fn(|_| Vec::with_capacity(ticks)),
        period_end_mean: [None; NF],
        tracking_sq: 0.0,
        dump: None,
        trace: keep_trace.then(|| RunTrace {
            estimates: vec![Vec::new(); NF],
            ..Default::default()
        }),
    };
    let mut texts = [String::new(), String::new(), String::new()];
    let mut errors: [Vec<Vector3<f64>>; NF] = std::array::from_fn(|_| Vec::with_capacity(ticks));
    let mut observed = Vec::with_capacity(ticks);

    for (k, r) in reference.iter().enumerate().take(ticks) {
        let t = k as f64 * s.dt;
        let truth_state = uav.state;
        let truth = uav.position();
        let seen = k % s.frame_every == 0 && s.areas.iter().any(|a| a.contains(&truth));
        let bearings = if seen {
            draw_bearings(s, &truth, &mut rng)
        } else {
            Vec::new()
        };
        observed.push(seen);
        for (e, f) in est.iter_mut().zip(&filters) {
            if !bearings.is_empty() {
                *e = f.get().correct(e, &bearings).estimate;
            }
        }
        for (i, e) in est.iter().enumerate() {
            let err = e.position() - truth;
            errors[i].push(err);
            out.sq_err[i] += err.norm_squared();
            if seen {
                out.sq_err_observed[i] += err.norm_squared();
            }
            let nees = e
                .position_covariance()
                .try_inverse()
                .map_or(f64::INFINITY, |inv| (err.transpose() * inv * err)[(0, 0)]);
            out.nees[i].push(nees);
            out.sigma[i].push(e.position_sigma());
            out.error_norm[i].push(err.norm());
        }
        out.observed_ticks += usize::from(seen);
        out.tracking_sq += (truth - r.position).norm_squared();

        let command = controller.command(r, &est[0].position(), &est[0].velocity());
        let applied = uav.fly(&command, &mut rng);

        if dump {
            let v = truth_state.fixed_rows::<3>(3);
            let _ = writeln!(
                texts[0],
                "{run},{t:.3},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.6},{:.6},{:.6}",
                truth.x, truth.y, truth.z, v.x, v.y, v.z, applied.x, applied.y, applied.z
            );
            for b in &bearings {
                let _ = writeln!(
                    texts[1],
                    "{run},{t:.3},{:.4},{:.4},{:.4},{:.9},{:.9}",
                    b.landmark.x, b.landmark.y, b.landmark.z, b.phi, b.lambda
                );
            }
            for (name, e) in FILTER_NAMES.iter().zip(&est) {
                let _ = writeln!(
                    texts[2],
                    "{run},{t:.3},{name},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}",
                    e.x[0],
                    e.x[1],
                    e.x[2],
                    e.x[3],
                    e.x[4],
                    e.x[5],
                    e.p[(0, 0)],
                    e.p[(1, 1)],
                    e.p[(2, 2)]
                );
            }
        }
        if let Some(trace) = out.trace.as_mut() {
            trace.t.push(t);
            trace.reference.push(r.position);
            trace.truth.push(truth);
            trace.observed.push(seen);
            for (i, e) in est.iter().enumerate() {
                trace.estimates[i].push(*e);
            }
        }
        for (e, f) in est.iter_mut().zip(&filters) {
            *e = f.get().predict(e, &applied);
        }
    }

    // Bias samples: the error at the end of each observation period. The
    // period's end is fixed by the reference (1 s before it leaves the area),
    // not by the true path: the true path's exit depends on the estimate
    // through the controller, and sampling there would select on the error.
    let period_ends: Vec<usize> = period_end_ticks(s, reference)
        .into_iter()
        .filter(|&k| k < ticks && observed[k])
        .collect();
    if !period_ends.is_empty() {
        for (mean, errs) in out.period_end_mean.iter_mut().zip(&errors) {
            let sum = period_ends
                .iter()
                .fold(Vector3::zeros(), |a, &k| a + errs[k]);
            *mean = Some(sum / period_ends.len() as f64);
        }
    }
    if dump {
        out.dump = Some(texts);
    }
    out
}

/// Ticks that end the observation periods: 1 s before the reference leaves an area.
pub fn period_end_ticks(s: &Scenario, reference: &[ReferencePoint]) -> Vec<usize> {
    let inside: Vec<bool> = reference
        .iter()
        .map(|r| s.areas.iter().any(|a| a.contains(&r.position)))
        .collect();
    let margin = (1.0 / s.dt).round() as usize;
    (0..inside.len().saturating_sub(1))
        .filter(|&k| inside[k] && !inside[k + 1] && k >= margin)
        .map(|k| k - margin)
        .collect()
}

/// Runs the Monte Carlo and, with `dump`, writes its files.
pub fn run_monte_carlo(options: &MonteCarloOptions) -> std::io::Result<MonteCarloReport> {
    let started = std::time::Instant::now();
    let s = &options.scenario;
    let reference_traj = s.reference();
    let ticks = s.ticks();
    let reference: Vec<ReferencePoint> = (0..=ticks)
        .map(|k| reference_traj.at_tick(k, s.dt))
        .collect();
    let runs = options.runs;
    let dump = options.dump.is_some();

    let mut writers = match &options.dump {
        Some(dir) => {
            std::fs::create_dir_all(dir)?;
            std::fs::write(
                dir.join("config.json"),
                serde_json::to_string_pretty(&s.to_json())?,
            )?;
            let open =
                |name: &str, header: &str| -> std::io::Result<std::io::BufWriter<std::fs::File>> {
                    let mut w = std::io::BufWriter::new(std::fs::File::create(dir.join(name))?);
                    std::io::Write::write_all(&mut w, header.as_bytes())?;
                    Ok(w)
                };
            Some([
                open("truth.csv", "run,t,x,y,z,vx,vy,vz,ax,ay,az\n")?,
                open("measurements.csv", "run,t,lx,ly,lz,phi,lambda\n")?,
                open("estimates.csv", "run,t,filter,x,y,z,vx,vy,vz,pxx,pyy,pzz\n")?,
            ])
        }
        None => None,
    };

    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::sync_channel::<RunOutput>(8);
    let mut sq_err = [0.0; NF];
    let mut sq_err_observed = [0.0; NF];
    let (mut all_ticks, mut all_observed, mut tracking_sq) = (0usize, 0usize, 0.0);
    let mut nees_sum = vec![vec![0.0; ticks]; NF];
    let mut sigma_sum = vec![vec![0.0; ticks]; NF];
    let mut error_sum = vec![vec![0.0; ticks]; NF];
    let mut bias_samples: Vec<Vec<Vector3<f64>>> = vec![Vec::new(); NF];
    let mut trace = RunTrace::default();

    std::thread::scope(|scope| -> std::io::Result<()> {
        for _ in 0..options.threads.max(1) {
            let tx = tx.clone();
            let next = &next;
            let reference = &reference;
            scope.spawn(move || loop {
                let run = next.fetch_add(1, Ordering::Relaxed);
                if run >= runs {
                    break;
                }
                let out = simulate_run(s, reference, run, options.seed, dump, run == 0);
                if tx.send(out).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        // Merge in run order so dumps are ordered and sums are deterministic.
        let mut pending = BTreeMap::new();
        let mut expected = 0;
        for out in rx {
            pending.insert(out.run, out);
            while let Some(out) = pending.remove(&expected) {
                expected += 1;
                for i in 0..NF {
                    sq_err[i] += out.sq_err[i];
                    sq_err_observed[i] += out.sq_err_observed[i];
                    for k in 0..ticks {
                        nees_sum[i][k] += out.nees[i][k];
                        sigma_sum[i][k] += out.sigma[i][k];
                        error_sum[i][k] += out.error_norm[i][k];
                    }
                    if let Some(b) = out.period_end_mean[i] {
                        bias_samples[i].push(b);
                    }
                }
                all_ticks += out.ticks;
                all_observed += out.observed_ticks;
                tracking_sq += out.tracking_sq;
                if let (Some(w), Some(texts)) = (writers.as_mut(), out.dump.as_ref()) {
                    for (w, text) in w.iter_mut().zip(texts) {
                        std::io::Write::write_all(w, text.as_bytes())?;
                    }
                }
                if let Some(t) = out.trace {
                    trace = t;
                }
            }
        }
        Ok(())
    })?;
    if let Some(w) = writers.as_mut() {
        for w in w.iter_mut() {
            std::io::Write::flush(w)?;
        }
    }

    let bounds = anees_bounds95(runs, 3);
    let filters = FILTER_NAMES
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let (bias, ci) = mean_with_ci95(&bias_samples[i]);
            let per_tick: Vec<f64> = nees_sum[i]
                .iter()
                .map(|s| s / (3.0 * runs as f64))
                .collect();
            let anees = per_tick.iter().sum::<f64>() / ticks as f64;
            let inside = per_tick
                .iter()
                .filter(|&&a| a >= bounds.0 && a <= bounds.1)
                .count();
            (
                *name,
                FilterStats {
                    bias_m: bias,
                    bias_ci95_m: ci,
                    rmse_m: (sq_err[i] / all_ticks as f64).sqrt(),
                    rmse_observed_m: (sq_err_observed[i] / all_observed.max(1) as f64).sqrt(),
                    anees,
                    anees_bounds95: bounds,
                    anees_in_bounds_fraction: inside as f64 / ticks as f64,
                    sigma_profile: sigma_sum[i].iter().map(|s| s / runs as f64).collect(),
                    error_profile: error_sum[i].iter().map(|s| s / runs as f64).collect(),
                },
            )
        })
        .collect();
    let reference_observed = reference[..ticks]
        .iter()
        .map(|r| s.areas.iter().any(|a| a.contains(&r.position)))
        .collect();
    Ok(MonteCarloReport {
        runs,
        seed: options.seed,
        filters,
        tracking_rmse_m: (tracking_sq / all_ticks as f64).sqrt(),
        observed_fraction: all_observed as f64 / all_ticks as f64,
        reference_observed,
        trace,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}
