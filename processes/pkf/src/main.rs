//! `lodestar-pkf`: the pseudo-measurement Kalman filter (paper sec. 3.2, 4).
//! It predicts every tick with the acceleration the source applied (eq. 2,
//! 11-12), corrects with each fix's bearings at the fix's capture tick
//! (eq. 6, 10, 19; a late fix re-propagates the ticks after it), carries
//! the part of the fixes' error that persists between frames as a shift of
//! the position they see (`lodestar_filter::ShiftPkf`), and
//! publishes the state and covariance of each tick once that tick's fix is
//! in, or, in realtime, once waiting longer would make the command late.

use std::collections::VecDeque;
use std::time::Duration;

use anyhow::{bail, ensure, Result};
use lodestar_filter::{BearingFrame, Estimate, ShiftEstimate, ShiftPkf, Timeline};
use lodestar_messages::{EstimateMsg, Fix, FixStatus, Stamp, Tick, MAX_BEARINGS};
use lodestar_stage::prior::{pkf_from_state, pkf_state};
use lodestar_stage::{
    fill_bearing_frame, main_of, now_ns, Context, Flow, Harness, Input, Mode, Output, Stage,
    TickWindow, Topic,
};
use nalgebra::{Matrix3, Matrix6, SMatrix, Vector3, Vector6};

/// Ticks of history kept for late fixes.
const HISTORY: usize = 64;
/// Realtime: publish the prediction alone once a fix is this late (fraction
/// of a tick after its slot began), leaving the rest of the tick to the
/// control stage and the source.
const FIX_WAIT: f64 = 0.8;
/// Most fixes kept for ticks not yet predicted to. A legitimate early fix is
/// a tick or two ahead (its tick message is on another service), and only
/// one fix a tick is ever applied, so one per tick of the tick window's lead
/// is room to spare; past that the farthest ahead are dropped and counted.
const EARLY_MAX: usize = lodestar_stage::window::AHEAD_TICKS as usize;

/// The tick whose estimate is not out yet because its fix has not come.
#[derive(Clone, Copy, Debug)]
struct Waiting {
    tick: u64,
    capture_ns: u64,
    since_ns: u64,
    /// Realtime: when the prediction goes out if the fix has not come.
    deadline_ns: u64,
}

struct PkfStage {
    filter: ShiftPkf,
    initial: ShiftEstimate,
    timeline: Option<Timeline<ShiftPkf>>,
    waiting: Option<Waiting>,
    ticks: Input<Tick>,
    fixes: Input<Fix>,
    out: Output<EstimateMsg>,
    /// Fixes for ticks not yet predicted to (their tick message is still on
    /// its way): at most one a tick, at most [`EARLY_MAX`].
    early: Vec<Fix>,
    /// The step's ticks and fixes, kept between steps so the loop reuses
    /// their capacity instead of allocating.
    step_ticks: Vec<Tick>,
    step_fixes: Vec<Fix>,
    /// The fix being applied, as the filter takes it (its storage reused).
    frame: BearingFrame,
    /// The ticks this stage believes (ticks and fixes outside are rejected).
    window: TickWindow,
    /// Early fixes dropped: a second one for a tick, or past [`EARLY_MAX`].
    early_dropped: u64,
    /// Most early fixes kept between two steps.
    early_peak: usize,
    /// Ticks whose fix has been applied.
    applied: VecDeque<u64>,
    /// The last tick the predecessor published (its fixes are in the hand-over estimate).
    predecessor_served: Option<u64>,
    mode: Mode,
    fix_wait_ns: u64,
    /// A tick, ns.
    tick_ns: u64,
    late_fixes: u64,
    too_old: u64,
    published_without_fix: u64,
    /// Realtime: estimates published on the prediction alone because the tick's fix was late.
    fix_timeouts: u64,
    /// Of those, the ones seen only when the next tick came: published then.
    timeouts_overrun: u64,
    bearings_accepted: u64,
    bearings_rejected: u64,
    /// `fix_noise.white_scale`, on the bearings' noise.
    white_scale: f64,
}

impl PkfStage {
    fn new(h: &mut Harness) -> Result<Self> {
        let config = h.config().clone();
        let pkf = config.pkf();
        let filter = ShiftPkf {
            pkf,
            persistent: config.fix_noise.persistent(),
            common: config.fix_noise.common(),
        };
        // The launch point is known to within the initial sigmas.
        let (x, sigma) = config.initial_estimate()?;
        let initial = ShiftEstimate::new(&Estimate {
            x,
            p: Matrix6::from_diagonal(&sigma.component_mul(&sigma)),
        });
        h.wake_on(&Topic::Ticks);
        h.wake_on(&Topic::Fixes);
        let bus = h.bus();
        Ok(Self {
            filter,
            initial,
            timeline: None,
            waiting: None,
            ticks: bus.input(Topic::Ticks, 64)?,
            fixes: bus.input(Topic::Fixes, 64)?,
            out: bus.output(Topic::Estimates)?,
            early: Vec::with_capacity(EARLY_MAX + 64),
            step_ticks: Vec::with_capacity(64),
            step_fixes: Vec::with_capacity(EARLY_MAX + 64),
            frame: BearingFrame::independent(Vec::with_capacity(MAX_BEARINGS)),
            window: TickWindow::new(&config),
            early_dropped: 0,
            early_peak: 0,
            applied: VecDeque::with_capacity(HISTORY),
            predecessor_served: None,
            mode: config.mode,
            fix_wait_ns: (FIX_WAIT * config.dt * 1e9) as u64,
            tick_ns: config.tick_ns(),
            late_fixes: 0,
            too_old: 0,
            published_without_fix: 0,
            fix_timeouts: 0,
            timeouts_overrun: 0,
            bearings_accepted: 0,
            bearings_rejected: 0,
            white_scale: config.fix_noise.white_scale,
        })
    }

    /// The current estimate as published: the position and velocity with
    /// their covariance, and the shift state beside them; `None` before
    /// the first tick.
    fn estimate_msg(&self, tick: u64, capture_ns: u64, fix: bool) -> Option<EstimateMsg> {
        let state = self.timeline.as_ref()?.current();
        let mut msg = EstimateMsg {
            stamp: Stamp::new(0, tick, capture_ns),
            x: state.estimate().x.into(),
            fix_applied: fix as u8,
            late_fixes: self.late_fixes,
            ..Default::default()
        };
        for i in 0..9 {
            for j in 0..9 {
                msg.joint_p[i][j] = state.p[(i, j)];
            }
            if i < 6 {
                msg.p[i].copy_from_slice(&msg.joint_p[i][..6]);
            }
        }
        for i in 0..3 {
            msg.shift[i] = state.x[6 + i];
            for j in 0..3 {
                msg.shift_level[i][j] = state.level[(i, j)];
            }
        }
        Some(msg)
    }

    fn publish(
        &mut self,
        ctx: &mut Context,
        tick: u64,
        capture_ns: u64,
        start_ns: u64,
        fix: bool,
    ) -> Result<()> {
        let msg = self.estimate_msg(tick, capture_ns, fix).expect("started");
        if !fix {
            self.published_without_fix += 1;
        }
        self.out.send(msg)?;
        ctx.metrics.served(tick, start_ns, capture_ns);
        Ok(())
    }

    /// Publishes the prediction alone for `w`, whose fix did not come by
    /// its deadline.
    fn publish_prediction(&mut self, ctx: &mut Context, w: Waiting) -> Result<()> {
        self.fix_timeouts += 1;
        self.publish(ctx, w.tick, w.capture_ns, w.since_ns, false)
    }

    /// When tick `t`'s prediction goes out if its fix has not come:
    /// [`FIX_WAIT`] of a tick after the tick's slot began (its `due_ns` less
    /// a tick), so that a tick the source started late still leaves control
    /// and the source their share of it; from the capture time where there
    /// is no slot.
    fn deadline(&self, t: &Tick) -> u64 {
        let from_capture = t.stamp.capture_ns + self.fix_wait_ns;
        if t.due_ns == 0 {
            return from_capture;
        }
        from_capture.min(t.due_ns.saturating_sub(self.tick_ns - self.fix_wait_ns))
    }

    fn on_tick(&mut self, ctx: &mut Context, t: &Tick) -> Result<()> {
        let now = now_ns();
        if let Some(w) = self.waiting.filter(|w| t.stamp.tick > w.tick) {
            self.waiting = None;
            if self.mode == Mode::Realtime {
                // A newer tick while the previous one still waits for its
                // fix: this process did not run between that tick's
                // deadline and this tick. Its estimate goes out now, late
                // but not lost, and before the timeline moves past it.
                self.timeouts_overrun += 1;
                self.publish_prediction(ctx, w)?;
            } else {
                // Lockstep: the source moved on, so that tick's command came
                // from another instance (a hand-over); nothing to publish.
                ctx.metrics.dropped(1);
            }
        }
        match self.timeline.as_mut() {
            None => self.timeline = Some(timeline(self.filter, self.initial, t.stamp.tick)),
            // Already predicted to: a resend, or history after a hand-over.
            Some(timeline) if t.stamp.tick <= timeline.current_tick() => return Ok(()),
            Some(timeline) => {
                while timeline.current_tick() < t.stamp.tick {
                    timeline.advance(&Vector3::from(t.applied_accel));
                }
            }
        }
        if t.has_frame == 1 {
            self.waiting = Some(Waiting {
                tick: t.stamp.tick,
                capture_ns: t.stamp.capture_ns,
                since_ns: now,
                deadline_ns: self.deadline(t),
            });
        } else {
            self.publish(ctx, t.stamp.tick, t.stamp.capture_ns, now, false)?;
        }
        Ok(())
    }

    fn on_fix(&mut self, ctx: &mut Context, f: &Fix) -> Result<bool> {
        let start = now_ns();
        let Some(timeline) = self.timeline.as_mut() else {
            return Ok(false);
        };
        let tick = f.stamp.tick;
        if tick > timeline.current_tick() {
            return Ok(false); // keep it until its tick arrives
        }
        if self.applied.contains(&tick) || self.predecessor_served.is_some_and(|t| tick <= t) {
            return Ok(true); // applied already, here or by the predecessor
        }
        if f.status() == Some(FixStatus::Ok) {
            // The noise model's parts scale with what the bearings alone
            // tell the filter, not with the fix's centre from all its
            // inliers (docs/accuracy.md, "What the filter takes").
            fill_bearing_frame(&mut self.frame, f, &self.filter.pkf, self.white_scale);
            match timeline.correct_frame(tick, &self.frame) {
                Ok(c) => {
                    self.bearings_accepted += c.accepted as u64;
                    self.bearings_rejected += c.rejected.len() as u64;
                }
                Err(_) => {
                    self.too_old += 1;
                    ctx.metrics.dropped(1);
                    return Ok(true);
                }
            }
        }
        while self.applied.len() >= HISTORY {
            self.applied.pop_front();
        }
        self.applied.push_back(tick);
        match self.waiting {
            Some(w) if w.tick == tick => {
                self.waiting = None;
                self.publish(
                    ctx,
                    tick,
                    w.capture_ns,
                    start,
                    f.status() == Some(FixStatus::Ok),
                )?;
            }
            _ => self.late_fixes += 1,
        }
        Ok(true)
    }
}

impl PkfStage {
    /// Keeps `early` bounded: the first fix of each tick (only one a tick is
    /// ever applied), and of those the [`EARLY_MAX`] nearest the filter's
    /// tick, the ones a legitimate early fix is among. Each drop is counted.
    fn bound_early(&mut self, ctx: &mut Context) {
        // `early` is in tick order, each tick's fixes in arrival order.
        let before = self.early.len();
        self.early.dedup_by_key(|f| f.stamp.tick);
        self.early.truncate(EARLY_MAX);
        let dropped = (before - self.early.len()) as u64;
        if dropped > 0 {
            self.early_dropped += dropped;
            ctx.metrics.dropped(dropped);
        }
    }
}

/// A timeline of [`HISTORY`] ticks from `estimate` at `tick`, its storage
/// set aside for one fix a tick (only one is ever applied) of up to
/// [`MAX_BEARINGS`] bearings: the loop then stores fixes without allocating.
fn timeline(filter: ShiftPkf, estimate: ShiftEstimate, tick: u64) -> Timeline<ShiftPkf> {
    let mut timeline = Timeline::new(filter, estimate, tick, HISTORY);
    timeline.reserve_frames(1, MAX_BEARINGS);
    timeline
}

/// Sorts `fixes` by tick, stably, in place and without allocating.
fn insertion_sort_by_tick(fixes: &mut [Fix]) {
    for i in 1..fixes.len() {
        let mut j = i;
        while j > 0 && fixes[j - 1].stamp.tick > fixes[j].stamp.tick {
            fixes.swap(j - 1, j);
            j -= 1;
        }
    }
}

impl Stage for PkfStage {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        let mut ticks = std::mem::take(&mut self.step_ticks);
        ticks.clear();
        ticks.extend(self.ticks.drain_within(&mut self.window, ctx.metrics));
        ticks.sort_unstable_by_key(|t| t.stamp.tick);
        let mut fixes = std::mem::take(&mut self.step_fixes);
        fixes.clear();
        fixes.append(&mut self.early);
        fixes.extend(self.fixes.drain_within(&mut self.window, ctx.metrics));
        // Stable, so a tick's fixes stay in arrival order; by insertion, as
        // the few fixes of a step need no scratch buffer (`sort_by_key` may
        // allocate one).
        insertion_sort_by_tick(&mut fixes);
        // Interleave by tick: a fix is applied once its tick has been predicted to.
        let mut fi = 0;
        for t in &ticks {
            while fi < fixes.len() && fixes[fi].stamp.tick < t.stamp.tick {
                if !self.on_fix(ctx, &fixes[fi])? {
                    self.early.push(fixes[fi]);
                }
                fi += 1;
            }
            self.on_tick(ctx, t)?;
        }
        for f in &fixes[fi..] {
            if !self.on_fix(ctx, f)? {
                self.early.push(*f);
            }
        }
        self.step_ticks = ticks;
        self.step_fixes = fixes;
        self.bound_early(ctx);
        self.early_peak = self.early_peak.max(self.early.len());
        if self.mode == Mode::Realtime {
            if let Some(w) = self.waiting {
                if now_ns() >= w.deadline_ns {
                    self.waiting = None;
                    self.publish_prediction(ctx, w)?;
                }
            }
        }
        Ok(Flow::Continue)
    }

    fn timeout(&self, now: u64) -> Option<Duration> {
        match (self.mode, self.waiting) {
            (Mode::Realtime, Some(w)) => {
                Some(Duration::from_nanos(w.deadline_ns.saturating_sub(now)))
            }
            _ => None,
        }
    }

    fn last_tick(&self) -> Option<u64> {
        self.timeline.as_ref().map(|t| t.current_tick())
    }

    fn handover_state(&self) -> Vec<f64> {
        // A predecessor without the shift's part (45 numbers) starts the shift afresh.
        self.estimate_msg(0, 0, false).map_or_else(Vec::new, |e| {
            pkf_state(&e, self.waiting.map(|w| w.capture_ns))
        })
    }

    fn take_over(&mut self, last_tick: Option<u64>, state: &[f64]) -> Result<()> {
        self.window.resume_after(last_tick);
        let Some(tick) = last_tick else {
            return Ok(()); // the predecessor had not started: start afresh
        };
        let Some(handover) = pkf_from_state(state, tick) else {
            bail!(
                "pkf hand-over state has {} numbers, expected at least 42",
                state.len()
            );
        };
        let e = &handover.estimate;
        let mut estimate = ShiftEstimate::new(&Estimate {
            x: Vector6::from(e.x),
            p: Matrix6::from_fn(|i, j| e.p[i][j]),
        });
        if handover.has_shift {
            estimate.x.fixed_rows_mut::<3>(6).copy_from_slice(&e.shift);
            estimate.p = SMatrix::<f64, 9, 9>::from_fn(|i, j| e.joint_p[i][j]);
            estimate.level = Matrix3::from_fn(|i, j| e.shift_level[i][j]);
        }
        ensure!(
            estimate.is_finite(),
            "pkf hand-over state is not finite: {estimate:?}"
        );
        self.timeline = Some(timeline(self.filter, estimate, tick));
        // Waiting for its fix: that fix is still to be applied here.
        self.predecessor_served = if handover.waiting_capture_ns.is_some() {
            tick.checked_sub(1)
        } else {
            Some(tick)
        };
        // The hand-over carries the capture time alone: the deadline is
        // then counted from it.
        self.waiting = handover.waiting_capture_ns.map(|capture_ns| Waiting {
            tick,
            capture_ns,
            since_ns: now_ns(),
            deadline_ns: capture_ns + self.fix_wait_ns,
        });
        self.late_fixes = e.late_fixes;
        Ok(())
    }

    fn refresh(&self) {
        self.out.refresh();
    }

    fn extra(&self) -> serde_json::Value {
        serde_json::json!({
            "late_fixes": self.late_fixes,
            "fixes_too_old": self.too_old,
            "published_without_fix": self.published_without_fix,
            "fix_timeouts": self.fix_timeouts,
            "fix_timeouts_overrun": self.timeouts_overrun,
            "bearings_accepted": self.bearings_accepted,
            "bearings_rejected": self.bearings_rejected,
            "early_fixes_dropped": self.early_dropped,
            "early_fixes_peak": self.early_peak,
        })
    }
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("pkf", PkfStage::new);
}
