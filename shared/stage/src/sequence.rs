//! The frames a stage has served, by tick.

use crate::metrics::Metrics;

/// Tracks the last frame tick a stage served: a frame it has served already
/// (a lockstep resend, history delivered after a hand-over) is skipped, and
/// frames it never saw (overwritten in a latest-only buffer) are counted as
/// dropped from the gap in ticks. Its ticks must come through the stage's
/// [`crate::TickWindow`] (`latest_within`): one frame stamped far ahead would
/// otherwise make every later frame look served already.
#[derive(Clone, Copy, Debug)]
pub struct FrameSequence {
    last: Option<u64>,
    every: u64,
}

impl FrameSequence {
    /// No frame served yet; a frame comes every `frame_every` ticks.
    pub fn new(frame_every: u32) -> Self {
        Self {
            last: None,
            every: u64::from(frame_every.max(1)),
        }
    }

    /// True when the frame of `tick` is new; then the frames skipped since
    /// the last one served are counted into `metrics`.
    pub fn admit(&self, tick: u64, metrics: &mut Metrics) -> bool {
        match self.last {
            Some(last) if tick <= last => false,
            Some(last) => {
                metrics.dropped((tick - last).saturating_sub(self.every) / self.every);
                true
            }
            None => true,
        }
    }

    /// The frame of `tick` has been served.
    pub fn served(&mut self, tick: u64) {
        self.last = Some(tick);
    }

    /// The last tick served.
    pub fn last(&self) -> Option<u64> {
        self.last
    }

    /// Continues after a predecessor that served up to `last`.
    pub fn resume_after(&mut self, last: Option<u64>) {
        self.last = last;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn served_frames_are_skipped_and_gaps_counted_as_dropped() {
        let mut m = Metrics::new("test", 0, 1);
        let mut s = FrameSequence::new(2);
        assert!(s.admit(0, &mut m));
        s.served(0);
        assert!(!s.admit(0, &mut m), "a resend is not served twice");
        assert!(s.admit(2, &mut m));
        s.served(2);
        // Frames 4 and 6 never arrived.
        assert!(s.admit(8, &mut m));
        assert_eq!(m.counters().2, 2);
        s.resume_after(Some(10));
        assert!(!s.admit(10, &mut m) && s.admit(12, &mut m));
    }
}
