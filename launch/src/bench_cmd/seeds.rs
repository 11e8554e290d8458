//! `lodestar bench seeds`: one route flown at many seeds in lockstep, the
//! spread of its accuracy and consistency over them (docs/accuracy.md,
//! "The first minute at twelve seeds"). A seed draws the camera's attitude
//! noise, the wind and the image noise; the route, the world and the map
//! stay. Each flight's `report.json` gives its fix error, observed RMSE,
//! ANEES and per-axis NEES with the 95% bounds an honest filter keeps over
//! that flight (`lodestar_stats::consistency`); the flights' noise is
//! independent, so their NEES pooled has bounds narrower by the square root
//! of their number. Their ground is not: every seed flies the same world,
//! whose orthophotos' difference is most of the fixes' persistent error (a
//! quarter to a third of a fix's error variance is the same at every seed
//! on the default route; docs/accuracy.md, "What the filter takes"), so the
//! pooled bounds are those of the seeds' noise on this one stretch of
//! ground. Prints the table, writes `seeds.json` and each flight under
//! `OUT/seed-S/`.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use clap::Args;
use serde_json::{json, Value};

use crate::pipeline::run_cmd::{self, RunArgs};

/// `lodestar bench seeds`
#[derive(Args, Clone, Debug)]
pub struct SeedsArgs {
    /// Scenario TOML (the built-in default scenario without it).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// The first seed; the flights take consecutive seeds from it.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// How many flights.
    #[arg(long, default_value_t = 12)]
    pub flights: usize,
    /// Seconds of each flight.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Fly the whole route instead (`--duration` is then ignored).
    #[arg(long)]
    pub whole_route: bool,
    /// Output folder.
    #[arg(long, default_value = "out/bench/seeds")]
    pub out: PathBuf,
}

/// The consistency targets: ANEES within this, each axis's NEES
/// within [`AXIS_TARGET`].
const ANEES_TARGET: (f64, f64) = (0.7, 1.4);
/// Per-axis NEES target.
const AXIS_TARGET: (f64, f64) = (0.5, 2.0);

/// One flight's figures, from its report.
#[derive(Clone, Debug, PartialEq)]
pub struct Flight {
    /// Its seed.
    pub seed: u64,
    /// Fixes.
    pub fixes: u64,
    /// Median fix error, m.
    pub fix_error_median_m: f64,
    /// Position RMSE over the observation areas, m.
    pub observed_rmse_m: f64,
    /// ANEES and its honest 95% bounds.
    pub anees: f64,
    /// `anees`'s bounds.
    pub anees_bounds: (f64, f64),
    /// NEES per axis.
    pub axis_nees: [f64; 3],
    /// NEES samples the ANEES is the mean of.
    pub samples: usize,
    /// Their integrated autocorrelation time, ticks.
    pub correlation_ticks: f64,
}

impl Flight {
    /// The figures of the run whose `report.json` is `report`.
    pub fn from_report(seed: u64, report: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(report)
            .with_context(|| format!("cannot read {}", report.display()))?;
        let json: Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", report.display()))?;
        let a = &json["accuracy"];
        let number = |v: &Value, name: &str| {
            v.as_f64()
                .with_context(|| format!("{}: accuracy.{name} is not a number", report.display()))
        };
        let pair = |name: &str| -> Result<(f64, f64)> {
            Ok((number(&a[name][0], name)?, number(&a[name][1], name)?))
        };
        let axis = |i: usize| number(&a["nees_per_axis"][i], "nees_per_axis");
        Ok(Self {
            seed,
            fixes: a["fixes"].as_u64().unwrap_or(0),
            fix_error_median_m: number(&a["fix_error_median_m"], "fix_error_median_m")?,
            observed_rmse_m: number(&a["position_rmse_observed_m"], "position_rmse_observed_m")?,
            anees: number(&a["anees"], "anees")?,
            anees_bounds: pair("anees_bounds95")?,
            axis_nees: [axis(0)?, axis(1)?, axis(2)?],
            samples: a["nees_samples"]
                .as_u64()
                .with_context(|| format!("{}: no accuracy.nees_samples", report.display()))?
                as usize,
            correlation_ticks: number(&a["nees_correlation_ticks"], "nees_correlation_ticks")?,
        })
    }

    /// ANEES within the target.
    pub fn anees_on_target(&self) -> bool {
        (ANEES_TARGET.0..=ANEES_TARGET.1).contains(&self.anees)
    }

    /// Every axis's NEES within its target.
    pub fn axes_on_target(&self) -> bool {
        self.axis_nees
            .iter()
            .all(|n| (AXIS_TARGET.0..=AXIS_TARGET.1).contains(n))
    }

    /// ANEES within the bounds an honest filter keeps over this flight.
    pub fn within_own_bounds(&self) -> bool {
        (self.anees_bounds.0..=self.anees_bounds.1).contains(&self.anees)
    }
}

/// How many flights met each target.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OnTarget {
    /// ANEES within [`ANEES_TARGET`].
    pub anees: usize,
    /// Every axis within [`AXIS_TARGET`].
    pub axes: usize,
    /// ANEES within the flight's own honest bounds.
    pub own_bounds: usize,
}

impl OnTarget {
    /// The counts over `flights`.
    pub fn of(flights: &[Flight]) -> Self {
        let count = |p: fn(&Flight) -> bool| flights.iter().filter(|f| p(f)).count();
        Self {
            anees: count(Flight::anees_on_target),
            axes: count(Flight::axes_on_target),
            own_bounds: count(Flight::within_own_bounds),
        }
    }
}

/// The flights' NEES pooled: the mean over all their samples, and the 95%
/// bounds of an honest filter's, from the independent samples they hold
/// together (`Σ samples / τ`).
pub fn pooled_anees(flights: &[Flight]) -> (f64, (f64, f64)) {
    let samples: usize = flights.iter().map(|f| f.samples).sum();
    let independent: f64 = flights
        .iter()
        .map(|f| f.samples as f64 / f.correlation_ticks.max(1.0))
        .sum();
    let mean = flights
        .iter()
        .map(|f| f.anees * f.samples as f64)
        .sum::<f64>()
        / samples as f64;
    let tau = samples as f64 / independent;
    (mean, lodestar_stats::nees_mean_bounds95(samples, tau, 3))
}

/// Runs the command.
pub fn run(args: &SeedsArgs) -> Result<()> {
    ensure!(
        args.flights >= 1,
        "--flights {}: at least one",
        args.flights
    );
    ensure!(
        args.duration > 0.0,
        "--duration {}: must be positive",
        args.duration
    );
    let mut flights = Vec::with_capacity(args.flights);
    for seed in args.seed..args.seed + args.flights as u64 {
        let out = args.out.join(format!("seed-{seed}"));
        run_cmd::run(&RunArgs {
            duration: (!args.whole_route).then_some(args.duration),
            ..RunArgs::lockstep(
                args.scenario.clone(),
                seed,
                out.clone(),
                format!("seeds-{seed}"),
            )
        })
        .with_context(|| format!("the flight at seed {seed}"))?;
        flights.push(Flight::from_report(seed, &out.join("report.json"))?);
    }
    let (pooled, pooled_bounds) = pooled_anees(&flights);
    print!("{}", table(&flights, pooled, pooled_bounds));
    let on_target = OnTarget::of(&flights);
    let json = json!({
        "scenario": args.scenario.as_ref().map(|p| p.display().to_string()),
        "duration_s": (!args.whole_route).then_some(args.duration),
        "flights": flights.iter().map(|f| json!({
            "seed": f.seed,
            "fixes": f.fixes,
            "fix_error_median_m": f.fix_error_median_m,
            "position_rmse_observed_m": f.observed_rmse_m,
            "anees": f.anees,
            "anees_bounds95": [f.anees_bounds.0, f.anees_bounds.1],
            "nees_per_axis": f.axis_nees,
            "nees_samples": f.samples,
            "nees_correlation_ticks": f.correlation_ticks,
        })).collect::<Vec<_>>(),
        "anees_on_target": on_target.anees,
        "axes_on_target": on_target.axes,
        "within_own_bounds": on_target.own_bounds,
        "pooled_anees": pooled,
        "pooled_anees_bounds95": [pooled_bounds.0, pooled_bounds.1],
        "mean_position_rmse_observed_m":
            flights.iter().map(|f| f.observed_rmse_m).sum::<f64>() / flights.len() as f64,
    });
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let path = args.out.join("seeds.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}

/// The printed table: a row per flight, then the counts and the pooled ANEES.
fn table(flights: &[Flight], pooled: f64, bounds: (f64, f64)) -> String {
    let mut s =
        String::from("seed   fixes  fix err m  obs RMSE m  ANEES  honest 95%   NEES x / y / z\n");
    for f in flights {
        s += &format!(
            "{:<6} {:>5}  {:>9.2}  {:>10.2}  {:>5.2}  {:.2}-{:.2}  {:.2} / {:.2} / {:.2}{}\n",
            f.seed,
            f.fixes,
            f.fix_error_median_m,
            f.observed_rmse_m,
            f.anees,
            f.anees_bounds.0,
            f.anees_bounds.1,
            f.axis_nees[0],
            f.axis_nees[1],
            f.axis_nees[2],
            if f.within_own_bounds() {
                ""
            } else {
                "  (outside its bounds)"
            }
        );
    }
    let n = flights.len();
    let on_target = OnTarget::of(flights);
    s += &format!(
        "ANEES in [{}, {}]: {} of {n}; every axis in [{}, {}]: {} of {n}; \
         inside its own honest bounds: {} of {n}\n\
         pooled ANEES {pooled:.3} (an honest filter's 95% over these flights: {:.3}-{:.3})\n",
        ANEES_TARGET.0,
        ANEES_TARGET.1,
        on_target.anees,
        AXIS_TARGET.0,
        AXIS_TARGET.1,
        on_target.axes,
        on_target.own_bounds,
        bounds.0,
        bounds.1,
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flight(seed: u64, anees: f64, samples: usize, tau: f64) -> Flight {
        Flight {
            seed,
            fixes: 500,
            fix_error_median_m: 2.5,
            observed_rmse_m: 2.4,
            anees,
            anees_bounds: lodestar_stats::nees_mean_bounds95(samples, tau, 3),
            axis_nees: [anees; 3],
            samples,
            correlation_ticks: tau,
        }
    }

    /// Independent flights pooled: the mean weighted by samples, and bounds
    /// as narrow as one flight's with all their independent samples.
    #[test]
    fn pooled_flights_have_the_bounds_of_their_independent_samples_together() {
        let flights = [flight(1, 0.6, 600, 20.0), flight(2, 0.9, 300, 10.0)];
        let (mean, (lo, hi)) = pooled_anees(&flights);
        assert!((mean - (0.6 * 600.0 + 0.9 * 300.0) / 900.0).abs() < 1e-12);
        // 30 + 30 independent samples: the bounds of one flight of 60.
        let (lo60, hi60) = lodestar_stats::nees_mean_bounds95(60, 1.0, 3);
        assert!((lo - lo60).abs() < 1e-9 && (hi - hi60).abs() < 1e-9);
        let (lo1, hi1) = flights[0].anees_bounds;
        assert!(
            lo > lo1 && hi < hi1,
            "pooled {lo}-{hi}, one flight {lo1}-{hi1}"
        );
    }

    #[test]
    fn the_targets_and_the_own_bounds_are_told_apart() {
        let f = flight(1, 0.69, 600, 18.0);
        assert!(!f.anees_on_target());
        assert!(f.axes_on_target());
        assert!(!f.within_own_bounds(), "{:?}", f.anees_bounds);
        let g = flight(2, 1.0, 600, 18.0);
        assert!(g.anees_on_target() && g.within_own_bounds());
    }
}
