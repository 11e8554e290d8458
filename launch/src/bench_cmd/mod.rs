//! `lodestar bench ...`: the pipeline's benchmarks (issue 6), each writing a
//! table, JSON and PNG plots under `out/bench/`.

pub mod deadline;
pub mod mavlink;
pub mod render;
pub mod seeds;
pub mod stages;
pub mod transport;

use clap::{Args, Subcommand};

/// `lodestar bench`
#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// One frame hop: iceoryx2 zero-copy against a Unix socket and a crossbeam channel.
    Transport(transport::TransportArgs),
    /// The receiving side of the transport benchmark (started by it).
    #[command(hide = true)]
    TransportPeer(transport::PeerArgs),
    /// Each stage alone, fed at the nominal rate: service-time percentiles and margins.
    Stages(stages::StagesArgs),
    /// The whole pipeline at 10 to 50 Hz on two cores, on one core, and beside a CPU hog.
    Deadline(deadline::DeadlineArgs),
    /// The on-board camera's render time per frame along the scenario's route.
    Render(render::RenderArgs),
    /// The MAVLink bridge: the flight with and without it, and its estimate-to-wire latency.
    Mavlink(mavlink::MavlinkBenchArgs),
    /// One route flown at many seeds in lockstep: accuracy and ANEES, each
    /// flight's against its honest bounds, and pooled.
    Seeds(seeds::SeedsArgs),
    /// The CPU hog of the deadline study (started by it).
    #[command(hide = true)]
    Hog,
}

/// Runs the command.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    match &args.command {
        BenchCommand::Transport(a) => transport::run(a),
        BenchCommand::TransportPeer(a) => transport::peer(a),
        BenchCommand::Stages(a) => stages::run(a),
        BenchCommand::Deadline(a) => deadline::run(a),
        BenchCommand::Render(a) => render::run(a),
        BenchCommand::Mavlink(a) => mavlink::run(a),
        BenchCommand::Seeds(a) => seeds::run(a),
        BenchCommand::Hog => deadline::hog(),
    }
}

/// Pins the calling thread to `core`.
pub fn pin_thread(core: usize) {
    // SAFETY: a zeroed cpu_set_t is valid; sched_setaffinity(0, ..) applies to this thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(core, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}
