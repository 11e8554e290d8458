//! `lodestar swap STAGE [--binary PATH]`: asks the launcher of a running
//! pipeline to replace one stage process, make before break, and waits for
//! the answer.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Result};
use clap::Args;
use iceoryx2::prelude::*;
use lodestar_messages::{padded, LauncherRequest, Stamp};
use lodestar_stage::bus::Svc;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::{now_ns, Bus, Topic};

use super::supervisor::STAGES;

/// `lodestar swap`
#[derive(Args, Clone, Debug)]
pub struct SwapArgs {
    /// The stage to replace: source, features, ransac, pkf or control.
    pub stage: String,
    /// The binary to start instead (default: the stage's own, beside `lodestar`).
    #[arg(long)]
    pub binary: Option<PathBuf>,
    /// Name of the run.
    #[arg(long, default_value = "default")]
    pub run: String,
    /// Seconds to wait for the swap.
    #[arg(long, default_value_t = 120.0)]
    pub timeout: f64,
}

/// Runs the command; prints the launcher's answer as JSON.
pub fn run(args: &SwapArgs) -> Result<()> {
    if !STAGES.contains(&args.stage.as_str())
        && !super::supervisor::BRIDGES.contains(&args.stage.as_str())
    {
        bail!(
            "'{}' is not a stage (one of {}, {})",
            args.stage,
            STAGES.join(", "),
            super::supervisor::BRIDGES.join(", ")
        );
    }
    let binary = match &args.binary {
        Some(b) => {
            let b = std::path::absolute(b)?;
            if !b.is_file() {
                bail!("--binary {}: no such file", b.display());
            }
            b.display().to_string()
        }
        None => String::new(),
    };
    if binary.len() >= 256 {
        bail!("--binary: path longer than 255 bytes");
    }
    let bus = Bus::new(&args.run, "swap", std::process::id())?;
    let requests = bus.output::<LauncherRequest>(Topic::Launcher)?;
    let replies = bus.input::<LauncherRequest>(Topic::LauncherReply, 16)?;
    let listener = bus.listener(&Topic::LauncherReply)?;
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("cannot create a WaitSet: {e:?}"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(|e| anyhow!("cannot attach: {e:?}"))?;
    let id = now_ns();
    let request = LauncherRequest {
        stamp: Stamp::new(0, id, 0),
        stage: padded(&args.stage),
        binary: padded(&binary),
        ..Default::default()
    };
    let mut metrics = Metrics::new("swap", 0, 1);
    let start = now_ns();
    let mut sent = false;
    loop {
        if !sent {
            // The launcher's subscriber must be connected before the request goes out.
            requests.refresh();
            sent = requests.send(request).is_ok();
        }
        let _ = waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(200),
            )
            .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
        let _ = listener.try_wait(|_| {});
        for r in replies.drain(&mut metrics) {
            if r.stamp.tick != id {
                continue;
            }
            if r.result != 0 {
                bail!(
                    "the launcher could not swap {} (code {})",
                    args.stage,
                    r.result
                );
            }
            println!(
                "{}",
                serde_json::json!({"stage": args.stage, "took_over_at_tick": r.at_tick,
                                   "seconds": (now_ns() - start) as f64 / 1e9})
            );
            return Ok(());
        }
        if (now_ns() - start) as f64 / 1e9 > args.timeout {
            bail!(
                "no answer from a pipeline named '{}' within {} s (is it running?)",
                args.run,
                args.timeout
            );
        }
    }
}
