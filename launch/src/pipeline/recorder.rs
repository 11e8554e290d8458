//! What the launcher hears on the bus: the flight (truth, ticks, matches,
//! fixes, estimates, commands) drained into the [`Trace`] the report is built
//! from, the stages' latest stats (a successor's role says when it is up and
//! when it has taken over), and the requests of `lodestar swap`.
//!
//! The launcher sleeps on one WaitSet over all of them and its children's
//! deaths (the [`Doorbell`]) and drains everything on each wake-up; it never
//! polls.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{anyhow, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::{WaitSetGuard, WaitSetRunResult};
use lodestar_messages::{
    Command, EstimateMsg, Fix, LauncherRequest, Matches, StageStats, Tick, Truth,
};
use lodestar_stage::bus::Svc;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::{Bus, Input, PipelineConfig, Topic};

use super::child_exits::ChildExits;
use super::evaluator::Trace;

/// The services the launcher listens to.
const TOPICS: [Topic; 8] = [
    Topic::Truth,
    Topic::Ticks,
    Topic::Fixes,
    Topic::Estimates,
    Topic::Commands,
    Topic::Matches,
    Topic::Stats,
    Topic::Launcher,
];

/// The launcher's one WaitSet and the listeners of every service it hears.
///
/// It lives outside the [`Recorder`] because the WaitSet's attachments
/// borrow both it and the listeners.
pub struct Doorbell {
    waitset: WaitSet<Svc>,
    listeners: Vec<Listener<Svc>>,
    /// Rings when a child process ends.
    child_exits: ChildExits,
}

impl Doorbell {
    /// Listeners on the launcher's services of `bus`, the SIGCHLD signalfd
    /// (SIGCHLD is blocked from here on), and the WaitSet.
    pub fn new(bus: &Bus) -> Result<Self> {
        let listeners = TOPICS
            .iter()
            .map(|t| bus.listener(t))
            .collect::<Result<Vec<_>>>()?;
        let waitset = WaitSetBuilder::new()
            .create::<Svc>()
            .map_err(|e| anyhow!("cannot create the launcher's WaitSet: {e:?}"))?;
        Ok(Self {
            waitset,
            listeners,
            child_exits: ChildExits::new()?,
        })
    }
}

/// Why the launcher woke up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wake {
    /// A message arrived, or the timeout passed.
    Ready,
    /// SIGINT or SIGTERM: the run is to stop.
    Interrupted,
}

/// The launcher's subscriptions and what it made of them.
pub struct Recorder<'a> {
    doorbell: &'a Doorbell,
    _attached: Vec<WaitSetGuard<'a, 'a, Svc>>,
    truth: Input<Truth>,
    ticks: Input<Tick>,
    fixes: Input<Fix>,
    estimates: Input<EstimateMsg>,
    commands: Input<Command>,
    matches: Input<Matches>,
    stats_in: Input<StageStats>,
    requests: Input<LauncherRequest>,
    /// Counts the malformed messages the launcher rejects.
    metrics: Metrics,
    /// The flight as heard so far.
    pub trace: Trace,
    /// The newest stats of each (stage, instance).
    stats: BTreeMap<(String, u32), StageStats>,
}

impl<'a> Recorder<'a> {
    /// Subscribes on `bus` and attaches the doorbell's listeners to its WaitSet.
    pub fn new(bus: &Bus, doorbell: &'a Doorbell, config: &PipelineConfig) -> Result<Self> {
        let truth = bus.input(Topic::Truth, 512)?;
        let ticks = bus.input(Topic::Ticks, 64)?;
        let fixes = bus.input(Topic::Fixes, 64)?;
        let estimates = bus.input(Topic::Estimates, 64)?;
        let commands = bus.input(Topic::Commands, 64)?;
        let matches = bus.input(Topic::Matches, 4)?;
        let stats_in = bus.input(Topic::Stats, 512)?;
        let requests = bus.input(Topic::Launcher, 16)?;
        let attached = doorbell
            .listeners
            .iter()
            .map(|l| {
                doorbell
                    .waitset
                    .attach_notification(l)
                    .map_err(|e| anyhow!("cannot attach: {e:?}"))
            })
            .chain(std::iter::once(
                doorbell
                    .waitset
                    .attach_notification(&doorbell.child_exits)
                    .map_err(|e| anyhow!("cannot attach the SIGCHLD signalfd: {e:?}")),
            ))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            doorbell,
            _attached: attached,
            truth,
            ticks,
            fixes,
            estimates,
            commands,
            matches,
            stats_in,
            requests,
            metrics: Metrics::new("launcher", 0, config.tick_ns()),
            trace: Trace {
                no_truth: config.replay.as_ref().is_some_and(|r| !r.truth),
                camera: Some(lodestar_geometry::PinholeCamera::new(
                    config.camera.fx,
                    config.camera.fy,
                    config.camera.cx,
                    config.camera.cy,
                )),
                frame_filter: Some((config.pkf(), config.fix_noise.white_scale)),
                ..Trace::default()
            },
            stats: BTreeMap::new(),
        })
    }

    /// Sleeps until a message arrives, a child process ends or `timeout` passes.
    pub fn wait(&self, timeout: Duration) -> Result<Wake> {
        let r = self
            .doorbell
            .waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow!("launcher WaitSet: {e:?}"))?;
        for l in &self.doorbell.listeners {
            let _ = l.try_wait(|_| {});
        }
        self.doorbell.child_exits.clear();
        Ok(
            if matches!(
                r,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
            ) {
                Wake::Interrupted
            } else {
                Wake::Ready
            },
        )
    }

    /// Takes every message that arrived into the trace and the stats.
    pub fn drain(&mut self) {
        let (trace, metrics) = (&mut self.trace, &mut self.metrics);
        for t in self.truth.drain(metrics) {
            trace.truth(&t);
        }
        for t in self.ticks.drain(metrics) {
            trace.tick(&t);
        }
        for f in self.fixes.drain(metrics) {
            trace.fix(&f);
        }
        for e in self.estimates.drain(metrics) {
            trace.estimate(&e);
        }
        for c in self.commands.drain(metrics) {
            trace.command(&c);
        }
        while let Some(m) = self.matches.next_valid(metrics) {
            trace.matches(m.payload());
        }
        for s in self.stats_in.drain(metrics) {
            self.stats.insert((s.name(), s.stamp.instance), s);
        }
    }

    /// The requests of `lodestar swap` that arrived since the last call.
    pub fn swap_requests(&mut self) -> Vec<LauncherRequest> {
        self.requests.drain(&mut self.metrics)
    }

    /// The newest stats of instance `instance` of `stage`, if any came.
    pub fn stats(&self, stage: &str, instance: u32) -> Option<&StageStats> {
        self.stats.get(&(stage.to_string(), instance))
    }
}
