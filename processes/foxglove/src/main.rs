//! `lodestar-foxglove`: the Foxglove bridge beside the five stages. It
//! serves the flight live over the Foxglove WebSocket protocol and/or
//! records it to an MCAP file (zstd chunks), in the SDK's well-known schemas:
//! the camera frame (rate-limited), the frame-to-map inliers, each fix, the
//! estimate with its covariance, the truth and reference, the error and
//! sigma per tick, and every stage's latency and deadline counters.
//!
//! Nothing waits on it: it subscribes like the evaluator does, copies what
//! it needs and lets go of each sample at once, and hands the encoding and
//! the sinks to a worker thread (`sinks`) through a bounded queue that drops
//! rather than blocks. It runs at a lower CPU priority than the stages.

mod convert;
mod sinks;

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use lodestar_messages::{CorrespondenceMsg, EstimateMsg, Fix, Matches, StageStats, Truth};
use lodestar_stage::{
    main_of, now_ns, Context, Flow, FoxgloveConfig, FrameInput, Harness, Input, Stage, Topic,
};
use sinks::{Item, Outlet, SinkSettings};

/// Stats are sent to Foxglove this often, ns.
const STATS_NS: u64 = 1_000_000_000;
/// Frames' matches and truths kept to pair with a later fix or estimate.
const PAIRING: usize = 16;

/// The newest ticks handled per kind; `None` before the first.
#[derive(Clone, Copy, Debug, Default)]
struct Served {
    estimate: Option<u64>,
    fix: Option<u64>,
    truth: Option<u64>,
}

impl Served {
    fn to_state(self) -> Vec<f64> {
        [self.estimate, self.fix, self.truth]
            .iter()
            .map(|t| t.map_or(-1.0, |t| t as f64))
            .collect()
    }

    fn from_state(state: &[f64]) -> Self {
        let at = |i: usize| state.get(i).filter(|v| **v >= 0.0).map(|v| *v as u64);
        Self {
            estimate: at(0),
            fix: at(1),
            truth: at(2),
        }
    }
}

/// `FILE.mcap` for the first instance, `FILE.N.mcap` for instance N.
fn segment_path(record: &Path, instance: u32) -> PathBuf {
    if instance == 0 {
        return record.to_path_buf();
    }
    let stem = record
        .file_stem()
        .map_or("recording".into(), |s| s.to_string_lossy().into_owned());
    record.with_file_name(format!("{stem}.{instance}.mcap"))
}

struct Bridge {
    settings: SinkSettings,
    outlet: Option<Outlet>,
    frames: FrameInput,
    matches: Input<Matches>,
    fixes: Input<Fix>,
    estimates: Input<EstimateMsg>,
    truth: Input<Truth>,
    stats: Input<StageStats>,
    served: Served,
    image_every: u64,
    last_image: Option<u64>,
    intrinsics: [f64; 4],
    recent_matches: VecDeque<(u64, Vec<CorrespondenceMsg>)>,
    recent_truth: VecDeque<Truth>,
    latest_stats: BTreeMap<(String, u32), StageStats>,
    stats_at: u64,
}

impl Bridge {
    fn new(h: &mut Harness, standby: bool) -> Result<Self> {
        let config = h.config().clone();
        let Some(fox) = config.foxglove.clone() else {
            bail!("pipeline config has no foxglove section: nothing to serve or record");
        };
        let FoxgloveConfig {
            address, record, ..
        } = &fox;
        for t in [
            Topic::Frames,
            Topic::Matches,
            Topic::Fixes,
            Topic::Estimates,
            Topic::Truth,
            Topic::Stats,
        ] {
            h.wake_on(&t);
        }
        let settings = SinkSettings {
            address: address.clone(),
            record: record.as_ref().map(|r| segment_path(r, h.bus().instance())),
            world: config.world.clone(),
            inlier_px: lodestar_geometry::PoseOptions::default().threshold_px,
            retry_bind: standby,
        };
        // The first instance opens its sinks before it reports in, so a port
        // in use or an unwritable file fails the launch with the reason; a
        // successor opens them when it takes over (its predecessor holds the port).
        let outlet = if standby {
            None
        } else {
            Some(Outlet::start(settings.clone(), true)?)
        };
        let bus = h.bus();
        let c = config.camera;
        Ok(Self {
            settings,
            outlet,
            frames: bus.frame_input()?,
            matches: bus.input(Topic::Matches, 4)?,
            fixes: bus.input(Topic::Fixes, 64)?,
            estimates: bus.input(Topic::Estimates, 64)?,
            truth: bus.input(Topic::Truth, 512)?,
            stats: bus.input(Topic::Stats, 512)?,
            served: Served::default(),
            image_every: fox.image_every_ticks(config.dt),
            last_image: None,
            intrinsics: [c.fx, c.fy, c.cx, c.cy],
            recent_matches: VecDeque::new(),
            recent_truth: VecDeque::new(),
            latest_stats: BTreeMap::new(),
            stats_at: now_ns(),
        })
    }

    fn outlet(&mut self) -> Result<&Outlet> {
        if self.outlet.is_none() {
            self.outlet = Some(Outlet::start(self.settings.clone(), false)?);
        }
        let outlet = self.outlet.as_ref().expect("started");
        if let Some(e) = outlet.failure() {
            bail!("{e}");
        }
        Ok(outlet)
    }
}

fn newer(last: Option<u64>, tick: u64) -> bool {
    last.is_none_or(|l| tick > l)
}

impl Stage for Bridge {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        self.outlet()?;
        let start = now_ns();
        let outlet = self.outlet.as_ref().expect("started");
        if let Some(frame) = self.frames.latest(ctx.metrics) {
            let h = *frame.user_header();
            self.intrinsics = h.intrinsics;
            let due = self
                .last_image
                .is_none_or(|l| h.stamp.tick >= l + self.image_every);
            if due {
                // Copied out, and the sample let go of at once.
                let pixels = frame.payload().to_vec();
                drop(frame);
                self.last_image = Some(h.stamp.tick);
                outlet.offer(Item::Image {
                    capture_ns: h.stamp.capture_ns,
                    width: h.width,
                    height: h.height,
                    pixels,
                });
            }
        }
        while let Some(m) = self.matches.next_valid(ctx.metrics) {
            let m = m.payload();
            keep_recent(
                &mut self.recent_matches,
                (m.stamp.tick, m.entries().to_vec()),
            );
        }
        for t in self.truth.drain(ctx.metrics) {
            if !newer(self.served.truth, t.stamp.tick) {
                continue;
            }
            self.served.truth = Some(t.stamp.tick);
            outlet.offer(Item::Truth(t));
            keep_recent(&mut self.recent_truth, t);
        }
        for f in self.fixes.drain(ctx.metrics) {
            if !newer(self.served.fix, f.stamp.tick) {
                continue;
            }
            self.served.fix = Some(f.stamp.tick);
            let matches = self
                .recent_matches
                .iter()
                .find(|(t, _)| *t == f.stamp.tick)
                .map(|(_, m)| m.clone())
                .unwrap_or_default();
            outlet.offer(Item::Fix(Box::new(f), matches, self.intrinsics));
        }
        for e in self.estimates.drain(ctx.metrics) {
            let tick = e.stamp.tick;
            if !newer(self.served.estimate, tick) {
                continue;
            }
            self.served.estimate = Some(tick);
            if let Some(t) = self.recent_truth.iter().find(|t| t.stamp.tick == tick) {
                let value = convert::accuracy(tick, &t.state, &e.x, &e.p);
                outlet.offer(Item::Accuracy(e.stamp.capture_ns, value));
            }
            outlet.offer(Item::Estimate(Box::new(e)));
            ctx.metrics.served(tick, start, e.stamp.capture_ns);
        }
        for s in self.stats.drain(ctx.metrics) {
            self.latest_stats.insert((s.name(), s.stamp.instance), s);
        }
        let now = now_ns();
        if now >= self.stats_at && !self.latest_stats.is_empty() {
            self.stats_at = now + STATS_NS;
            // A process that left is dropped from the table once it says so.
            self.latest_stats
                .retain(|_, s| s.role != lodestar_messages::Role::Leaving as u32);
            let rows = self.latest_stats.values().copied().collect();
            outlet.offer(Item::Stats(now, rows));
        }
        Ok(Flow::Continue)
    }

    fn last_tick(&self) -> Option<u64> {
        self.served.estimate
    }

    fn handover_state(&self) -> Vec<f64> {
        self.served.to_state()
    }

    fn take_over(&mut self, _last_tick: Option<u64>, state: &[f64]) -> Result<()> {
        self.served = Served::from_state(state);
        Ok(())
    }

    fn refresh(&self) {}

    fn finish(&mut self) {
        if let Some(o) = self.outlet.as_mut() {
            o.close();
        }
    }

    fn extra(&self) -> serde_json::Value {
        let progress = self.outlet.as_ref().map(Outlet::progress);
        serde_json::json!({
            "recording": progress.as_ref().filter(|p| p.path.is_some()),
            "websocket": {
                "address": self.settings.address,
                "port": progress.as_ref().and_then(|p| p.port),
            },
            "logged": progress.as_ref().map(|p| p.messages.clone()),
            "dropped": progress.as_ref().map(|p| p.dropped.clone()),
            "error": progress.as_ref().and_then(|p| p.error.clone()),
        })
    }
}

/// Appends `item` to `recent`, keeping the newest [`PAIRING`].
fn keep_recent<T>(recent: &mut VecDeque<T>, item: T) {
    recent.push_back(item);
    if recent.len() > PAIRING {
        recent.pop_front();
    }
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("foxglove", |h| {
        let standby = h.standby();
        Bridge::new(h, standby)
    });
}
