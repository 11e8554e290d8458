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

use crate::{Bearing, BearingFilter, BearingFrame, Correction, Estimate, Pkf};

/// What a [`Timeline`] needs of a filter: a prediction and a frame's
/// correction over the filter's own state, as pure functions.
pub trait TimelineFilter {
    /// State and covariance: an [`Estimate`] for the six-state filters.
    type State: Copy + std::fmt::Debug;
    /// Prediction over one tick with the applied acceleration (eq. 10).
    fn predict_state(&self, state: &Self::State, accel: &Vector3<f64>) -> Self::State;
    /// Correction with one frame's bearings.
    fn correct_state(&self, state: &Self::State, frame: &BearingFrame) -> Correction<Self::State>;
}

impl TimelineFilter for Pkf {
    type State = Estimate;

    fn predict_state(&self, state: &Estimate, accel: &Vector3<f64>) -> Estimate {
        self.predict(state, accel)
    }

    fn correct_state(&self, state: &Estimate, frame: &BearingFrame) -> Correction {
        self.correct_frame(state, frame)
    }
}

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
struct Entry<S> {
    tick: u64,
    prior: S,
    /// The frames applied at this tick are the first `live`; the rest is
    /// storage kept from earlier use, refilled before anything is allocated.
    frames: Vec<BearingFrame>,
    live: usize,
    posterior: S,
    /// The acceleration applied from this tick to the next (`None` for the newest).
    command: Option<Vector3<f64>>,
}

impl<S: Copy> Entry<S> {
    fn new(tick: u64, prior: S) -> Self {
        Self {
            tick,
            prior,
            frames: Vec::new(),
            live: 0,
            posterior: prior,
            command: None,
        }
    }

    /// Makes this the entry of `tick`, keeping the frames' storage.
    fn reset(&mut self, tick: u64, prior: S) {
        self.tick = tick;
        self.prior = prior;
        self.live = 0;
        self.posterior = prior;
        self.command = None;
    }

    /// A frame slot for this tick, reusing storage when there is some.
    fn store(&mut self) -> &mut BearingFrame {
        if self.live == self.frames.len() {
            self.frames.push(BearingFrame::default());
        }
        self.live += 1;
        &mut self.frames[self.live - 1]
    }

    /// Storage for `frames` frames of `bearings` bearings each.
    fn reserve(&mut self, frames: usize, bearings: usize) {
        if self.frames.len() < frames {
            self.frames.reserve_exact(frames - self.frames.len());
            self.frames.resize_with(frames, BearingFrame::default);
        }
        for f in &mut self.frames {
            f.bearings
                .reserve_exact(bearings.saturating_sub(f.bearings.len()));
        }
    }
}

/// A filter with a short history, so that late fixes land where they belong.
///
/// Its storage is reused: the entry of a tick that leaves the history
/// becomes the newest, its frames' bearings refilled in place. With
/// [`Timeline::reserve_frames`] nothing is allocated once running.
#[derive(Clone, Debug)]
pub struct Timeline<F: TimelineFilter> {
    filter: F,
    entries: VecDeque<Entry<F::State>>,
    /// Entries made ahead by [`Timeline::reserve_frames`], taken while the
    /// history grows to `capacity`.
    spare: Vec<Entry<F::State>>,
    capacity: usize,
}

impl<F: TimelineFilter> Timeline<F> {
    /// Starts at `tick` with `initial` as the estimate; keeps `capacity` ticks (at least 1).
    pub fn new(filter: F, initial: F::State, tick: u64, capacity: usize) -> Self {
        let mut entries = VecDeque::with_capacity(capacity.max(1));
        entries.push_back(Entry::new(tick, initial));
        Self {
            filter,
            entries,
            spare: Vec::new(),
            capacity: capacity.max(1),
        }
    }

    /// Sets aside storage for every tick of the history: `frames_per_tick`
    /// frames of up to `bearings_per_frame` bearings each. Frames within
    /// those sizes are then stored without allocating; larger ones grow the
    /// storage once.
    pub fn reserve_frames(&mut self, frames_per_tick: usize, bearings_per_frame: usize) {
        let missing = self
            .capacity
            .saturating_sub(self.entries.len() + self.spare.len());
        self.spare.reserve_exact(missing);
        let newest = *self.current();
        self.spare
            .extend((0..missing).map(|_| Entry::new(0, newest)));
        for e in self.entries.iter_mut().chain(self.spare.iter_mut()) {
            e.reserve(frames_per_tick, bearings_per_frame);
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
    pub fn current(&self) -> &F::State {
        &self.newest().posterior
    }

    /// The prediction for the newest tick, before any fix of that tick.
    pub fn current_prior(&self) -> &F::State {
        &self.newest().prior
    }

    /// The estimate at `tick`, if kept.
    pub fn estimate_at(&self, tick: u64) -> Option<&F::State> {
        self.index_of(tick).map(|i| &self.entries[i].posterior)
    }

    fn newest(&self) -> &Entry<F::State> {
        self.entries.back().expect("a timeline is never empty")
    }

    fn index_of(&self, tick: u64) -> Option<usize> {
        let oldest = self.entries.front()?.tick;
        let i = tick.checked_sub(oldest)? as usize;
        (i < self.entries.len()).then_some(i)
    }

    /// Predicts one tick ahead with the acceleration applied during it.
    pub fn advance(&mut self, applied: &Vector3<f64>) -> &F::State {
        let last = self.entries.back_mut().expect("never empty");
        last.command = Some(*applied);
        let prior = self.filter.predict_state(&last.posterior, applied);
        let tick = last.tick + 1;
        // A full history gives its oldest entry (and its storage) to the newest.
        let reused = if self.entries.len() >= self.capacity {
            self.entries.pop_front()
        } else {
            self.spare.pop()
        };
        let entry = match reused {
            Some(mut e) => {
                e.reset(tick, prior);
                e
            }
            None => Entry::new(tick, prior),
        };
        self.entries.push_back(entry);
        self.current()
    }

    /// Applies the bearings of a frame captured at `tick`, re-propagating
    /// every later tick. Returns what the filter made of the frame.
    pub fn correct(
        &mut self,
        tick: u64,
        bearings: &[Bearing],
    ) -> Result<Correction<F::State>, TimelineError> {
        self.apply(tick, |stored| {
            stored.bearings.clear();
            stored.bearings.extend_from_slice(bearings);
            stored.attitude_covariance = None;
            stored.fix_covariance = None;
        })
    }

    /// [`Timeline::correct`] for a frame whose bearings may share an attitude error.
    pub fn correct_frame(
        &mut self,
        tick: u64,
        frame: &BearingFrame,
    ) -> Result<Correction<F::State>, TimelineError> {
        self.apply(tick, |stored| stored.clone_from(frame))
    }

    /// Stores the frame `fill` writes at `tick`, corrects with it and
    /// re-propagates every later tick.
    fn apply(
        &mut self,
        tick: u64,
        fill: impl FnOnce(&mut BearingFrame),
    ) -> Result<Correction<F::State>, TimelineError> {
        let current = self.current_tick();
        if tick > current {
            return Err(TimelineError::InFuture { tick, current });
        }
        let index = self.index_of(tick).ok_or(TimelineError::TooOld {
            tick,
            oldest: self.entries.front().map_or(current, |e| e.tick),
        })?;
        let entry = &mut self.entries[index];
        fill(entry.store());
        let correction = self
            .filter
            .correct_state(&entry.posterior, &entry.frames[entry.live - 1]);
        entry.posterior = correction.estimate;
        let filter = &self.filter;
        let entries = self.entries.make_contiguous();
        for j in index + 1..entries.len() {
            let (head, tail) = entries.split_at_mut(j);
            let previous = &head[j - 1];
            let command = previous.command.expect("every older entry has its command");
            let entry = &mut tail[0];
            entry.prior = filter.predict_state(&previous.posterior, &command);
            entry.posterior = entry.prior;
            for frame in &entry.frames[..entry.live] {
                entry.posterior = filter.correct_state(&entry.posterior, frame).estimate;
            }
        }
        Ok(correction)
    }
}

#[cfg(test)]
mod tests {
    use lodestar_flight::MotionModel;
    use nalgebra::{Matrix3, Matrix6, Vector6};

    use super::*;
    use crate::{BearingNoise, ElevationForm, Pkf};

    fn pkf() -> Pkf {
        Pkf {
            model: MotionModel {
                dt: 0.1,
                perturbation_sigma: 0.2,
            },
            noise: BearingNoise {
                landmark_sigma: Vector3::new(0.5, 0.5, 0.5),
                tan_phi_sigma: 2e-3,
                tan_lambda_sigma: 2e-3,
            },
            elevation: ElevationForm::Range,
        }
    }

    /// Tick `k`'s frame: a count of bearings that varies from tick to tick,
    /// with and without a shared attitude error.
    fn frame(k: u64) -> BearingFrame {
        let position = Vector3::new(3.0 * k as f64, 1.0, 800.0);
        let bearings = (0..3 + k % 7)
            .map(|i| {
                let a = i as f64 * 1.3 + k as f64 * 0.1;
                let landmark = position + Vector3::new(300.0 * a.cos(), 250.0 * a.sin(), -800.0);
                Bearing::exact(&position, &landmark)
            })
            .collect();
        BearingFrame {
            bearings,
            attitude_covariance: k
                .is_multiple_of(2)
                .then(|| Matrix3::from_diagonal_element(1e-6)),
            fix_covariance: None,
        }
    }

    #[test]
    fn late_fixes_through_reused_storage_give_the_on_time_estimates() {
        let initial = Estimate {
            x: Vector6::new(5.0, -5.0, 810.0, 3.0, 0.0, 0.0),
            p: Matrix6::from_diagonal(&Vector6::new(100.0, 100.0, 100.0, 1.0, 1.0, 1.0)),
        };
        let command = |k: u64| Vector3::new(0.1, -0.05 * k as f64, 0.0);
        // On time, by hand.
        let filter = pkf();
        let mut on_time = Vec::new();
        let mut e = initial;
        for k in 0..40u64 {
            e = filter.correct_frame(&e, &frame(k)).estimate;
            on_time.push(e);
            e = filter.predict(&e, &command(k));
        }
        // Odd ticks' frames on time, even ticks' two ticks late (so the
        // odd ones are re-applied from storage), in a history of four whose
        // storage wraps ten times, reserved for fewer bearings than some
        // frames hold.
        let mut late = Timeline::new(pkf(), initial, 0, 4);
        late.reserve_frames(1, 4);
        for k in 0..40u64 {
            if !k.is_multiple_of(2) {
                late.correct_frame(k, &frame(k)).unwrap();
            }
            if k >= 2 && k.is_multiple_of(2) {
                late.correct_frame(k - 2, &frame(k - 2)).unwrap();
                for j in k - 2..k {
                    assert_eq!(*late.estimate_at(j).unwrap(), on_time[j as usize]);
                }
            }
            if k < 39 {
                late.advance(&command(k));
            }
        }
        late.correct_frame(38, &frame(38)).unwrap();
        assert_eq!(*late.current(), on_time[39]);
    }
}
