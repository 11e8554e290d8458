//! `lodestar-ransac`: gates each frame's correspondences with the predicted
//! pose, runs P3P-RANSAC with adaptive N (uniform sampling; SPRT verification
//! only on frames with many matches) and least-squares refinement, rejects
//! a fix that contradicts the prediction (after ten in a row, takes the
//! next unchecked: the prediction is lost), and publishes the pose and the
//! bearings of a spread of its inliers with their noise (paper sec. 2, 5).
//! Every frame gets an answer, a failed one with its reason.

use anyhow::Result;
use lodestar_geometry::{
    BearingPicker, FixNoise, PinholeCamera, PoseError, PoseOptions, PoseWorkspace,
};
use lodestar_messages::{
    BearingMsg, EstimateMsg, Fix, FixStatus, Matches, Stamp, MAX_CORRESPONDENCES,
};
use lodestar_stage::prior::{pose_prior, Guide};
use lodestar_stage::{
    main_of, now_ns, Context, Flow, FrameSequence, Harness, Input, Output, Stage, TickWindow, Topic,
};
use nalgebra::{Vector2, Vector3};

/// Fewest correspondences on which RANSAC verifies models with SPRT (see `step`).
const SPRT_MIN_MATCHES: usize = 200;

/// After this many fixes in a row contradict the prediction, the next one is
/// taken without that check. The check passes all but one fix in a thousand
/// of a filter that is right (`PoseOptions::fix_confidence`), so ten in a
/// row say the prediction is lost: after a run of wrong fixes has pulled it
/// off, the check would otherwise turn the right ones away until the
/// prediction's covariance has grown to reach them (18-23 s measured at the
/// map's edge; docs/accuracy.md, "Taken back after ten contradictions").
/// The filter's own update, not this stage, then weighs the fix.
const RECOVER_AFTER: u32 = 10;

struct Ransac {
    camera: PinholeCamera,
    matches: Input<Matches>,
    estimates: Input<EstimateMsg>,
    out: Output<Fix>,
    prior: Guide,
    sequence: FrameSequence,
    /// The ticks believed, for frames and estimates alike: one stamped far
    /// ahead would otherwise lock the frame sequence or the guide on it.
    window: TickWindow,
    by_status: [u64; 4],
    /// Fixes in a row that contradicted the prediction (frames without a
    /// fix in between do not break the run; an accepted fix does).
    contradicted: u32,
    /// Fixes taken without the check after [`RECOVER_AFTER`] contradictions.
    recoveries: u64,
    /// The frame's pixels and landmarks, the estimator's vectors and the
    /// bearing picker's: kept from frame to frame, so a warm loop does not
    /// allocate.
    pixels: Vec<Vector2<f64>>,
    points: Vec<Vector3<f64>>,
    workspace: PoseWorkspace,
    picker: BearingPicker,
}

impl Ransac {
    fn new(h: &mut Harness) -> Result<Self> {
        let c = h.config().camera;
        h.wake_on(&Topic::Matches);
        h.wake_on(&Topic::Estimates);
        let frame_every = h.config().frame_every;
        let bus = h.bus();
        Ok(Self {
            camera: PinholeCamera::new(c.fx, c.fy, c.cx, c.cy),
            matches: bus.input(Topic::Matches, 1)?,
            estimates: bus.input(Topic::Estimates, 8)?,
            out: bus.output(Topic::Fixes)?,
            prior: Guide::new(h.config()),
            sequence: FrameSequence::new(frame_every),
            window: TickWindow::new(h.config()),
            by_status: [0; 4],
            contradicted: 0,
            recoveries: 0,
            // A frame brings at most MAX_CORRESPONDENCES matches.
            pixels: Vec::with_capacity(MAX_CORRESPONDENCES),
            points: Vec::with_capacity(MAX_CORRESPONDENCES),
            workspace: PoseWorkspace::with_capacity(MAX_CORRESPONDENCES),
            picker: BearingPicker::with_capacity(MAX_CORRESPONDENCES),
        })
    }
}

fn status_of(e: &PoseError) -> FixStatus {
    match e {
        PoseError::TooFewCorrespondences { .. } | PoseError::TooFewAfterGate { .. } => {
            FixStatus::TooFewMatches
        }
        PoseError::ContradictsPrediction { .. } => FixStatus::ContradictsPrediction,
        _ => FixStatus::NoConsensus,
    }
}

impl Stage for Ransac {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        self.prior
            .update(self.estimates.drain_within(&mut self.window, ctx.metrics));
        let Some(sample) = self.matches.latest_within(&mut self.window, ctx.metrics) else {
            return Ok(Flow::Continue);
        };
        let start = now_ns();
        let m = sample.payload();
        let tick = m.stamp.tick;
        if !self.sequence.admit(tick, ctx.metrics) {
            return Ok(Flow::Continue);
        }
        let (pixels, points) = (&mut self.pixels, &mut self.points);
        pixels.clear();
        pixels.extend(m.entries().iter().map(|c| Vector2::from(c.pixel)));
        points.clear();
        points.extend(m.entries().iter().map(|c| Vector3::from(c.landmark)));
        let capture_ns = m.stamp.capture_ns;
        drop(sample);

        let config = ctx.config;
        let prior = self.prior.estimate().map(|e| pose_prior(config, e, tick));
        let mut options = PoseOptions {
            // The fix is checked against the prediction with its whole error
            // (the noise model's white and persistent parts), not the
            // refinement's sigma alone: fixes are 1.5x that on the default
            // world (docs/accuracy.md, "The fix checked against the
            // prediction with its whole error").
            fix_error_scale: config.fix_noise.total_scale(),
            check_fix: self.contradicted < RECOVER_AFTER,
            ..PoseOptions::default()
        };
        // Uniform sampling: PROSAC on the ratio-test order lost 41-116 of 272
        // fixes on the default flight (its early samples all come from the
        // top few matches, whose ranking says little here). SPRT only pays
        // when there are many points to skip; on the ~60 matches of a frame
        // it rejected good models and lost 11 fixes, so below
        // `SPRT_MIN_MATCHES` every model is scored on every point.
        if pixels.len() < SPRT_MIN_MATCHES {
            options.ransac.sprt = None;
        }
        // The same draws in every run with this seed, whichever instance serves the frame.
        options.ransac.seed = config.seed ^ tick.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let mut fix = Fix {
            stamp: Stamp::new(0, tick, capture_ns),
            matches: pixels.len() as u32,
            ..Default::default()
        };
        let estimated = self.workspace.estimate(
            &self.camera,
            (pixels, points),
            None,
            &options,
            prior.as_ref(),
        );
        match &estimated {
            Ok(_) if !options.check_fix => self.recoveries += 1,
            Ok(_) => {}
            Err(PoseError::ContradictsPrediction { .. }) => self.contradicted += 1,
            Err(_) => {}
        }
        if estimated.is_ok() {
            self.contradicted = 0;
        }
        match estimated {
            Ok(pose_fix) => {
                let a = pose_fix.pose.rotation;
                let attitude_world = pose_fix.attitude_covariance_world();
                let shared = config.shared_attitude_error && attitude_world.is_some();
                let attitude_sigma = attitude_world.map_or(config.camera.attitude_sigma, |c| {
                    (c.trace() / 3.0).max(0.0).sqrt()
                });
                // The part of the fix's error new at every frame (`c_w`);
                // the part that persists is the pkf stage's shift state.
                let white = config.fix_noise.white_scale;
                let noise = FixNoise {
                    pixel_sigma: config.pixel_sigma.max(pose_fix.pixel_sigma()) * white,
                    // Shared: the filter adds it once for the whole frame.
                    attitude_sigma: if shared { 0.0 } else { attitude_sigma * white },
                };
                if let (true, Some(c)) = (shared, attitude_world) {
                    let c = c * white.powi(2);
                    fix.attitude_covariance =
                        std::array::from_fn(|i| std::array::from_fn(|j| c[(i, j)]));
                }
                let bearings = self.picker.pick(
                    &self.camera,
                    &pose_fix.pose,
                    (pixels, points),
                    &pose_fix.inliers,
                    config.max_bearings,
                    noise,
                );
                fix.status = FixStatus::Ok as u32;
                fix.inliers = pose_fix.inliers.len() as u32;
                for &i in &pose_fix.inliers {
                    fix.mark_inlier(i);
                }
                fix.iterations = pose_fix.iterations as u32;
                fix.gated = pose_fix.gated_count as u32;
                fix.rms_px = pose_fix.rms_px;
                fix.rotation = std::array::from_fn(|i| std::array::from_fn(|j| a[(i, j)]));
                fix.centre = pose_fix.pose.centre.into();
                if let Some(c) = pose_fix.covariance {
                    fix.centre_covariance =
                        std::array::from_fn(|i| std::array::from_fn(|j| c[(3 + i, 3 + j)]));
                }
                fix.bearing_count = bearings.len() as u32;
                for (slot, b) in fix.bearings.iter_mut().zip(bearings) {
                    *slot = BearingMsg {
                        landmark: b.landmark.into(),
                        phi: b.phi,
                        lambda: b.lambda,
                        tan_sigma: b.tan_sigma,
                    };
                }
                self.workspace.recycle(pose_fix);
            }
            Err(e) => fix.status = status_of(&e) as u32,
        }
        self.by_status[fix.status as usize] += 1;
        self.out.send(fix)?;
        ctx.metrics.served(tick, start, capture_ns);
        self.sequence.served(tick);
        Ok(Flow::Continue)
    }

    fn last_tick(&self) -> Option<u64> {
        self.sequence.last()
    }

    fn handover_state(&self) -> Vec<f64> {
        self.prior.to_state()
    }

    fn take_over(&mut self, last_tick: Option<u64>, state: &[f64]) -> Result<()> {
        self.sequence.resume_after(last_tick);
        self.window.resume_after(last_tick);
        self.prior.restore(state);
        Ok(())
    }

    fn refresh(&self) {
        self.out.refresh();
    }

    fn extra(&self) -> serde_json::Value {
        serde_json::json!({
            "fixes_ok": self.by_status[0],
            "too_few_matches": self.by_status[1],
            "no_consensus": self.by_status[2],
            "contradicts_prediction": self.by_status[3],
            "recovered_after_contradictions": self.recoveries,
        })
    }
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("ransac", Ransac::new);
}
