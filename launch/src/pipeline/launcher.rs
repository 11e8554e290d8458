//! The launcher of `lodestar run`: it starts the processes, serves the flight
//! (swap requests, the schedule's swaps and kills, crash recovery, the
//! progress watchdog) until the flight ends, is interrupted or stalls, and
//! finishes: stops everyone and writes `report.json`, `trace.csv` and the
//! plots. What it hears goes through the [`Recorder`]; what it does to the
//! processes, through the [`Supervisor`].

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use lodestar_messages::unpadded;
use lodestar_stage::bus::Svc;
use lodestar_stage::wake::WakeBoard;
use lodestar_stage::{now_ns, Bus, PipelineConfig};

use super::recorder::{Doorbell, Recorder, Wake};
use super::schedule::Schedule;
use super::supervisor::{Pending, Stalled, Supervisor, STAGES, STARTUP_NS};
use super::watchdog::{self, Stall, Watchdog};
use super::{plots, report};

/// What the run's flags ask of the launcher, checked (`lodestar run`,
/// `lodestar record`).
#[derive(Clone, Debug)]
pub struct LaunchOptions {
    /// CPUs to pin the processes to.
    pub cores: Vec<usize>,
    /// Processes to supervise beside the five stages (`--mavlink`; see
    /// [`BRIDGES`](super::supervisor::BRIDGES)).
    pub bridges: Vec<String>,
    /// Swaps at ticks (`--swap-at STAGE@TICK`).
    pub swap_at: Vec<(String, u64)>,
    /// SIGKILLs at ticks (`--kill-at STAGE@TICK`).
    pub kill_at: Vec<(String, u64)>,
    /// Seconds without progress before the run is stopped (`--stall-timeout`).
    pub stall_timeout_s: f64,
    /// Whether each process (stage or bridge) gets a warm spare (`--spares on|off`).
    pub spares: bool,
}

/// Once the source has ended the flight, how long the last messages have to come in.
const LAST_MESSAGES_NS: u64 = 500_000_000;

/// Flies the run `config` describes: start, serve, finish. Returns the
/// per-stage table.
pub fn launch(args: &LaunchOptions, config: &PipelineConfig) -> Result<String> {
    check_not_running(&config.run)?;
    // A fresh wake board: one left by a crashed run of this name holds
    // slots of dead processes.
    WakeBoard::remove(&config.run);
    let flown = fly(args, config);
    // The stages have exited (or never started): nothing sleeps on it now.
    WakeBoard::remove(&config.run);
    flown
}

/// [`launch`] after the checks, between the wake board's removals.
fn fly(args: &LaunchOptions, config: &PipelineConfig) -> Result<String> {
    let bus = Bus::new(&config.run, "launcher", std::process::id())?;
    let (cleaned, failed) = bus.clean_up_dead_nodes();
    if cleaned + failed > 0 {
        eprintln!(
            "lodestar: removed what {cleaned} dead process(es) left in shared memory ({failed} could not be removed)"
        );
    }
    let doorbell = Doorbell::new(&bus)?;
    let mut launcher = Launcher::start(args, config, &bus, &doorbell)?;
    let ending = launcher.serve();
    launcher.finish(ending)
}

/// How the flight ended.
enum Ending {
    /// The source flew the last tick and the last messages came in.
    Finished,
    /// SIGINT or SIGTERM.
    Interrupted,
    /// The watchdog stopped it: what stalled and the message saying so.
    Stalled(Stall, String),
}

/// A run in flight.
struct Launcher<'a> {
    args: &'a LaunchOptions,
    config: &'a PipelineConfig,
    recorder: Recorder<'a>,
    supervisor: Supervisor,
    schedule: Schedule,
    watchdog: Watchdog,
    stall_ns: u64,
    flight_start: u64,
}

impl<'a> Launcher<'a> {
    /// Subscribes, then starts every process and waits until each is up.
    fn start(
        args: &'a LaunchOptions,
        config: &'a PipelineConfig,
        bus: &Bus,
        doorbell: &'a Doorbell,
    ) -> Result<Self> {
        let mut recorder = Recorder::new(bus, doorbell, config)?;
        let names = STAGES
            .iter()
            .map(|s| s.to_string())
            .chain(args.bridges.iter().cloned())
            .collect();
        let mut supervisor = Supervisor::new(bus, names, config, &args.cores, args.spares)?;
        supervisor.start_all(&mut recorder)?;
        let flight_start = now_ns();
        eprintln!(
            "lodestar: run '{}' started: {} mode, {} ticks of {} s, cores {:?}, out {}",
            config.run,
            config.mode.name(),
            config.ticks,
            config.dt,
            args.cores,
            config.out.display()
        );
        let stall_ns = (args.stall_timeout_s * 1e9) as u64;
        Ok(Self {
            args,
            config,
            recorder,
            supervisor,
            schedule: Schedule::new(&args.swap_at, &args.kill_at),
            // The source loads the world before its first tick: the stages' start-up bound.
            watchdog: Watchdog::new(stall_ns, STARTUP_NS, now_ns()),
            stall_ns,
            flight_start,
        })
    }

    /// Serves the flight until it ends: on each wake-up, takes in what
    /// arrived, queues the swaps asked for and due, makes the kills due,
    /// deals with processes that ended, moves the swap or restart in
    /// progress on, checks for a stall, starts the next swap or restart and,
    /// when none is left, replaces the spares promoted.
    fn serve(&mut self) -> Result<Ending> {
        loop {
            let busy = self.supervisor.in_operation() || self.over();
            let timeout = Duration::from_millis(if busy { 10 } else { 50 });
            if self.recorder.wait(timeout)? == Wake::Interrupted {
                return Ok(Ending::Interrupted);
            }
            self.recorder.drain();
            let tick = self.recorder.trace.current_tick();
            self.supervisor.note_progress(&self.recorder.trace);
            self.take_swap_requests();
            self.take_scheduled(tick);
            self.supervisor.reap(tick)?;
            if self.supervisor.advance(&self.recorder, self.config)? {
                self.watchdog.reset(now_ns());
            }
            if let Some(stalled) = self.stalled(tick) {
                return Ok(self.stall(stalled));
            }
            if !self.over() {
                self.supervisor.begin_next(tick)?;
                // A promoted spare is up already: hand over on this wake-up.
                if self.supervisor.advance(&self.recorder, self.config)? {
                    self.watchdog.reset(now_ns());
                }
                if self.supervisor.idle() {
                    self.supervisor.ensure_spares()?;
                }
            }
            // The flight is over: let the last messages through, then stop everyone.
            if let Some(at) = self.supervisor.flight_over_at() {
                if now_ns() - at > LAST_MESSAGES_NS && !self.supervisor.in_operation() {
                    return Ok(Ending::Finished);
                }
            }
        }
    }

    /// Stops every process and writes the report, the trace and the plots
    /// (but not after an error); returns the per-stage table.
    fn finish(mut self, ending: Result<Ending>) -> Result<String> {
        self.recorder.drain();
        self.supervisor.shutdown();
        let ending = ending?;
        let config = self.config;
        let trace = &self.recorder.trace;
        let wall_s = (now_ns() - self.flight_start) as f64 / 1e9;
        let events = self.supervisor.events();
        let mut report = report::build(config, &self.args.cores, trace, events, wall_s)?;
        report["stalled"] = match &ending {
            Ending::Stalled(s, message) => serde_json::json!({
                "stage": s.stage, "tick": s.tick, "missing": s.missing,
                "timeout_s": self.args.stall_timeout_s, "message": message,
            }),
            _ => serde_json::Value::Null,
        };
        let path = config.out.join("report.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        let csv = config.out.join("trace.csv");
        trace
            .write_csv(&csv)
            .with_context(|| format!("cannot write {}", csv.display()))?;
        if let Err(e) = plots::write_all(config, trace, &config.out) {
            eprintln!("lodestar: plots: {e:#}");
        }
        match ending {
            Ending::Interrupted => {
                eprintln!(
                    "lodestar: interrupted; partial report in {}",
                    path.display()
                );
            }
            Ending::Stalled(_, message) => {
                bail!("{message}; partial report in {}", path.display());
            }
            Ending::Finished => {}
        }
        Ok(report::table(&report))
    }

    /// The source has ended the flight.
    fn over(&self) -> bool {
        self.supervisor.flight_over_at().is_some()
    }

    /// Queues the swaps `lodestar swap` asked for; refuses those of unknown
    /// processes, and all once the flight is over.
    fn take_swap_requests(&mut self) {
        for req in self.recorder.swap_requests() {
            let stage = unpadded(&req.stage);
            let binary = unpadded(&req.binary);
            if !self.supervisor.supervises(&stage) || self.over() {
                self.supervisor.refuse(req);
                continue;
            }
            self.supervisor.enqueue(Pending::swap(
                &stage,
                (!binary.is_empty()).then(|| PathBuf::from(binary)),
                Some(req.stamp.tick),
                "lodestar swap".into(),
            ));
        }
    }

    /// Queues the swaps due at `tick`; makes the kills due once no swap or
    /// restart is in progress or waiting.
    fn take_scheduled(&mut self, tick: u64) {
        for due in self.schedule.due_swaps(tick) {
            let cause = format!("--swap-at {}@{}", due.stage, due.at);
            self.supervisor
                .enqueue(Pending::swap(&due.stage, None, None, cause));
        }
        if self.supervisor.idle() {
            for due in self.schedule.due_kills(tick) {
                self.supervisor.kill(&due.stage, tick);
            }
        }
    }

    /// A swap or restart phase that does not end, or no progress, at `tick`.
    fn stalled(&mut self, tick: u64) -> Option<Stalled> {
        let now = now_ns();
        if self.supervisor.in_operation() {
            self.supervisor.stalled_operation(now, self.stall_ns, tick)
        } else if self.over() {
            None
        } else {
            let stall = self.watchdog.check(&self.recorder.trace, now)?;
            Some(self.supervisor.waited_on(stall))
        }
    }

    /// Says what stalled, with the process's state.
    fn stall(&self, stalled: Stalled) -> Ending {
        let Stalled {
            stall: s,
            instance,
            pid,
        } = stalled;
        let state = watchdog::process_state(pid).unwrap_or("gone");
        let message = format!(
            "run stalled at tick {}: waiting on {} (instance {}, pid {pid}, {state}): {}; no progress for {:.1} s (--stall-timeout)",
            s.tick,
            s.stage,
            instance.map_or("?".into(), |i| i.to_string()),
            s.missing,
            self.args.stall_timeout_s
        );
        eprintln!("lodestar: {message}");
        Ending::Stalled(s, message)
    }
}

/// Fails when a launcher of run `run` is alive already.
fn check_not_running(run: &str) -> Result<()> {
    let prefix = format!("{run}-launcher-");
    let mut alive = None;
    Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = view.details() {
                if d.name().as_str().starts_with(&prefix) {
                    alive = Some(d.name().to_string());
                    return CallbackProgression::Stop;
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
    match alive {
        Some(name) => {
            bail!("a pipeline named '{run}' is already running (node {name}); use --run NAME")
        }
        None => Ok(()),
    }
}
