//! The window of ticks a stage believes: a message whose tick no sender of
//! the pipeline could have stamped is rejected and counted, so that one
//! absurd tick can neither make a stage loop (the PKF predicting to tick
//! 2^60) nor silence it (every later message looking already served).
//!
//! The window is around the newest tick the stage has accepted:
//!
//! - **Ahead**: in lockstep no stage is ever more than a frame period ahead
//!   of the source's next tick (the source waits for every command), so the
//!   legitimate lead of a message over what a stage has seen is one frame
//!   period and a tick; a stage restarted after a crash resumes from the
//!   tick the launcher saw last, which trails by a few ticks at most.
//!   [`AHEAD_TICKS`] (64, the PKF's history) covers that many times over. In
//!   realtime the source ticks on while a stage is descheduled, stopped or
//!   restarting, so the window also grows by one tick per tick period since
//!   the stage's newest tick advanced (or since the process started, which
//!   covers the whole of a restart): a stage that was away for ten seconds
//!   accepts the hundred ticks it missed.
//! - **Behind**: the PKF applies a fix up to 64 ticks late (its history,
//!   `processes/pkf`) and counts an older one as too old, a successor gets up
//!   to 32 ticks of tick history and 8 fixes of history, and lockstep resends
//!   repeat the current tick. [`BEHIND_TICKS`] (128, twice the history) plus
//!   8 frame periods keeps all of those: a message further behind is not late,
//!   it is wrong.
//! - **End**: no sender stamps a tick at or past the flight's last
//!   ([`PipelineConfig::ticks`]).

use lodestar_messages::Invalid;

use crate::clock::now_ns;
use crate::config::PipelineConfig;

/// Lead over the newest accepted tick that lockstep and a restart explain
/// (beside a frame period and the realtime growth); see the module doc.
pub const AHEAD_TICKS: u64 = 64;
/// Lag behind the newest accepted tick that late fixes and history explain
/// (beside 8 frame periods); see the module doc.
pub const BEHIND_TICKS: u64 = 128;

/// The ticks a stage accepts; one per stage, shared by its inputs.
#[derive(Clone, Copy, Debug)]
pub struct TickWindow {
    /// Newest tick accepted (`None`: unknown, only the end applies).
    newest: Option<u64>,
    /// When `newest` last advanced (or the window was made), monotonic ns.
    since_ns: u64,
    ahead: u64,
    behind: u64,
    tick_ns: u64,
    /// First tick past the flight.
    end: u64,
}

impl TickWindow {
    /// The window of a stage starting with the flight: the flight begins at
    /// tick 0, and the window grows from now in realtime.
    pub fn new(config: &PipelineConfig) -> Self {
        let every = u64::from(config.frame_every.max(1));
        Self {
            newest: Some(0),
            since_ns: now_ns(),
            ahead: AHEAD_TICKS + every + 1,
            behind: BEHIND_TICKS + 8 * every,
            tick_ns: config.tick_ns().max(1),
            end: config.ticks,
        }
    }

    /// A window with explicit bounds, for tests: `newest` tick seen at
    /// `since_ns`, `ahead` and `behind` ticks of slack, ticks `tick_ns` apart,
    /// the flight ending before tick `end`.
    pub fn with_bounds(
        newest: Option<u64>,
        since_ns: u64,
        ahead: u64,
        behind: u64,
        tick_ns: u64,
        end: u64,
    ) -> Self {
        Self {
            newest,
            since_ns,
            ahead,
            behind,
            tick_ns: tick_ns.max(1),
            end,
        }
    }

    /// Whether `tick` (of `field`) is believable now.
    pub fn check(&self, field: &'static str, tick: u64) -> Result<(), Invalid> {
        self.check_at(field, tick, now_ns())
    }

    /// [`TickWindow::check`] at `now_ns`.
    pub fn check_at(&self, field: &'static str, tick: u64, now_ns: u64) -> Result<(), Invalid> {
        if tick >= self.end {
            return Err(Invalid::TickPastEnd { field });
        }
        let Some(newest) = self.newest else {
            return Ok(());
        };
        let grown = now_ns.saturating_sub(self.since_ns) / self.tick_ns;
        if tick > newest.saturating_add(self.ahead).saturating_add(grown) {
            return Err(Invalid::TickAhead { field });
        }
        if tick.saturating_add(self.behind) < newest {
            return Err(Invalid::TickBehind { field });
        }
        Ok(())
    }

    /// `tick` was accepted: the window moves with it when it is the newest.
    pub fn accept(&mut self, tick: u64) {
        self.accept_at(tick, now_ns());
    }

    /// [`TickWindow::accept`] at `now_ns`.
    pub fn accept_at(&mut self, tick: u64, now_ns: u64) {
        if self.newest.is_none_or(|n| tick > n) {
            self.newest = Some(tick);
            self.since_ns = now_ns;
        }
    }

    /// Continues after a predecessor whose last tick was `last` (`None`:
    /// unknown). The growth keeps counting from this process's start, which
    /// covers the time the hand-over or restart took.
    pub fn resume_after(&mut self, last: Option<u64>) {
        self.newest = last;
    }

    /// The newest tick accepted.
    pub fn newest(&self) -> Option<u64> {
        self.newest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn ticks_outside_the_window_are_refused_with_their_own_reason() {
        // Seen tick 100 at t = 0; 64 ahead, 128 behind, 100 ms ticks, 1000 in the flight.
        let w = TickWindow::with_bounds(Some(100), 0, 64, 128, 100 * MS, 1000);
        let f = "tick";
        assert_eq!(w.check_at(f, 101, 0), Ok(()));
        assert_eq!(w.check_at(f, 164, 0), Ok(()));
        assert_eq!(w.check_at(f, 165, 0), Err(Invalid::TickAhead { field: f }));
        assert_eq!(
            w.check_at(f, 1 << 60, 0),
            Err(Invalid::TickPastEnd { field: f })
        );
        assert_eq!(
            w.check_at(f, u64::MAX, 0),
            Err(Invalid::TickPastEnd { field: f })
        );
        assert_eq!(
            w.check_at(f, 1000, 0),
            Err(Invalid::TickPastEnd { field: f })
        );
        // A late fix 64 ticks back, and tick history, are believed; far older is not.
        assert_eq!(w.check_at(f, 0, 0), Ok(()));
        let w = TickWindow::with_bounds(Some(500), 0, 64, 128, 100 * MS, 1000);
        assert_eq!(w.check_at(f, 372, 0), Ok(()));
        assert_eq!(w.check_at(f, 371, 0), Err(Invalid::TickBehind { field: f }));
    }

    #[test]
    fn the_window_grows_while_the_stage_hears_nothing_and_moves_with_accepted_ticks() {
        let mut w = TickWindow::with_bounds(Some(100), 0, 64, 128, 100 * MS, 10_000);
        // Ten seconds away in realtime: the hundred ticks missed are believable.
        assert_eq!(w.check_at("t", 264, 10_000 * MS), Ok(()));
        assert!(w.check_at("t", 265, 10_000 * MS).is_err());
        w.accept_at(264, 10_000 * MS);
        assert_eq!(w.newest(), Some(264));
        assert!(w.check_at("t", 329, 10_000 * MS).is_err());
        // An older tick does not move it back.
        w.accept_at(200, 10_000 * MS);
        assert_eq!(w.newest(), Some(264));
        // Unknown start (a successor of a stage that never served): only the end applies.
        w.resume_after(None);
        assert_eq!(w.check_at("t", 9_999, 10_000 * MS), Ok(()));
        assert!(w.check_at("t", 10_000, 10_000 * MS).is_err());
    }
}
