//! `lodestar-source`: flies the true UAV (eq. 2, wind as W), applies the latest
//! command, renders the on-board camera frame from the true pose straight into
//! a loaned shared-memory sample and publishes it (paper sec. 3.1, 7).
//!
//! Realtime: tick k+1 starts at `t0 + (k+1) dt` by the wall clock; a command
//! for tick k that has not arrived by then is a deadline miss, and the last
//! command is held. Lockstep: tick k+1 starts when the command of tick k
//! arrives; a frame that got no answer in two seconds is sent again (the
//! stages downstream drop what they have already served).
//!
//! Replay (`replay` in the config): the flight is a recorded one. Each tick
//! sends the acceleration `motion.csv` says was flown over it, the frame
//! whose time is nearest the tick (undistorted with `camera.yaml`; a missing
//! or unreadable one is a dropped frame and the flight goes on) and the
//! recorded truth; commands are still awaited and counted, but not flown
//! (open loop). Record (`record` in the config): every tick's frame (PNG),
//! acceleration and truth also go into a dataset folder.

use std::time::Duration;

use anyhow::{Context as _, Result};
use lodestar_dataset::{Dataset, DatasetWriter, FrameSchedule, Prefetcher};
use lodestar_flight::{camera_pose_from_flight, ReferenceTrajectory, TrueUav};
use lodestar_geometry::PinholeCamera;
use lodestar_messages::{Command, FrameHeader, Stamp, Tick, Truth};
use lodestar_render::FrameRenderer;
use lodestar_stage::bus::FrameOutput;
use lodestar_stage::{main_of, now_ns, Context, Flow, Harness, Input, Mode, Output, Stage, Topic};
use lodestar_world::World;
use nalgebra::{Vector3, Vector6};

/// Lockstep: resend a frame that got no command in this long.
const RESEND_NS: u64 = 2_000_000_000;
/// Replay: frames decoded ahead of the flight.
const PREFETCH: usize = 2;

/// Where the flight comes from.
enum Flight {
    /// Flown here and rendered over the world.
    Simulated(Box<FrameRenderer<'static>>),
    /// Read from a dataset.
    Replayed(Box<Replay>),
}

/// A recorded flight being replayed.
struct Replay {
    dataset: Dataset,
    /// Decodes the coming frames on its own thread while the source waits.
    frames: Prefetcher,
    schedule: FrameSchedule,
    has_truth: bool,
    width: usize,
    height: usize,
    /// Frames that could not be read.
    dropped: u64,
}

struct Source {
    flight: Flight,
    camera: PinholeCamera,
    reference: ReferenceTrajectory,
    /// The true UAV (replay: the recorded state, zeros without truth).
    uav: TrueUav,
    /// `lodestar record`: the dataset written as the flight goes.
    recorder: Option<DatasetWriter>,
    /// Newest tick recorded.
    recorded: Option<u64>,
    mode: Mode,
    paced: bool,
    dt: f64,
    tick_ns: u64,
    ticks: u64,
    frame_every: u64,
    attitude_sigma: f64,
    /// The current tick (its frame is out).
    tick: u64,
    /// Capture time of the current tick.
    capture_ns: u64,
    /// Realtime: tick k is due at `origin_ns + k * tick_ns`.
    origin_ns: u64,
    /// The command applied while no newer one has arrived, and its tick.
    held: (Vector3<f64>, Option<u64>),
    /// The acceleration applied into the current tick.
    applied: Vector3<f64>,
    /// The command for the current tick, once it is here.
    answer: Option<Vector3<f64>>,
    misses: u64,
    resends: u64,
    /// Realtime ticks flown without a frame to catch up after an outage.
    caught_up: u64,
    sent_at_ns: u64,
    started: bool,
    frames: FrameOutput,
    /// A replayed frame read into its loaned sample, sent after the tick message.
    replay_frame: Option<lodestar_stage::bus::FrameSample>,
    tick_out: Output<Tick>,
    truth_out: Output<Truth>,
    commands: Input<Command>,
    config: lodestar_stage::PipelineConfig,
}

impl Source {
    fn new(h: &mut Harness) -> Result<Self> {
        let config = h.config().clone();
        let c = &config.camera;
        let camera = PinholeCamera::new(c.fx, c.fy, c.cx, c.cy);
        let reference = config.reference()?;
        let flight = match &config.replay {
            None => {
                let world = World::load(&config.world)
                    .with_context(|| format!("world {}", config.world.display()))?;
                // The world lives as long as the process.
                let world: &'static World = Box::leak(Box::new(world));
                Flight::Simulated(Box::new(
                    FrameRenderer::new(world, camera, c.width as usize, c.height as usize)
                        .with_threads(config.render_threads.max(1)),
                ))
            }
            Some(r) => {
                let dataset = Dataset::load(&r.dir, config.dt)
                    .with_context(|| format!("replay {}", r.dir.display()))?;
                // The undistortion on the low-priority prefetch thread alone,
                // never on OpenCV workers that would preempt this loop.
                lodestar_dataset::decode_on_the_calling_thread()?;
                let reader = dataset.reader()?;
                let undistorts = reader.undistorts();
                let schedule = dataset.schedule(config.dt, config.ticks);
                let order = schedule.by_tick.values().copied().collect();
                let mut frames = Prefetcher::new(reader, order, dataset.pixels(), PREFETCH);
                frames.start();
                eprintln!(
                    "lodestar-source: replaying {}: {} frames at {} ticks ({} skipped, {} more than 1 ms off their tick, largest offset {:.3} ms), undistortion {}",
                    r.dir.display(),
                    dataset.frames.len(),
                    schedule.by_tick.len(),
                    schedule.skipped,
                    schedule.off_tick,
                    schedule.max_offset_s * 1e3,
                    if undistorts { "on" } else { "off (no distortion)" },
                );
                Flight::Replayed(Box::new(Replay {
                    width: dataset.calibration.width as usize,
                    height: dataset.calibration.height as usize,
                    has_truth: dataset.truth.is_some(),
                    dataset,
                    frames,
                    schedule,
                    dropped: 0,
                }))
            }
        };
        let state = match &flight {
            Flight::Replayed(r) => replayed_state(r, 0, config.dt),
            Flight::Simulated(_) => config.launch_state()?,
        };
        let uav = TrueUav::new(state, config.model(), config.limits());
        let recorder = match &config.record {
            Some(dir) => Some(
                DatasetWriter::open(dir)
                    .with_context(|| format!("recording into {}", dir.display()))?,
            ),
            None => None,
        };
        h.wake_on(&Topic::Commands);
        let bus = h.bus();
        Ok(Self {
            flight,
            camera,
            reference,
            uav,
            recorder,
            recorded: None,
            mode: config.mode,
            paced: config.paced,
            dt: config.dt,
            tick_ns: config.tick_ns(),
            ticks: config.ticks,
            frame_every: config.frame_every as u64,
            attitude_sigma: config.camera.attitude_sigma,
            tick: 0,
            capture_ns: 0,
            origin_ns: 0,
            held: (Vector3::zeros(), None),
            applied: Vector3::zeros(),
            answer: None,
            misses: 0,
            resends: 0,
            caught_up: 0,
            sent_at_ns: 0,
            started: false,
            frames: bus.frame_output(c.width as usize * c.height as usize)?,
            replay_frame: None,
            tick_out: bus.output(Topic::Ticks)?,
            truth_out: bus.output(Topic::Truth)?,
            commands: bus.input(Topic::Commands, 64)?,
            config,
        })
    }

    /// Publishes the current tick: the tick message, the frame, the truth.
    fn publish(
        &mut self,
        ctx: &mut Context,
        applied: Vector3<f64>,
        missed: bool,
        camera_on: bool,
    ) -> Result<()> {
        let start = now_ns();
        self.applied = applied;
        self.capture_ns = start;
        let tick = self.tick;
        let stamp = Stamp::new(0, tick, self.capture_ns);
        let t = tick as f64 * self.dt;
        let has_frame = match &mut self.flight {
            Flight::Simulated(_) => camera_on && tick.is_multiple_of(self.frame_every),
            // A frame that cannot be read is dropped: the tick goes out without it.
            Flight::Replayed(r) => {
                let pixels = r.width * r.height;
                match r.schedule.by_tick.get(&tick) {
                    Some(&i) if camera_on => {
                        let mut sample = self.frames.loan(pixels)?;
                        match r.frames.take(i, sample.payload_mut()) {
                            Ok(()) => {
                                *sample.user_header_mut() = FrameHeader {
                                    stamp,
                                    width: r.width as u32,
                                    height: r.height as u32,
                                    intrinsics: [
                                        self.camera.fx,
                                        self.camera.fy,
                                        self.camera.cx,
                                        self.camera.cy,
                                    ],
                                };
                                self.replay_frame = Some(sample);
                                true
                            }
                            Err(e) => {
                                r.dropped += 1;
                                ctx.metrics.dropped(1);
                                ctx.metrics
                                    .note_error(&format!("tick {tick}: {e} (dropped)"));
                                false
                            }
                        }
                    }
                    _ => false,
                }
            }
        };
        self.tick_out.send(Tick {
            stamp,
            applied_accel: applied.into(),
            command_tick: self.held.1.unwrap_or(u64::MAX),
            due_ns: self.due_ns(),
            has_frame: has_frame as u8,
            deadline_missed: missed as u8,
            _pad: [0; 6],
        })?;
        let record = self.recorder.is_some() && self.recorded.is_none_or(|r| tick > r);
        // The true attitude of this tick's rendered frame, for the evaluator's Cramér-Rao bound.
        let mut camera_rotation = [[0.0; 3]; 3];
        if let Some(sample) = self.replay_frame.take() {
            self.frames.send(sample)?;
        } else if has_frame {
            let Flight::Simulated(renderer) = &mut self.flight else {
                unreachable!("a replayed frame is loaned above")
            };
            let mut rng = self.config.rng("attitude", tick);
            let pose = camera_pose_from_flight(
                &self.uav.position(),
                &self.uav.state.fixed_rows::<3>(3).into_owned(),
                self.attitude_sigma,
                &mut rng,
            );
            camera_rotation =
                std::array::from_fn(|i| std::array::from_fn(|j| pose.rotation[(i, j)]));
            let (width, height) = (renderer.width(), renderer.height());
            let mut sample = self.frames.loan(width * height)?;
            renderer
                .render(&pose, sample.payload_mut())
                .with_context(|| format!("rendering frame {tick}"))?;
            if let (true, Some(w)) = (record, self.recorder.as_mut()) {
                w.frame(t, tick, sample.payload(), width as u32, height as u32)?;
            }
            *sample.user_header_mut() = FrameHeader {
                stamp,
                width: width as u32,
                height: height as u32,
                intrinsics: [
                    self.camera.fx,
                    self.camera.fy,
                    self.camera.cx,
                    self.camera.cy,
                ],
            };
            self.frames.send(sample)?;
        }
        if let Flight::Replayed(r) = &self.flight {
            self.uav.state = replayed_state(r, tick, self.dt);
        }
        if let (true, Some(w)) = (record, self.recorder.as_mut()) {
            if tick > 0 {
                // The acceleration flown over the tick that just ended.
                w.motion((tick - 1) as f64 * self.dt, applied.into())?;
            }
            w.truth(t, self.uav.state.into())?;
            w.flush()?;
            self.recorded = Some(tick);
        }
        let r = self.reference.at_tick(tick as usize, self.dt);
        self.truth_out.send(Truth {
            stamp,
            state: self.uav.state.into(),
            reference: r.position.into(),
            applied_accel: applied.into(),
            deadline_misses: self.misses,
            command_tick: self.held.1.unwrap_or(u64::MAX),
            camera_rotation,
        })?;
        ctx.metrics.served(tick, start, self.capture_ns);
        self.sent_at_ns = now_ns();
        Ok(())
    }

    /// Flies from the current tick to the next with the command for it (or
    /// the held one) and publishes the new tick.
    fn advance(&mut self, ctx: &mut Context, camera_on: bool) -> Result<()> {
        let missed = self.answer.is_none();
        let command = match self.answer.take() {
            Some(a) => {
                self.held = (a, Some(self.tick));
                a
            }
            None => {
                self.misses += 1;
                ctx.metrics.missed_deadline();
                self.held.0
            }
        };
        let applied = match &self.flight {
            Flight::Simulated(_) => {
                let mut rng = self.config.rng("wind", self.tick);
                self.uav.fly(&command, &mut rng)
            }
            // Open loop: the recorded acceleration over the coming tick.
            Flight::Replayed(r) => {
                let t = self.tick as f64 * self.dt;
                Vector3::from(r.dataset.motion.mean(t, t + self.dt))
            }
        };
        self.tick += 1;
        self.publish(ctx, applied, missed, camera_on)
    }

    /// Realtime: when the current tick ends by the wall clock, the deadline
    /// of its command (the tick message carries it); 0 in lockstep.
    fn due_ns(&self) -> u64 {
        match self.mode {
            Mode::Realtime => self.origin_ns + (self.tick + 1) * self.tick_ns,
            Mode::Lockstep => 0,
        }
    }

    fn read_commands(&mut self, ctx: &mut Context) {
        // One sample at a time, not `drain`'s Vec: the loop allocates nothing.
        while let Some(sample) = self.commands.next_valid(ctx.metrics) {
            let c = *sample.payload();
            if c.stamp.tick == self.tick {
                self.answer = Some(Vector3::from(c.accel));
            }
        }
    }
}

impl Stage for Source {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        if !self.started {
            self.started = true;
            if self.origin_ns == 0 {
                self.origin_ns = now_ns();
                self.publish(ctx, Vector3::zeros(), false, true)?;
                return Ok(Flow::Continue);
            }
        }
        self.read_commands(ctx);
        let now = now_ns();
        match self.mode {
            Mode::Lockstep => {
                let slot = self.origin_ns + (self.tick + 1) * self.tick_ns;
                if self.answer.is_some() && (!self.paced || now >= slot) {
                    if self.tick + 1 >= self.ticks {
                        return Ok(Flow::Finished);
                    }
                    self.advance(ctx, true)?;
                } else if now.saturating_sub(self.sent_at_ns) > RESEND_NS {
                    // Nobody answered: a stage died holding the frame. Send it again.
                    self.resends += 1;
                    self.publish(ctx, self.applied, false, true)?;
                }
            }
            Mode::Realtime => {
                // After an outage (a restarted source) the UAV flew on with
                // the held command: catch up without frames, then tick.
                while now >= self.origin_ns + (self.tick + 2) * self.tick_ns
                    && self.tick + 2 < self.ticks
                {
                    self.advance(ctx, false)?;
                    self.caught_up += 1;
                }
                if now >= self.due_ns() {
                    if self.tick + 1 >= self.ticks {
                        return Ok(Flow::Finished);
                    }
                    self.advance(ctx, true)?;
                }
            }
        }
        Ok(Flow::Continue)
    }

    fn timeout(&self, now: u64) -> Option<Duration> {
        Some(match self.mode {
            Mode::Realtime => Duration::from_nanos(self.due_ns().saturating_sub(now)),
            Mode::Lockstep => {
                let resend = (self.sent_at_ns + RESEND_NS).saturating_sub(now);
                let slot = (self.origin_ns + (self.tick + 1) * self.tick_ns).saturating_sub(now);
                Duration::from_nanos(if self.paced && self.answer.is_some() {
                    slot
                } else {
                    resend
                })
            }
        })
    }

    fn last_tick(&self) -> Option<u64> {
        self.started.then_some(self.tick)
    }

    fn handover_state(&self) -> Vec<f64> {
        let mut s = vec![self.tick as f64];
        s.extend(self.uav.state.iter());
        s.extend(self.held.0.iter());
        s.push(self.held.1.map_or(-1.0, |t| t as f64));
        s.push(self.misses as f64);
        s.push(self.origin_ns as f64);
        // The command for the current tick, if it came before the hand-over.
        match self.answer {
            Some(a) => s.extend([1.0, a.x, a.y, a.z]),
            None => s.extend([0.0; 4]),
        }
        s
    }

    fn take_over(&mut self, last_tick: Option<u64>, state: &[f64]) -> Result<()> {
        anyhow::ensure!(
            state.len() == 13 || state.len() == 17,
            "source hand-over state has {} numbers, expected 13 or 17",
            state.len()
        );
        self.tick = last_tick.unwrap_or(state[0] as u64);
        self.uav.state = Vector6::from_column_slice(&state[1..7]);
        self.held = (
            Vector3::new(state[7], state[8], state[9]),
            (state[10] >= 0.0).then_some(state[10] as u64),
        );
        self.misses = state[11] as u64;
        self.origin_ns = state[12] as u64;
        if state.len() == 17 && state[13] == 1.0 {
            self.answer = Some(Vector3::new(state[14], state[15], state[16]));
        }
        self.started = true;
        self.sent_at_ns = now_ns();
        // The predecessor recorded up to its last tick.
        self.recorded = Some(self.tick);
        Ok(())
    }

    fn refresh(&self) {
        self.frames.refresh();
        self.tick_out.refresh();
        self.truth_out.refresh();
    }

    fn extra(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
            "command_deadline_misses": self.misses,
            "lockstep_resends": self.resends,
            "caught_up_ticks": self.caught_up,
            "tick": self.tick,
        });
        if let Flight::Replayed(r) = &self.flight {
            v["replay"] = serde_json::json!({
                "frames_sent_at_ticks": r.schedule.by_tick.len(),
                "frames_skipped": r.schedule.skipped,
                "frames_unreadable": r.dropped,
                "frames_off_tick": r.schedule.off_tick,
                "max_frame_offset_ms": r.schedule.max_offset_s * 1e3,
                "truth": r.has_truth,
            });
        }
        v
    }
}

/// The recorded state at `tick`: the truth where there is one, else zeros
/// (the launcher then reports no accuracy).
fn replayed_state(r: &Replay, tick: u64, dt: f64) -> Vector6<f64> {
    r.dataset
        .truth
        .as_ref()
        .and_then(|t| t.at(tick as f64 * dt))
        .map_or_else(Vector6::zeros, Vector6::from)
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("source", Source::new);
}
