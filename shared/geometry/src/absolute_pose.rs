//! Absolute pose from 2D-3D correspondences: the paper's section 2 pipeline.
//!
//! `estimate_pose` validates the input, applies the prediction gate when a
//! prior is given (sec. 5), runs P3P-RANSAC through the small
//! [`AbsolutePoseEstimator`] adapter, refines the best pose by
//! Levenberg-Marquardt over its inliers, and finally rejects a fix that
//! contradicts the prediction.

use std::cell::Cell;

use nalgebra::{Matrix3, Matrix6, Vector2, Vector3};

use crate::camera::PinholeCamera;
use crate::error::PoseError;
use crate::gate::{check_fix_against_prior, gate_correspondences_into, PosePrior};
use crate::p3p::{check_sample, P3pSolver};
use crate::pose::CameraPose;
use crate::ransac::{
    ransac_with, Estimator, RansacBuffers, RansacOptions, RansacResult, Sampling, Score,
};
use crate::refine::{refine_pose, RefineOptions};
use crate::score_lanes::{self, projection, LaneData, Scoring, CHUNK};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;

/// Everything `estimate_pose` can be told.
#[derive(Clone, Copy, Debug)]
pub struct PoseOptions {
    /// Reprojection threshold `d` of an inlier, px.
    pub threshold_px: f64,
    /// Minimal solver run on each sample.
    pub solver: P3pSolver,
    /// Sampling and stopping of RANSAC.
    pub ransac: RansacOptions,
    /// Fewest inliers of an accepted fix.
    pub min_inliers: usize,
    /// Confidence of the per-correspondence prediction gate (paper: 95%).
    pub gate_confidence: f64,
    /// Confidence of the whole-fix check against the prediction.
    pub fix_confidence: f64,
    /// Whether a fix is checked against the prediction at all (when there
    /// is one; its correspondences are gated by it either way).
    pub check_fix: bool,
    /// The fix centre's error over the refinement's own sigma, per world
    /// axis, for that check: what a noise model measured against truth says
    /// a fix's error is (1: the refinement's covariance as it is).
    pub fix_error_scale: Vector3<f64>,
    /// Final Levenberg-Marquardt refinement.
    pub refine: RefineOptions,
    /// How models are verified (vector lanes or the scalar reference).
    pub scoring: Scoring,
}

impl Default for PoseOptions {
    fn default() -> Self {
        Self {
            // 1 px noise per axis: |e|² / σ² is χ²₂, whose 99% point is 9.21, so d = 3.03 σ.
            threshold_px: 3.0,
            solver: P3pSolver::Fast,
            ransac: RansacOptions::default(),
            min_inliers: 6,
            gate_confidence: 0.95,
            // A rejected fix is a lost measurement: only reject what is very unlikely.
            fix_confidence: 0.999,
            check_fix: true,
            fix_error_scale: Vector3::repeat(1.0),
            refine: RefineOptions::default(),
            scoring: Scoring::F32Lanes,
        }
    }
}

/// A pose fix and how it was reached.
#[derive(Clone, Debug)]
pub struct PoseFix {
    /// The refined pose (`A*`, `b*`).
    pub pose: CameraPose,
    /// Indices (into the input) of the inliers of the refined pose.
    pub inliers: Vec<usize>,
    /// RANSAC samples drawn.
    pub iterations: usize,
    /// Samples rejected as degenerate.
    pub degenerate_samples: usize,
    /// P3P solutions scored.
    pub models_scored: usize,
    /// Correspondences that entered RANSAC (all of them without a prior).
    pub gated_count: usize,
    /// RMS reprojection error over the inliers, px.
    pub rms_px: f64,
    /// Covariance of `[ω; δb]` from the refinement (rad, m), when determined.
    pub covariance: Option<Matrix6<f64>>,
    /// Squared Mahalanobis distance of the fix from the prior, when there was one.
    pub prior_mahalanobis_sq: Option<f64>,
}

impl PoseFix {
    /// The pixel noise per image axis the inliers' residuals show, px: their
    /// sum of squares over its degrees of freedom (two per inlier less the
    /// pose's six), the variance the refinement's covariance is scaled by.
    /// Not `rms_px`, the RMS of the residuals' length, which is `√2` times
    /// larger on many inliers and only `√(8/7)` on seven, so that bearings
    /// given it as their noise would be surer of few-inlier fixes than of
    /// many-inlier ones. 0 with six inliers or fewer.
    pub fn pixel_sigma(&self) -> f64 {
        let n = self.inliers.len() as f64;
        let dof = 2.0 * n - 6.0;
        if dof > 0.0 {
            self.rms_px * (n / dof).sqrt()
        } else {
            0.0
        }
    }

    /// Covariance of the attitude's error as a small world-frame rotation,
    /// rad²: the refinement perturbs `A ← exp([ω]×) A`, so a world direction
    /// `d = Aᵀ r` of a ray `r` moves by `d × (Aᵀ ω)`; `None` when undetermined.
    pub fn attitude_covariance_world(&self) -> Option<Matrix3<f64>> {
        let a = self.pose.rotation;
        self.covariance
            .map(|c| a.transpose() * c.fixed_view::<3, 3>(0, 0) * a)
    }
}

/// RANSAC's view of an absolute-pose problem: a subset of correspondences,
/// their unit bearings, the threshold and the minimal solver.
///
/// Samples index `subset` (so PROSAC sees it in the caller's order, best
/// first); models are verified over the subset in a shuffled order, as SPRT
/// requires, with the [`Scoring`] chosen.
pub struct AbsolutePoseEstimator<'a> {
    camera: &'a PinholeCamera,
    pixels: &'a [Vector2<f64>],
    points: &'a [Vector3<f64>],
    bearings: &'a [Vector3<f64>],
    subset: &'a [usize],
    threshold_sq: f64,
    solver: P3pSolver,
    inlier_buffer: Vec<usize>,
    scoring: Scoring,
    /// The subset's input indices in verification (shuffled) order.
    order: Vec<usize>,
    /// Centroid of the subset's world points (the lanes' origin).
    origin: Vector3<f64>,
    lanes64: LaneData<f64>,
    lanes32: LaneData<f32>,
    /// Models verified so far: each starts at its own chunk of the order.
    verified: Cell<usize>,
}

/// Pixels, world points and the pixels' unit bearings, index for index.
pub type Observations<'a> = (&'a [Vector2<f64>], &'a [Vector3<f64>], &'a [Vector3<f64>]);

/// The vectors an [`AbsolutePoseEstimator`] fills, handed from one
/// estimator to the next ([`AbsolutePoseEstimator::with_buffers`]).
#[derive(Clone, Debug, Default)]
pub struct EstimatorBuffers {
    inlier_buffer: Vec<usize>,
    order: Vec<usize>,
    lanes64: LaneData<f64>,
    lanes32: LaneData<f32>,
}

impl<'a> AbsolutePoseEstimator<'a> {
    /// An estimator over `subset` of the correspondences. `bearings[i]` must be
    /// the unit bearing of `pixels[i]`. `shuffle_seed` fixes the verification order.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        camera: &'a PinholeCamera,
        pixels: &'a [Vector2<f64>],
        points: &'a [Vector3<f64>],
        bearings: &'a [Vector3<f64>],
        subset: &'a [usize],
        threshold_px: f64,
        solver: P3pSolver,
        scoring: Scoring,
        shuffle_seed: u64,
    ) -> Self {
        Self::with_buffers(
            camera,
            (pixels, points, bearings),
            subset,
            threshold_px,
            solver,
            scoring,
            shuffle_seed,
            EstimatorBuffers::default(),
        )
    }

    /// [`AbsolutePoseEstimator::new`] filling `buffers` (given back by
    /// [`AbsolutePoseEstimator::into_buffers`]) instead of new vectors.
    #[allow(clippy::too_many_arguments)]
    pub fn with_buffers(
        camera: &'a PinholeCamera,
        (pixels, points, bearings): Observations<'a>,
        subset: &'a [usize],
        threshold_px: f64,
        solver: P3pSolver,
        scoring: Scoring,
        shuffle_seed: u64,
        buffers: EstimatorBuffers,
    ) -> Self {
        let EstimatorBuffers {
            mut inlier_buffer,
            mut order,
            mut lanes64,
            mut lanes32,
        } = buffers;
        order.clear();
        order.extend_from_slice(subset);
        order.shuffle(&mut StdRng::seed_from_u64(shuffle_seed ^ 0x005e_ed0f_0bde));
        let origin = if subset.is_empty() {
            Vector3::zeros()
        } else {
            subset.iter().map(|&i| points[i]).sum::<Vector3<f64>>() / subset.len() as f64
        };
        lanes64.clear();
        lanes32.clear();
        match scoring {
            Scoring::Scalar => {}
            Scoring::F64Lanes => lanes64.fill(pixels, points, &order, &origin),
            Scoring::F32Lanes => lanes32.fill(pixels, points, &order, &origin),
        }
        inlier_buffer.clear();
        inlier_buffer.reserve(subset.len());
        Self {
            camera,
            pixels,
            points,
            bearings,
            subset,
            threshold_sq: threshold_px * threshold_px,
            solver,
            inlier_buffer,
            scoring,
            order,
            origin,
            lanes64,
            lanes32,
            verified: Cell::new(0),
        }
    }

    /// The estimator's vectors, for the next estimator to fill.
    pub fn into_buffers(self) -> EstimatorBuffers {
        EstimatorBuffers {
            inlier_buffer: self.inlier_buffer,
            order: self.order,
            lanes64: self.lanes64,
            lanes32: self.lanes32,
        }
    }

    /// The chunk the next verification starts at. Each model starts
    /// elsewhere in the shuffled order (a stride of 7919 chunks, a prime),
    /// so a run of outliers in the order cannot make SPRT reject every model.
    fn next_start_chunk(&self) -> usize {
        let k = self.verified.get();
        self.verified.set(k.wrapping_add(1));
        k.wrapping_mul(7919) % self.order.len().div_ceil(CHUNK).max(1)
    }

    /// Squared reprojection error of correspondence `i`, infinite behind the camera.
    #[inline]
    fn error_sq(&self, pose: &CameraPose, i: usize) -> f64 {
        match self.camera.project(pose, &self.points[i]) {
            Some(c) => (self.pixels[i] - c).norm_squared(),
            None => f64::INFINITY,
        }
    }

    /// Input indices of the inliers of `pose` within the subset.
    pub fn inliers(&self, pose: &CameraPose, out: &mut Vec<usize>) {
        out.clear();
        out.extend(
            self.subset
                .iter()
                .copied()
                .filter(|&i| self.error_sq(pose, i) < self.threshold_sq),
        );
    }

    fn triple(&self, sample: &[usize]) -> ([Vector3<f64>; 3], [Vector3<f64>; 3]) {
        let idx = [
            self.subset[sample[0]],
            self.subset[sample[1]],
            self.subset[sample[2]],
        ];
        (idx.map(|i| self.bearings[i]), idx.map(|i| self.points[i]))
    }

    /// The scalar reference: one point at a time, chunks of [`CHUNK`] reported.
    fn score_scalar(
        &self,
        pose: &CameraPose,
        bound: &Score,
        keep: &mut dyn FnMut(usize, usize) -> bool,
    ) -> Option<Score> {
        let mut inliers = 0;
        let mut cost = 0.0;
        let n = self.order.len();
        let chunks = n.div_ceil(CHUNK);
        let start = self.next_start_chunk();
        for c in (start..chunks).chain(0..start) {
            let chunk = &self.order[c * CHUNK..n.min((c + 1) * CHUNK)];
            let mut consistent = 0;
            for &i in chunk {
                let e = self.error_sq(pose, i);
                if e < self.threshold_sq {
                    consistent += 1;
                    cost += e;
                } else {
                    cost += self.threshold_sq;
                }
            }
            inliers += consistent;
            if !keep(consistent, chunk.len()) {
                return None;
            }
            if cost > bound.cost {
                break;
            }
        }
        Some(Score { inliers, cost })
    }
}

impl Estimator for AbsolutePoseEstimator<'_> {
    type Model = CameraPose;
    const SAMPLE_SIZE: usize = 3;

    fn num_data(&self) -> usize {
        self.subset.len()
    }

    fn is_degenerate(&self, sample: &[usize]) -> bool {
        let (b, p) = self.triple(sample);
        check_sample(&b, &p).is_err()
    }

    fn generate_models(&mut self, sample: &[usize], models: &mut Vec<CameraPose>) {
        let (b, p) = self.triple(sample);
        self.solver.solve(&b, &p, models);
    }

    fn score(&self, pose: &CameraPose, bound: &Score) -> Score {
        self.score_sequential(pose, bound, &mut |_, _| true)
            .expect("a test that keeps every chunk")
    }

    fn score_sequential(
        &self,
        pose: &CameraPose,
        bound: &Score,
        keep: &mut dyn FnMut(usize, usize) -> bool,
    ) -> Option<Score> {
        let p = || projection(self.camera, pose, &self.origin);
        let (thr, cost) = (self.threshold_sq, bound.cost);
        match self.scoring {
            Scoring::Scalar => self.score_scalar(pose, bound, keep),
            Scoring::F64Lanes => {
                let start = self.next_start_chunk();
                score_lanes::score(&self.lanes64, &p(), thr, cost, start, keep)
            }
            Scoring::F32Lanes => {
                let start = self.next_start_chunk();
                score_lanes::score(&self.lanes32, &p(), thr, cost, start, keep)
            }
        }
    }

    fn inlier_flags(&self, pose: &CameraPose, flags: &mut Vec<bool>) {
        flags.clear();
        flags.extend(
            self.subset
                .iter()
                .map(|&i| self.error_sq(pose, i) < self.threshold_sq),
        );
    }

    fn local_optimize(&mut self, pose: &CameraPose, _score: &Score) -> Option<CameraPose> {
        let mut inliers = std::mem::take(&mut self.inlier_buffer);
        self.inliers(pose, &mut inliers);
        let refined = (inliers.len() > 3).then(|| {
            let opts = RefineOptions {
                max_iterations: 4,
                relative_tolerance: 1e-6,
            };
            refine_pose(self.camera, self.pixels, self.points, &inliers, pose, &opts).pose
        });
        self.inlier_buffer = inliers;
        refined
    }
}

fn check_options(options: &PoseOptions) -> Result<(), PoseError> {
    let invalid = |name, reason: &str| {
        Err(PoseError::InvalidOption {
            name,
            reason: reason.to_string(),
        })
    };
    if !(options.threshold_px.is_finite() && options.threshold_px > 0.0) {
        return invalid("threshold", "must be a positive number of pixels");
    }
    let p = options.ransac.confidence;
    if !(p > 0.0 && p < 1.0) {
        return invalid("confidence", "must be strictly between 0 and 1");
    }
    for (name, p) in [
        ("gate confidence", options.gate_confidence),
        ("fix confidence", options.fix_confidence),
    ] {
        if !(p > 0.0 && p < 1.0) {
            return invalid(name, "must be strictly between 0 and 1");
        }
    }
    if !options
        .fix_error_scale
        .iter()
        .all(|c| c.is_finite() && *c > 0.0)
    {
        return invalid("fix error scale", "must be positive on every axis");
    }
    if options.ransac.max_iterations == 0 {
        return invalid("max iterations", "must be at least 1");
    }
    Ok(())
}

/// Estimates the camera pose from pixel / world-point correspondences.
///
/// With a `prior`, correspondences outside its 95% region are dropped before
/// sampling and a fix that contradicts it is rejected (paper sec. 5).
pub fn estimate_pose(
    camera: &PinholeCamera,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    options: &PoseOptions,
    prior: Option<&PosePrior>,
) -> Result<PoseFix, PoseError> {
    estimate_pose_ranked(camera, pixels, points, None, options, prior)
}

/// [`estimate_pose`] with a quality per correspondence (`quality[i]`, lower
/// is better, e.g. the ratio-test distance ratio). With
/// [`Sampling::Progressive`] RANSAC then samples best first (PROSAC); with
/// uniform sampling, or without `quality`, the order is ignored.
pub fn estimate_pose_ranked(
    camera: &PinholeCamera,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    quality: Option<&[f64]>,
    options: &PoseOptions,
    prior: Option<&PosePrior>,
) -> Result<PoseFix, PoseError> {
    PoseWorkspace::default().estimate(camera, (pixels, points), quality, options, prior)
}

/// The vectors [`estimate_pose_ranked`] fills, kept from one call to the
/// next: a stage that estimates with one workspace, and gives each fix's
/// inlier list back ([`PoseWorkspace::recycle`]), allocates nothing once
/// the vectors have grown to its frames (SPRT's history and PROSAC's state
/// excepted).
#[derive(Clone, Debug, Default)]
pub struct PoseWorkspace {
    subset: Vec<usize>,
    bearings: Vec<Vector3<f64>>,
    estimator: EstimatorBuffers,
    ransac: RansacBuffers<CameraPose>,
    inliers: Vec<usize>,
}

impl PoseWorkspace {
    /// A workspace whose vectors hold `correspondences` from the start, so
    /// that frames of at most that many never make them grow.
    pub fn with_capacity(correspondences: usize) -> Self {
        let n = correspondences;
        Self {
            subset: Vec::with_capacity(n),
            bearings: Vec::with_capacity(n),
            estimator: EstimatorBuffers {
                inlier_buffer: Vec::with_capacity(n),
                order: Vec::with_capacity(n),
                lanes64: LaneData::with_capacity(n),
                lanes32: LaneData::with_capacity(n),
            },
            ransac: RansacBuffers::with_capacity(3, 4),
            inliers: Vec::with_capacity(n),
        }
    }

    /// Takes back the inlier list of a fix this workspace made.
    pub fn recycle(&mut self, fix: PoseFix) {
        self.inliers = fix.inliers;
    }

    /// [`estimate_pose_ranked`] in this workspace.
    pub fn estimate(
        &mut self,
        camera: &PinholeCamera,
        (pixels, points): (&[Vector2<f64>], &[Vector3<f64>]),
        quality: Option<&[f64]>,
        options: &PoseOptions,
        prior: Option<&PosePrior>,
    ) -> Result<PoseFix, PoseError> {
        let ws = self;
        if !camera.is_valid() {
            return Err(PoseError::InvalidCamera);
        }
        check_options(options)?;
        if pixels.len() != points.len() {
            return Err(PoseError::LengthMismatch {
                pixels: pixels.len(),
                points: points.len(),
            });
        }
        if let Some(index) = pixels.iter().position(|c| !c.iter().all(|v| v.is_finite())) {
            return Err(PoseError::NonFinite {
                index,
                what: "pixel",
            });
        }
        if let Some(index) = points.iter().position(|r| !r.iter().all(|v| v.is_finite())) {
            return Err(PoseError::NonFinite {
                index,
                what: "world point",
            });
        }
        if pixels.len() < 3 {
            return Err(PoseError::TooFewCorrespondences {
                given: pixels.len(),
            });
        }

        if let Some(q) = quality {
            if q.len() != pixels.len() {
                return Err(PoseError::QualityLength {
                    quality: q.len(),
                    pixels: pixels.len(),
                });
            }
            if let Some(index) = q.iter().position(|v| !v.is_finite()) {
                return Err(PoseError::NonFinite {
                    index,
                    what: "match quality",
                });
            }
        }

        let subset = &mut ws.subset;
        match prior {
            Some(prior) => {
                prior.validate()?;
                gate_correspondences_into(
                    camera,
                    prior,
                    pixels,
                    points,
                    options.gate_confidence,
                    subset,
                );
                if subset.len() < 3 {
                    return Err(PoseError::TooFewAfterGate {
                        kept: subset.len(),
                        total: pixels.len(),
                    });
                }
            }
            None => {
                subset.clear();
                subset.extend(0..pixels.len());
            }
        }
        let progressive = matches!(options.ransac.sampling, Sampling::Progressive { .. });
        let mut ransac_options = options.ransac;
        match quality {
            // PROSAC draws from the front of the subset: best first (stable, so ties keep input order).
            Some(q) if progressive => subset.sort_by(|&a, &b| q[a].total_cmp(&q[b])),
            // Without a ranking there is nothing to progress through.
            None if progressive => ransac_options.sampling = Sampling::Uniform,
            _ => {}
        }
        let bearings = &mut ws.bearings;
        bearings.clear();
        bearings.extend(pixels.iter().map(|c| camera.unit_bearing(c)));

        let mut estimator = AbsolutePoseEstimator::with_buffers(
            camera,
            (pixels, points, bearings),
            subset,
            options.threshold_px,
            options.solver,
            options.scoring,
            options.ransac.seed,
            std::mem::take(&mut ws.estimator),
        );
        let outcome = ransac_with(&mut estimator, &ransac_options, &mut ws.ransac);
        let required = options.min_inliers.max(4);
        // The vectors go back to the workspace however the estimate ends.
        let mut inliers = std::mem::take(&mut ws.inliers);
        let fix = finish(
            camera,
            (pixels, points),
            options,
            prior,
            &estimator,
            &outcome,
            &mut inliers,
            required,
        );
        ws.estimator = estimator.into_buffers();
        match fix {
            Ok(mut fix) => {
                fix.inliers = inliers;
                fix.gated_count = ws.subset.len();
                Ok(fix)
            }
            Err(e) => {
                ws.inliers = inliers;
                Err(e)
            }
        }
    }
}

/// The refined fix from RANSAC's best model: its inliers into `inliers`,
/// and the fix (whose `inliers` and `gated_count` the caller fills).
#[allow(clippy::too_many_arguments)]
fn finish(
    camera: &PinholeCamera,
    (pixels, points): (&[Vector2<f64>], &[Vector3<f64>]),
    options: &PoseOptions,
    prior: Option<&PosePrior>,
    estimator: &AbsolutePoseEstimator,
    outcome: &RansacResult<CameraPose>,
    inliers: &mut Vec<usize>,
    required: usize,
) -> Result<PoseFix, PoseError> {
    let Some(best) = outcome.model else {
        if outcome.degenerate_samples == outcome.iterations {
            return Err(PoseError::Degenerate {
                samples: outcome.iterations,
            });
        }
        return Err(PoseError::NoConsensus {
            best_inliers: 0,
            required,
            iterations: outcome.iterations,
        });
    };

    // Final refinement over the inliers; once more if the inlier set moved.
    estimator.inliers(&best, inliers);
    let mut pose = best;
    let mut refinement = None;
    for _ in 0..3 {
        if inliers.len() < 4 {
            break;
        }
        let r = refine_pose(camera, pixels, points, inliers, &pose, &options.refine);
        pose = r.pose;
        refinement = Some(r);
        let previous = inliers.len();
        estimator.inliers(&pose, inliers);
        if inliers.len() == previous {
            break;
        }
    }
    if inliers.len() < required {
        return Err(PoseError::NoConsensus {
            best_inliers: inliers.len(),
            required,
            iterations: outcome.iterations,
        });
    }
    let refinement = refinement.expect("at least 4 inliers were refined");
    let covariance = refinement.covariance;

    let prior_mahalanobis_sq = match prior {
        Some(prior) if options.check_fix => {
            let scale = nalgebra::Matrix3::from_diagonal(&options.fix_error_scale);
            let fix_cov = scale
                * refinement
                    .centre_covariance()
                    .unwrap_or_else(nalgebra::Matrix3::zeros)
                * scale;
            Some(check_fix_against_prior(
                prior,
                &pose.centre,
                &fix_cov,
                options.fix_confidence,
            )?)
        }
        _ => None,
    };

    Ok(PoseFix {
        pose,
        rms_px: refinement.rms(inliers.len()),
        inliers: Vec::new(),
        iterations: outcome.iterations,
        degenerate_samples: outcome.degenerate_samples,
        models_scored: outcome.models_scored,
        gated_count: 0,
        covariance,
        prior_mahalanobis_sq,
    })
}
