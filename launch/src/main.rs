//! `lodestar`: the command people use. `main` only parses flags and dispatches;
//! each subcommand lives in its own module.

mod bench_cmd;
mod correspondences_csv;
mod demo;
mod fix_noise_cmd;
mod fuzz_cmd;
mod locate_cmd;
mod map_cmd;
mod montecarlo_cmd;
mod pipeline;
mod pose_cmd;
mod record_cmd;
mod world_cmd;

use clap::{Parser, Subcommand};

/// GPS-denied navigation of a UAV from one downward camera and a map.
///
/// lodestar flies a UAV without GPS (Karpenko et al. 2015): feature points of
/// the camera frame, matched against a geo-referenced map, give landmarks; a
/// P3P-RANSAC gated by the filter's prediction turns them into a pose fix; a
/// pseudo-measurement Kalman filter estimates position and velocity from the
/// fixes' bearings; a locally optimal controller keeps to the route.
///
/// `run` flies the whole loop as five processes over iceoryx2 shared memory
/// (simulated, or a recorded flight replayed) and writes report.json, the
/// trace and plots; `stats` and `swap` act on a running one; `record` writes
/// a simulated flight as a dataset. `world` and `map` make what a flight
/// needs, and `fix-noise` measures its fixes' error model; `pose`, `locate`,
/// `demo` and `montecarlo` run the parts offline;
/// `bench` measures the pipeline.
#[derive(Parser)]
#[command(name = "lodestar", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Camera pose from 2D-3D correspondences (CSV `u,v,x,y,z`), printed as JSON.
    Pose(pose_cmd::PoseArgs),
    /// One photo located against the map (with or without a position prior), printed as JSON.
    Locate(locate_cmd::LocateArgs),
    /// Pose fixes along a synthetic flight over relief, with and without the
    /// prediction gate, against ground truth.
    Demo(demo::DemoArgs),
    /// Bearing-only Monte Carlo flights: PKF against EKF and UKF, bias and ANEES.
    Montecarlo(montecarlo_cmd::MonteCarloArgs),
    /// The world: generate the default one, import one from your GeoTIFFs
    /// (two orthophotos and a height model or a flat height), or preview one.
    World(world_cmd::WorldArgs),
    /// The map database: build it from a world's template orthophoto.
    Map(map_cmd::MapArgs),
    /// The camera fixes' error model, measured against truth on a
    /// calibration flight: the `[fix_noise]` table a scenario takes.
    FixNoise(fix_noise_cmd::FixNoiseArgs),
    /// The whole pipeline: five stage processes over iceoryx2, swapped and
    /// restarted as asked or when one dies, evaluated, with report.json,
    /// trace.csv and plots (`--check`: the pre-flight check alone).
    Run(pipeline::run_cmd::RunArgs),
    /// The live per-stage table of a running pipeline.
    Stats(pipeline::stats_cmd::StatsArgs),
    /// Record a simulated flight as a recorded-flight dataset (replay it with `replay = "DIR"`).
    Record(record_cmd::RecordArgs),
    /// Replace one stage of a running pipeline with a new process (make before break).
    Swap(pipeline::swap_cmd::SwapArgs),
    /// The pipeline's benchmarks: transport, per-stage latency, the deadline
    /// study, render time, the MAVLink bridge, accuracy over many seeds.
    Bench(bench_cmd::BenchArgs),
    /// The fuzz campaign over every parser and message: no panic, no hang.
    Fuzz(fuzz_cmd::FuzzArgs),
}

fn main() {
    // iceoryx2 warns on stderr that no config file was loaded; its defaults are ours.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Pose(args) => pose_cmd::run(&args),
        Command::Locate(args) => locate_cmd::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Montecarlo(args) => montecarlo_cmd::run(&args),
        Command::World(args) => world_cmd::run(&args),
        Command::Map(args) => map_cmd::run(&args),
        Command::FixNoise(args) => fix_noise_cmd::run(&args),
        Command::Run(args) => pipeline::run_cmd::run(&args),
        Command::Record(args) => record_cmd::run(&args),
        Command::Stats(args) => pipeline::stats_cmd::run(&args),
        Command::Swap(args) => pipeline::swap_cmd::run(&args),
        Command::Bench(args) => bench_cmd::run(&args),
        Command::Fuzz(args) => fuzz_cmd::run(&args),
    };
    if let Err(err) = result {
        eprintln!("lodestar: error: {err:#}");
        std::process::exit(1);
    }
}
