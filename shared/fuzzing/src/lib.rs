//! The fuzz campaign over every parser and every message (`lodestar fuzz`).
//!
//! A [`runner::Target`] wraps one real loader: bytes in, a valid result or
//! a named error out. The [`mutate::Mutator`] edits real seed files
//! (`tests/data/fuzz-seeds/`), not only random bytes, so cases get past the
//! first checks: byte edits for every input, number and line edits for the
//! text formats, aligned extreme words for binary layouts, and the map
//! file's checksum recomputed for half the cases. The runner runs each case
//! on a worker thread under `catch_unwind` and a per-case watchdog; a panic
//! or a hang is counted and its input saved, and the campaign goes on.
//!
//! Targets here: [`files::MapFile`], [`files::WorldFolder`],
//! [`files::CameraYaml`], [`files::DatasetFolder`] and
//! [`messages::Messages`]; the launcher adds the scenario TOML and the
//! `lodestar pose` CSV, whose parsers live in it.
#![deny(missing_docs)]

pub mod files;
pub mod messages;
pub mod mutate;
pub mod runner;

pub use mutate::{InputKind, Mutator};
pub use runner::{run_all, run_target, Options, Rejected, Report, SeedFile, Target, TargetReport};

use std::sync::Arc;

/// The targets of this crate, in the order `lodestar fuzz` runs them.
pub fn library_targets() -> Vec<Arc<dyn Target>> {
    vec![
        Arc::new(files::MapFile),
        Arc::new(files::WorldFolder),
        Arc::new(files::CameraYaml),
        Arc::new(files::DatasetFolder),
        Arc::new(messages::Messages),
    ]
}
