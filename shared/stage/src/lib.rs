//! The harness every lodestar stage process runs in (docs/design.md's "What each
//! stage reports"): the iceoryx2 node and services of a pipeline run, an
//! event-driven loop sleeping on the run's wake board (no busy polling), hdrhistogram latency
//! recording, periodic stats, make-before-break hand-over between two
//! instances of a stage, and a clean exit on SIGINT and SIGTERM.

pub mod allocations;
pub mod bus;
pub mod clock;
pub mod config;
pub mod faults;
pub mod fix;
pub mod harness;
pub mod metrics;
pub mod prior;
pub mod scheduling;
pub mod sequence;
pub mod service;
pub mod wake;
pub mod window;

pub use bus::{Bus, FrameInput, FrameOutput, Input, Output, Topic};
pub use clock::now_ns;
pub use config::{
    CameraConfig, FixNoise, FoxgloveConfig, MavlinkConfig, Mode, PipelineConfig, ReplayConfig,
    StagePriorities,
};
pub use fix::{bearing_frame, fill_bearing_frame, frame_position};
pub use harness::{main_of, Context, Flow, Harness, Stage, StageArgs};
pub use metrics::{Metrics, StageRecord};
pub use sequence::FrameSequence;
pub use window::TickWindow;
