//! The launcher's side of the Foxglove bridge (`processes/foxglove`):
//! `--foxglove [HOST:PORT]`, `--record FILE.mcap` and the scenario's
//! `[foxglove]` table into the pipeline config, the bridge's block of
//! `report.json` (`bridges.foxglove`) and the report's `recording` section.
//! A restarted bridge needs no state: it records what comes.
//!
//! A recording is one MCAP file per bridge instance: the first writes
//! `FILE.mcap`, a successor (after a swap, or a restart after the bridge
//! died) writes `FILE.N.mcap` with N its instance number. Each instance's
//! stage record says which estimate ticks its file holds on disk; the report
//! lists the segments in order and, as `gaps`, every range of ticks that no
//! segment holds. A killed bridge's record is its last periodic one, written
//! after a flush, so its `last_tick` is a lower bound of what its file holds
//! (the file may have up to a second more) and its file has no summary
//! (`complete: false`): readers read it record by record to its end.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lodestar_stage::config::DEFAULT_FOXGLOVE_ADDRESS;
use lodestar_stage::{FoxgloveConfig, PipelineConfig};
use serde_json::{json, Value};

use super::report::MergedStage;
use super::run_cmd::RunArgs;
use super::schedule::refuse_for_absent_bridge;

/// The bridge's process name (its binary is `lodestar-foxglove`).
pub const STAGE: &str = "foxglove";

/// Fills in `config.foxglove` from `--foxglove [HOST:PORT]` (with no
/// address: the default one) and `--record FILE.mcap`, over the scenario's
/// `[foxglove]` table (whose other keys stay), makes the recording's path
/// absolute and checks it, naming the field; refuses `--swap-at foxglove@T`
/// and `--kill-at foxglove@T` without a bridge.
pub fn apply(config: &mut PipelineConfig, args: &RunArgs) -> Result<()> {
    if args.foxglove.is_some() || args.record.is_some() {
        let f = config.foxglove.get_or_insert_with(FoxgloveConfig::default);
        if let Some(a) = &args.foxglove {
            f.address = Some(if a.is_empty() {
                DEFAULT_FOXGLOVE_ADDRESS.into()
            } else {
                a.clone()
            });
        }
        if let Some(r) = &args.record {
            f.record = Some(r.clone());
        }
    }
    match config.foxglove.as_mut() {
        Some(f) => {
            if let Some(r) = &f.record {
                let path = std::path::absolute(r)
                    .with_context(|| format!("foxglove.record {}", r.display()))?;
                f.record = Some(path);
            }
            f.validate(config.dt)?;
        }
        None => refuse_for_absent_bridge(
            &args.swap_at,
            &args.kill_at,
            STAGE,
            "Foxglove bridge",
            "give --foxglove, --record FILE.mcap or a [foxglove] table",
        )?,
    }
    Ok(())
}

/// The bridge's block of `report.json` (`bridges.foxglove`) over all its
/// instances: estimates served, their service time (receipt to handed to
/// the sinks' worker) and age since capture, the WebSocket address and
/// port, messages logged per topic and items dropped per kind (the worker
/// was behind) summed, and the last error.
pub fn report(m: &MergedStage) -> Value {
    let extras = || m.records.iter().map(|r| &r.extra);
    let last_error = extras()
        .filter_map(|e| e.get("error").and_then(Value::as_str))
        .rfind(|e| !e.is_empty())
        .unwrap_or("");
    let port = extras()
        .filter_map(|e| e["websocket"]["port"].as_u64())
        .next_back();
    json!({
        "count": m.records.iter().map(|r| r.count).sum::<u64>(),
        "service": super::report::percentiles(&m.service),
        "age_since_capture": super::report::percentiles(&m.since_capture),
        "deadline_misses": m.records.iter().map(|r| r.deadline_misses).sum::<u64>(),
        "rejected_inputs": m.records.iter().map(|r| r.rejected_inputs).sum::<u64>(),
        "websocket": {
            "address": extras().find_map(|e| e["websocket"]["address"].as_str()),
            "port": port,
        },
        "logged": sum_counts(extras().map(|e| &e["logged"])),
        "dropped": sum_counts(extras().map(|e| &e["dropped"])),
        "last_error": last_error,
        "instances": m.records.len(),
    })
}

/// Per-key sums of JSON objects of counts (`{"/estimate/pose": 12, ...}`).
fn sum_counts<'a>(objects: impl Iterator<Item = &'a Value>) -> serde_json::Map<String, Value> {
    let mut totals = serde_json::Map::new();
    for (k, v) in objects.filter_map(Value::as_object).flatten() {
        let n = totals.get(k).and_then(Value::as_u64).unwrap_or(0) + v.as_u64().unwrap_or(0);
        totals.insert(k.clone(), json!(n));
    }
    totals
}

/// One bridge instance's segment, as its stage record tells.
#[derive(Debug)]
struct Segment {
    instance: u32,
    path: PathBuf,
    first_tick: Option<u64>,
    last_tick: Option<u64>,
    complete: bool,
    /// Messages per topic (a JSON object of counts).
    messages: Value,
}

/// The report's `recording`: `{path, segments, gaps, messages}` (messages
/// per topic summed over the segments); `None` without a recording.
/// `bridge` is the bridge's merged records, `last_tick` the last estimate
/// tick of the flight.
pub fn recording(
    config: &PipelineConfig,
    bridge: Option<&MergedStage>,
    last_tick: Option<u64>,
) -> Option<Value> {
    let path = config.foxglove.as_ref()?.record.clone()?;
    let mut segments: Vec<Segment> = bridge
        .map(|m| {
            m.records
                .iter()
                .filter_map(|r| {
                    let rec = r.extra.get("recording")?;
                    let tick = |k: &str| rec.get(k).and_then(Value::as_u64);
                    Some(Segment {
                        instance: r.instance,
                        path: PathBuf::from(rec.get("path")?.as_str()?),
                        first_tick: tick("first_tick"),
                        last_tick: tick("last_tick"),
                        complete: rec.get("complete").and_then(Value::as_bool) == Some(true),
                        messages: rec.get("messages").cloned().unwrap_or(Value::Null),
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    segments.sort_by_key(|s| (s.first_tick.unwrap_or(u64::MAX), s.instance));
    let totals = sum_counts(segments.iter().map(|s| &s.messages));
    Some(json!({
        "path": path.display().to_string(),
        "segments": segments.iter().map(|s| json!({
            "path": s.path.display().to_string(),
            "instance": s.instance,
            "first_tick": s.first_tick,
            "last_tick": s.last_tick,
            "complete": s.complete,
            "messages": s.messages,
        })).collect::<Vec<_>>(),
        "gaps": gaps(&segments, last_tick),
        "messages": totals,
    }))
}

/// Tick ranges `{from_tick, to_tick}` (inclusive) of the flight's estimates
/// that no segment holds: between segments, and after the last one up to
/// `last_tick`.
fn gaps(segments: &[Segment], last_tick: Option<u64>) -> Vec<Value> {
    let mut out = Vec::new();
    // The next tick not yet covered.
    let mut next = 0u64;
    for s in segments {
        let (Some(first), Some(last)) = (s.first_tick, s.last_tick) else {
            continue;
        };
        if first > next {
            out.push(json!({"from_tick": next, "to_tick": first - 1, "before": s.path.display().to_string()}));
        }
        next = next.max(last + 1);
    }
    if let Some(end) = last_tick {
        if end >= next {
            out.push(json!({"from_tick": next, "to_tick": end, "before": Value::Null}));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seg(instance: u32, first: u64, last: u64) -> Segment {
        Segment {
            instance,
            path: format!("r.{instance}.mcap").into(),
            first_tick: Some(first),
            last_tick: Some(last),
            complete: true,
            messages: Value::Null,
        }
    }

    #[test]
    fn gaps_are_the_ticks_no_segment_holds() {
        // Contiguous segments (a swap): no gap.
        assert!(gaps(&[seg(0, 0, 40), seg(3, 41, 99)], Some(99)).is_empty());
        // A killed bridge: ticks 41..=49 lost, and the tail after the last segment.
        let g = gaps(&[seg(0, 0, 40), seg(3, 50, 90)], Some(99));
        assert_eq!(g.len(), 2);
        assert_eq!(
            (g[0]["from_tick"].as_u64(), g[0]["to_tick"].as_u64()),
            (Some(41), Some(49))
        );
        assert_eq!(
            (g[1]["from_tick"].as_u64(), g[1]["to_tick"].as_u64()),
            (Some(91), Some(99))
        );
        // A late first segment misses the start.
        let g = gaps(&[seg(0, 5, 99)], Some(99));
        assert_eq!(g[0]["to_tick"].as_u64(), Some(4));
    }
}
