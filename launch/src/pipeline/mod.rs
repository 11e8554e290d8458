//! The multi-process pipeline from the launcher's side: `lodestar run`,
//! `lodestar stats` and `lodestar swap`.
//!
//! Read `run_cmd` (flags to a checked configuration), then `launcher` (start,
//! serve, finish), which hears the bus through the `recorder` and acts on the
//! processes through the `supervisor` (one `process` each; `recovery` is the
//! state a restarted stage is given) following the `schedule` of swaps and
//! kills, with the `watchdog` against stalls (`mavlink`, `foxglove`: the bridges'
//! config, recovery state and report blocks); `report` and `plots` write what
//! the flight gave (the `evaluator`'s figures).

pub mod bootstrap;
pub mod child_exits;
pub mod evaluator;
pub mod foxglove;
pub mod launcher;
pub mod mavlink;
pub mod plots;
pub mod preflight;
pub mod process;
pub mod recorder;
pub mod recovery;
pub mod replay;
pub mod report;
pub mod run_cmd;
pub mod scenario;
pub mod schedule;
pub mod stats_cmd;
pub mod supervisor;
pub mod swap_cmd;
pub mod watchdog;
