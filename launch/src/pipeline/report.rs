//! The run's report: the stages' histogram files merged into `report.json`
//! (docs/design.md's contract, extended) and the per-stage table. The plots
//! are in [`super::plots`].

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use hdrhistogram::Histogram;
use lodestar_messages::FixStatus;
use lodestar_stage::metrics::{decode, StageRecord};
use lodestar_stage::PipelineConfig;
use serde_json::{json, Value};

use super::evaluator::{finite, Trace};
use super::supervisor::{Change, StageEvent, BRIDGES, STAGES};

/// One stage's records merged over all its instances.
pub struct MergedStage {
    /// Records, one per instance.
    pub records: Vec<StageRecord>,
    /// Service time, ns.
    pub service: Histogram<u64>,
    /// Age at receipt, ns.
    pub input_age: Histogram<u64>,
    /// Age since capture at publish, ns.
    pub since_capture: Histogram<u64>,
}

/// Reads `DIR/stages/*.json` and merges them by stage.
pub fn merge(dir: &Path) -> Result<BTreeMap<String, MergedStage>> {
    let mut out: BTreeMap<String, MergedStage> = BTreeMap::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(_) => return Ok(out),
    };
    for entry in entries {
        let path = entry?.path();
        if path.extension().is_none_or(|e| e != "json") {
            continue;
        }
        let r = StageRecord::read(&path)?;
        let service = decode(&r.service_ns).with_context(|| path.display().to_string())?;
        let input_age = decode(&r.input_age_ns).with_context(|| path.display().to_string())?;
        let since = decode(&r.age_since_capture_ns).with_context(|| path.display().to_string())?;
        match out.get_mut(&r.stage) {
            Some(m) => {
                m.service.add(&service)?;
                m.input_age.add(&input_age)?;
                m.since_capture.add(&since)?;
                m.records.push(r);
            }
            None => {
                out.insert(
                    r.stage.clone(),
                    MergedStage {
                        records: vec![r],
                        service,
                        input_age,
                        since_capture: since,
                    },
                );
            }
        }
    }
    Ok(out)
}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    if h.is_empty() {
        0.0
    } else {
        h.value_at_quantile(q) as f64 / 1e3
    }
}

/// p50, p90, p99, p99.9 and max of a histogram of ns, in µs.
pub(crate) fn percentiles(h: &Histogram<u64>) -> Value {
    json!({
        "p50_us": us(h, 0.5), "p90_us": us(h, 0.9), "p99_us": us(h, 0.99),
        "p999_us": us(h, 0.999), "max_us": h.max() as f64 / 1e3,
    })
}

/// Builds `report.json`.
pub fn build(
    config: &PipelineConfig,
    cores: &[usize],
    trace: &Trace,
    events: &[StageEvent],
    wall_s: f64,
) -> Result<Value> {
    let merged = merge(&config.stages_dir())?;
    let mut stages = serde_json::Map::new();
    for name in STAGES {
        let Some(m) = merged.get(name) else {
            stages.insert(name.into(), json!({"count": 0, "missing": true}));
            continue;
        };
        let sum = |f: &dyn Fn(&StageRecord) -> u64| m.records.iter().map(f).sum::<u64>();
        let mut rejections = BTreeMap::new();
        for r in &m.records {
            for (k, v) in &r.rejections {
                *rejections.entry(k.clone()).or_insert(0u64) += v;
            }
        }
        let mut s = json!({
            "count": sum(&|r| r.count),
            "p50_us": us(&m.service, 0.5),
            "p90_us": us(&m.service, 0.9),
            "p99_us": us(&m.service, 0.99),
            "p999_us": us(&m.service, 0.999),
            "max_us": m.service.max() as f64 / 1e3,
            "deadline_us": m.records[0].deadline_us,
            "deadline_misses": sum(&|r| r.deadline_misses),
            "dropped_inputs": sum(&|r| r.dropped_inputs),
            "rejected_inputs": sum(&|r| r.rejected_inputs),
            "input_age": percentiles(&m.input_age),
            "age_since_capture": percentiles(&m.since_capture),
            "instances": m.records.len(),
            "rejections": rejections,
            "extra": m.records.iter().map(|r| json!({"instance": r.instance, "figures": r.extra})).collect::<Vec<_>>(),
            // Per instance, the class it ran under (lodestar_stage::scheduling).
            "scheduling": m.records.iter().filter_map(|r| r.extra.get("scheduling").and_then(Value::as_str)).collect::<Vec<_>>(),
        });
        if name == "source" {
            // The source's misses are the commands that were late for their tick.
            s["deadline_misses"] = json!(sum(&|r| r
                .extra
                .get("command_deadline_misses")
                .and_then(Value::as_u64)
                .unwrap_or(0)));
        }
        stages.insert(name.into(), s);
    }
    // The processes beside the stages (docs/design.md), by name.
    let mut bridges = serde_json::Map::new();
    if let Some(m) = merged.get("mavlink") {
        bridges.insert("mavlink".into(), super::mavlink::report(m));
    }
    let foxglove = merged.get(super::foxglove::STAGE);
    if let Some(m) = foxglove {
        bridges.insert(super::foxglove::STAGE.into(), super::foxglove::report(m));
    }
    let recording =
        super::foxglove::recording(config, foxglove, trace.last_estimate.map(|e| e.stamp.tick));
    let e2e = merged.get("control").map(|m| &m.since_capture);
    let source_misses = stages["source"]["deadline_misses"].as_u64().unwrap_or(0);
    let end_to_end = match e2e {
        Some(h) => json!({
            "count": h.len(),
            "p50_us": us(h, 0.5), "p90_us": us(h, 0.9), "p99_us": us(h, 0.99),
            "p999_us": us(h, 0.999), "max_us": h.max() as f64 / 1e3,
            "deadline_misses": source_misses,
            "deadline_us": config.tick_ns() / 1000,
        }),
        None => json!({"count": 0, "deadline_misses": source_misses}),
    };
    let frames = trace.frames();
    let lost = trace.lost_frames(0, u64::MAX);
    let mut by_status = BTreeMap::new();
    for r in trace.ticks.values() {
        if let Some((status, _)) = r.fix {
            let name = match FixStatus::from_raw(status) {
                Some(FixStatus::Ok) => "ok",
                Some(FixStatus::TooFewMatches) => "too_few_matches",
                Some(FixStatus::NoConsensus) => "no_consensus",
                Some(FixStatus::ContradictsPrediction) => "contradicts_prediction",
                None => "unknown",
            };
            *by_status.entry(name).or_insert(0u64) += 1;
        }
    }
    let event_json = |kind: Change| -> Vec<Value> {
        events
            .iter()
            .filter(|e| e.kind == kind)
            .map(|e| {
                // Frames from the request until a few ticks after the take-over.
                let to = e.done_tick + 5;
                json!({
                    "stage": e.stage,
                    "at_tick": e.at_tick,
                    "took_over_at_tick": e.done_tick,
                    "lost_frames": trace.lost_frames(e.at_tick, to),
                    "missed_deadlines": trace.misses_between(e.at_tick, to),
                    "from_instance": e.from_instance,
                    "to_instance": e.to_instance,
                    "duration_ms": e.duration_ms,
                    "cause": e.cause,
                    "binary": e.binary.display().to_string(),
                    "promoted_spare": e.promoted,
                    "detect_to_serving_ms": e.detect_to_serving_ms,
                    "kill_to_serving_ms": e.kill_to_serving_ms,
                    "outage": outage(config, trace, &merged, e.at_tick, to),
                })
            })
            .collect()
    };
    let ticks_flown = trace.ticks.values().filter(|r| r.flown).count() as u64;
    // What realtime did to keep the tick: fixes the PKF applied after the
    // tick's estimate had gone out without them (a cumulative count each
    // instance inherits, so the largest is the run's), estimates published on
    // the prediction alone (for any reason, and because the fix was late:
    // `fix_timeouts`), and ticks the source flew without a frame to
    // catch up after an outage (per instance, so summed).
    let figure = |stage: &str, key: &str| -> Vec<u64> {
        merged.get(stage).map_or(Vec::new(), |m| {
            m.records
                .iter()
                .filter_map(|r| r.extra.get(key).and_then(Value::as_u64))
                .collect()
        })
    };
    let timeliness = json!({
        "late_fixes": figure("pkf", "late_fixes").into_iter().max().unwrap_or(0),
        "published_without_fix": figure("pkf", "published_without_fix").iter().sum::<u64>(),
        "fix_timeouts": figure("pkf", "fix_timeouts").iter().sum::<u64>(),
        "caught_up_ticks": figure("source", "caught_up_ticks").iter().sum::<u64>(),
    });
    Ok(json!({
        "scenario": config.scenario,
        "mode": config.mode.name(),
        "cores": cores,
        "tick_s": config.dt,
        "frames": frames,
        "duration_s": ticks_flown.saturating_sub(1) as f64 * config.dt,
        "stages": stages,
        "bridges": bridges,
        "recording": recording,
        "end_to_end": end_to_end,
        "accuracy": trace.accuracy(&config.areas),
        "swaps": event_json(Change::Swap),
        "restarts": event_json(Change::Restart),
        "lost_frames": lost,
        "latency_bounded": trace.latency_bounded(),
        "timeliness": timeliness,
        "ticks": ticks_flown,
        "fix_status": by_status,
        "wall_s": finite(wall_s),
        "seed": config.seed,
        "run": config.run,
    }))
}

/// What a swap or restart cost in ticks `[from, to]` (from the tick it began
/// to five ticks after the take-over): frames lost or never captured, and
/// the deadline misses of each stage (the source's being its late commands)
/// and of each bridge the run had.
fn outage(
    config: &PipelineConfig,
    trace: &Trace,
    merged: &BTreeMap<String, MergedStage>,
    from: u64,
    to: u64,
) -> Value {
    let mut misses = serde_json::Map::new();
    let bridges = BRIDGES.into_iter().filter(|b| merged.contains_key(*b));
    for name in STAGES.into_iter().chain(bridges) {
        let n = if name == "source" {
            trace.misses_between(from, to)
        } else {
            merged.get(name).map_or(0, |m| {
                m.records
                    .iter()
                    .flat_map(|r| &r.missed_ticks)
                    .filter(|t| (from..=to).contains(*t))
                    .count() as u64
            })
        };
        misses.insert(name.into(), json!(n));
    }
    json!({
        "from_tick": from,
        "to_tick": to,
        "lost_frames": trace.outage_lost_frames(from, to, config.frame_every),
        "misses": misses,
    })
}

/// The per-stage latency table printed at the end of a run.
pub fn table(report: &Value) -> String {
    let mut out = format!(
        "{:<9} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>8} {:>8}\n",
        "stage",
        "count",
        "p50 ms",
        "p90 ms",
        "p99 ms",
        "p99.9 ms",
        "max ms",
        "misses",
        "dropped",
        "rejected"
    );
    let ms = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN) / 1e3;
    let row = |name: &str, v: &Value| {
        format!(
            "{:<9} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>7} {:>8} {:>8}\n",
            name,
            v["count"].as_u64().unwrap_or(0),
            ms(v, "p50_us"),
            ms(v, "p90_us"),
            ms(v, "p99_us"),
            ms(v, "p999_us"),
            ms(v, "max_us"),
            v["deadline_misses"].as_u64().unwrap_or(0),
            v["dropped_inputs"].as_u64().unwrap_or(0),
            v["rejected_inputs"].as_u64().unwrap_or(0),
        )
    };
    for name in STAGES {
        out += &row(name, &report["stages"][name]);
    }
    out += &row("e2e", &report["end_to_end"]);
    let a = &report["accuracy"];
    out += &format!(
        "{} frames, {} fixes, {} lost; position RMSE {:.2} m ({:.2} m over the areas), max {:.1} m, tracking RMSE {:.1} m, ANEES {:.2} (an honest filter's 95%: {:.2}-{:.2}); {} swaps, {} restarts",
        report["frames"],
        a["fixes"],
        report["lost_frames"],
        a["position_rmse_m"].as_f64().unwrap_or(f64::NAN),
        a["position_rmse_observed_m"].as_f64().unwrap_or(f64::NAN),
        a["max_position_error_m"].as_f64().unwrap_or(f64::NAN),
        a["tracking_rmse_m"].as_f64().unwrap_or(f64::NAN),
        a["anees"].as_f64().unwrap_or(f64::NAN),
        a["anees_bounds95"][0].as_f64().unwrap_or(f64::NAN),
        a["anees_bounds95"][1].as_f64().unwrap_or(f64::NAN),
        report["swaps"].as_array().map_or(0, Vec::len),
        report["restarts"].as_array().map_or(0, Vec::len),
    );
    out
}
