//! The launcher's progress watchdog: a run whose control loop makes no
//! progress for `--stall-timeout` seconds is stopped, and the message names
//! the stage that has not served the tick everyone waits for.
//!
//! Progress is a command for a newer tick: every tick's chain (frame ->
//! matches -> fix -> estimate -> command) ends in one, in lockstep and in
//! realtime alike (in realtime the PKF publishes the prediction when a fix is
//! late, so only a stalled PKF, control or source stops the commands). The
//! source's lockstep resends repeat the same tick and are no progress.
//!
//! The timeout holds once the run has made progress: before the first
//! command, and again after a swap or restart until the next one, the first
//! input of a fresh process pays for its warm-up (the source loads the world,
//! the first frame faults the map in), which under load takes longer than
//! any tick later on; the stages' start-up bound applies then.

use super::evaluator::Trace;

/// Why the run is stalled.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Stall {
    /// The stage waited on.
    pub stage: String,
    /// The tick it has not served.
    pub tick: u64,
    /// What is missing, in words.
    pub missing: String,
}

/// Watches the newest commanded tick.
#[derive(Clone, Debug)]
pub struct Watchdog {
    timeout_ns: u64,
    /// Allowed until the first progress (fresh processes warm up).
    startup_ns: u64,
    /// Progress has been seen since the start or the last reset.
    armed: bool,
    /// Newest tick, at most the source's current one, that got a command.
    commanded: Option<u64>,
    since_ns: u64,
}

impl Watchdog {
    /// A watchdog that fires after `timeout_ns` without progress, counted
    /// from `now_ns`; until the first progress, after `startup_ns`.
    pub fn new(timeout_ns: u64, startup_ns: u64, now_ns: u64) -> Self {
        Self {
            timeout_ns,
            startup_ns: startup_ns.max(timeout_ns),
            armed: false,
            commanded: None,
            since_ns: now_ns,
        }
    }

    /// Starts the clock again, with the start-up allowance until the next
    /// progress (after a swap or restart, which has its own timeout).
    pub fn reset(&mut self, now_ns: u64) {
        self.since_ns = now_ns;
        self.armed = false;
    }

    /// The stall, once there has been no progress for the timeout.
    pub fn check(&mut self, trace: &Trace, now_ns: u64) -> Option<Stall> {
        // Commands for ticks the source has not reached are not believed (the
        // launcher's trace takes any well-formed message).
        let current = trace.current_tick();
        let from = self.commanded.map_or(0, |c| c + 1);
        if from <= current {
            if let Some((&k, _)) = trace
                .ticks
                .range(from..=current)
                .rev()
                .find(|(_, r)| r.commanded)
            {
                self.commanded = Some(k);
                self.since_ns = now_ns;
                self.armed = true;
            }
        }
        let allowed = if self.armed {
            self.timeout_ns
        } else {
            self.startup_ns
        };
        if now_ns.saturating_sub(self.since_ns) < allowed {
            return None;
        }
        Some(diagnose(trace, self.commanded.map_or(0, |c| c + 1)))
    }
}

/// The first stage of `tick`'s chain that has not served it.
pub fn diagnose(trace: &Trace, tick: u64) -> Stall {
    let stall = |stage: &str, missing: String| Stall {
        stage: stage.into(),
        tick,
        missing,
    };
    let record = trace.ticks.get(&tick).filter(|r| r.truth.is_some());
    let Some(r) = record else {
        return stall("source", format!("tick {tick} was never published"));
    };
    if r.estimate.is_none() {
        if r.has_frame {
            if trace.last_matches_tick.is_none_or(|m| m < tick) {
                return stall(
                    "features",
                    format!("no matches for the frame of tick {tick}"),
                );
            }
            if r.fix.is_none() {
                return stall("ransac", format!("no fix for the frame of tick {tick}"));
            }
        }
        return stall("pkf", format!("no estimate for tick {tick}"));
    }
    if !r.commanded {
        return stall("control", format!("no command for tick {tick}"));
    }
    stall("source", format!("tick {} was never published", tick + 1))
}

/// The state letter of process `pid` in words (`/proc/PID/stat`), if it can be read.
pub fn process_state(pid: u32) -> Option<&'static str> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The state follows the command name, which is in parentheses and may hold spaces.
    let state = stat.rsplit_once(')')?.1.split_whitespace().next()?;
    Some(match state {
        "R" => "running",
        "S" => "sleeping",
        "D" => "in uninterruptible wait",
        "T" | "t" => "stopped",
        "Z" => "a zombie",
        _ => "in an unusual state",
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use lodestar_messages::{Command, EstimateMsg, Fix, Stamp, Tick, Truth};

    fn flown(trace: &mut Trace, tick: u64, upto: &str) {
        trace.truth(&Truth {
            stamp: Stamp::new(0, tick, 0),
            ..Default::default()
        });
        trace.tick(&Tick {
            stamp: Stamp::new(0, tick, 0),
            has_frame: 1,
            ..Default::default()
        });
        let chain = ["features", "ransac", "pkf", "control"];
        let n = chain.iter().position(|s| *s == upto).unwrap_or(chain.len());
        if n > 0 {
            trace.last_matches_tick = Some(tick);
        }
        if n > 1 {
            trace.fix(&Fix {
                stamp: Stamp::new(0, tick, 0),
                ..Default::default()
            });
        }
        if n > 2 {
            trace.estimate(&EstimateMsg {
                stamp: Stamp::new(0, tick, 0),
                ..Default::default()
            });
        }
        if n > 3 {
            trace.command(&Command {
                stamp: Stamp::new(0, tick, 0),
                ..Default::default()
            });
        }
    }

    #[test]
    fn the_stall_names_the_first_stage_that_has_not_served_the_tick() {
        for stage in ["features", "ransac", "pkf", "control"] {
            let mut trace = Trace::default();
            flown(&mut trace, 0, "all");
            flown(&mut trace, 1, stage);
            let mut w = Watchdog::new(1000, 0, 0);
            assert_eq!(w.check(&trace, 0), None, "tick 0 commanded at 0");
            assert_eq!(w.check(&trace, 999), None, "not yet");
            let s = w.check(&trace, 1000).expect("stalled");
            assert_eq!((s.stage.as_str(), s.tick), (stage, 1), "{s:?}");
        }
        // Everything served: the source has not published the next tick.
        let mut trace = Trace::default();
        flown(&mut trace, 0, "all");
        let mut w = Watchdog::new(10, 0, 0);
        assert_eq!(w.check(&trace, 0), None);
        let s = w.check(&trace, 10).unwrap();
        assert_eq!((s.stage.as_str(), s.tick), ("source", 1));
    }

    #[test]
    fn a_newer_command_is_progress_and_a_command_from_the_future_is_not() {
        let mut trace = Trace::default();
        flown(&mut trace, 0, "all");
        let mut w = Watchdog::new(1000, 0, 0);
        assert_eq!(w.check(&trace, 500), None);
        flown(&mut trace, 1, "all");
        assert_eq!(w.check(&trace, 1400), None, "tick 1 commanded at 1400");
        // A command stamped with a tick the source never reached.
        trace.command(&Command {
            stamp: Stamp::new(0, 1 << 60, 0),
            ..Default::default()
        });
        flown(&mut trace, 2, "pkf");
        assert_eq!(w.check(&trace, 2000), None);
        let s = w.check(&trace, 2400).expect("stalled at tick 2");
        assert_eq!((s.stage.as_str(), s.tick), ("pkf", 2));
    }

    #[test]
    fn until_the_first_command_and_after_a_reset_the_start_up_allowance_holds() {
        let mut w = Watchdog::new(10, 1000, 0);
        let mut trace = Trace::default();
        assert_eq!(w.check(&trace, 999), None, "still loading the world");
        let s = w.check(&trace, 1000).expect("never started");
        assert_eq!((s.stage.as_str(), s.tick), ("source", 0));
        flown(&mut trace, 0, "pkf");
        let mut w = Watchdog::new(10, 1000, 0);
        assert_eq!(w.check(&trace, 999), None, "the first frame warms up");
        assert_eq!(w.check(&trace, 1000).map(|s| s.stage), Some("pkf".into()));
        // Armed by a command; a reset (a swap done) disarms it until the next one.
        let mut trace = Trace::default();
        flown(&mut trace, 0, "all");
        flown(&mut trace, 1, "ransac");
        let mut w = Watchdog::new(10, 1000, 0);
        assert_eq!(w.check(&trace, 5), None);
        assert_eq!(w.check(&trace, 15).map(|s| s.stage), Some("ransac".into()));
        w.reset(15);
        assert_eq!(w.check(&trace, 500), None);
        assert!(w.check(&trace, 1015).is_some());
    }

    #[test]
    fn a_stopped_process_reads_as_stopped() {
        let mut child = std::process::Command::new("sleep")
            .arg("30")
            .spawn()
            .expect("sleep starts");
        let pid = child.id();
        // Running, asleep, or in uninterruptible wait while exec reads the
        // binary (seen on a cold page cache), depending on how far it got;
        // alive and never stopped yet.
        let first = process_state(pid);
        assert!(first.is_some() && first != Some("stopped"), "{first:?}");
        // SAFETY: kill(2) on the child this test started.
        unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
        // The stop takes effect asynchronously: up to a second.
        let stopped = (0..100).any(|_| {
            std::thread::sleep(std::time::Duration::from_millis(10));
            process_state(pid) == Some("stopped")
        });
        let _ = child.kill();
        let _ = child.wait();
        assert!(stopped, "{:?}", process_state(pid));
        assert_eq!(process_state(pid), None, "gone");
    }
}
