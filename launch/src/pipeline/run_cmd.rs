//! `lodestar run`: the whole pipeline as five processes, watched, swapped and
//! restarted by this launcher, which also evaluates the flight and writes
//! `DIR/report.json` (docs/design.md's contract) and the plots.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use lodestar_messages::{
    padded, unpadded, Command, EstimateMsg, Fix, Handover, LauncherRequest, Matches, Role,
    StageRequest, StageStats, Stamp, Tick, Truth, HANDOVER_STATE_LEN,
};
use lodestar_stage::bus::Svc;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::prior::{estimate_to_state, prior_to_state};
use lodestar_stage::{now_ns, Bus, Input, Mode, Output, PipelineConfig, Topic};

use super::evaluator::Trace;
use super::report;
use super::scenario::{resolve, ScenarioFile};
use super::supervisor::{self, describe, StageProcess, STAGES};
use super::watchdog::{self, Watchdog};

/// `lodestar run`
#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    /// Scenario file (TOML); default: the built-in default scenario.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// realtime (ticks by the wall clock) or lockstep (deterministic).
    #[arg(long, default_value = "realtime")]
    pub mode: Mode,
    /// Seconds of flight; default: the whole route.
    #[arg(long)]
    pub duration: Option<f64>,
    /// CPUs to pin the stage processes to, e.g. 0,1; default: every CPU this
    /// process may use (its affinity mask).
    #[arg(long, value_delimiter = ',')]
    pub cores: Vec<usize>,
    /// Seed of wind, camera jitter, initial error and RANSAC.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Name of the run (prefixes its services; `lodestar stats` and `lodestar swap` use it).
    #[arg(long, default_value = "default")]
    pub run: String,
    /// Swap STAGE for a fresh process once the flight reaches TICK (STAGE@TICK, repeatable).
    #[arg(long = "swap-at", value_parser = parse_at)]
    pub swap_at: Vec<(String, u64)>,
    /// SIGKILL STAGE once the flight reaches TICK (STAGE@TICK, repeatable): a crash the launcher must recover from.
    #[arg(long = "kill-at", value_parser = parse_at)]
    pub kill_at: Vec<(String, u64)>,
    /// Lockstep: also keep to the tick's wall-clock rate (each stage then serves
    /// one input at a time at the nominal rate: the per-stage benchmark).
    #[arg(long)]
    pub paced: bool,
    /// Stop the run (exit 1, report marked `stalled`) when no command for a
    /// newer tick comes for this many seconds, or a swap or restart phase
    /// does not end in it; the message names the stage waited on.
    #[arg(long, default_value_t = 10.0)]
    pub stall_timeout: f64,
    /// Build the world and the map first if they are missing.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub build_missing: bool,
    /// Print the pre-flight check (route, heights above ground, map coverage,
    /// tick rate) and exit without flying: 0 when it passes, 1 when not.
    #[arg(long)]
    pub check: bool,
    /// Serve the flight live to Foxglove (WebSocket) on HOST:PORT, by default 127.0.0.1:8765.
    #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = "")]
    pub foxglove: Option<String>,
    /// Record the flight's Foxglove channels into this MCAP file (zstd chunks).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
}

fn parse_at(text: &str) -> Result<(String, u64), String> {
    let (stage, tick) = text
        .split_once('@')
        .ok_or_else(|| format!("'{text}': expected STAGE@TICK"))?;
    if !STAGES.contains(&stage) && !supervisor::OPTIONAL_STAGES.contains(&stage) {
        return Err(format!(
            "'{stage}': not a stage (one of {}, {})",
            STAGES.join(", "),
            supervisor::OPTIONAL_STAGES.join(", ")
        ));
    }
    let tick = tick
        .parse()
        .map_err(|_| format!("'{text}': '{tick}' is not a tick number"))?;
    Ok((stage.to_string(), tick))
}

/// A swap or a restart, as the report lists it.
#[derive(Clone, Debug)]
pub struct StageEvent {
    /// "swap" or "restart".
    pub kind: &'static str,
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
}

enum Phase {
    /// The successor is starting; waiting for its standby stats.
    Starting,
    /// The old instance was asked to hand over; waiting for it to exit.
    HandingOver,
}

struct Operation {
    kind: &'static str,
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
}

struct Ports {
    requests: BTreeMap<String, Output<StageRequest>>,
    handovers: BTreeMap<String, Output<Handover>>,
    reply: Output<LauncherRequest>,
}

/// Longest a stage may take to come up (load the world and the map).
const STARTUP_NS: u64 = 300_000_000_000;

/// Runs the command.
pub fn run(args: &RunArgs) -> Result<()> {
    let mut args = args.clone();
    if args.cores.is_empty() {
        args.cores = supervisor::available_cores();
    }
    let config = prepare(&args)?;
    let preflight = super::preflight::run(&config)?;
    if args.check {
        print!("{}", preflight.table(&config));
    }
    preflight.require(&config)?;
    if args.check {
        return Ok(());
    }
    let summary = launch(&args, &config)?;
    println!("{summary}");
    Ok(())
}

/// Resolves the scenario, builds world and map when missing, writes `DIR/pipeline.json`.
pub(crate) fn prepare(args: &RunArgs) -> Result<PipelineConfig> {
    let mut file = match &args.scenario {
        Some(path) => Some((path.as_path(), ScenarioFile::load(path)?)),
        None => None,
    };
    let bootstrap = file.as_mut().map(|(path, f)| {
        super::bootstrap::Bootstrap::new(path, f.world_import.take(), f.map_build.take())
    });
    let mut config = resolve(file)?;
    config.run = args.run.clone();
    config.mode = args.mode;
    if args.paced && args.mode != Mode::Lockstep {
        bail!("--paced applies to --mode lockstep only");
    }
    config.paced = args.paced;
    if !(args.stall_timeout.is_finite() && args.stall_timeout > 0.0) {
        bail!(
            "--stall-timeout {}: must be a positive number of seconds",
            args.stall_timeout
        );
    }
    config.seed = args.seed;
    super::foxglove::apply(
        args.foxglove.as_deref(),
        args.record.as_deref(),
        &mut config,
    )?;
    config.out =
        std::path::absolute(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration {d}: must be a positive number of seconds");
        }
        config.ticks = config.ticks.min((d / config.dt).round() as u64 + 1);
    }
    let available = supervisor::available_cores();
    if let Some(c) = args.cores.iter().find(|c| !available.contains(c)) {
        bail!("--cores: CPU {c} is not available here (available: {available:?})");
    }
    config.validate()?;
    if args.build_missing && config.scenario == "default" {
        crate::world_cmd::ensure_default_world(&config.world)?;
        crate::map_cmd::ensure_default_map(&config.world, &config.map)?;
    } else if let (true, Some(b)) = (args.build_missing, &bootstrap) {
        b.ensure(&config)?;
    }
    config.world = std::path::absolute(&config.world)?;
    config.map = std::path::absolute(&config.map)?;
    for (what, path) in [
        ("world", config.world.join("world.json")),
        ("map", config.map.clone()),
    ] {
        if !path.exists() {
            bail!("{what} {} is missing", path.display());
        }
    }
    std::fs::create_dir_all(&config.out)
        .with_context(|| format!("cannot create {}", config.out.display()))?;
    let stages_dir = config.stages_dir();
    if stages_dir.exists() {
        std::fs::remove_dir_all(&stages_dir)
            .with_context(|| format!("cannot clear {}", stages_dir.display()))?;
    }
    let path = config.out.join("pipeline.json");
    std::fs::write(&path, serde_json::to_string_pretty(&config)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(config)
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

struct Subscriptions {
    truth: Input<Truth>,
    ticks: Input<Tick>,
    fixes: Input<Fix>,
    estimates: Input<EstimateMsg>,
    commands: Input<Command>,
    matches: Input<Matches>,
    stats: Input<StageStats>,
    launcher: Input<LauncherRequest>,
}

pub(crate) fn launch(args: &RunArgs, config: &PipelineConfig) -> Result<String> {
    check_not_running(&config.run)?;
    let supervised = supervisor::supervised_stages(config);
    for (flag, (stage, _)) in args
        .swap_at
        .iter()
        .map(|a| ("--swap-at", a))
        .chain(args.kill_at.iter().map(|a| ("--kill-at", a)))
    {
        if !supervised.contains(&stage.as_str()) {
            bail!("{flag} {stage}: {stage} does not run in this flight (the foxglove bridge runs with --foxglove or --record)");
        }
    }
    let bus = Bus::new(&config.run, "launcher", std::process::id())?;
    let (cleaned, failed) = bus.clean_up_dead_nodes();
    if cleaned + failed > 0 {
        eprintln!(
            "lodestar: removed what {cleaned} dead process(es) left in shared memory ({failed} could not be removed)"
        );
    }
    let topics = [
        Topic::Truth,
        Topic::Ticks,
        Topic::Fixes,
        Topic::Estimates,
        Topic::Commands,
        Topic::Matches,
        Topic::Stats,
        Topic::Launcher,
    ];
    let listeners = topics
        .iter()
        .map(|t| bus.listener(t))
        .collect::<Result<Vec<_>>>()?;
    let subs = Subscriptions {
        truth: bus.input(Topic::Truth, 512)?,
        ticks: bus.input(Topic::Ticks, 64)?,
        fixes: bus.input(Topic::Fixes, 64)?,
        estimates: bus.input(Topic::Estimates, 64)?,
        commands: bus.input(Topic::Commands, 64)?,
        matches: bus.input(Topic::Matches, 4)?,
        stats: bus.input(Topic::Stats, 512)?,
        launcher: bus.input(Topic::Launcher, 16)?,
    };
    let mut ports = Ports {
        requests: BTreeMap::new(),
        handovers: BTreeMap::new(),
        reply: bus.output(Topic::LauncherReply)?,
    };
    for s in supervised.iter().copied() {
        ports
            .requests
            .insert(s.into(), bus.output(Topic::Requests(s.into()))?);
        ports
            .handovers
            .insert(s.into(), bus.output(Topic::Handover(s.into()))?);
    }
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("cannot create the launcher's WaitSet: {e:?}"))?;
    let _guards = listeners
        .iter()
        .map(|l| {
            waitset
                .attach_notification(l)
                .map_err(|e| anyhow!("cannot attach: {e:?}"))
        })
        .collect::<Result<Vec<_>>>()?;

    let config_path = config.out.join("pipeline.json");
    let mut metrics = Metrics::new("launcher", 0, config.tick_ns());
    let mut trace = Trace {
        no_truth: config.replay.as_ref().is_some_and(|r| !r.truth),
        ..Trace::default()
    };
    let mut stats: BTreeMap<(String, u32), StageStats> = BTreeMap::new();
    let mut active: BTreeMap<String, StageProcess> = BTreeMap::new();
    let mut events: Vec<StageEvent> = Vec::new();
    let mut next_instance = 1u32;
    let mut op: Option<Operation> = None;
    let mut queue: VecDeque<Queued> = VecDeque::new();
    let mut swap_at = args.swap_at.clone();
    let mut kill_at = args.kill_at.clone();
    let mut restarts: BTreeMap<String, u32> = BTreeMap::new();

    let drain = |trace: &mut Trace,
                 stats: &mut BTreeMap<(String, u32), StageStats>,
                 metrics: &mut Metrics| {
        for t in subs.truth.drain(metrics) {
            trace.truth(&t);
        }
        for t in subs.ticks.drain(metrics) {
            trace.tick(&t);
        }
        for f in subs.fixes.drain(metrics) {
            trace.fix(&f);
        }
        for e in subs.estimates.drain(metrics) {
            trace.estimate(&e);
        }
        for c in subs.commands.drain(metrics) {
            trace.command(&c);
        }
        while let Some(m) = subs.matches.next_valid(metrics) {
            let t = m.payload().stamp.tick;
            trace.last_matches_tick = Some(trace.last_matches_tick.map_or(t, |l| l.max(t)));
        }
        for s in subs.stats.drain(metrics) {
            stats.insert((s.name(), s.stamp.instance), s);
        }
    };
    let wait = |timeout_ms: u64| -> Result<bool> {
        let r = waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(timeout_ms),
            )
            .map_err(|e| anyhow!("launcher WaitSet: {e:?}"))?;
        for l in &listeners {
            let _ = l.try_wait(|_| {});
        }
        Ok(matches!(
            r,
            WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
        ))
    };

    // Start the stages downstream first, so nothing the source sends is missed.
    let started = now_ns();
    // How long each stage took to come up: a successor may take as long.
    let mut startup_ns: BTreeMap<String, u64> = BTreeMap::new();
    for stage in supervised.iter().rev() {
        let spawned = now_ns();
        let binary = supervisor::default_binary(stage)?;
        let p = supervisor::spawn(
            stage,
            0,
            &binary,
            &config_path,
            &config.out,
            &args.cores,
            false,
        )?;
        active.insert(stage.to_string(), p);
        if *stage == "source" {
            // Its start-up ends with its first tick (below).
            startup_ns.insert(stage.to_string(), spawned);
            break;
        }
        // Wait for its first stats: it has attached every port.
        loop {
            if wait(50)? {
                stop_all(&mut active, &ports);
                bail!("interrupted while starting the pipeline");
            }
            drain(&mut trace, &mut stats, &mut metrics);
            if stats.contains_key(&(stage.to_string(), 0)) {
                startup_ns.insert(stage.to_string(), now_ns() - spawned);
                break;
            }
            let p = active.get_mut(*stage).expect("just started");
            if let Some(status) = p.exited() {
                let tail = p.log_tail();
                stop_all(&mut active, &ports);
                bail!(
                    "stage {stage} exited during start-up ({}):\n{tail}",
                    describe(&status)
                );
            }
            if now_ns() - started > STARTUP_NS {
                stop_all(&mut active, &ports);
                bail!("stage {stage} did not start within 300 s");
            }
        }
    }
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

    let mut interrupted = false;
    let mut finished_at: Option<u64> = None;
    let stall_ns = (args.stall_timeout * 1e9) as u64;
    let mut source_spawned = startup_ns.remove("source");
    // The source loads the world before its first tick: the stages' start-up bound.
    let mut dog = Watchdog::new(stall_ns, STARTUP_NS, now_ns());
    let mut stalled: Option<(watchdog::Stall, String)> = None;
    let result: Result<()> = loop {
        let timeout = if op.is_some() || finished_at.is_some() {
            10
        } else {
            50
        };
        match wait(timeout) {
            Ok(true) => {
                interrupted = true;
                break Ok(());
            }
            Ok(false) => {}
            Err(e) => break Err(e),
        }
        drain(&mut trace, &mut stats, &mut metrics);
        let tick = trace.current_tick();
        if trace.last_truth.is_some() {
            if let Some(at) = source_spawned.take() {
                startup_ns.insert("source".into(), now_ns() - at);
            }
        }

        // Requests from `lodestar swap`.
        for req in subs.launcher.drain(&mut metrics) {
            let stage = unpadded(&req.stage);
            let binary = unpadded(&req.binary);
            if !supervised.contains(&stage.as_str()) || finished_at.is_some() {
                let mut answer = req;
                answer.result = 1;
                let _ = ports.reply.send(answer);
                continue;
            }
            queue.push_back(Queued {
                stage,
                kind: "swap",
                binary: (!binary.is_empty()).then(|| PathBuf::from(binary)),
                reply: Some(req.stamp.tick),
                from: None,
                cause: "lodestar swap".into(),
            });
        }
        // Scheduled swaps and kills.
        swap_at.retain(|(stage, at)| {
            let due = tick >= *at;
            if due {
                queue.push_back(Queued {
                    stage: stage.clone(),
                    kind: "swap",
                    binary: None,
                    reply: None,
                    from: None,
                    cause: format!("--swap-at {stage}@{at}"),
                });
            }
            !due
        });
        if op.is_none() && queue.is_empty() {
            kill_at.retain(|(stage, at)| {
                let due = tick >= *at;
                if due {
                    if let Some(p) = active.get(stage) {
                        eprintln!(
                            "lodestar: SIGKILL to {stage} (instance {}) at tick {tick}",
                            p.instance
                        );
                        p.signal(libc::SIGKILL);
                    }
                }
                !due
            });
        }

        // Processes that ended.
        let died: Vec<(String, std::process::ExitStatus)> = active
            .iter_mut()
            .filter_map(|(stage, p)| p.exited().map(|s| (stage.clone(), s)))
            .collect();
        for (stage, status) in died {
            let p = active.remove(&stage).expect("listed");
            let handed_over = op.as_ref().is_some_and(|o| {
                o.stage == stage && matches!(o.phase, Phase::HandingOver) && o.kind == "swap"
            });
            if stage == "source" && status.code() == Some(0) && !handed_over {
                finished_at.get_or_insert(now_ns());
                continue;
            }
            if let Some(o) = op.as_mut().filter(|o| o.stage == stage) {
                if matches!(o.phase, Phase::HandingOver) && status.code() == Some(0) {
                    continue; // it handed over and left, as asked
                }
                // It died mid-swap: its successor takes over from the launcher's state.
                o.kind = "restart";
                o.cause = describe(&status);
                o.phase = Phase::Starting;
                o.phase_ns = now_ns();
                continue;
            }
            if finished_at.is_some() {
                continue;
            }
            let count = restarts.entry(stage.clone()).or_insert(0);
            *count += 1;
            if *count > 5 {
                stop_all(&mut active, &ports);
                bail!(
                    "stage {stage} died {count} times; last ({}):\n{}",
                    describe(&status),
                    p.log_tail()
                );
            }
            eprintln!(
                "lodestar: stage {stage} (instance {}) died at tick {tick} ({}); restarting",
                p.instance,
                describe(&status)
            );
            queue.push_front(Queued {
                stage,
                kind: "restart",
                binary: Some(p.binary.clone()),
                reply: None,
                from: Some(p.instance),
                cause: describe(&status),
            });
        }

        // The operation in progress.
        if let Some(o) = op.as_mut() {
            let role = stats
                .get(&(o.stage.clone(), o.successor.instance))
                .map(|s| s.role);
            if let Some(status) = o.successor.exited() {
                let tail = o.successor.log_tail();
                stop_all(&mut active, &ports);
                bail!(
                    "the successor of {} exited before taking over ({}):\n{tail}",
                    o.stage,
                    describe(&status)
                );
            }
            match o.phase {
                Phase::Starting if role.is_some() => {
                    let old = active.get(&o.stage).map(|p| p.instance);
                    match (o.kind, old) {
                        ("swap", Some(old)) => {
                            ports.requests[&o.stage].send(StageRequest {
                                stamp: Stamp::new(0, 0, 0),
                                target_instance: old,
                                action: StageRequest::HAND_OVER,
                                successor: o.successor.instance,
                                _pad: 0,
                            })?;
                        }
                        _ => {
                            let h =
                                recovery_handover(&o.stage, &trace, config, o.successor.instance);
                            ports.handovers[&o.stage].send(h)?;
                        }
                    }
                    o.phase = Phase::HandingOver;
                    o.phase_ns = now_ns();
                }
                Phase::HandingOver => {
                    let took_over = role == Some(Role::Active as u32);
                    let old_gone = active
                        .get_mut(&o.stage)
                        .is_none_or(|p| p.exited().is_some());
                    if took_over && old_gone {
                        let o = op.take().expect("in progress");
                        let event = StageEvent {
                            kind: o.kind,
                            stage: o.stage.clone(),
                            at_tick: o.at_tick,
                            done_tick: trace.current_tick(),
                            from_instance: o.from,
                            to_instance: o.successor.instance,
                            duration_ms: (now_ns() - o.started_ns) as f64 / 1e6,
                            cause: o.cause.clone(),
                            binary: o.successor.binary.clone(),
                        };
                        eprintln!(
                            "lodestar: {} of {} done: instance {} took over at tick {} in {:.0} ms",
                            event.kind,
                            event.stage,
                            event.to_instance,
                            event.done_tick,
                            event.duration_ms
                        );
                        if let Some(r) = o.reply {
                            let _ = ports.reply.send(LauncherRequest {
                                stamp: Stamp::new(0, r, 0),
                                stage: padded(&o.stage),
                                result: 0,
                                at_tick: event.done_tick,
                                ..Default::default()
                            });
                        }
                        if let Some(mut old) = active.insert(o.stage.clone(), o.successor) {
                            let _ = old.child.wait();
                        }
                        events.push(event);
                        dog.reset(now_ns());
                    }
                }
                _ => {}
            }
        }
        // The watchdog: a swap or restart phase that does not end, or no progress.
        let now = now_ns();
        let stall = match op.as_ref() {
            Some(o) => {
                // A successor may take as long to come up as the first instance did, thrice.
                let allowed = match o.phase {
                    Phase::Starting => {
                        stall_ns.max(3 * startup_ns.get(&o.stage).copied().unwrap_or(0))
                    }
                    Phase::HandingOver => stall_ns,
                };
                (now - o.phase_ns > allowed).then(|| {
                    let missing = match o.phase {
                        Phase::Starting => format!(
                            "its successor (instance {}) did not come up in standby within {:.1} s",
                            o.successor.instance,
                            allowed as f64 / 1e9
                        ),
                        Phase::HandingOver => format!(
                            "the {} to instance {} did not complete within {:.1} s",
                            if o.kind == "swap" {
                                "hand-over"
                            } else {
                                "take-over"
                            },
                            o.successor.instance,
                            allowed as f64 / 1e9
                        ),
                    };
                    // A swap's old instance, asked to hand over and still there, is the one waited on.
                    let old = active
                        .get(&o.stage)
                        .filter(|_| matches!(o.phase, Phase::HandingOver) && o.kind == "swap");
                    let (instance, pid) = old
                        .map_or((o.successor.instance, o.successor.child.id()), |p| {
                            (p.instance, p.child.id())
                        });
                    (
                        watchdog::Stall {
                            stage: o.stage.clone(),
                            tick,
                            missing,
                        },
                        Some(instance),
                        pid,
                    )
                })
            }
            None if finished_at.is_none() => dog.check(&trace, now).map(|s| {
                let p = active.get(&s.stage);
                (s, p.map(|p| p.instance), p.map_or(0, |p| p.child.id()))
            }),
            None => None,
        };
        if let Some((s, instance, pid)) = stall {
            let state = watchdog::process_state(pid).unwrap_or("gone");
            let message = format!(
                "run stalled at tick {}: waiting on {} (instance {}, pid {pid}, {state}): {}; no progress for {:.1} s (--stall-timeout)",
                s.tick,
                s.stage,
                instance.map_or("?".into(), |i| i.to_string()),
                s.missing,
                args.stall_timeout
            );
            eprintln!("lodestar: {message}");
            stalled = Some((s, message));
            break Ok(());
        }
        if op.is_none() && finished_at.is_none() {
            if let Some(q) = queue.pop_front() {
                let binary = match q.binary.clone() {
                    Some(b) => b,
                    None => supervisor::default_binary(&q.stage)?,
                };
                let instance = next_instance;
                next_instance += 1;
                eprintln!(
                    "lodestar: {} of {} at tick {tick}: starting instance {instance}",
                    q.kind, q.stage
                );
                let from = q
                    .from
                    .or_else(|| active.get(&q.stage).map(|p| p.instance))
                    .unwrap_or(0);
                match supervisor::spawn(
                    &q.stage,
                    instance,
                    &binary,
                    &config_path,
                    &config.out,
                    &args.cores,
                    true,
                ) {
                    Ok(successor) => {
                        op = Some(Operation {
                            kind: q.kind,
                            stage: q.stage,
                            successor,
                            phase: Phase::Starting,
                            phase_ns: now_ns(),
                            started_ns: now_ns(),
                            at_tick: tick,
                            from,
                            cause: q.cause,
                            reply: q.reply,
                        })
                    }
                    Err(e) => {
                        eprintln!("lodestar: {} of {} failed: {e:#}", q.kind, q.stage);
                        if let Some(r) = q.reply {
                            let _ = ports.reply.send(LauncherRequest {
                                stamp: Stamp::new(0, r, 0),
                                stage: padded(&q.stage),
                                result: 2,
                                ..Default::default()
                            });
                        }
                        if q.kind == "restart" {
                            break Err(e);
                        }
                    }
                }
            }
        }
        // The flight is over: let the last messages through, then stop everyone.
        if let Some(at) = finished_at {
            if now_ns() - at > 500_000_000 && op.is_none() {
                break Ok(());
            }
        }
    };
    drain(&mut trace, &mut stats, &mut metrics);
    if let Some(mut o) = op.take() {
        o.successor.signal(libc::SIGTERM);
        // A stopped (or wedged) successor ignores SIGTERM: SIGKILL after 3 s.
        let deadline = now_ns() + 3_000_000_000;
        while o.successor.exited().is_none() && now_ns() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        o.successor.signal(libc::SIGKILL);
        let _ = o.successor.child.wait();
    }
    stop_all(&mut active, &ports);
    result?;
    let wall_s = (now_ns() - flight_start) as f64 / 1e9;
    let mut report = report::build(config, &args.cores, &trace, &events, wall_s)?;
    if let Some(r) = super::foxglove::recording(config, trace.last_estimate.map(|e| e.stamp.tick))?
    {
        report["recording"] = r;
    }
    report["stalled"] = match &stalled {
        Some((s, message)) => serde_json::json!({
            "stage": s.stage, "tick": s.tick, "missing": s.missing,
            "timeout_s": args.stall_timeout, "message": message,
        }),
        None => serde_json::Value::Null,
    };
    let path = config.out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let csv = config.out.join("trace.csv");
    trace
        .write_csv(&csv)
        .with_context(|| format!("cannot write {}", csv.display()))?;
    if let Err(e) = report::plots(config, &trace, &config.out) {
        eprintln!("lodestar: plots: {e:#}");
    }
    if interrupted {
        eprintln!(
            "lodestar: interrupted; partial report in {}",
            path.display()
        );
    }
    if let Some((_, message)) = stalled {
        bail!("{message}; partial report in {}", path.display());
    }
    Ok(report::table(&report))
}

/// A swap or restart waiting its turn.
struct Queued {
    stage: String,
    kind: &'static str,
    binary: Option<PathBuf>,
    reply: Option<u64>,
    from: Option<u32>,
    cause: String,
}

/// The hand-over the launcher gives a restarted stage, from the newest
/// messages it saw of the dead one.
fn recovery_handover(
    stage: &str,
    trace: &Trace,
    config: &PipelineConfig,
    successor: u32,
) -> Handover {
    let none = u64::MAX;
    let (last_tick, state): (u64, Vec<f64>) = match stage {
        "source" => match trace.last_truth {
            Some(t) => {
                let mut s = vec![t.stamp.tick as f64];
                s.extend(t.state);
                s.extend(t.applied_accel);
                s.push(if t.command_tick == u64::MAX {
                    -1.0
                } else {
                    t.command_tick as f64
                });
                s.push(t.deadline_misses as f64);
                s.push((t.stamp.capture_ns - t.stamp.tick * config.tick_ns()) as f64);
                (t.stamp.tick, s)
            }
            None => (none, Vec::new()),
        },
        "features" => (
            trace.last_matches_tick.unwrap_or(none),
            prior_to_state(trace.last_estimate.as_ref()),
        ),
        "ransac" => (
            trace.last_fix_tick.unwrap_or(none),
            prior_to_state(trace.last_estimate.as_ref()),
        ),
        // The bridge keeps no state a successor needs: it records what comes.
        super::foxglove::STAGE => (none, Vec::new()),
        "pkf" => match trace.last_estimate {
            Some(e) => {
                let mut s = estimate_to_state(&e);
                s.extend([0.0, 0.0, e.late_fixes as f64]);
                (e.stamp.tick, s)
            }
            None => (none, Vec::new()),
        },
        _ => match trace.last_command {
            Some(c) => (c.stamp.tick, c.accel.to_vec()),
            None => (none, Vec::new()),
        },
    };
    let mut h = Handover {
        stamp: Stamp::new(0, last_tick, 0),
        successor,
        state_len: state.len().min(HANDOVER_STATE_LEN) as u32,
        ..Default::default()
    };
    let n = state.len().min(HANDOVER_STATE_LEN);
    h.state[..n].copy_from_slice(&state[..n]);
    h
}

/// Asks every stage to stop, then SIGTERM, then SIGKILL, and reaps them.
fn stop_all(active: &mut BTreeMap<String, StageProcess>, ports: &Ports) {
    for (stage, p) in active.iter() {
        if let Some(out) = ports.requests.get(stage) {
            let _ = out.send(StageRequest {
                stamp: Stamp::new(0, 0, 0),
                target_instance: p.instance,
                action: StageRequest::STOP,
                successor: 0,
                _pad: 0,
            });
        }
    }
    let deadline = now_ns() + 3_000_000_000;
    let mut termed = false;
    loop {
        let all_done = active.values_mut().all(|p| p.exited().is_some());
        if all_done {
            break;
        }
        if now_ns() > deadline {
            if termed {
                for p in active.values() {
                    p.signal(libc::SIGKILL);
                }
                break;
            }
            for p in active.values() {
                p.signal(libc::SIGTERM);
            }
            termed = true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for p in active.values_mut() {
        let _ = p.child.wait();
    }
    active.clear();
}
