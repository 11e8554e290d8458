//! The multi-process pipeline from the launcher's side: `lodestar run`,
//! `lodestar stats` and `lodestar swap`.

pub mod bootstrap;
pub mod evaluator;
pub mod foxglove;
pub mod preflight;
pub mod replay;
pub mod report;
pub mod run_cmd;
pub mod scenario;
pub mod stats_cmd;
pub mod supervisor;
pub mod swap_cmd;
pub mod watchdog;
