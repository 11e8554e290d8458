//! `lodestar run`: its flags, checked and turned into the run's
//! configuration (`DIR/pipeline.json`) and the launcher's options; the
//! pre-flight check; then the [`launcher`](super::launcher) flies it.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use lodestar_stage::{Mode, PipelineConfig};

use super::launcher::{launch, LaunchOptions};
use super::process;
use super::scenario::{resolve, ScenarioFile};
use super::supervisor::{bridges, BRIDGES, STAGES};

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
    /// Give each stage (and bridge) a warm spare in standby, promoted when
    /// the process dies or is swapped (on|off).
    #[arg(long, default_value = "on", value_parser = parse_on_off, action = clap::ArgAction::Set)]
    pub spares: bool,
    /// Fly the scenario's waypoints in reverse order (over the same map and
    /// areas): e.g. the calibration flight of `lodestar fix-noise`.
    #[arg(long)]
    pub reverse_route: bool,
    /// Build the world and the map first if they are missing.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub build_missing: bool,
    /// Print the pre-flight check (route, heights above ground, map coverage,
    /// tick rate) and exit without flying: 0 when it passes, 1 when not.
    #[arg(long)]
    pub check: bool,
    /// Run the MAVLink bridge, sending to ADDR (`udpout:HOST:PORT`,
    /// `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`); the scenario's `[mavlink]`
    /// table sets the rest.
    #[arg(long, value_name = "ADDR")]
    pub mavlink: Option<String>,
    /// Serve the flight live to Foxglove (the Foxglove WebSocket protocol)
    /// on HOST:PORT, by default 127.0.0.1:8765; the scenario's `[foxglove]`
    /// table sets the rest.
    #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = "")]
    pub foxglove: Option<String>,
    /// Record the flight's Foxglove channels into this MCAP file (zstd chunks).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
}

impl RunArgs {
    /// A lockstep flight of `scenario` (the default scenario with `None`)
    /// at `seed` into `out`, on every available core, building a missing
    /// world and map, with no swaps, kills or bridges: what the commands
    /// that fly the pipeline as a measurement (`fix-noise`, `record`,
    /// `bench seeds`) start from.
    pub fn lockstep(scenario: Option<PathBuf>, seed: u64, out: PathBuf, run: String) -> Self {
        Self {
            scenario,
            mode: Mode::Lockstep,
            duration: None,
            cores: Vec::new(),
            seed,
            out,
            run,
            swap_at: Vec::new(),
            kill_at: Vec::new(),
            paced: false,
            stall_timeout: 10.0,
            spares: false,
            reverse_route: false,
            build_missing: true,
            check: false,
            mavlink: None,
            foxglove: None,
            record: None,
        }
    }

    /// What the flags ask of the launcher for the run `config` describes
    /// (its bridges: `--mavlink`, `--foxglove`, `--record` or the scenario's
    /// `[mavlink]` and `[foxglove]` tables).
    pub(crate) fn launch_options(&self, config: &PipelineConfig) -> LaunchOptions {
        LaunchOptions {
            cores: self.cores.clone(),
            bridges: bridges(config),
            swap_at: self.swap_at.clone(),
            kill_at: self.kill_at.clone(),
            stall_timeout_s: self.stall_timeout,
            spares: self.spares,
        }
    }
}

fn parse_on_off(text: &str) -> Result<bool, String> {
    match text {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("'{text}': expected on or off")),
    }
}

fn parse_at(text: &str) -> Result<(String, u64), String> {
    let (stage, tick) = text
        .split_once('@')
        .ok_or_else(|| format!("'{text}': expected STAGE@TICK"))?;
    if !STAGES.contains(&stage) && !BRIDGES.contains(&stage) {
        return Err(format!(
            "'{stage}': not a stage (one of {}, {})",
            STAGES.join(", "),
            BRIDGES.join(", ")
        ));
    }
    let tick = tick
        .parse()
        .map_err(|_| format!("'{text}': '{tick}' is not a tick number"))?;
    Ok((stage.to_string(), tick))
}

/// Runs the command.
pub fn run(args: &RunArgs) -> Result<()> {
    let mut args = args.clone();
    if args.cores.is_empty() {
        args.cores = process::available_cores();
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
    let summary = launch(&args.launch_options(&config), &config)?;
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
    if args.reverse_route {
        if config.replay.is_some() {
            bail!("--reverse-route: a replayed flight's route is the recording's");
        }
        config.waypoints.reverse();
        config.ticks = (config.reference()?.duration() / config.dt).floor() as u64;
    }
    super::mavlink::apply(&mut config, args)?;
    super::foxglove::apply(&mut config, args)?;
    config.out =
        std::path::absolute(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration {d}: must be a positive number of seconds");
        }
        config.ticks = config.ticks.min((d / config.dt).round() as u64 + 1);
    }
    let available = process::available_cores();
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
