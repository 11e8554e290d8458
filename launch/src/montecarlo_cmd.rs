//! `lodestar montecarlo --runs N --seed S [--dump DIR]`: docs/design.md's contract.
//!
//! Prints one JSON object on stdout (a block per filter: bias with its 95%
//! interval, RMSE over whole flights and inside the observation areas, ANEES
//! with its 95% bounds); a readable table and the plot paths go to stderr.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use lodestar_montecarlo::plots::write_plots;
use lodestar_montecarlo::{run_monte_carlo, MonteCarloOptions, Scenario};

/// Flags of `lodestar montecarlo`.
#[derive(Args)]
pub struct MonteCarloArgs {
    /// Number of flights.
    #[arg(long, default_value_t = 200)]
    runs: usize,
    /// Seed of the flights.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write truth.csv, measurements.csv, estimates.csv and config.json here.
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Where the PNG plots go.
    #[arg(long, default_value = "out/montecarlo")]
    plots: PathBuf,
    /// Do not draw the plots.
    #[arg(long)]
    no_plots: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Override the landmarks seen per frame (default scenario: 8).
    #[arg(long)]
    landmarks: Option<usize>,
    /// Override the standard deviation of the angle tangents' error (default 0.002).
    #[arg(long)]
    tan_sigma: Option<f64>,
    /// Override the landmark position error, m per axis (default 3, 3, 5).
    #[arg(long)]
    landmark_sigma: Option<f64>,
    /// Override the perturbation W, m/s per tick (default 0.1).
    #[arg(long)]
    wind: Option<f64>,
}

/// The default scenario with the command line's overrides.
fn scenario(args: &MonteCarloArgs) -> Result<Scenario> {
    let mut s = Scenario::default();
    if let Some(n) = args.landmarks {
        if n == 0 {
            bail!("--landmarks 0: at least one landmark per frame is needed");
        }
        s.landmarks_per_frame = n;
    }
    let positive = |name: &str, v: f64| -> Result<f64> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            bail!("--{name} {v}: must be a finite, non-negative number")
        }
    };
    if let Some(v) = args.tan_sigma {
        s.noise.tan_phi_sigma = positive("tan-sigma", v)?;
        s.noise.tan_lambda_sigma = s.noise.tan_phi_sigma;
    }
    if let Some(v) = args.landmark_sigma {
        let v = positive("landmark-sigma", v)?;
        s.noise.landmark_sigma = nalgebra::Vector3::new(v, v, v);
    }
    if let Some(v) = args.wind {
        s.perturbation_sigma = positive("wind", v)?;
    }
    Ok(s)
}

/// Runs the command.
pub fn run(args: &MonteCarloArgs) -> Result<()> {
    if args.runs < 2 {
        bail!(
            "--runs {}: at least 2 runs are needed for an interval",
            args.runs
        );
    }
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let options = MonteCarloOptions {
        runs: args.runs,
        seed: args.seed,
        threads,
        scenario: scenario(args)?,
        dump: args.dump.clone(),
    };
    let report = run_monte_carlo(&options).context("writing the Monte Carlo dump")?;
    println!("{}", report.to_json());

    eprintln!(
        "{} runs of {:.0} s in {:.1} s; tracking RMSE {:.2} m; landmarks seen in {:.0}% of ticks",
        report.runs,
        options.scenario.ticks() as f64 * options.scenario.dt,
        report.elapsed_s,
        report.tracking_rmse_m,
        report.observed_fraction * 100.0
    );
    eprintln!(
        "{:<10} {:>28} {:>9} {:>9} {:>7} {:>15}",
        "filter", "bias x,y,z m (95% CI holds 0?)", "rmse m", "obs m", "anees", "bounds"
    );
    for (name, s) in &report.filters {
        let holds: Vec<&str> = s
            .bias_ci95_m
            .iter()
            .map(|(lo, hi)| if *lo <= 0.0 && *hi >= 0.0 { "y" } else { "N" })
            .collect();
        eprintln!(
            "{:<10} {:>7.3},{:>7.3},{:>7.3} ({}) {:>9.2} {:>9.2} {:>7.3} [{:.3},{:.3}]",
            name,
            s.bias_m.x,
            s.bias_m.y,
            s.bias_m.z,
            holds.join(""),
            s.rmse_m,
            s.rmse_observed_m,
            s.anees,
            s.anees_bounds95.0,
            s.anees_bounds95.1
        );
    }
    if !args.no_plots {
        let paths = write_plots(&report, &args.plots)?;
        for p in paths {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(())
}
