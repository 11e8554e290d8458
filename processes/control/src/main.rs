//! `lodestar-control`: locally optimal tracking of the reference trajectory
//! with saturation (paper sec. 6, eq. 22-23). Each estimate gives the command
//! for the tick after it; its age since capture at publish is the pipeline's
//! end-to-end latency.

use anyhow::Result;
use lodestar_control::TrackingController;
use lodestar_flight::ReferenceTrajectory;
use lodestar_messages::{Command, EstimateMsg, Stamp};
use lodestar_stage::{
    main_of, now_ns, Context, Flow, Harness, Input, Output, Stage, TickWindow, Topic,
};
use nalgebra::Vector3;

struct Control {
    controller: TrackingController,
    reference: ReferenceTrajectory,
    dt: f64,
    estimates: Input<EstimateMsg>,
    out: Output<Command>,
    last_tick: Option<u64>,
    last_command: Vector3<f64>,
    /// The ticks believed: an estimate stamped far ahead would otherwise
    /// make every later one look served already.
    window: TickWindow,
}

impl Control {
    fn new(h: &mut Harness) -> Result<Self> {
        let config = h.config().clone();
        h.wake_on(&Topic::Estimates);
        let bus = h.bus();
        Ok(Self {
            controller: TrackingController {
                dt: config.dt,
                limits: config.limits(),
            },
            reference: config.reference()?,
            dt: config.dt,
            estimates: bus.input(Topic::Estimates, 64)?,
            out: bus.output(Topic::Commands)?,
            last_tick: None,
            last_command: Vector3::zeros(),
            window: TickWindow::new(&config),
        })
    }
}

impl Stage for Control {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        while let Some(sample) = self.estimates.next_within(&mut self.window, ctx.metrics) {
            let start = now_ns();
            let e = *sample.payload();
            drop(sample);
            let tick = e.stamp.tick;
            if self.last_tick.is_some_and(|t| tick <= t) {
                continue;
            }
            let r = self.reference.at_tick(tick as usize, self.dt);
            let position = Vector3::new(e.x[0], e.x[1], e.x[2]);
            let velocity = Vector3::new(e.x[3], e.x[4], e.x[5]);
            let accel = self.controller.command(&r, &position, &velocity);
            self.out.send(Command {
                stamp: Stamp::new(0, tick, e.stamp.capture_ns),
                accel: accel.into(),
            })?;
            ctx.metrics.served(tick, start, e.stamp.capture_ns);
            self.last_tick = Some(tick);
            self.last_command = accel;
        }
        Ok(Flow::Continue)
    }

    fn last_tick(&self) -> Option<u64> {
        self.last_tick
    }

    fn handover_state(&self) -> Vec<f64> {
        self.last_command.iter().copied().collect()
    }

    fn take_over(&mut self, last_tick: Option<u64>, state: &[f64]) -> Result<()> {
        self.last_tick = last_tick;
        self.window.resume_after(last_tick);
        if state.len() == 3 {
            self.last_command = Vector3::from_column_slice(state);
        }
        Ok(())
    }

    fn refresh(&self) {
        self.out.refresh();
    }
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("control", Control::new);
}
