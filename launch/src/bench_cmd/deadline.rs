//! The two-core deadline study: the whole pipeline in realtime, pinned to
//! cores 0 and 1, at 10, 20, 30, 40 and 50 Hz; then on one core; then at 10
//! Hz with a CPU hog on core 1. Per case: deadline misses, dropped frames,
//! end-to-end and per-stage percentiles, whether the end-to-end maximum
//! stayed within two periods, and whether the latency stayed bounded.
//! Writes `deadline.json`, the table and `deadline.png`.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result};
use clap::Args;
use hdrhistogram::Histogram;
use lodestar_plots::{write_png, Panel, Series, Style};
use serde_json::{json, Value};

use super::pin_thread;
use super::stages::run_pipeline;
use crate::pipeline::report::merge;
use crate::pipeline::supervisor::STAGES;

/// `lodestar bench deadline`
#[derive(Args, Clone, Debug)]
pub struct DeadlineArgs {
    /// Seconds of flight per case.
    #[arg(long, default_value_t = 40.0)]
    pub seconds: f64,
    /// Output folder.
    #[arg(long, default_value = "out/bench")]
    pub out: PathBuf,
    /// The scenario to fly (its world, map, camera, ...), without `dt` or
    /// `perturbation_sigma`, which each case sets; default: the built-in
    /// default scenario.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Only the cases named (comma-separated, e.g. `2cores-30hz`); default: all.
    #[arg(long, value_delimiter = ',')]
    pub cases: Vec<String>,
}

/// A CPU hog pinned to core 1: spins until killed (the adversary of the study).
pub fn hog() -> Result<()> {
    pin_thread(1);
    let mut x = 0u64;
    loop {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
}

struct Case {
    name: &'static str,
    rate_hz: f64,
    cores: Vec<usize>,
    hog: bool,
}

/// The machine's own pauses while a case flies: the steal time the
/// hypervisor reports for the VM (`/proc/stat`, all cores) and how late a
/// thread that sleeps in 5 ms steps wakes at worst. A pause of the whole VM
/// shows in both, and in the pipeline's end-to-end time as well; a stall of
/// the pipeline's own shows in neither.
struct MachineMeter {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<u64>,
    steal_start: Option<u64>,
}

/// The meter's SCHED_FIFO priority: above every stage's (stages may ask for
/// 1-99; the default scenario's highest is 60).
const METER_PRIORITY: u8 = 95;
/// The step the meter sleeps.
const METER_STEP: std::time::Duration = std::time::Duration::from_millis(5);

/// The VM's stolen time so far, in clock ticks (`/proc/stat`'s `cpu` line,
/// eighth number); `None` where the kernel does not say.
fn steal_ticks() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().next()?.strip_prefix("cpu ")?;
    cpu.split_whitespace().nth(7)?.parse().ok()
}

impl MachineMeter {
    fn start() -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = std::sync::Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            // Above every stage, so that its lateness is the VM's and the
            // kernel's, not the pipeline's use of the cores; where
            // SCHED_FIFO is refused it still runs, and says less.
            let _ = lodestar_stage::scheduling::apply(
                "machine meter",
                lodestar_stage::scheduling::Scheduling::Fifo(METER_PRIORITY),
            );
            let mut worst = 0u64;
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                let before = lodestar_stage::now_ns();
                std::thread::sleep(METER_STEP);
                let slept = lodestar_stage::now_ns() - before;
                worst = worst.max(slept.saturating_sub(METER_STEP.as_nanos() as u64));
            }
            worst
        });
        Self {
            stop,
            thread,
            steal_start: steal_ticks(),
        }
    }

    /// `(steal_ms, late_max_ms)` since the start.
    fn finish(self) -> (Option<f64>, f64) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let late = self.thread.join().unwrap_or(0);
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        let steal = match (self.steal_start, steal_ticks()) {
            (Some(a), Some(b)) => Some(b.saturating_sub(a) as f64 * 1e3 / hz),
            _ => None,
        };
        (steal, late as f64 / 1e6)
    }
}

fn start_hog() -> Result<Child> {
    Command::new(std::env::current_exe()?)
        .args(["bench", "hog"])
        .stdout(Stdio::null())
        .spawn()
        .context("starting the CPU hog")
}

/// Runs the study.
pub fn run(args: &DeadlineArgs) -> Result<()> {
    // (name, rate, cores, CPU hog on core 1)
    let table: [(&'static str, f64, &[usize], bool); 7] = [
        ("2cores-10hz", 10.0, &[0, 1], false),
        ("2cores-20hz", 20.0, &[0, 1], false),
        ("2cores-30hz", 30.0, &[0, 1], false),
        ("2cores-40hz", 40.0, &[0, 1], false),
        ("2cores-50hz", 50.0, &[0, 1], false),
        ("1core-10hz", 10.0, &[0], false),
        ("2cores-10hz-hog", 10.0, &[0, 1], true),
    ];
    let cases = table.map(|(name, rate_hz, cores, hog)| Case {
        name,
        rate_hz,
        cores: cores.to_vec(),
        hog,
    });
    for wanted in &args.cases {
        if !cases.iter().any(|c| c.name == wanted) {
            let names: Vec<_> = cases.iter().map(|c| c.name).collect();
            anyhow::bail!("--cases: no case '{wanted}' (cases: {})", names.join(", "));
        }
    }
    let base = match &args.scenario {
        Some(path) => std::fs::read_to_string(path)
            .with_context(|| format!("reading the scenario {}", path.display()))?,
        None => "name = \"default\"\n".to_string(),
    };
    std::fs::create_dir_all(&args.out)?;
    let mut results = Vec::new();
    let mut curves = Vec::new();
    for case in cases
        .iter()
        .filter(|c| args.cases.is_empty() || args.cases.iter().any(|w| w == c.name))
    {
        let dir = args.out.join(format!("deadline-{}", case.name));
        std::fs::create_dir_all(&dir)?;
        // The scenario at this rate (its keys first, before any table of
        // the base); the wind keeps its strength per second.
        let dt = 1.0 / case.rate_hz;
        let scenario = dir.join("scenario.toml");
        std::fs::write(
            &scenario,
            format!(
                "dt = {dt}\nperturbation_sigma = {}\n{base}",
                0.1 * (dt / 0.1f64).sqrt()
            ),
        )?;
        // A rate the pre-flight check refuses (the frame chain cannot keep
        // up with the period) is recorded as refused, with the check's reason.
        if let Some(why) = refused(&scenario, &dir.join("check"))? {
            println!(
                "{:<16} {:>5} Hz refused before take-off: {why}",
                case.name, case.rate_hz
            );
            results.push(json!({
                "name": case.name,
                "rate_hz": case.rate_hz,
                "cores": case.cores,
                "hog": case.hog,
                "refused": why,
            }));
            continue;
        }
        let mut hog = if case.hog { Some(start_hog()?) } else { None };
        let cores = case
            .cores
            .iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(",");
        let meter = MachineMeter::start();
        let report = run_pipeline(
            &[
                "--scenario".into(),
                scenario.display().to_string(),
                "--duration".into(),
                args.seconds.to_string(),
                "--cores".into(),
                cores,
                "--run".into(),
                format!("bench-{}-{}", case.name, std::process::id()),
            ],
            &dir,
        );
        let (steal_ms, machine_late_max_ms) = meter.finish();
        if let Some(h) = hog.as_mut() {
            let _ = h.kill();
            let _ = h.wait();
        }
        let report = report?;
        let e = &report["end_to_end"];
        let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let period_us = 1e6 / case.rate_hz;
        let per_stage: serde_json::Map<String, Value> = STAGES
            .iter()
            .map(|s| {
                let v = &report["stages"][*s];
                (
                    s.to_string(),
                    json!({"p50_us": f(v, "p50_us"), "p99_us": f(v, "p99_us"), "max_us": f(v, "max_us"),
                           "dropped_inputs": v["dropped_inputs"], "deadline_misses": v["deadline_misses"]}),
                )
            })
            .collect();
        let result = json!({
            "name": case.name,
            "rate_hz": case.rate_hz,
            "cores": case.cores,
            "hog": case.hog,
            "deadline_misses": report["end_to_end"]["deadline_misses"],
            "dropped_frames": report["lost_frames"],
            "e2e_p50_us": f(e, "p50_us"),
            "e2e_p99_us": f(e, "p99_us"),
            "e2e_max_us": f(e, "max_us"),
            "period_us": period_us,
            "e2e_p99_within_two_periods": f(e, "p99_us") <= 2.0 * period_us,
            "e2e_max_within_two_periods": f(e, "max_us") <= 2.0 * period_us,
            "latency_bounded": report["latency_bounded"],
            "frames": report["frames"],
            // "0 misses" means the commands came in time; these say whether
            // the fixes did: fixes applied after their tick's estimate went
            // out, and estimates published on the prediction alone because
            // the fix was late.
            "pkf_late_fixes": report["timeliness"]["late_fixes"],
            "pkf_fix_timeouts": report["timeliness"]["fix_timeouts"],
            "fixes": report["accuracy"]["fixes"],
            // The machine's own pauses over the case (launch and landing
            // included): the VM's stolen time, and the latest wake-up of a
            // thread sleeping 5 ms steps.
            "steal_ms": steal_ms,
            "machine_late_max_ms": machine_late_max_ms,
            "stages": per_stage,
        });
        println!(
            "{:<16} {:>5} Hz cores {:<5} hog {:<5} misses {:>4} dropped {:>4} e2e p50 {:>6.1} ms p99 {:>6.1} ms max {:>6.1} ms bounded {} late fixes {} fix timeouts {} steal {} ms machine late max {:.1} ms",
            case.name,
            case.rate_hz,
            format!("{:?}", case.cores),
            case.hog,
            result["deadline_misses"],
            result["dropped_frames"],
            f(e, "p50_us") / 1e3,
            f(e, "p99_us") / 1e3,
            f(e, "max_us") / 1e3,
            result["latency_bounded"],
            result["pkf_late_fixes"],
            result["pkf_fix_timeouts"],
            steal_ms.map_or("-".into(), |s| format!("{s:.0}")),
            machine_late_max_ms
        );
        if let Some(m) = merge(&dir.join("stages"))?.get("control") {
            curves.push((case.name, m.since_capture.clone()));
        }
        results.push(result);
    }
    // The highest two-core rate below which every rate had no miss and kept
    // its end-to-end maximum within two periods.
    let mut two_core: Vec<&Value> = results
        .iter()
        .filter(|r| r["cores"] == json!([0, 1]) && !r["hog"].as_bool().unwrap_or(true))
        .collect();
    let rate = |r: &Value| r["rate_hz"].as_f64().unwrap_or(0.0);
    two_core.sort_by(|a, b| rate(a).total_cmp(&rate(b)));
    let max_rate = two_core
        .iter()
        .take_while(|r| r["deadline_misses"] == 0)
        .map(|r| rate(r))
        .fold(0.0, f64::max);
    let max_bounded_rate = two_core
        .iter()
        .take_while(|r| {
            r["deadline_misses"] == 0 && r["e2e_max_within_two_periods"].as_bool() == Some(true)
        })
        .map(|r| rate(r))
        .fold(0.0, f64::max);
    let out = json!({"cases": results, "max_zero_miss_rate_hz": max_rate,
        "max_zero_miss_two_period_rate_hz": max_bounded_rate, "seconds_per_case": args.seconds});
    let path = args.out.join("deadline.json");
    std::fs::write(&path, serde_json::to_string_pretty(&out)?)?;
    println!("highest rate with zero misses on two cores: {max_rate} Hz (and end-to-end max within two periods: {max_bounded_rate} Hz)");
    plot(&curves, &args.out.join("deadline.png"))?;
    println!("wrote {} and deadline.png", path.display());
    Ok(())
}

/// The pre-flight check's objections to `scenario` (`lodestar run --check`,
/// writing into `out`), or `None` when it passes.
fn refused(scenario: &std::path::Path, out: &std::path::Path) -> Result<Option<String>> {
    let out = Command::new(std::env::current_exe()?)
        .args(["run", "--check", "--scenario"])
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .output()
        .context("running the pre-flight check")?;
    if out.status.success() {
        return Ok(None);
    }
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    // The check prints its objections on stdout and again in the error.
    let mut reasons: Vec<&str> = Vec::new();
    for reason in text
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("- "))
    {
        if !reasons.contains(&reason) {
            reasons.push(reason);
        }
    }
    Ok(Some(if reasons.is_empty() {
        text.trim().to_string()
    } else {
        reasons.join("; ")
    }))
}

fn plot(curves: &[(&str, Histogram<u64>)], path: &std::path::Path) -> Result<()> {
    const COLORS: [(u8, u8, u8); 5] = [
        (40, 90, 200),
        (230, 140, 20),
        (210, 40, 40),
        (40, 150, 60),
        (120, 60, 170),
    ];
    let series = curves
        .iter()
        .enumerate()
        .map(|(i, (name, h))| Series {
            label: name.to_string(),
            points: (0..=200)
                .map(|k| {
                    let q = 1.0 - 10f64.powf(-3.0 * k as f64 / 200.0);
                    (
                        -(1.0 - q).max(1e-3).log10(),
                        h.value_at_quantile(q) as f64 / 1e6,
                    )
                })
                .collect(),
            color: COLORS[i % COLORS.len()],
            style: Style::Line,
        })
        .collect();
    let panel = Panel {
        title: "end-to-end latency (capture to command) quantiles per case (x: 1 = p90, 2 = p99, 3 = p99.9)".into(),
        x_label: "-log10(1 - q)".into(),
        y_label: "ms".into(),
        series,
        bands: Vec::new(),
    };
    write_png(path, &[panel], 1100, 460)?;
    Ok(())
}
