//! `lodestar-features`: extracts feature points from each frame (OpenCV) and
//! matches them against the map database near the footprint the filter's
//! prediction gives; publishes the 2D-3D correspondences (paper sec. 2).
//!
//! Frames are read in place from shared memory, newest only: a frame that was
//! overwritten before this stage got to it is counted as dropped.

use anyhow::{bail, Context as _, Result};
use hdrhistogram::Histogram;
use lodestar_features::{Detector, DetectorKind, Grid};
use lodestar_geometry::PinholeCamera;
use lodestar_mapdb::refine::{GrayImage, PatchRefiner, RefineOptions};
use lodestar_mapdb::{
    match_frame, Correspondence, FrameMatchOptions, GuidedMatcher, MapDatabase, MatchFunnel,
};
use lodestar_messages::{CorrespondenceMsg, EstimateMsg, Matches, Stamp, MAX_CORRESPONDENCES};
use lodestar_stage::bus::FrameInput;
use lodestar_stage::clock::thread_cpu_ns;
use lodestar_stage::metrics::histogram;
use lodestar_stage::prior::{pose_prior, Guide};
use lodestar_stage::{
    main_of, now_ns, Context, Flow, FrameSequence, Harness, Input, Output, Stage, TickWindow, Topic,
};
use lodestar_world::World;

/// The smallest scale a frame is shrunk to before detection.
const MIN_DETECTION_SCALE: f64 = 0.4;

struct Features {
    detector: Detector,
    map: MapDatabase,
    world: World,
    /// Ground size of a template pixel, m.
    template_gsd: f64,
    /// Detect at the template's ground resolution when the frame is finer.
    match_resolution: bool,
    heights: (f64, f64),
    options: FrameMatchOptions,
    frames: FrameInput,
    estimates: Input<EstimateMsg>,
    out: Output<Matches>,
    prior: Guide,
    /// The frame's features, the guided matcher and the ranking of its
    /// matches: buffers reused from frame to frame.
    features: lodestar_features::Features,
    matcher: GuidedMatcher,
    ranked: Vec<usize>,
    /// The matches of a frame without a prior (the whole map searched).
    unguided_matches: Vec<Correspondence>,
    sequence: FrameSequence,
    /// The ticks believed, for frames and estimates alike: one stamped far
    /// ahead would otherwise lock the frame sequence or the guide on it.
    window: TickWindow,
    unguided: u64,
    /// Sum and count of the detection scales, for their mean.
    scales: (f64, u64),
    /// Wall and CPU time of detection and of matching, per frame.
    phases: Phases,
    /// Moves each guided match's landmark onto the ground its pixel sees
    /// (`refine_matches`); `None` when off.
    refiner: Option<PatchRefiner>,
    refine_counts: RefineCounts,
    refine_wall: Histogram<u64>,
}

/// What the refinement did over the flight, for the report.
#[derive(Default)]
struct RefineCounts {
    /// Matches tried.
    tried: u64,
    /// Matches whose landmark moved.
    refined: u64,
    /// Sum of the ground shifts of those, m.
    shift_sum_m: f64,
}

/// Per-frame times of the stage's two phases: wall time (what the deadline
/// sees) and this thread's CPU time (what the work costs; the difference is
/// time spent preempted or waiting on OpenCV's workers).
struct Phases {
    detect_wall: Histogram<u64>,
    detect_cpu: Histogram<u64>,
    match_wall: Histogram<u64>,
    match_cpu: Histogram<u64>,
}

impl Phases {
    fn new() -> Self {
        Self {
            detect_wall: histogram(),
            detect_cpu: histogram(),
            match_wall: histogram(),
            match_cpu: histogram(),
        }
    }

    fn json(&self) -> serde_json::Value {
        let ms = |h: &Histogram<u64>| {
            serde_json::json!({
                "p50_ms": h.value_at_quantile(0.5) as f64 / 1e6,
                "p90_ms": h.value_at_quantile(0.9) as f64 / 1e6,
                "p99_ms": h.value_at_quantile(0.99) as f64 / 1e6,
                "max_ms": h.max() as f64 / 1e6,
                "mean_ms": h.mean() / 1e6,
            })
        };
        serde_json::json!({
            "detect_wall": ms(&self.detect_wall),
            "detect_cpu": ms(&self.detect_cpu),
            "match_wall": ms(&self.match_wall),
            "match_cpu": ms(&self.match_cpu),
        })
    }
}

impl Features {
    fn new(h: &mut Harness) -> Result<Self> {
        let config = h.config().clone();
        let world = World::load(&config.world)
            .with_context(|| format!("world {}", config.world.display()))?;
        let map = MapDatabase::load(&config.map, Some(lodestar_mapdb::world_fingerprint(&world)))
            .with_context(|| format!("map {}", config.map.display()))?;
        let kind: DetectorKind = config
            .detector
            .parse()
            .map_err(|e| anyhow::anyhow!("detector: {e}"))?;
        if map.detector.in_flight() != kind.in_flight() {
            bail!(
                "detector '{}' cannot match map {} built with {:?} descriptors",
                config.detector,
                config.map.display(),
                map.detector
            );
        }
        let mut detector = Detector::new(kind.in_flight(), config.max_features)?;
        let [columns, rows] = config.feature_grid;
        if columns * rows > 1 && matches!(kind.in_flight(), DetectorKind::Orb) {
            detector = detector.with_spread(Grid { columns, rows })?;
        }
        h.wake_on(&Topic::Frames);
        h.wake_on(&Topic::Estimates);
        let bus = h.bus();
        // Buffers sized for the flight's frames and the map, so the loop never grows them.
        let map_family = map.family();
        let (max_features, landmarks) = (config.max_features, map.landmarks.len());
        let frame_size = (config.camera.width as usize, config.camera.height as usize);
        detector.reserve_for(frame_size.0, frame_size.1, MIN_DETECTION_SCALE);
        Ok(Self {
            detector,
            heights: world.height_range(),
            map,
            template_gsd: world.template.geo.pixel,
            world,
            match_resolution: config.match_resolution,
            options: FrameMatchOptions {
                coarse_features: if config.coarse_to_fine {
                    lodestar_mapdb::matching::COARSE_FEATURES
                } else {
                    0
                },
                distinct_px: config.match_distinct_px,
                ..Default::default()
            },
            frames: bus.frame_input()?,
            estimates: bus.input(Topic::Estimates, 8)?,
            out: bus.output(Topic::Matches)?,
            prior: Guide::new(h.config()),
            features: lodestar_features::Features::with_capacity(map_family, max_features),
            matcher: GuidedMatcher::with_capacity(max_features, landmarks, frame_size),
            ranked: Vec::with_capacity(MAX_CORRESPONDENCES),
            unguided_matches: Vec::new(),
            sequence: FrameSequence::new(config.frame_every),
            window: TickWindow::new(&config),
            unguided: 0,
            scales: (0.0, 0),
            phases: Phases::new(),
            refiner: config
                .refine_matches
                .then(|| PatchRefiner::new(RefineOptions::default())),
            refine_counts: RefineCounts::default(),
            refine_wall: histogram(),
        })
    }
}

impl Stage for Features {
    fn step(&mut self, ctx: &mut Context) -> Result<Flow> {
        self.prior
            .update(self.estimates.drain_within(&mut self.window, ctx.metrics));
        let Some(frame) = self.frames.latest_within(&mut self.window, ctx.metrics) else {
            return Ok(Flow::Continue);
        };
        let start = now_ns();
        let header = *frame.user_header();
        let tick = header.stamp.tick;
        if !self.sequence.admit(tick, ctx.metrics) {
            return Ok(Flow::Continue); // served already (a resend, or history after a swap)
        }
        let [fx, fy, cx, cy] = header.intrinsics;
        let camera = PinholeCamera::new(fx, fy, cx, cy);
        let prior = self
            .prior
            .estimate()
            .map(|e| pose_prior(ctx.config, e, tick));
        if prior.is_none() {
            self.unguided += 1;
        }
        let size = (header.width as usize, header.height as usize);
        // The frame's ground resolution at the predicted height above the terrain.
        let scale = match (&prior, self.match_resolution) {
            (Some(p), true) => {
                let c = p.pose.centre;
                let ground = self.world.height(c.x, c.y).unwrap_or(self.heights.0);
                let gsd = (c.z - ground).max(1.0) / fx.min(fy);
                (gsd / self.template_gsd).clamp(MIN_DETECTION_SCALE, 1.0)
            }
            _ => 1.0,
        };
        self.scales = (self.scales.0 + scale, self.scales.1 + 1);
        let (wall0, cpu0) = (now_ns(), thread_cpu_ns());
        let phases = &mut self.phases;
        let features = &mut self.features;
        let found = self
            .detector
            .detect_scaled_into(frame.payload(), size.0, size.1, scale, features)
            .and_then(|()| {
                let (wall1, cpu1) = (now_ns(), thread_cpu_ns());
                let _ = phases
                    .detect_wall
                    .record(wall1.saturating_sub(wall0).max(1));
                let _ = phases.detect_cpu.record(cpu1.saturating_sub(cpu0).max(1));
                let (correspondences, funnel) = match &prior {
                    Some(p) => self.matcher.match_frame(
                        &self.map,
                        features,
                        &camera,
                        size,
                        p,
                        self.heights,
                        &self.options,
                    )?,
                    None => {
                        // The whole map: every feature has candidates; the
                        // ratio test and the mutual check are not told apart
                        // (allocates: only until the first estimate).
                        self.unguided_matches =
                            match_frame(&self.map, features, None, &self.options)?;
                        let all = &self.unguided_matches;
                        let funnel = MatchFunnel {
                            predicted_landmarks: self.map.landmarks.len(),
                            with_candidates: features.len(),
                            ratio_passed: all.len(),
                            mutual_passed: all.len(),
                            ..MatchFunnel::default()
                        };
                        (all.as_slice(), funnel)
                    }
                };
                let _ = phases
                    .match_wall
                    .record(now_ns().saturating_sub(wall1).max(1));
                let _ = phases
                    .match_cpu
                    .record(thread_cpu_ns().saturating_sub(cpu1).max(1));
                Ok((features.len(), correspondences, funnel))
            });
        let mut msg = Matches {
            stamp: Stamp::new(0, tick, header.stamp.capture_ns),
            guided: prior.is_some() as u8,
            prior_tick: self.prior.estimate().map_or(u64::MAX, |p| p.stamp.tick),
            detection_scale: scale,
            ..Default::default()
        };
        match found {
            Ok((features, correspondences, funnel)) => {
                msg.features = features as u32;
                msg.predicted_landmarks = funnel.predicted_landmarks as u32;
                msg.with_candidates = funnel.with_candidates as u32;
                msg.ratio_passed = funnel.ratio_passed as u32;
                // The best first by ratio, ties in match order (a stable
                // order, sorted without a scratch buffer).
                let best = &mut self.ranked;
                best.clear();
                best.extend(0..correspondences.len());
                best.sort_unstable_by(|&a, &b| {
                    correspondences[a]
                        .ratio
                        .total_cmp(&correspondences[b].ratio)
                        .then(a.cmp(&b))
                });
                best.truncate(MAX_CORRESPONDENCES);
                msg.count = best.len() as u32;
                let best = best.iter().map(|&i| &correspondences[i]);
                for (slot, c) in msg.correspondences.iter_mut().zip(best) {
                    *slot = CorrespondenceMsg {
                        pixel: c.pixel.into(),
                        landmark: c.landmark.into(),
                        score: c.ratio as f64,
                    };
                }
                if let (Some(refiner), Some(p)) = (&mut self.refiner, &prior) {
                    let refine_start = now_ns();
                    // The image the points were detected in: the frame, or
                    // its copy shrunk to the template's resolution.
                    let image = match self.detector.shrunk() {
                        Some((data, w, h)) => GrayImage {
                            data,
                            width: w,
                            height: h,
                            step: size.0 as f64 / w.max(1) as f64,
                        },
                        _ => GrayImage {
                            data: frame.payload(),
                            width: size.0,
                            height: size.1,
                            step: 1.0,
                        },
                    };
                    let count = msg.count as usize;
                    for slot in &mut msg.correspondences[..count] {
                        self.refine_counts.tried += 1;
                        let pixel = slot.pixel.into();
                        let landmark = slot.landmark.into();
                        if let Some(r) =
                            refiner.refine(&image, &self.world, &camera, &p.pose, &pixel, &landmark)
                        {
                            slot.landmark = r.landmark.into();
                            self.refine_counts.refined += 1;
                            self.refine_counts.shift_sum_m += r.shift_m;
                        }
                    }
                    let _ = self
                        .refine_wall
                        .record(now_ns().saturating_sub(refine_start).max(1));
                }
            }
            Err(e) => ctx.metrics.note_error(&format!("frame {tick}: {e}")),
        }
        drop(frame);
        self.out.send(msg)?;
        ctx.metrics.served(tick, start, header.stamp.capture_ns);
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
        let mean_scale = self.scales.0 / self.scales.1.max(1) as f64;
        serde_json::json!({
            "unguided_frames": self.unguided,
            "mean_detection_scale": mean_scale,
            "phases": self.phases.json(),
            "refine": self.refiner.as_ref().map(|_| {
                let c = &self.refine_counts;
                serde_json::json!({
                    "tried": c.tried,
                    "refined": c.refined,
                    "mean_shift_m": c.shift_sum_m / c.refined.max(1) as f64,
                    "p50_ms": self.refine_wall.value_at_quantile(0.5) as f64 / 1e6,
                    "p99_ms": self.refine_wall.value_at_quantile(0.99) as f64 / 1e6,
                })
            }),
        })
    }
}

lodestar_stage::count_allocations!();

fn main() {
    main_of("features", Features::new);
}
