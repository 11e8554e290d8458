//! The event loop every stage runs, with hand-over and shutdown.
//!
//! A stage process sleeps on its slot of the run's wake board
//! ([`crate::wake`]), rung by its inputs, its request topic and its hand-over
//! topic, and wakes for the earliest of: an
//! input, the stage's own timeout (the source's next tick), or housekeeping
//! (every 100 ms: deliver history to late subscribers; every second: publish
//! stats and write the histogram file). SIGINT and SIGTERM end the loop
//! cleanly with the histograms written.
//!
//! Make before break: a successor starts with `--standby`, attaches every
//! port and announces itself on the stats service as standby without touching
//! its inputs. The launcher then asks the active instance to hand over; it
//! finishes what it holds, publishes its state and the last tick it served on
//! the hand-over topic, and exits. The successor takes the state and serves
//! every input after that tick, so nothing is lost and nothing is served twice.
//! After a crash the launcher sends the hand-over itself, from the state it
//! saw last.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;
use iceoryx2_bb_posix::signal::SignalHandler;
use lodestar_messages::{Handover, Role, StageRequest, StageStats, Stamp, HANDOVER_STATE_LEN};

use crate::allocations::{self, StepAllocations};
use crate::bus::{Bus, Input, Output, Topic};
use crate::clock::now_ns;
use crate::config::PipelineConfig;
use crate::faults::{self, StepFaults};
use crate::metrics::{Metrics, RecordWriter};
use crate::scheduling::{self, Scheduling, HELPER_NICE};
use crate::wake::WakeSlot;

/// Housekeeping period: history for late subscribers, request checks.
const HOUSEKEEPING_NS: u64 = 100_000_000;
/// Stats and histogram file period.
const REPORT_NS: u64 = 1_000_000_000;

/// Command-line flags every stage process takes.
#[derive(Args, Clone, Debug)]
pub struct StageArgs {
    /// The pipeline config the launcher wrote (`DIR/pipeline.json`).
    #[arg(long)]
    pub config: PathBuf,
    /// This process's instance number (the launcher counts them).
    #[arg(long, default_value_t = 0)]
    pub instance: u32,
    /// Attach and wait for a hand-over instead of serving at once.
    #[arg(long)]
    pub standby: bool,
}

/// Whether the loop goes on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flow {
    /// Keep serving.
    Continue,
    /// The stage's work is done (the source at the end of the flight).
    Finished,
}

/// What a stage's `step` gets: the bus, its recording and the config.
pub struct Context<'a> {
    /// The run's services.
    pub bus: &'a Bus,
    /// Latency recording and counters.
    pub metrics: &'a mut Metrics,
    /// The pipeline config.
    pub config: &'a PipelineConfig,
}

/// A stage: the thin glue between its inputs, a library call and its outputs.
pub trait Stage {
    /// Serves whatever inputs are waiting; called after every wake-up.
    fn step(&mut self, ctx: &mut Context) -> Result<Flow>;
    /// The longest the loop may sleep before the next `step`, from `now_ns`.
    fn timeout(&self, _now_ns: u64) -> Option<Duration> {
        None
    }
    /// The last tick this stage served.
    fn last_tick(&self) -> Option<u64>;
    /// The state a successor needs (at most [`HANDOVER_STATE_LEN`] numbers).
    fn handover_state(&self) -> Vec<f64>;
    /// Takes over from a predecessor that served up to `last_tick`.
    fn take_over(&mut self, last_tick: Option<u64>, state: &[f64]) -> Result<()>;
    /// Connects late subscribers to every output (delivers history).
    fn refresh(&self);
    /// Stage-specific figures for the record.
    fn extra(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
    /// Called once when the loop ends, before the final record is written:
    /// a stage that owns files or threads closes them here.
    fn finish(&mut self) {}
}

/// A stage process's node, ports and recording.
pub struct Harness {
    name: String,
    bus: Bus,
    config: PipelineConfig,
    metrics: Metrics,
    /// Where the process sleeps.
    wake: WakeSlot,
    /// The topics of the stage's inputs, which wake it while it is active.
    input_topics: u64,
    requests: Input<StageRequest>,
    handovers: Input<Handover>,
    handover_out: Output<Handover>,
    stats: Output<StageStats>,
    standby: bool,
    /// The scheduling class the process got ([`crate::scheduling`]), for its record.
    scheduling: String,
    /// Whether its memory is locked ([`crate::faults::lock_memory`]), for its record.
    memory: String,
}

/// How process `name` asks to be scheduled in a run of `config`: the
/// stages by `[scheduling]`, the MAVLink bridge by `[mavlink]
/// realtime_priority`, the Foxglove bridge nicer than the stages; all on
/// the normal scheduler in lockstep.
fn scheduling_of(name: &str, config: &PipelineConfig) -> Option<Scheduling> {
    if config.mode != crate::Mode::Realtime {
        return None;
    }
    Some(match name {
        "mavlink" => Scheduling::Fifo(config.mavlink.as_ref().map_or(0, |m| m.realtime_priority)),
        "foxglove" => Scheduling::Nicer(HELPER_NICE),
        stage => config
            .scheduling
            .of(stage)
            .map_or(Scheduling::Normal, Scheduling::Fifo),
    })
}

/// A stage's figures with the scheduling class it ran under and its loop's
/// allocations added.
fn with_harness(
    extra: serde_json::Value,
    scheduling: &str,
    memory: &str,
    steps: &StepAllocations,
    faults: &StepFaults,
) -> serde_json::Value {
    let mut extra = match extra {
        serde_json::Value::Object(m) => m,
        serde_json::Value::Null => serde_json::Map::new(),
        other => {
            let mut m = serde_json::Map::new();
            m.insert("figures".into(), other);
            m
        }
    };
    extra.insert("scheduling".into(), scheduling.into());
    extra.insert("memory".into(), memory.into());
    extra.insert(
        "allocations".into(),
        serde_json::to_value(steps).unwrap_or_default(),
    );
    extra.insert(
        "page_faults".into(),
        serde_json::to_value(faults).unwrap_or_default(),
    );
    serde_json::Value::Object(extra)
}

/// Encodes "no tick yet" in a stamp.
const NO_TICK: u64 = u64::MAX;

impl Harness {
    /// Opens the node and the control ports of stage `name`.
    pub fn new(name: &str, args: &StageArgs) -> Result<Self> {
        let config = PipelineConfig::load(&args.config)?;
        // First, so that every thread the process starts inherits it.
        let scheduling = match scheduling_of(name, &config) {
            Some(wanted) => scheduling::apply(&format!("lodestar-{name}"), wanted),
            None => "other (lockstep)".into(),
        };
        // A real-time stage must not wait for a page either.
        let memory = if scheduling.starts_with("fifo") {
            faults::lock_memory(&format!("lodestar-{name}"))
        } else {
            "not locked (normal scheduler)".into()
        };
        let bus = Bus::new(&config.run, name, args.instance)?;
        let metrics = Metrics::new(name, args.instance, config.tick_ns());
        // Installs iceoryx2's SIGINT and SIGTERM record before the first wait.
        let _ = SignalHandler::termination_requested();
        let requests_topic = Topic::Requests(name.to_string());
        let handover_topic = Topic::Handover(name.to_string());
        let wake = bus.wake_board().claim()?;
        wake.listen(requests_topic.wake_bit() | handover_topic.wake_bit());
        let requests = bus.input(requests_topic, 16)?;
        let handovers = bus.input(handover_topic.clone(), 16)?;
        let handover_out = bus.output(handover_topic)?;
        let stats = bus.output(Topic::Stats)?;
        Ok(Self {
            name: name.to_string(),
            bus,
            config,
            metrics,
            wake,
            input_topics: 0,
            requests,
            handovers,
            handover_out,
            stats,
            standby: args.standby,
            scheduling,
            memory,
        })
    }

    /// The run's services.
    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// The pipeline config.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// True when this instance starts in standby (a successor waiting to take over).
    pub fn standby(&self) -> bool {
        self.standby
    }

    /// Wakes the loop whenever `topic` gets a sample.
    pub fn wake_on(&mut self, topic: &Topic) {
        self.input_topics |= topic.wake_bit();
    }

    /// Runs `stage` until it finishes, is asked to leave, or a signal arrives.
    pub fn run<S: Stage>(self, mut stage: S) -> Result<()> {
        let Harness {
            name,
            bus,
            config,
            mut metrics,
            wake,
            input_topics,
            requests,
            handovers,
            handover_out,
            stats,
            mut standby,
            scheduling,
            memory,
        } = self;
        let me = bus.instance();
        // In standby only the request and hand-over topics wake the process
        // (a warm spare sleeps through the flight); its inputs wake it from
        // when it takes over.
        if !standby {
            wake.listen(input_topics);
        }
        let mut ever_active = !standby;
        let dir = config.stages_dir();
        let writer = RecordWriter::new(dir.clone());
        let mut housekeeping_at = now_ns();
        let mut report_at = now_ns();
        let mut role = if standby { Role::Standby } else { Role::Active };
        let mut first = true;
        // Read before the inputs are looked at: a ring after it ends the next sleep at once.
        let mut since = wake.sequence();
        let mut step_allocations = StepAllocations::default();
        step_allocations.probe();
        let mut step_faults = StepFaults::default();
        let outcome: Result<()> = loop {
            let now = now_ns();
            let mut wait_ns = housekeeping_at.saturating_sub(now);
            if !standby {
                if let Some(t) = stage.timeout(now) {
                    wait_ns = wait_ns.min(t.as_nanos() as u64);
                }
            }
            if !first {
                wake.sleep(since, Duration::from_nanos(wait_ns));
                since = wake.sequence();
                // iceoryx2's handler restarts the wait after a signal, so a
                // SIGINT or SIGTERM is seen here within one housekeeping period.
                if SignalHandler::termination_requested() {
                    break Ok(());
                }
            }
            first = false;

            let mut leave = None;
            for req in requests.drain(&mut metrics) {
                if req.target_instance != me {
                    continue;
                }
                match req.action {
                    StageRequest::HAND_OVER => leave = Some(Some(req.successor)),
                    _ => leave = Some(None),
                }
            }
            if let Some(successor) = leave {
                if let Some(successor) = successor {
                    let state = stage.handover_state();
                    if state.len() > HANDOVER_STATE_LEN {
                        bail!("{name}: hand-over state of {} numbers", state.len());
                    }
                    let mut h = Handover {
                        stamp: Stamp::new(me, stage.last_tick().unwrap_or(NO_TICK), 0),
                        successor,
                        state_len: state.len() as u32,
                        ..Default::default()
                    };
                    h.state[..state.len()].copy_from_slice(&state);
                    handover_out.send(h)?;
                    let _ = stats.send(metrics.snapshot(Role::Leaving));
                }
                break Ok(());
            }
            if standby {
                for h in handovers.drain(&mut metrics) {
                    if h.successor == me {
                        let last = (h.stamp.tick != NO_TICK).then_some(h.stamp.tick);
                        stage.take_over(last, h.state())?;
                        wake.listen(input_topics);
                        standby = false;
                        ever_active = true;
                        role = Role::Active;
                        let _ = stats.send(metrics.snapshot(role));
                    }
                }
            } else {
                // Hand-overs meant for others are read and ignored.
                let _ = handovers.drain(&mut metrics);
            }
            if !standby {
                let mut ctx = Context {
                    bus: &bus,
                    metrics: &mut metrics,
                    config: &config,
                };
                step_allocations.arm();
                let before = (
                    allocations::this_thread(),
                    allocations::this_thread_in_iceoryx2(),
                    allocations::whole_process(),
                );
                let faults_before = faults::this_thread();
                let flow = stage.step(&mut ctx);
                let faults_after = faults::this_thread();
                step_faults.record(
                    faults_after.0 - faults_before.0,
                    faults_after.1 - faults_before.1,
                );
                step_allocations.record(
                    allocations::this_thread() - before.0,
                    allocations::this_thread_in_iceoryx2() - before.1,
                    allocations::whole_process().wrapping_sub(before.2),
                );
                match flow {
                    Ok(Flow::Continue) => {}
                    Ok(Flow::Finished) => break Ok(()),
                    Err(e) => break Err(e),
                }
            }
            let now = now_ns();
            if now >= housekeeping_at {
                housekeeping_at = now + HOUSEKEEPING_NS;
                stage.refresh();
                handover_out.refresh();
            }
            if now >= report_at {
                report_at = now + REPORT_NS;
                let _ = stats.send(metrics.snapshot(role));
                if ever_active {
                    writer.offer(
                        &metrics,
                        with_harness(
                            stage.extra(),
                            &scheduling,
                            &memory,
                            &step_allocations,
                            &step_faults,
                        ),
                    );
                }
            }
        };
        drop(wake);
        drop(writer); // its last periodic record, before the final one
        stage.finish();
        // A spare that never served has nothing to report.
        if ever_active {
            metrics
                .record(with_harness(
                    stage.extra(),
                    &scheduling,
                    &memory,
                    &step_allocations,
                    &step_faults,
                ))
                .write(&dir)?;
        }
        let _ = stats.send(metrics.snapshot(Role::Leaving));
        outcome
    }
}

/// Parses a stage's flags, runs `make` to build the stage on its harness, and
/// runs it; errors are printed with the stage's name and exit with code 1.
pub fn main_of<S: Stage>(name: &str, make: impl FnOnce(&mut Harness) -> Result<S>) {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: StageArgs,
    }
    let cli = <Cli as clap::Parser>::parse();
    let result = Harness::new(name, &cli.args).and_then(|mut h| {
        let stage = make(&mut h)?;
        h.run(stage)
    });
    if let Err(e) = result {
        eprintln!("lodestar-{name}: error: {e:#}");
        std::process::exit(1);
    }
}
