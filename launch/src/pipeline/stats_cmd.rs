//! `lodestar stats`: the live per-stage table of a running pipeline, from the
//! stats every stage process publishes once a second.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{anyhow, bail, Result};
use clap::Args;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use lodestar_messages::{Role, StageStats};
use lodestar_stage::bus::Svc;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::{now_ns, Bus, Topic};

/// `lodestar stats`
#[derive(Args, Clone, Debug)]
pub struct StatsArgs {
    /// Name of the run.
    #[arg(long, default_value = "default")]
    pub run: String,
    /// Print one table (after two seconds of stats) and exit.
    #[arg(long)]
    pub once: bool,
    /// Give up when no stats arrive for this many seconds.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
}

fn role(r: u32) -> &'static str {
    match r {
        x if x == Role::Active as u32 => "active",
        x if x == Role::Standby as u32 => "standby",
        _ => "leaving",
    }
}

/// Formats the table of the newest stats of every process.
pub fn format_table(stats: &BTreeMap<(String, u32), StageStats>) -> String {
    let mut out = format!(
        "{:<9} {:>4} {:<8} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9} {:>6} {:>7} {:>8}\n",
        "stage",
        "inst",
        "role",
        "tick",
        "count",
        "p50 ms",
        "p99 ms",
        "max ms",
        "age p99",
        "misses",
        "dropped",
        "rejected"
    );
    for ((name, inst), s) in stats {
        out += &format!(
            "{:<9} {:>4} {:<8} {:>7} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>6} {:>7} {:>8}\n",
            name,
            inst,
            role(s.role),
            s.last_tick,
            s.count,
            s.service_us[0] / 1e3,
            s.service_us[2] / 1e3,
            s.service_us[4] / 1e3,
            s.age_us[1] / 1e3,
            s.deadline_misses,
            s.dropped_inputs,
            s.rejected_inputs
        );
    }
    out
}

/// Runs the command.
pub fn run(args: &StatsArgs) -> Result<()> {
    let bus = Bus::new(&args.run, "stats", std::process::id())?;
    let input = bus.input::<StageStats>(Topic::Stats, 512)?;
    let listener = bus.listener(&Topic::Stats)?;
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("cannot create a WaitSet: {e:?}"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(|e| anyhow!("cannot attach: {e:?}"))?;
    let mut metrics = Metrics::new("stats", 0, 1);
    let mut latest: BTreeMap<(String, u32), StageStats> = BTreeMap::new();
    let start = now_ns();
    let mut last_seen = now_ns();
    let mut printed_at = 0u64;
    loop {
        let r = waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(250),
            )
            .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
        let _ = listener.try_wait(|_| {});
        if matches!(
            r,
            WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
        ) {
            return Ok(());
        }
        for s in input.drain(&mut metrics) {
            last_seen = now_ns();
            // A process that left is taken off the table.
            if s.role == Role::Leaving as u32 {
                latest.remove(&(s.name(), s.stamp.instance));
            } else {
                latest.insert((s.name(), s.stamp.instance), s);
            }
        }
        let now = now_ns();
        if (now - last_seen) as f64 / 1e9 > args.timeout {
            if latest.is_empty() {
                bail!(
                    "no pipeline named '{}' is running (no stats for {} s)",
                    args.run,
                    args.timeout
                );
            }
            bail!("the pipeline '{}' stopped publishing stats", args.run);
        }
        if args.once {
            if now - start > 2_000_000_000 && !latest.is_empty() {
                print!("{}", format_table(&latest));
                return Ok(());
            }
        } else if now - printed_at > 1_000_000_000 && !latest.is_empty() {
            printed_at = now;
            println!("{}", format_table(&latest));
        }
    }
}
