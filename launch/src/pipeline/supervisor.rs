//! The processes of a run and what happens to them: start-up (downstream
//! first, so nothing the source sends is missed), swaps make before break
//! (the successor attaches in standby, the old instance hands over its state
//! and leaves), crash recovery (the replacement is handed the state the
//! launcher saw last), and the stop at the end.
//!
//! The supervisor works over a list of process names, not over the five
//! stages as such: a process named `NAME` runs `lodestar-NAME` from beside
//! the `lodestar` executable and takes requests and hand-overs on
//! `requests/NAME` and `handover/NAME`, so an optional process (a bridge)
//! joins by its name in the list and its binary. One swap or restart runs at
//! a time; the others wait in a queue, a restart ahead of the swaps.
//!
//! Warm spares (on unless `--spares off`): every process has a second
//! instance of the same binary started at launch, attached in standby at
//! nice +10, asleep until a hand-over names it. A swap or a restart promotes
//! it (its threads reniced by -10) instead of starting a process that must first load its
//! world or map; once the promotion is done a new spare is started in the
//! background. A spare that dies is replaced (three times at most).

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::process::ExitStatus;
use std::time::Duration;

use anyhow::{bail, Result};
use lodestar_messages::{padded, Handover, LauncherRequest, Role, StageRequest, Stamp};
use lodestar_stage::{now_ns, Bus, Output, PipelineConfig, Topic};

use super::evaluator::Trace;
use super::process::{self, describe, StageProcess, Start};
use super::recorder::{Recorder, Wake};
use super::recovery::recovery_handover;
use super::watchdog::Stall;

/// The five stages, in pipeline order.
pub const STAGES: [&str; 5] = ["source", "features", "ransac", "pkf", "control"];

/// Processes a run may add beside the five stages (docs/design.md: never
/// waited on, but supervised, swapped and restarted like the stages).
pub const BRIDGES: [&str; 2] = ["mavlink", super::foxglove::STAGE];

/// The bridges the run `config` describes enables, in the order they join
/// the supervisor's list after the stages. The list starts from its end, so
/// the MAVLink bridge (last) attaches first: a topic's publisher wakes its
/// listeners in the order they attached, and the autopilot's estimate is
/// the one that must not wait behind the others.
pub fn bridges(config: &PipelineConfig) -> Vec<String> {
    let mut out = Vec::new();
    if config.foxglove.is_some() {
        out.push(super::foxglove::STAGE.to_string());
    }
    if config.mavlink.is_some() {
        out.push("mavlink".to_string());
    }
    out
}

/// The stage that flies: it starts last, and its exit with code 0 ends the flight.
const SOURCE: &str = "source";

/// Longest a stage may take to come up (load the world and the map).
pub const STARTUP_NS: u64 = 300_000_000_000;

/// How long the processes have, each time they are told to stop, before the next signal.
const STOP_GRACE_NS: u64 = 3_000_000_000;

/// The most times one stage may die before the run gives up.
const MAX_RESTARTS: u32 = 5;

/// The most times one stage's spare may die before the stage goes without one.
const MAX_SPARE_FAILURES: u32 = 3;

/// What replaces a process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Change {
    /// A fresh process takes over from a live one, which hands over its state.
    Swap,
    /// A fresh process takes over from a dead one, with the launcher's state.
    Restart,
}

impl Change {
    /// "swap" or "restart", as logs and `report.json` say.
    pub fn name(self) -> &'static str {
        match self {
            Change::Swap => "swap",
            Change::Restart => "restart",
        }
    }
}

/// A swap or a restart, as the report lists it.
#[derive(Clone, Debug)]
pub struct StageEvent {
    /// A swap or a restart.
    pub kind: Change,
    /// The stage.
    pub stage: String,
    /// Tick of the flight when it began.
    pub at_tick: u64,
    /// Tick when the successor took over.
    pub done_tick: u64,
    /// The instance that left (or died).
    pub from_instance: u32,
    /// The instance that took over.
    pub to_instance: u32,
    /// Wall time from start to take-over, ms.
    pub duration_ms: f64,
    /// Why (a restart's exit status).
    pub cause: String,
    /// Binary of the successor.
    pub binary: PathBuf,
    /// The successor was the stage's warm spare.
    pub promoted: bool,
    /// A restart: wall time from the launcher noticing the death to the
    /// successor serving, ms.
    pub detect_to_serving_ms: Option<f64>,
    /// A restart after `--kill-at`: wall time from the SIGKILL to the
    /// successor serving, ms.
    pub kill_to_serving_ms: Option<f64>,
}

/// A swap or restart waiting its turn.
#[derive(Clone, Debug)]
pub struct Pending {
    /// The stage.
    pub stage: String,
    /// A swap or a restart.
    pub kind: Change,
    /// The successor's binary; `None`: the stage's own.
    pub binary: Option<PathBuf>,
    /// The `lodestar swap` request to answer (its number), if any.
    pub reply: Option<u64>,
    /// The instance replaced; `None`: the one active when it starts.
    pub from: Option<u32>,
    /// Why, in words (as the report's `cause`).
    pub cause: String,
    /// A restart: when the launcher noticed the death (monotonic ns).
    pub detected_ns: Option<u64>,
}

impl Pending {
    /// A swap of `stage` for a fresh process of `binary` (default: its own).
    pub fn swap(stage: &str, binary: Option<PathBuf>, reply: Option<u64>, cause: String) -> Self {
        Self {
            stage: stage.to_string(),
            kind: Change::Swap,
            binary,
            reply,
            from: None,
            cause,
            detected_ns: None,
        }
    }
}

enum Phase {
    /// The successor is starting; waiting for its standby stats.
    Starting,
    /// The old instance was asked to hand over; waiting for it to exit.
    HandingOver,
}

/// The swap or restart in progress.
struct Operation {
    kind: Change,
    stage: String,
    successor: StageProcess,
    phase: Phase,
    /// When the phase began (the watchdog's clock for it).
    phase_ns: u64,
    started_ns: u64,
    at_tick: u64,
    from: u32,
    cause: String,
    reply: Option<u64>,
    promoted: bool,
    detected_ns: Option<u64>,
}

impl Operation {
    /// `q` begun at `tick`: `successor` (the spare when `promoted`) is to
    /// replace instance `from`.
    fn begin(q: Pending, successor: StageProcess, promoted: bool, from: u32, tick: u64) -> Self {
        let now = now_ns();
        Self {
            kind: q.kind,
            stage: q.stage,
            successor,
            phase: Phase::Starting,
            phase_ns: now,
            started_ns: now,
            at_tick: tick,
            from,
            cause: q.cause,
            reply: q.reply,
            promoted,
            detected_ns: q.detected_ns,
        }
    }
}

/// A stall and the process it names.
pub struct Stalled {
    /// What is stalled, where.
    pub stall: Stall,
    /// The instance waited on, if known.
    pub instance: Option<u32>,
    /// Its pid (0 if none).
    pub pid: u32,
}

/// The processes of a run, their swaps, restarts and stop.
pub struct Supervisor {
    /// The processes, in pipeline order (the source first).
    names: Vec<String>,
    config_path: PathBuf,
    out: PathBuf,
    cores: Vec<usize>,
    active: BTreeMap<String, StageProcess>,
    requests: BTreeMap<String, Output<StageRequest>>,
    handovers: BTreeMap<String, Output<Handover>>,
    reply: Output<LauncherRequest>,
    next_instance: u32,
    operation: Option<Operation>,
    queue: VecDeque<Pending>,
    restarts: BTreeMap<String, u32>,
    /// How long each process took to come up: a successor may take as long.
    startup_ns: BTreeMap<String, u64>,
    /// When the source was started, until its first tick.
    source_spawned: Option<u64>,
    /// When the source ended the flight (exit 0).
    flight_over_at: Option<u64>,
    events: Vec<StageEvent>,
    /// Whether each process gets a warm spare.
    spares_on: bool,
    /// The warm spare of each process, in standby.
    spares: BTreeMap<String, StageProcess>,
    /// How often each process's spare died.
    spare_failures: BTreeMap<String, u32>,
    /// Spares of a binary no longer active, told to stop, not yet reaped.
    retired: Vec<StageProcess>,
    /// When `kill` SIGKILLed each process, until its restart is done.
    killed_at: BTreeMap<String, u64>,
}

impl Supervisor {
    /// A supervisor of the processes `names` (pipeline order, the source
    /// first) of the run `config` describes, pinned to `cores`; it opens their
    /// request and hand-over ports on `bus`; with `spares`, each gets a warm spare.
    pub fn new(
        bus: &Bus,
        names: Vec<String>,
        config: &PipelineConfig,
        cores: &[usize],
        spares: bool,
    ) -> Result<Self> {
        let reply = bus.output(Topic::LauncherReply)?;
        let mut requests = BTreeMap::new();
        let mut handovers = BTreeMap::new();
        for s in &names {
            requests.insert(s.clone(), bus.output(Topic::Requests(s.clone()))?);
            handovers.insert(s.clone(), bus.output(Topic::Handover(s.clone()))?);
        }
        Ok(Self {
            names,
            config_path: config.out.join("pipeline.json"),
            out: config.out.clone(),
            cores: cores.to_vec(),
            active: BTreeMap::new(),
            requests,
            handovers,
            reply,
            next_instance: 1,
            operation: None,
            queue: VecDeque::new(),
            restarts: BTreeMap::new(),
            startup_ns: BTreeMap::new(),
            source_spawned: None,
            flight_over_at: None,
            events: Vec::new(),
            spares_on: spares,
            spares: BTreeMap::new(),
            spare_failures: BTreeMap::new(),
            retired: Vec::new(),
            killed_at: BTreeMap::new(),
        })
    }

    /// Starts instance 0 of every process, the last in the list first, each
    /// once the one before has attached every port (its first stats), the
    /// source last; with spares, each process's spare is up in standby before
    /// the next process starts (the source's before the source). On failure
    /// every process started is stopped.
    pub fn start_all(&mut self, recorder: &mut Recorder) -> Result<()> {
        let result = self.start_each(recorder);
        if result.is_err() {
            self.stop_all();
        }
        result
    }

    fn start_each(&mut self, recorder: &mut Recorder) -> Result<()> {
        let started = now_ns();
        for stage in self.names.clone().iter().rev() {
            let binary = process::default_binary(stage)?;
            let spare = if self.spares_on {
                Some(self.spawn_spare(stage, &binary)?)
            } else {
                None
            };
            if stage == SOURCE {
                if let Some(i) = spare {
                    self.wait_up(recorder, stage, i, started)?;
                }
            }
            let spawned = now_ns();
            let p = process::spawn(
                stage,
                0,
                &binary,
                &self.config_path,
                &self.out,
                &self.cores,
                Start::Active,
            )?;
            self.active.insert(stage.clone(), p);
            if stage == SOURCE {
                // Its start-up ends with its first tick (`note_progress`).
                self.source_spawned = Some(spawned);
                break;
            }
            self.wait_up(recorder, stage, 0, started)?;
            self.startup_ns.insert(stage.clone(), now_ns() - spawned);
            if let Some(i) = spare {
                self.wait_up(recorder, stage, i, started)?;
            }
        }
        Ok(())
    }

    /// Starts a spare of `stage` running `binary`; returns its instance.
    fn spawn_spare(&mut self, stage: &str, binary: &std::path::Path) -> Result<u32> {
        let instance = self.next_instance;
        self.next_instance += 1;
        let p = process::spawn(
            stage,
            instance,
            binary,
            &self.config_path,
            &self.out,
            &self.cores,
            Start::Spare,
        )?;
        self.spares.insert(stage.to_string(), p);
        Ok(instance)
    }

    /// Waits during start-up until instance `instance` of `stage` (active or
    /// spare) has sent its first stats; fails if it exits first or the
    /// start-up, begun at `started`, takes longer than [`STARTUP_NS`].
    fn wait_up(
        &mut self,
        recorder: &mut Recorder,
        stage: &str,
        instance: u32,
        started: u64,
    ) -> Result<()> {
        loop {
            recorder.drain();
            if recorder.stats(stage, instance).is_some() {
                return Ok(());
            }
            let p = [self.active.get_mut(stage), self.spares.get_mut(stage)]
                .into_iter()
                .flatten()
                .find(|p| p.instance == instance)
                .expect("just started");
            if let Some(status) = p.exited() {
                bail!(
                    "stage {stage} (instance {instance}) exited during start-up ({}):\n{}",
                    describe(&status),
                    p.log_tail()
                );
            }
            if now_ns() - started > STARTUP_NS {
                bail!("stage {stage} did not start within 300 s");
            }
            if recorder.wait(Duration::from_millis(50))? == Wake::Interrupted {
                bail!("interrupted while starting the pipeline");
            }
        }
    }

    /// Gives every process without a spare a new one (after a promotion, or
    /// a spare's death), of the binary it runs, and retires a spare whose
    /// binary is no longer the active one's (after a swap to another binary).
    /// Call it when no swap or restart is in progress: the spare loads in the
    /// background, at nice 10.
    pub fn ensure_spares(&mut self) -> Result<()> {
        if !self.spares_on || self.flight_over_at.is_some() {
            return Ok(());
        }
        for stage in self.names.clone() {
            let Some(binary) = self.active.get(&stage).map(|p| p.binary.clone()) else {
                continue;
            };
            if self.spares.get(&stage).is_some_and(|s| s.binary != binary) {
                let old = self.spares.remove(&stage).expect("listed");
                self.send_stop(&stage, old.instance);
                self.retired.push(old);
            }
            let failures = self.spare_failures.get(&stage).copied().unwrap_or(0);
            if self.spares.contains_key(&stage) || failures >= MAX_SPARE_FAILURES {
                continue;
            }
            let instance = self.spawn_spare(&stage, &binary)?;
            eprintln!("lodestar: spare of {stage}: starting instance {instance}");
        }
        Ok(())
    }

    /// Whether `stage` is one of the processes supervised.
    pub fn supervises(&self, stage: &str) -> bool {
        self.names.iter().any(|n| n == stage)
    }

    /// When the source ended the flight, if it has.
    pub fn flight_over_at(&self) -> Option<u64> {
        self.flight_over_at
    }

    /// A swap or restart is in progress.
    pub fn in_operation(&self) -> bool {
        self.operation.is_some()
    }

    /// No swap or restart in progress or waiting.
    pub fn idle(&self) -> bool {
        self.operation.is_none() && self.queue.is_empty()
    }

    /// The swaps and restarts done so far.
    pub fn events(&self) -> &[StageEvent] {
        &self.events
    }

    /// Notes the end of the source's start-up: its first tick in `trace`.
    pub fn note_progress(&mut self, trace: &Trace) {
        if trace.last_truth.is_some() {
            if let Some(at) = self.source_spawned.take() {
                self.startup_ns.insert(SOURCE.into(), now_ns() - at);
            }
        }
    }

    /// Queues a swap behind those waiting.
    pub fn enqueue(&mut self, swap: Pending) {
        self.queue.push_back(swap);
    }

    /// Answers a `lodestar swap` request that will not be served (result 1).
    pub fn refuse(&self, request: LauncherRequest) {
        let mut answer = request;
        answer.result = 1;
        let _ = self.reply.send(answer);
    }

    /// SIGKILLs the active instance of `stage` (`--kill-at`), a crash to recover from.
    pub fn kill(&mut self, stage: &str, tick: u64) {
        if let Some(p) = self.active.get(stage) {
            self.killed_at.insert(stage.to_string(), now_ns());
            eprintln!(
                "lodestar: SIGKILL to {stage} (instance {}) at tick {tick}",
                p.instance
            );
            p.signal(libc::SIGKILL);
        }
    }

    /// Looks at the processes that ended: the source at the end of the
    /// flight, an old instance that handed over, or a crash to recover from.
    pub fn reap(&mut self, tick: u64) -> Result<()> {
        self.reap_spares(tick);
        for (stage, p, status) in take_exited(&mut self.active) {
            let handing_over = self
                .operation
                .as_ref()
                .is_some_and(|o| o.stage == stage && matches!(o.phase, Phase::HandingOver));
            let swapped_out = handing_over
                && self
                    .operation
                    .as_ref()
                    .is_some_and(|o| o.kind == Change::Swap);
            if stage == SOURCE && status.code() == Some(0) && !swapped_out {
                self.flight_over_at.get_or_insert(now_ns());
                continue;
            }
            if handing_over && status.code() == Some(0) {
                continue; // it handed over and left, as asked
            }
            self.recover(stage, p, status, tick)?;
        }
        Ok(())
    }

    /// Drops the spares that died (`ensure_spares` replaces them) and reaps
    /// the retired ones that left.
    fn reap_spares(&mut self, tick: u64) {
        for (stage, p, status) in take_exited(&mut self.spares) {
            if self.flight_over_at.is_some() {
                continue;
            }
            *self.spare_failures.entry(stage.clone()).or_insert(0) += 1;
            eprintln!(
                "lodestar: the spare of {stage} (instance {}) died at tick {tick} ({}):\n{}",
                p.instance,
                describe(&status),
                p.log_tail()
            );
        }
        self.retired.retain_mut(|p| p.exited().is_none());
    }

    /// Crash recovery: instance `dead` of `stage` ended with `status` at
    /// `tick`, unasked. Mid-swap, the swap's successor takes over instead,
    /// from the launcher's state; otherwise a replacement of the same binary
    /// is queued ahead of everything else. After the flight nothing is
    /// restarted; a stage that dies more than five times fails the run.
    fn recover(
        &mut self,
        stage: String,
        dead: StageProcess,
        status: ExitStatus,
        tick: u64,
    ) -> Result<()> {
        if let Some(o) = self.operation.as_mut().filter(|o| o.stage == stage) {
            o.kind = Change::Restart;
            o.cause = describe(&status);
            o.phase = Phase::Starting;
            o.phase_ns = now_ns();
            return Ok(());
        }
        if self.flight_over_at.is_some() {
            return Ok(());
        }
        let count = self.restarts.entry(stage.clone()).or_insert(0);
        *count += 1;
        if *count > MAX_RESTARTS {
            bail!(
                "stage {stage} died {count} times; last ({}):\n{}",
                describe(&status),
                dead.log_tail()
            );
        }
        eprintln!(
            "lodestar: stage {stage} (instance {}) died at tick {tick} ({}); restarting",
            dead.instance,
            describe(&status)
        );
        self.queue.push_front(Pending {
            stage,
            kind: Change::Restart,
            binary: Some(dead.binary.clone()),
            reply: None,
            from: Some(dead.instance),
            cause: describe(&status),
            detected_ns: Some(now_ns()),
        });
        Ok(())
    }

    /// Moves the swap or restart in progress on: once its successor is up in
    /// standby, the old instance is asked to hand over (a swap) or the
    /// successor is given the launcher's state (a restart); once the
    /// successor is active and the old instance gone, it is done. Returns
    /// whether it finished now.
    pub fn advance(&mut self, recorder: &Recorder, config: &PipelineConfig) -> Result<bool> {
        let Some(o) = self.operation.as_mut() else {
            return Ok(false);
        };
        let role = recorder
            .stats(&o.stage, o.successor.instance)
            .map(|s| s.role);
        if let Some(status) = o.successor.exited() {
            bail!(
                "the successor of {} exited before taking over ({}):\n{}",
                o.stage,
                describe(&status),
                o.successor.log_tail()
            );
        }
        match o.phase {
            Phase::Starting if role.is_some() => {
                let old = self.active.get(&o.stage).map(|p| p.instance);
                match (o.kind, old) {
                    (Change::Swap, Some(old)) => {
                        self.requests[&o.stage].send(StageRequest {
                            stamp: Stamp::new(0, 0, 0),
                            target_instance: old,
                            action: StageRequest::HAND_OVER,
                            successor: o.successor.instance,
                            _pad: 0,
                        })?;
                    }
                    _ => {
                        let h = recovery_handover(
                            &o.stage,
                            &recorder.trace,
                            config,
                            o.successor.instance,
                        );
                        self.handovers[&o.stage].send(h)?;
                    }
                }
                o.phase = Phase::HandingOver;
                o.phase_ns = now_ns();
                Ok(false)
            }
            Phase::HandingOver => {
                let took_over = role == Some(Role::Active as u32);
                let old_gone = self
                    .active
                    .get_mut(&o.stage)
                    .is_none_or(|p| p.exited().is_some());
                if !(took_over && old_gone) {
                    return Ok(false);
                }
                let o = self.operation.take().expect("in progress");
                self.complete(o, recorder.trace.current_tick());
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// The successor of `o` has taken over at tick `done_tick`.
    fn complete(&mut self, o: Operation, done_tick: u64) {
        let event = StageEvent {
            kind: o.kind,
            stage: o.stage.clone(),
            at_tick: o.at_tick,
            done_tick,
            from_instance: o.from,
            to_instance: o.successor.instance,
            duration_ms: (now_ns() - o.started_ns) as f64 / 1e6,
            cause: o.cause.clone(),
            binary: o.successor.binary.clone(),
            promoted: o.promoted,
            detect_to_serving_ms: o.detected_ns.map(|d| (now_ns() - d) as f64 / 1e6),
            kill_to_serving_ms: match o.kind {
                Change::Restart => self
                    .killed_at
                    .remove(&o.stage)
                    .map(|k| (now_ns() - k) as f64 / 1e6),
                Change::Swap => None,
            },
        };
        eprintln!(
            "lodestar: {} of {} done: instance {}{} took over at tick {} in {:.0} ms",
            event.kind.name(),
            event.stage,
            event.to_instance,
            if event.promoted { " (the spare)" } else { "" },
            event.done_tick,
            event.duration_ms
        );
        if let Some(r) = o.reply {
            let _ = self.reply.send(LauncherRequest {
                stamp: Stamp::new(0, r, 0),
                stage: padded(&o.stage),
                result: 0,
                at_tick: event.done_tick,
                ..Default::default()
            });
        }
        if let Some(mut old) = self.active.insert(o.stage.clone(), o.successor) {
            let _ = old.child.wait();
        }
        self.events.push(event);
    }

    /// The swap or restart in progress, when its phase has not ended within
    /// `stall_ns` at `now` (a successor may take three times as long to come
    /// up as the first instance did); the flight is at `tick`.
    pub fn stalled_operation(&self, now: u64, stall_ns: u64, tick: u64) -> Option<Stalled> {
        let o = self.operation.as_ref()?;
        let allowed = match o.phase {
            Phase::Starting => {
                stall_ns.max(3 * self.startup_ns.get(&o.stage).copied().unwrap_or(0))
            }
            Phase::HandingOver => stall_ns,
        };
        if now - o.phase_ns <= allowed {
            return None;
        }
        let missing = match o.phase {
            Phase::Starting => format!(
                "its successor (instance {}) did not come up in standby within {:.1} s",
                o.successor.instance,
                allowed as f64 / 1e9
            ),
            Phase::HandingOver => format!(
                "the {} to instance {} did not complete within {:.1} s",
                if o.kind == Change::Swap {
                    "hand-over"
                } else {
                    "take-over"
                },
                o.successor.instance,
                allowed as f64 / 1e9
            ),
        };
        // A swap's old instance, asked to hand over and still there, is the one waited on.
        let old = self
            .active
            .get(&o.stage)
            .filter(|_| matches!(o.phase, Phase::HandingOver) && o.kind == Change::Swap);
        let (instance, pid) = old.map_or((o.successor.instance, o.successor.child.id()), |p| {
            (p.instance, p.child.id())
        });
        Some(Stalled {
            stall: Stall {
                stage: o.stage.clone(),
                tick,
                missing,
            },
            instance: Some(instance),
            pid,
        })
    }

    /// The active process `stall` names.
    pub fn waited_on(&self, stall: Stall) -> Stalled {
        let p = self.active.get(&stall.stage);
        Stalled {
            instance: p.map(|p| p.instance),
            pid: p.map_or(0, |p| p.child.id()),
            stall,
        }
    }

    /// Starts the next swap or restart waiting, if none is in progress, with
    /// its successor in standby; the flight is at `tick`. A restart that
    /// cannot start fails the run; a swap that cannot is answered and dropped.
    pub fn begin_next(&mut self, tick: u64) -> Result<()> {
        if self.operation.is_some() {
            return Ok(());
        }
        let Some(q) = self.queue.pop_front() else {
            return Ok(());
        };
        let binary = match q.binary.clone() {
            Some(b) => b,
            None => process::default_binary(&q.stage)?,
        };
        let from = q
            .from
            .or_else(|| self.active.get(&q.stage).map(|p| p.instance))
            .unwrap_or(0);
        if let Some(spare) = self.take_spare(&q.stage, &binary) {
            eprintln!(
                "lodestar: {} of {} at tick {tick}: promoting the spare, instance {}",
                q.kind.name(),
                q.stage,
                spare.instance
            );
            self.operation = Some(Operation::begin(q, spare, true, from, tick));
            return Ok(());
        }
        let instance = self.next_instance;
        self.next_instance += 1;
        eprintln!(
            "lodestar: {} of {} at tick {tick}: starting instance {instance}",
            q.kind.name(),
            q.stage
        );
        match process::spawn(
            &q.stage,
            instance,
            &binary,
            &self.config_path,
            &self.out,
            &self.cores,
            Start::Standby,
        ) {
            Ok(successor) => {
                self.operation = Some(Operation::begin(q, successor, false, from, tick));
                Ok(())
            }
            Err(e) => {
                eprintln!("lodestar: {} of {} failed: {e:#}", q.kind.name(), q.stage);
                if let Some(r) = q.reply {
                    let _ = self.reply.send(LauncherRequest {
                        stamp: Stamp::new(0, r, 0),
                        stage: padded(&q.stage),
                        result: 2,
                        ..Default::default()
                    });
                }
                match q.kind {
                    Change::Restart => Err(e),
                    Change::Swap => Ok(()),
                }
            }
        }
    }

    /// The spare of `stage`, out of the spares, if it runs `binary` and is
    /// alive; its threads' nice moved back by [`process::SPARE_NICE`] to serve.
    fn take_spare(&mut self, stage: &str, binary: &std::path::Path) -> Option<StageProcess> {
        let mut spare = self.spares.remove(stage)?;
        if spare.binary != binary || spare.exited().is_some() {
            self.spares.insert(stage.to_string(), spare);
            return None;
        }
        if let Err(e) = spare.renice_by(-process::SPARE_NICE) {
            eprintln!(
                "lodestar: the spare of {stage} serves {} nicer than it should: {e:#}",
                process::SPARE_NICE
            );
        }
        Some(spare)
    }

    /// Stops everything: the successor of a swap or restart in progress
    /// (SIGTERM, SIGKILL after 3 s: a stopped or wedged one ignores SIGTERM),
    /// then every active process.
    pub fn shutdown(&mut self) {
        if let Some(mut o) = self.operation.take() {
            o.successor.signal(libc::SIGTERM);
            let deadline = now_ns() + STOP_GRACE_NS;
            while o.successor.exited().is_none() && now_ns() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            if o.successor.exited().is_none() {
                o.successor.signal(libc::SIGKILL);
            }
            let _ = o.successor.child.wait();
        }
        self.stop_all();
    }

    /// Asks `instance` of `stage` to stop.
    fn send_stop(&self, stage: &str, instance: u32) {
        if let Some(out) = self.requests.get(stage) {
            let _ = out.send(StageRequest {
                stamp: Stamp::new(0, 0, 0),
                target_instance: instance,
                action: StageRequest::STOP,
                successor: 0,
                _pad: 0,
            });
        }
    }

    /// Asks every active process and spare to stop, then SIGTERM, then
    /// SIGKILL, and reaps them.
    fn stop_all(&mut self) {
        let mut all: Vec<(String, StageProcess)> = std::mem::take(&mut self.active)
            .into_iter()
            .chain(std::mem::take(&mut self.spares))
            .collect();
        all.extend(
            std::mem::take(&mut self.retired)
                .into_iter()
                .map(|p| (String::new(), p)),
        );
        for (stage, p) in &all {
            self.send_stop(stage, p.instance);
        }
        let deadline = now_ns() + STOP_GRACE_NS;
        let mut termed = false;
        loop {
            let all_done = all.iter_mut().all(|(_, p)| p.exited().is_some());
            if all_done {
                break;
            }
            if now_ns() > deadline {
                if termed {
                    for (_, p) in &all {
                        p.signal(libc::SIGKILL);
                    }
                    break;
                }
                for (_, p) in &all {
                    p.signal(libc::SIGTERM);
                }
                termed = true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        for (_, p) in &mut all {
            let _ = p.child.wait();
        }
    }
}

/// Takes the processes of `processes` that have exited out of it, each with
/// its name and exit status.
fn take_exited(
    processes: &mut BTreeMap<String, StageProcess>,
) -> Vec<(String, StageProcess, ExitStatus)> {
    let died: Vec<(String, ExitStatus)> = processes
        .iter_mut()
        .filter_map(|(name, p)| p.exited().map(|s| (name.clone(), s)))
        .collect();
    died.into_iter()
        .map(|(name, status)| {
            let p = processes.remove(&name).expect("listed");
            (name, p, status)
        })
        .collect()
}
