//! Late fixes applied at their capture time (docs/design.md's timing model).
//!
//! A fix arrives tens of milliseconds after its frame was captured, when the
//! filter may already have predicted past it. The timeline keeps, for the last
//! `capacity` ticks, the prior and posterior of each tick, the frames of
//! bearings applied there and the acceleration applied after it. A fix for an
//! earlier tick corrects that tick's posterior, then every later tick is
//! re-predicted with its stored command and re-corrected with its stored
//! frames: the result is the estimate the filter would have had, had the fix
//! arrived on time, to the last bit.

use std::collections::VecDeque;

use nalgebra::Vector3;

use crate::{Bearing, BearingFilter, BearingFrame, Correction, Estimate};

/// Why a fix could not be placed on the timeline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TimelineError {
    /// Older than the history kept.
    #[error("fix for tick {tick} is older than the oldest kept tick {oldest}")]
    TooOld {
        /// The fix's capture tick.
        tick: u64,
        /// The oldest tick still kept.
        oldest: u64,
    },
    /// Captured after the current tick.
    #[error("fix for tick {tick} is ahead of the current tick {current}")]
    InFuture {
        /// The fix's capture tick.
        tick: u64,
        /// The current tick.
        current: u64,
    },
}

#[derive(Clone, Debug)]
struct Entry {
    tick: u64,
    prior: Estimate,
    frames: Vec<BearingFrame>,
    posterior: Estimate,
    /// The acceleration applied from this tick to the next (`None` for the newest).
    command: Option<Vector3<f64>>,
}

/// A filter with a short history, so that late fixes land where they belong.
#[derive(Clone, Debug)]
pub struct Timeline<F> {
    filter: F,
    entries: VecDeque<Entry>,
    capacity: usize,
}

impl<F: BearingFilter> Timeline<F> {
    /// Starts at `tick` with `initial` as the estimate; keeps `capacity` ticks (at least 1).
    pub fn new(filter: F, initial: Estimate, tick: u64, capacity: usize) -> Self {
        let mut entries = VecDeque::with_capacity(capacity.max(1));
        entries.push_back(Entry {
            tick,
            prior: initial,
            frames: Vec::new(),
            posterior: initial,
            command: None,
        });
        Self {
            filter,
            entries,
            capacity: capacity.max(1),
        }
    }

    /// The filter.
    pub fn filter(&self) -> &F {
        &self.filter
    }

    /// The newest tick.
    pub fn current_tick(&self) -> u64 {
        self.newest().tick
    }

    /// The estimate at the newest tick.
    pub fn current(&self) -> &Estimate {
        &self.newest().posterior
    }

    /// The prediction for the newest tick, before any fix of that tick.
    pub fn current_prior(&self) -> &Estimate {
        &self.newest().prior
    }

    /// The estimate at `tick`, if kept.
    pub fn estimate_at(&self, tick: u64) -> Option<&Estimate> {
        self.index_of(tick).map(|i| &self.entries[i].posterior)
    }

    fn newest(&self) -> &Entry {
        self.entries.back().expect("a timeline is never empty")
    }

    fn index_of(&self, tick: u64) -> Option<usize> {
        let oldest = self.entries.front()?.tick;
        let i = tick.checked_sub(oldest)? as usize;
        (i < self.entries.len()).then_some(i)
    }

    /// Predicts one tick ahead with the acceleration applied during it.
    pub fn advance(&mut self, applied: &Vector3<f64>) -> &Estimate {
        let last = self.entries.back_mut().expect("never empty");
        last.command = Some(*applied);
        let prior = self.filter.predict(&last.posterior, applied);
        let tick = last.tick + 1;
        self.entries.push_back(Entry {
            tick,
            prior,
            frames: Vec::new(),
            posterior: prior,
            command: None,
        });
        while self.entries.len() > self.capacity {
            self.entries.pop_front();
        }
        self.current()
    }

    /// Applies the bearings of a frame captured at `tick`, re-propagating
    /// every later tick. Returns what the filter made of the frame.
    pub fn correct(
        &mut self,
        tick: u64,
        bearings: &[Bearing],
    ) -> Result<Correction, TimelineError> {
        self.correct_frame(tick, &BearingFrame::independent(bearings.to_vec()))
    }

    /// [`Timeline::correct`] for a frame whose bearings may share an attitude error.
    pub fn correct_frame(
        &mut self,
        tick: u64,
        frame: &BearingFrame,
    ) -> Result<Correction, TimelineError> {
        let current = self.current_tick();
        if tick > current {
            return Err(TimelineError::InFuture { tick, current });
        }
        let index = self.index_of(tick).ok_or(TimelineError::TooOld {
            tick,
            oldest: self.entries.front().map_or(current, |e| e.tick),
        })?;
        let entry = &mut self.entries[index];
        let correction = self.filter.correct_frame(&entry.posterior, frame);
        entry.posterior = correction.estimate;
        entry.frames.push(frame.clone());
        let filter = &self.filter;
        let entries = self.entries.make_contiguous();
        for j in index + 1..entries.len() {
            let (head, tail) = entries.split_at_mut(j);
            let previous = &head[j - 1];
            let command = previous.command.expect("every older entry has its command");
            let entry = &mut tail[0];
            entry.prior = filter.predict(&previous.posterior, &command);
            entry.posterior = entry.prior;
            for frame in &entry.frames {
                entry.posterior = filter.correct_frame(&entry.posterior, frame).estimate;
            }
        }
        Ok(correction)
    }
}
