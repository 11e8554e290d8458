//! The launcher's side of the Foxglove bridge (`processes/foxglove`):
//! `--foxglove [HOST:PORT]` and `--record FILE.mcap` into the pipeline
//! config, and the report's `recording` section.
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

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use lodestar_stage::config::DEFAULT_FOXGLOVE_ADDRESS;
use lodestar_stage::{FoxgloveConfig, PipelineConfig};
use serde_json::{json, Value};

/// The bridge's stage name (its binary is `lodestar-foxglove`).
pub const STAGE: &str = "foxglove";

/// Puts the flags into the config: `--foxglove` (with no address: the
/// default one) and `--record` override the scenario's `[foxglove]` table.
pub fn apply(
    foxglove: Option<&str>,
    record: Option<&Path>,
    config: &mut PipelineConfig,
) -> Result<()> {
    if foxglove.is_none() && record.is_none() {
        return Ok(());
    }
    let f = config.foxglove.get_or_insert_with(FoxgloveConfig::default);
    if let Some(a) = foxglove {
        f.address = Some(if a.is_empty() {
            DEFAULT_FOXGLOVE_ADDRESS.into()
        } else {
            a.into()
        });
    }
    if let Some(r) = record {
        f.record = Some(r.to_path_buf());
    }
    if let Some(r) = &f.record {
        f.record =
            Some(std::path::absolute(r).with_context(|| format!("--record {}", r.display()))?);
    }
    Ok(())
}

/// One bridge instance's segment, as its stage record tells.
#[derive(Debug)]
struct Segment {
    instance: u32,
    path: PathBuf,
    first_tick: Option<u64>,
    last_tick: Option<u64>,
    complete: bool,
    messages: serde_json::Map<String, Value>,
}

/// The report's `recording`: `{path, segments, gaps, messages}` (messages
/// per topic summed over the segments); `None` without `--record`.
/// `last_tick` is the last estimate tick of the flight.
pub fn recording(config: &PipelineConfig, last_tick: Option<u64>) -> Result<Option<Value>> {
    let Some(path) = config.foxglove.as_ref().and_then(|f| f.record.clone()) else {
        return Ok(None);
    };
    let merged = super::report::merge(&config.stages_dir())?;
    let mut segments: Vec<Segment> = merged
        .get(STAGE)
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
                        messages: rec
                            .get("messages")
                            .and_then(Value::as_object)
                            .cloned()
                            .unwrap_or_default(),
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    segments.sort_by_key(|s| (s.first_tick.unwrap_or(u64::MAX), s.instance));
    let mut totals = serde_json::Map::new();
    for s in &segments {
        for (k, v) in &s.messages {
            let n = totals.get(k).and_then(Value::as_u64).unwrap_or(0) + v.as_u64().unwrap_or(0);
            totals.insert(k.clone(), json!(n));
        }
    }
    Ok(Some(json!({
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
    })))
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
            messages: Default::default(),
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
