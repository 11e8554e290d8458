//! Crash recovery's state: the hand-over the launcher gives the replacement
//! of a stage that died, built from the newest messages of the dead one it
//! saw on the bus (a swap's hand-over comes from the old process itself).

use lodestar_messages::{Handover, Stamp, HANDOVER_STATE_LEN};
use lodestar_stage::prior::{pkf_state, prior_to_state};
use lodestar_stage::PipelineConfig;

use super::evaluator::Trace;

/// The hand-over for instance `successor` of `stage`, from `trace`: the
/// source's true state and clock, the features and ransac stages' prior (the
/// PKF's newest estimate), the PKF's estimate with its shift state, the control
/// stage's newest command, the MAVLink bridge's newest estimate and fix.
/// A process without a state of its own gets an empty one.
pub fn recovery_handover(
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
        "pkf" => match trace.last_estimate {
            Some(e) => (e.stamp.tick, pkf_state(&e, None)),
            None => (none, Vec::new()),
        },
        "control" => match trace.last_command {
            Some(c) => (c.stamp.tick, c.accel.to_vec()),
            None => (none, Vec::new()),
        },
        "mavlink" => super::mavlink::recovery_state(trace),
        _ => (none, Vec::new()),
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
