//! `lodestar-source`: flies the true UAV (eq. 2, wind as W), applies the latest
//! command, renders the on-board camera frame from the true pose straight into
//! a loaned shared-memory sample and publishes it (paper sec. 3.1, 7).
//!
//! Realtime: tick k+1 starts at `t0 + (k+1) dt` by the wall clock; a command
//! for tick k that has not arrived by then is a deadline miss, and the last
//! command is held. Lockstep: tick k+1 starts when the command of tick k
//! arrives; a frame that got no answer in two seconds is sent again (the
//! stages downstream drop what they have already served).

use std::time::Duration;

use anyhow::{Context as _, Result};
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

struct Source {
    renderer: FrameRenderer<'static>,
    camera: PinholeCamera,
    reference: ReferenceTrajectory,
    uav: TrueUav,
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
    sent_at_ns: u64,
    started: bool,
    frames: FrameOutput,
    tick_out: Output<Tick>,
    truth_out: Output<Truth>,
    commands: Input<Command>,
    config: lodestar_stage::PipelineConfig,
}

impl Source {
    fn new(h: &mut Harness) -> Result<Self> {
        let config = h.config().clone();
        let world = World::load(&config.world)
            .with_context(|| format!("world {}", config.world.display()))?;
        // The world lives as long as the process.
        let world: &'static World = Box::leak(Box::new(world));
        let c = &config.camera;
        let camera = PinholeCamera::new(c.fx, c.fy, c.cx, c.cy);
        let renderer = FrameRenderer::new(world, camera, c.width as usize, c.height as usize)
            .with_threads(config.render_threads.max(1));
        let reference = config.reference()?;
        let start = reference.at_tick(0, config.dt);
        let mut state = Vector6::zeros();
        state.fixed_rows_mut::<3>(0).copy_from(&start.position);
        state.fixed_rows_mut::<3>(3).copy_from(&start.velocity);
        let uav = TrueUav::new(state, config.model(), config.limits());
        h.wake_on(&Topic::Commands)?;
        let bus = h.bus();
        Ok(Self {
            renderer,
            camera,
            reference,
            uav,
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
            sent_at_ns: 0,
            started: false,
            frames: bus.frame_output(c.width as usize * c.height as usize)?,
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
        let has_frame = camera_on && tick.is_multiple_of(self.frame_every);
        self.tick_out.send(Tick {
            stamp,
            applied_accel: applied.into(),
            command_tick: self.held.1.unwrap_or(u64::MAX),
            has_frame: has_frame as u8,
            deadline_missed: missed as u8,
            _pad: [0; 6],
        })?;
        if has_frame {
            let mut rng = self.config.rng("attitude", tick);
            let pose = camera_pose_from_flight(
                &self.uav.position(),
                &self.uav.state.fixed_rows::<3>(3).into_owned(),
                self.attitude_sigma,
                &mut rng,
            );
            let pixels = self.renderer.width() * self.renderer.height();
            let mut sample = self.frames.loan(pixels)?;
            self.renderer
                .render(&pose, sample.payload_mut())
                .with_context(|| format!("rendering frame {tick}"))?;
            *sample.user_header_mut() = FrameHeader {
                stamp,
                width: self.renderer.width() as u32,
                height: self.renderer.height() as u32,
                intrinsics: [
                    self.camera.fx,
                    self.camera.fy,
                    self.camera.cx,
                    self.camera.cy,
                ],
            };
            self.frames.send(sample)?;
        }
        let r = self.reference.at_tick(tick as usize, self.dt);
        self.truth_out.send(Truth {
            stamp,
            state: self.uav.state.into(),
            reference: r.position.into(),
            applied_accel: applied.into(),
            deadline_misses: self.misses,
            command_tick: self.held.1.unwrap_or(u64::MAX),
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
        let mut rng = self.config.rng("wind", self.tick);
        let applied = self.uav.fly(&command, &mut rng);
        self.tick += 1;
        self.publish(ctx, applied, missed, camera_on)
    }

    fn read_commands(&mut self, ctx: &mut Context) {
        for c in self.commands.drain(ctx.metrics) {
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
                }
                let due = self.origin_ns + (self.tick + 1) * self.tick_ns;
                if now >= due {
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
            Mode::Realtime => {
                let due = self.origin_ns + (self.tick + 1) * self.tick_ns;
                Duration::from_nanos(due.saturating_sub(now))
            }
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
        Ok(())
    }

    fn refresh(&self) {
        self.frames.refresh();
        self.tick_out.refresh();
        self.truth_out.refresh();
    }

    fn extra(&self) -> serde_json::Value {
        serde_json::json!({
            "command_deadline_misses": self.misses,
            "lockstep_resends": self.resends,
            "tick": self.tick,
        })
    }
}

fn main() {
    main_of("source", Source::new);
}
