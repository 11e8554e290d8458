//! The launcher's side of the MAVLink bridge (`lodestar-mavlink`): turning
//! `--mavlink ADDR` and the scenario's `[mavlink]` table into the pipeline
//! config, the state a restarted bridge resumes from, and the bridge's block
//! of `report.json`.

use anyhow::{bail, Result};
use lodestar_messages::FixStatus;
use lodestar_stage::metrics::decode;
use lodestar_stage::{MavlinkConfig, PipelineConfig};
use serde_json::{json, Value};

use super::evaluator::Trace;
use super::report::MergedStage;
use super::run_cmd::RunArgs;
use super::schedule::refuse_for_absent_bridge;

/// Fills in `config.mavlink` from `--mavlink ADDR` (over the scenario's
/// `[mavlink]` table, whose other keys stay) and checks it, naming the field;
/// refuses `--swap-at mavlink@T` and `--kill-at mavlink@T` without a bridge.
pub fn apply(config: &mut PipelineConfig, args: &RunArgs) -> Result<()> {
    if let Some(address) = &args.mavlink {
        let m = config.mavlink.get_or_insert_with(MavlinkConfig::default);
        m.address = address.clone();
    }
    match &config.mavlink {
        Some(m) if m.address.is_empty() => {
            bail!("mavlink.address: the scenario's [mavlink] table needs an address (or give --mavlink ADDR)")
        }
        Some(m) => m.validate(config.dt)?,
        None => refuse_for_absent_bridge(
            &args.swap_at,
            &args.kill_at,
            "mavlink",
            "MAVLink bridge",
            "give --mavlink ADDR or a [mavlink] table",
        )?,
    }
    Ok(())
}

/// What a restarted bridge resumes from: the newest estimate's tick (it
/// sends the estimates after it) and the newest tick with a good fix (its
/// GPS_INPUT fix type).
pub fn recovery_state(trace: &Trace) -> (u64, Vec<f64>) {
    let ok = FixStatus::Ok as u32;
    let last_fix = trace
        .ticks
        .iter()
        .rev()
        .find(|(_, r)| r.fix.is_some_and(|(status, _)| status == ok))
        .map_or(-1.0, |(&t, _)| t as f64);
    match trace.last_estimate {
        Some(e) => (e.stamp.tick, vec![last_fix]),
        None => (u64::MAX, vec![last_fix]),
    }
}

/// The bridge's block of `report.json` (`bridges.mavlink`) over all its
/// instances: estimates served, their service time (receipt to queued) and
/// age since capture, messages sent by kind, link errors, connects and drops
/// summed, and the estimate-publish-to-wire latency merged, p50, p99, max by
/// kind.
pub fn report(m: &MergedStage) -> Value {
    let mut sent = serde_json::Map::new();
    let mut latency = serde_json::Map::new();
    let sum = |key: &str| -> u64 {
        m.records
            .iter()
            .filter_map(|r| r.extra.get(key).and_then(Value::as_u64))
            .sum()
    };
    for kind in ["heartbeat", "gps_input", "odometry"] {
        let n: u64 = m
            .records
            .iter()
            .filter_map(|r| r.extra["sent"].get(kind).and_then(Value::as_u64))
            .sum();
        sent.insert(kind.into(), n.into());
        if kind == "heartbeat" {
            continue;
        }
        let mut merged: Option<hdrhistogram::Histogram<u64>> = None;
        for r in &m.records {
            let Some(h) = r.extra["send_latency"][kind]["histogram"]
                .as_str()
                .and_then(|hex| decode(hex).ok())
            else {
                continue;
            };
            match merged.as_mut() {
                Some(acc) => {
                    let _ = acc.add(&h);
                }
                None => merged = Some(h),
            }
        }
        if let Some(h) = merged {
            let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
            latency.insert(
                kind.into(),
                json!({"count": h.len(), "p50_us": us(0.5), "p99_us": us(0.99),
                       "max_us": h.max() as f64 / 1e3}),
            );
        }
    }
    let last_error = m
        .records
        .iter()
        .filter_map(|r| r.extra.get("last_error").and_then(Value::as_str))
        .rfind(|e| !e.is_empty())
        .unwrap_or("");
    json!({
        "count": m.records.iter().map(|r| r.count).sum::<u64>(),
        "service": super::report::percentiles(&m.service),
        "age_since_capture": super::report::percentiles(&m.since_capture),
        "deadline_misses": m.records.iter().map(|r| r.deadline_misses).sum::<u64>(),
        "rejected_inputs": m.records.iter().map(|r| r.rejected_inputs).sum::<u64>(),
        "sent": sent,
        "link_errors": sum("link_errors"),
        "connects": sum("connects"),
        "dropped": sum("dropped"),
        "last_error": last_error,
        "send_latency": latency,
        // Each instance's (a swap or restart starts another).
        "scheduling": m
            .records
            .iter()
            .filter_map(|r| r.extra.get("scheduling").and_then(Value::as_str))
            .collect::<Vec<_>>(),
        "instances": m.records.len(),
    })
}
