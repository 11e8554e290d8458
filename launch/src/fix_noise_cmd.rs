//! `lodestar fix-noise`: measures the camera fixes' error model against
//! truth (README, "The noise model"). Flies a scenario's route in reverse,
//! in lockstep, a few times (or reads finished runs' `trace.csv`), fits
//! each axis's white and persistent part of the error of the position each
//! frame's bearings give on their own (the trace's `frame_*` columns: what
//! the filter takes; `lodestar_filter::fit_fix_errors`), and of the fix
//! centres' error against their own covariance (`fix_*`: what the ransac
//! stage checks against the prediction) the `check_scale`, and prints the
//! `[fix_noise]` table a scenario takes, also written to
//! `OUT/fix_noise.toml` and, with the measured statistics,
//! `OUT/fix_noise.json`.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use lodestar_filter::{fit_fix_errors, FixErrorFit, FixSample};
use nalgebra::Vector3;

use crate::pipeline::run_cmd::{self, RunArgs};

/// `lodestar fix-noise`.
#[derive(Args, Debug)]
pub struct FixNoiseArgs {
    /// Scenario to fly (TOML); the default scenario without one. Its route
    /// is flown in reverse, so the model is not measured on the flight it
    /// will be used on.
    #[arg(long, conflicts_with = "trace")]
    pub scenario: Option<PathBuf>,
    /// Fly the scenario's route as it is, not reversed.
    #[arg(long, conflicts_with = "trace")]
    pub same_route: bool,
    /// Fit finished runs' traces instead of flying, together (repeatable;
    /// each one's `report.json` beside it gives the tick).
    #[arg(long)]
    pub trace: Vec<PathBuf>,
    /// Seed of the first calibration flight (the others take the next ones).
    #[arg(long, default_value_t = 7, conflicts_with = "trace")]
    pub seed: u64,
    /// Calibration flights, their fixes fitted together.
    #[arg(long, default_value_t = 3, conflicts_with = "trace")]
    pub flights: usize,
    /// Fly only this many seconds of the route.
    #[arg(long, conflicts_with = "trace")]
    pub duration: Option<f64>,
    /// Output folder (each flight's report and trace in `flight-K/`, and the model).
    #[arg(long, default_value = "out/fix-noise")]
    pub out: PathBuf,
}

/// Runs the command.
pub fn run(args: &FixNoiseArgs) -> Result<()> {
    ensure!(
        args.flights >= 1,
        "--flights {}: at least one",
        args.flights
    );
    let traces: Vec<PathBuf> = match args.trace.is_empty() {
        false => args.trace.clone(),
        true => (0..args.flights)
            .map(|k| {
                let out = args.out.join(format!("flight-{k}"));
                fly(args, args.seed + k as u64, &out)?;
                Ok(out.join("trace.csv"))
            })
            .collect::<Result<_>>()?,
    };
    // The flights' fixes in one series, each flight's ticks past the last
    // one's by more than the longest lag: no pair spans two flights.
    let (mut bearings, mut centres, mut dt, mut offset) = (Vec::new(), Vec::new(), None, 0);
    for trace in &traces {
        let tick = tick_of(&trace.with_file_name("report.json"))?;
        if dt.is_some_and(|dt| dt != tick) {
            bail!(
                "{}: tick {tick} s, the other flights' {dt:?}",
                trace.display()
            );
        }
        dt = Some(tick);
        let (by_bearings, by_centre) = (
            read_fixes(trace, FixPosition::Bearings)?,
            read_fixes(trace, FixPosition::Centre)?,
        );
        let last = by_centre.iter().map(|s| s.tick).max().unwrap_or(0);
        let shifted = |s: FixSample| FixSample {
            tick: s.tick + offset,
            ..s
        };
        bearings.extend(by_bearings.into_iter().map(shifted));
        centres.extend(by_centre.into_iter().map(shifted));
        offset += last + 1 + lodestar_filter::shift::MAX_LAG as u64;
    }
    let dt = dt.expect("at least one flight");
    let fit_of = |samples: &[FixSample], what: &str| {
        fit_fix_errors(samples, dt).with_context(|| {
            format!(
                "{} fixes with {what} in {}: too few to fit (at least 20)",
                samples.len(),
                traces
                    .iter()
                    .map(|t| t.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
    };
    let fit = fit_of(&bearings, "a position from their bearings")?;
    let check = fit_of(&centres, "a centre covariance")?.c2.map(f64::sqrt);
    let table = fix_noise_toml(&fit, &check);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    std::fs::write(args.out.join("fix_noise.toml"), &table)?;
    std::fs::write(
        args.out.join("fix_noise.json"),
        serde_json::to_string_pretty(&fit_json(&fit, &check, &traces))?,
    )?;
    eprintln!(
        "{} fixes in {} flights; per axis x / y / z: c2 {:.2} / {:.2} / {:.2}, \
         rho(1) {:.2} / {:.2} / {:.2}, tau {:.1} / {:.1} / {:.1} fixes",
        fit.fixes,
        traces.len(),
        fit.c2.x,
        fit.c2.y,
        fit.c2.z,
        fit.rho1.x,
        fit.rho1.y,
        fit.rho1.z,
        fit.tau_ticks.x,
        fit.tau_ticks.y,
        fit.tau_ticks.z
    );
    print!("{table}");
    Ok(())
}

/// One calibration flight: `lodestar run --mode lockstep --reverse-route` into `out`.
fn fly(args: &FixNoiseArgs, seed: u64, out: &Path) -> Result<()> {
    run_cmd::run(&RunArgs {
        duration: args.duration,
        reverse_route: !args.same_route,
        ..RunArgs::lockstep(
            args.scenario.clone(),
            seed,
            out.to_path_buf(),
            "fix-noise".into(),
        )
    })
}

/// The run's tick, s, from its report.
fn tick_of(report: &Path) -> Result<f64> {
    let text = std::fs::read_to_string(report)
        .with_context(|| format!("cannot read {} (the run's report)", report.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", report.display()))?;
    let dt = json["tick_s"]
        .as_f64()
        .with_context(|| format!("{}: no number tick_s", report.display()))?;
    ensure!(
        dt > 0.0,
        "{}: tick_s = {dt} is not positive",
        report.display()
    );
    Ok(dt)
}

/// Which position of each fix the trace's columns give.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum FixPosition {
    /// The position the fix's bearings give on their own (`frame_*`):
    /// what the filter takes, which the model is measured on.
    Bearings,
    /// The fix's centre from all its inliers (`fix_*`): what the ransac
    /// stage checks against the prediction.
    Centre,
}

impl FixPosition {
    fn column(self) -> &'static str {
        match self {
            FixPosition::Bearings => "frame",
            FixPosition::Centre => "fix",
        }
    }
}

/// Every fix of the trace with a covariance: the error against the truth
/// of its `position`, and that position's own sigma.
fn read_fixes(trace: &Path, position: FixPosition) -> Result<Vec<FixSample>> {
    let text = std::fs::read_to_string(trace)
        .with_context(|| format!("cannot read trace {}", trace.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .with_context(|| format!("trace {} is empty", trace.display()))?
        .split(',')
        .collect();
    let column = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("trace {}: no column {name}", trace.display()))
    };
    let tick = column("tick")?;
    let status = column("fix_status")?;
    let truth = [column("x")?, column("y")?, column("z")?];
    let axes = |prefix: &str| -> Result<[usize; 3]> {
        Ok([
            column(&format!("{prefix}x"))?,
            column(&format!("{prefix}y"))?,
            column(&format!("{prefix}z"))?,
        ])
    };
    let fix = axes(&format!("{}_", position.column()))?;
    let sigma = axes(&format!("{}_s", position.column()))?;
    let mut samples = Vec::new();
    for (n, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        let row = n + 2;
        if cells.len() != header.len() {
            bail!(
                "trace {} line {row}: {} cells, the header has {}",
                trace.display(),
                cells.len(),
                header.len()
            );
        }
        if cells[status] != "0" || cells[fix[0]].is_empty() {
            continue; // no fix this tick
        }
        let number = |i: usize| -> Result<f64> {
            cells[i].parse().with_context(|| {
                format!(
                    "trace {} line {row}: {} = '{}' is not a number",
                    trace.display(),
                    header[i],
                    cells[i]
                )
            })
        };
        let v = |c: [usize; 3]| -> Result<Vector3<f64>> {
            Ok(Vector3::new(number(c[0])?, number(c[1])?, number(c[2])?))
        };
        let s = v(sigma)?;
        if s.iter().any(|v| *v <= 0.0) {
            continue; // a fix without a covariance
        }
        samples.push(FixSample {
            tick: cells[tick].parse().with_context(|| {
                format!(
                    "trace {} line {row}: tick '{}'",
                    trace.display(),
                    cells[tick]
                )
            })?,
            error: v(fix)? - v(truth)?,
            sigma: s,
        });
    }
    Ok(samples)
}

/// The `[fix_noise]` table of a scenario file.
fn fix_noise_toml(fit: &FixErrorFit, check: &Vector3<f64>) -> String {
    let p = &fit.persistent;
    let u = &fit.common_scale;
    format!(
        "[fix_noise]\nwhite_scale = {:.3}\ncommon_scale = [{:.3}, {:.3}, {:.3}]\n\
         persistent_scale = [{:.3}, {:.3}, {:.3}]\n\
         time_constant_s = [{:.2}, {:.2}, {:.2}]\n\
         check_scale = [{:.3}, {:.3}, {:.3}]\n",
        fit.white_scale,
        u.x,
        u.y,
        u.z,
        p.scale.x,
        p.scale.y,
        p.scale.z,
        p.time_constant_s.x,
        p.time_constant_s.y,
        p.time_constant_s.z,
        check.x,
        check.y,
        check.z
    )
}

fn fit_json(fit: &FixErrorFit, check: &Vector3<f64>, traces: &[PathBuf]) -> serde_json::Value {
    let v = |v: &Vector3<f64>| [v.x, v.y, v.z];
    serde_json::json!({
        "traces": traces.iter().map(|t| t.display().to_string()).collect::<Vec<_>>(),
        "fixes": fit.fixes,
        "c2": v(&fit.c2),
        "rho1": v(&fit.rho1),
        "tau_ticks": v(&fit.tau_ticks),
        "white": v(&fit.white),
        "fix_noise": {
            "white_scale": fit.white_scale,
            "common_scale": v(&fit.common_scale),
            "persistent_scale": v(&fit.persistent.scale),
            "time_constant_s": v(&fit.persistent.time_constant_s),
            "check_scale": v(check),
        },
    })
}
