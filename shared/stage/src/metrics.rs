//! What each stage records (docs/design.md): service time, input age and age since
//! capture in hdrhistograms; deadline misses, dropped and rejected inputs.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, Context as _, Result};
use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use hdrhistogram::Histogram;
use lodestar_messages::{Invalid, Role, StageStats, Stamp};
use serde::{Deserialize, Serialize};

use crate::clock::now_ns;

/// Highest latency a histogram holds, ns (ten minutes).
const MAX_NS: u64 = 600_000_000_000;

/// An empty latency histogram, ns, of the bounds every stage records with.
pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_NS, 3).expect("valid histogram bounds")
}

/// A stage process's latency recording and counters.
#[derive(Clone)]
pub struct Metrics {
    stage: String,
    instance: u32,
    deadline_ns: u64,
    service: Histogram<u64>,
    input_age: Histogram<u64>,
    publish_age: Histogram<u64>,
    count: u64,
    deadline_misses: u64,
    dropped_inputs: u64,
    rejected_inputs: u64,
    rejections: BTreeMap<String, u64>,
    errors: BTreeMap<String, u64>,
    first_tick: Option<u64>,
    last_tick: Option<u64>,
    started_ns: u64,
    missed_ticks: Vec<u64>,
}

/// The most missed ticks a record lists (a run of hours keeps the first ones).
const MAX_MISSED_TICKS: usize = 100_000;
/// Missed ticks the list holds before it first grows.
const MISSED_TICKS_RESERVED: usize = 4096;

impl Metrics {
    /// Empty recording for `stage` instance `instance` with a deadline of `deadline_ns`.
    pub fn new(stage: &str, instance: u32, deadline_ns: u64) -> Self {
        Self {
            stage: stage.to_string(),
            instance,
            deadline_ns,
            service: histogram(),
            input_age: histogram(),
            publish_age: histogram(),
            count: 0,
            deadline_misses: 0,
            dropped_inputs: 0,
            rejected_inputs: 0,
            rejections: BTreeMap::new(),
            errors: BTreeMap::new(),
            first_tick: None,
            last_tick: None,
            started_ns: now_ns(),
            // Room for a flight's misses without growing in the loop.
            missed_ticks: Vec::with_capacity(MISSED_TICKS_RESERVED),
        }
    }

    /// An input arrived that was published at `publish_ns`.
    pub fn received(&mut self, publish_ns: u64) {
        let age = now_ns().saturating_sub(publish_ns).clamp(1, MAX_NS);
        let _ = self.input_age.record(age);
    }

    /// An output for `tick` went out: served from `start_ns`, its frame captured
    /// at `capture_ns`. Past the deadline since capture counts as a miss.
    /// Returns true on a miss.
    pub fn served(&mut self, tick: u64, start_ns: u64, capture_ns: u64) -> bool {
        let now = now_ns();
        let _ = self
            .service
            .record(now.saturating_sub(start_ns).clamp(1, MAX_NS));
        let age = now.saturating_sub(capture_ns).clamp(1, MAX_NS);
        let _ = self.publish_age.record(age);
        self.count += 1;
        self.first_tick.get_or_insert(tick);
        self.last_tick = Some(tick);
        let missed = age > self.deadline_ns;
        if missed {
            self.deadline_misses += 1;
            if self.missed_ticks.len() < MAX_MISSED_TICKS {
                self.missed_ticks.push(tick);
            }
        }
        missed
    }

    /// Counts a deadline miss that `served` cannot see (the source's late command).
    pub fn missed_deadline(&mut self) {
        self.deadline_misses += 1;
    }

    /// `n` inputs were overwritten or skipped before they could be served.
    pub fn dropped(&mut self, n: u64) {
        self.dropped_inputs += n;
    }

    /// A malformed input on `topic`.
    pub fn reject(&mut self, topic: &str, why: &Invalid) {
        self.rejected_inputs += 1;
        let key = format!("{topic}: {why}");
        let seen = self.rejections.entry(key.clone()).or_insert(0);
        *seen += 1;
        if *seen == 1 {
            eprintln!("lodestar-{}[{}]: rejected {key}", self.stage, self.instance);
        }
    }

    /// A transport error that did not stop the stage.
    pub fn note_error(&mut self, what: &str) {
        let seen = self.errors.entry(what.to_string()).or_insert(0);
        *seen += 1;
        if *seen == 1 {
            eprintln!("lodestar-{}[{}]: {what}", self.stage, self.instance);
        }
    }

    /// Counters so far: (served, deadline misses, dropped, rejected).
    pub fn counters(&self) -> (u64, u64, u64, u64) {
        (
            self.count,
            self.deadline_misses,
            self.dropped_inputs,
            self.rejected_inputs,
        )
    }

    /// The live summary published on the stats service.
    pub fn snapshot(&self, role: Role) -> StageStats {
        let us = |h: &Histogram<u64>, q: f64| {
            if h.is_empty() {
                0.0
            } else {
                h.value_at_quantile(q) as f64 / 1e3
            }
        };
        let max = |h: &Histogram<u64>| h.max() as f64 / 1e3;
        let mut s = StageStats {
            stamp: Stamp::new(self.instance, self.last_tick.unwrap_or(0), 0),
            role: role as u32,
            pid: std::process::id(),
            count: self.count,
            service_us: [
                us(&self.service, 0.5),
                us(&self.service, 0.9),
                us(&self.service, 0.99),
                us(&self.service, 0.999),
                max(&self.service),
            ],
            age_us: [
                us(&self.publish_age, 0.5),
                us(&self.publish_age, 0.99),
                max(&self.publish_age),
            ],
            deadline_misses: self.deadline_misses,
            dropped_inputs: self.dropped_inputs,
            rejected_inputs: self.rejected_inputs,
            last_tick: self.last_tick.unwrap_or(0),
            ..Default::default()
        };
        s.set_name(&self.stage);
        s
    }

    /// Everything recorded, for the file the launcher merges.
    pub fn record(&self, extra: serde_json::Value) -> StageRecord {
        StageRecord {
            stage: self.stage.clone(),
            instance: self.instance,
            pid: std::process::id(),
            deadline_us: self.deadline_ns / 1000,
            count: self.count,
            deadline_misses: self.deadline_misses,
            dropped_inputs: self.dropped_inputs,
            rejected_inputs: self.rejected_inputs,
            rejections: self.rejections.clone(),
            errors: self.errors.clone(),
            first_tick: self.first_tick,
            last_tick: self.last_tick,
            started_ns: self.started_ns,
            written_ns: now_ns(),
            service_ns: encode(&self.service),
            input_age_ns: encode(&self.input_age),
            age_since_capture_ns: encode(&self.publish_age),
            extra,
            missed_ticks: self.missed_ticks.clone(),
        }
    }
}

fn encode(h: &Histogram<u64>) -> String {
    let mut bytes = Vec::new();
    V2Serializer::new()
        .serialize(h, &mut bytes)
        .expect("serialising into memory cannot fail");
    const HEX: &[u8; 16] = b"0123456789abcdef";
    let mut text = String::with_capacity(2 * bytes.len());
    for b in bytes {
        text.push(HEX[(b >> 4) as usize] as char);
        text.push(HEX[(b & 15) as usize] as char);
    }
    text
}

/// Writes a stage's periodic records on a thread of its own, so the event
/// loop spends only a copy of its counters on them (no serialising, no file
/// system): the loop offers a copy, and one that comes while the previous
/// is still being written is skipped (the next one carries it).
pub struct RecordWriter {
    slot: Option<std::sync::mpsc::SyncSender<(Metrics, serde_json::Value)>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RecordWriter {
    /// A writer into `dir`; errors go to stderr with the stage's name.
    pub fn new(dir: std::path::PathBuf) -> Self {
        let (tx, rx) = std::sync::mpsc::sync_channel::<(Metrics, serde_json::Value)>(1);
        let thread = std::thread::Builder::new()
            .name("record-writer".into())
            .spawn(move || {
                crate::allocations::off_the_loop();
                for (metrics, extra) in rx {
                    if let Err(e) = metrics.record(extra).write(&dir) {
                        eprintln!("{}: periodic record: {e:#}", metrics.stage);
                    }
                }
            })
            .expect("a thread for the stage's records");
        Self {
            slot: Some(tx),
            thread: Some(thread),
        }
    }

    /// Offers a copy of the recording; skipped while the last is being written.
    pub fn offer(&self, metrics: &Metrics, extra: serde_json::Value) {
        if let Some(tx) = &self.slot {
            let _ = tx.try_send((metrics.clone(), extra));
        }
    }
}

impl Drop for RecordWriter {
    fn drop(&mut self) {
        self.slot = None; // ends the thread's loop once it has written what it holds
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Decodes a histogram written by [`StageRecord`].
pub fn decode(hex: &str) -> Result<Histogram<u64>> {
    if !hex.len().is_multiple_of(2) {
        return Err(anyhow!("histogram text has an odd length"));
    }
    let bytes = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16))
        .collect::<Result<Vec<u8>, _>>()
        .context("histogram text is not hex")?;
    Deserializer::new()
        .deserialize(&mut bytes.as_slice())
        .map_err(|e| anyhow!("histogram does not decode: {e:?}"))
}

/// One stage process's recording, as written to `DIR/stages/STAGE-INSTANCE.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageRecord {
    /// Stage name.
    pub stage: String,
    /// Instance number.
    pub instance: u32,
    /// OS process id.
    pub pid: u32,
    /// The deadline, µs.
    pub deadline_us: u64,
    /// Inputs served.
    pub count: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Inputs dropped.
    pub dropped_inputs: u64,
    /// Inputs rejected as malformed.
    pub rejected_inputs: u64,
    /// Rejections by topic and reason.
    pub rejections: BTreeMap<String, u64>,
    /// Transport errors by kind.
    pub errors: BTreeMap<String, u64>,
    /// First tick served.
    pub first_tick: Option<u64>,
    /// Last tick served.
    pub last_tick: Option<u64>,
    /// Process start, monotonic ns.
    pub started_ns: u64,
    /// When this record was written, monotonic ns.
    pub written_ns: u64,
    /// Service-time histogram (hdrhistogram V2, hex).
    pub service_ns: String,
    /// Input-age histogram (hdrhistogram V2, hex).
    pub input_age_ns: String,
    /// Age-since-capture-at-publish histogram (hdrhistogram V2, hex).
    pub age_since_capture_ns: String,
    /// Stage-specific figures.
    pub extra: serde_json::Value,
    /// The ticks whose output missed its deadline (the first 100,000): what
    /// a restart's outage window is checked against. Absent in older records.
    #[serde(default)]
    pub missed_ticks: Vec<u64>,
}

impl StageRecord {
    /// Writes the record atomically (temporary file, then rename), so a reader
    /// or a SIGKILL never leaves half a file.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join(format!("{}-{}.json", self.stage, self.instance));
        let tmp = dir.join(format!(".{}-{}.json.tmp", self.stage, self.instance));
        std::fs::write(&tmp, serde_json::to_vec(self)?)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &path)
            .with_context(|| format!("cannot rename to {}", path.display()))?;
        Ok(())
    }

    /// Reads a record.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))
    }
}
