//! `lodestar-mavlink`: the MAVLink bridge beside the pipeline. Each estimate
//! (every `rate_hz`-th of a second of flight) goes to the autopilot as
//! GPS_INPUT and/or ODOMETRY, a HEARTBEAT every second; fixes tell it whether
//! the filter's position is fixed (3D) or coasting. It only reads the bus:
//! nothing in the pipeline waits on it, and its link never blocks its loop.
//! In realtime runs its harness asks for SCHED_FIFO (`[mavlink]
//! realtime_priority`, see `lodestar_stage::scheduling`): its work is a
//! fraction of a millisecond a tick, and on the normal scheduler an estimate
//! waited behind the stages for the CPU (estimate to wire p99 1.6 ms on two
//! cores).

use std::time::Duration;

use anyhow::{Context as _, Result};
use lodestar_autopilot::dialect::MavMessage;
use lodestar_autopilot::{encode, time, Encoder, Kind, Link, Outgoing};
use lodestar_messages::{EstimateMsg, Fix, FixStatus};
use lodestar_stage::{
    main_of, now_ns, Context, Flow, Harness, Input, MavlinkConfig, Stage, TickWindow, Topic,
};

/// HEARTBEAT period, ns (MAVLink's 1 Hz).
const HEARTBEAT_NS: u64 = 1_000_000_000;

struct Bridge {
    settings: MavlinkConfig,
    dt: f64,
    every: u64,
    encoder: Encoder,
    link: Link,
    estimates: Input<EstimateMsg>,
    fixes: Input<Fix>,
    window: TickWindow,
    last_tick: Option<u64>,
    /// Newest tick of a fix the filter applied or the ransac stage produced.
    last_fix_tick: Option<u64>,
    next_heartbeat_ns: u64,
}

impl Bridge {
    fn new(h: &mut Harness) -> Result<Self> {
        let config = h.config().clone();
        let settings = config
            .mavlink
            .clone()
            .context("pipeline config has no [mavlink] section")?;
        let geo = lodestar_world::World::geo_frame_of(&config.world)?;
        h.wake_on(&Topic::Estimates);
        h.wake_on(&Topic::Fixes);
        let bus = h.bus();
        let link = Link::open(
            &settings.address,
            settings.system_id,
            settings.component_id,
            settings.queue,
        );
        Ok(Self {
            every: settings.every_ticks(config.dt),
            dt: config.dt,
            settings,
            encoder: Encoder::new(geo),
            link,
            estimates: bus.input(Topic::Estimates, 64)?,
            fixes: bus.input(Topic::Fixes, 64)?,
            window: TickWindow::new(&config),
            last_tick: None,
            last_fix_tick: None,
            next_heartbeat_ns: now_ns(),
        })
    }

    fn fixed_at(&mut self, tick: u64) {
        self.last_fix_tick = Some(self.last_fix_tick.map_or(tick, |t| t.max(tick)));
    }

    /// The filter has had a fix within `fix_timeout_s` of flight before `tick`.
    fn fix_3d(&self, tick: u64) -> bool {
        self.last_fix_tick.is_some_and(|f| {
            f <= tick && (tick - f) as f64 * self.dt <= self.settings.fix_timeout_s
        })
    }

    fn send_estimate(&mut self, e: &EstimateMsg, ctx: &mut Context) {
        let capture_unix_ns = time::unix_ns_of(e.stamp.capture_ns);
        let publish_ns = e.stamp.publish_ns;
        if self.settings.sends("gps_input") {
            match self
                .encoder
                .gps_input(e, self.fix_3d(e.stamp.tick), capture_unix_ns)
            {
                Ok(m) => self.link.send(Outgoing {
                    kind: Kind::GpsInput,
                    message: MavMessage::GPS_INPUT(m),
                    publish_ns,
                }),
                Err(err) => ctx.metrics.note_error(&format!("GPS_INPUT: {err}")),
            }
        }
        if self.settings.sends("odometry") {
            self.link.send(Outgoing {
                kind: Kind::Odometry,
                message: MavMessage::ODOMETRY(encode::odometry(e, capture_unix_ns)),
                publish_ns,
            });
        }
    }
}

impl Stage for Bridge {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        for f in self.fixes.drain(ctx.metrics) {
            if FixStatus::from_raw(f.status) == Some(FixStatus::Ok) {
                self.fixed_at(f.stamp.tick);
            }
        }
        while let Some(sample) = self.estimates.next_within(&mut self.window, ctx.metrics) {
            let start = now_ns();
            let e = *sample.payload();
            drop(sample);
            let tick = e.stamp.tick;
            if self.last_tick.is_some_and(|t| tick <= t) {
                continue;
            }
            if e.fix_applied == 1 {
                self.fixed_at(tick);
            }
            if tick.is_multiple_of(self.every) {
                self.send_estimate(&e, ctx);
                ctx.metrics.served(tick, start, e.stamp.capture_ns);
            }
            self.last_tick = Some(tick);
        }
        let now = now_ns();
        if now >= self.next_heartbeat_ns {
            self.link.send(Outgoing {
                kind: Kind::Heartbeat,
                message: MavMessage::HEARTBEAT(encode::heartbeat()),
                publish_ns: 0,
            });
            // Keep the 1 Hz grid; after a long stall, restart it from now.
            self.next_heartbeat_ns += HEARTBEAT_NS;
            if self.next_heartbeat_ns <= now {
                self.next_heartbeat_ns = now + HEARTBEAT_NS;
            }
        }
        Ok(Flow::Continue)
    }

    fn timeout(&self, now_ns: u64) -> Option<Duration> {
        Some(Duration::from_nanos(
            self.next_heartbeat_ns.saturating_sub(now_ns),
        ))
    }

    fn last_tick(&self) -> Option<u64> {
        self.last_tick
    }

    fn handover_state(&self) -> Vec<f64> {
        vec![self.last_fix_tick.map_or(-1.0, |t| t as f64)]
    }

    fn take_over(&mut self, last_tick: Option<u64>, state: &[f64]) -> Result<()> {
        self.last_tick = last_tick;
        self.window.resume_after(last_tick);
        if let Some(&t) = state.first() {
            if t >= 0.0 {
                self.fixed_at(t as u64);
            }
        }
        Ok(())
    }

    fn refresh(&self) {}

    fn extra(&self) -> serde_json::Value {
        self.link.stats_json()
    }
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("mavlink", Bridge::new);
}
