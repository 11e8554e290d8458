//! RANSAC on the benchmark scene (640x480, f = 554 px, 1000 m over 300 m of
//! relief, 500 matches, 1 px noise) at 50% and 80% outliers.
//!
//! Tolerance, derived: with Gaussian pixel noise σ on the inliers, the
//! least-squares fix has covariance `σ² (JᵀJ)⁻¹` (the Cramér-Rao bound of
//! this problem), `J` the Jacobian of the inliers' reprojections at the true
//! pose. The centre error's squared Mahalanobis distance under the centre
//! block of that covariance is then χ²₃, so a correct estimator lands inside
//! the 99.9% ellipsoid (χ²₃ = 16.27) in all but 0.1% of frames. Over 60
//! frames we allow 2 outside (binomial probability of 3 or more: 3e-5). The
//! mean of that distance (the NEES) must be near its expectation of 3: a
//! RANSAC that stopped early, kept outliers or refined badly would be far
//! above it. We also state the tolerance in metres: the 99.9% bound's largest
//! semi-axis, printed by the test.

use lodestar_geometry::refine::{refine_pose, RefineOptions};
use lodestar_geometry::{
    estimate_pose, estimate_pose_ranked, PoseOptions, Sampling, Scoring, SprtOptions,
};
use lodestar_synthetic::{generate_scene, match_ratios, noisy_prior, rng_for, Scene, SceneSpec};
use nalgebra::Matrix3;

const FRAMES: usize = 60;
const CHI2_3_999: f64 = 16.266;

/// Centre covariance of the least-squares fix at the true pose, true inliers only.
fn cramer_rao_centre(scene: &Scene, sigma: f64) -> Matrix3<f64> {
    let inliers: Vec<usize> = (0..scene.pixels.len())
        .filter(|&i| scene.is_inlier[i])
        .collect();
    // Refinement from the truth with zero iterations gives JᵀJ at the truth;
    // its covariance uses the residual σ², so rescale to the known σ.
    let r = refine_pose(
        &scene.camera,
        &scene.pixels,
        &scene.points,
        &inliers,
        &scene.truth,
        &RefineOptions {
            max_iterations: 0,
            relative_tolerance: 0.0,
        },
    );
    let dof = 2.0 * inliers.len() as f64 - 6.0;
    let residual_sigma_sq = r.cost / dof;
    r.centre_covariance().expect("well-determined") * (sigma * sigma / residual_sigma_sq)
}

/// What one configuration did over the frames of [`run_with`].
#[derive(Debug)]
#[allow(dead_code)]
struct Outcome {
    iterations_mean: f64,
    models_scored: usize,
}

fn run(outlier_ratio: f64) {
    run_with(outlier_ratio, &PoseOptions::default(), false);
}

/// Fixes on `FRAMES` seeded scenes with `base` options (the seed set per
/// frame), asserting the Cramér-Rao consistency below; `ranked` passes
/// each scene's match ratios (for PROSAC).
fn run_with(outlier_ratio: f64, base: &PoseOptions, ranked: bool) -> Outcome {
    let spec = SceneSpec {
        outlier_ratio,
        ..Default::default()
    };
    let mut rng = rng_for(&format!("ransac_accuracy_{outlier_ratio}"));
    let mut outside = 0;
    let mut nees_sum = 0.0;
    let mut worst_axis_m: f64 = 0.0;
    let mut worst_error_m: f64 = 0.0;
    let mut missed_inliers = 0;
    let mut true_inliers = 0;
    let (mut iterations, mut models_scored) = (0, 0);
    for frame in 0..FRAMES {
        let scene = generate_scene(&spec, &mut rng);
        // Drawn from their own generator, so every configuration sees the same scenes.
        let quality = match_ratios(&scene, &mut rng_for(&format!("quality_{frame}")));
        let mut options = *base;
        options.ransac.seed = frame as u64;
        let fix = estimate_pose_ranked(
            &scene.camera,
            &scene.pixels,
            &scene.points,
            ranked.then_some(quality.as_slice()),
            &options,
            None,
        )
        .unwrap_or_else(|e| panic!("frame {frame}: {e}"));
        iterations += fix.iterations;
        models_scored += fix.models_scored;
        let cov = cramer_rao_centre(&scene, spec.pixel_noise);
        let err = fix.pose.centre - scene.truth.centre;
        let d2 = (err.transpose() * cov.try_inverse().unwrap() * err)[(0, 0)];
        nees_sum += d2;
        if d2 > CHI2_3_999 {
            outside += 1;
        }
        worst_axis_m = worst_axis_m.max((cov.symmetric_eigenvalues().max() * CHI2_3_999).sqrt());
        worst_error_m = worst_error_m.max(err.norm());
        let n_true = scene.is_inlier.iter().filter(|&&b| b).count();
        let found_true = fix.inliers.iter().filter(|&&i| scene.is_inlier[i]).count();
        true_inliers += n_true;
        missed_inliers += n_true - found_true;
    }
    let nees = nees_sum / FRAMES as f64;
    let iterations_mean = iterations as f64 / FRAMES as f64;
    println!(
        "{:.0}% outliers: NEES {nees:.2} (expect 3), {outside}/{FRAMES} outside the 99.9% ellipsoid, \
         largest 99.9% semi-axis {worst_axis_m:.1} m, largest error {worst_error_m:.2} m, \
         {:.2}% of true inliers missed, {iterations_mean:.0} iterations a frame",
        outlier_ratio * 100.0,
        100.0 * missed_inliers as f64 / true_inliers as f64
    );
    assert!(
        outside <= 2,
        "{outside} frames outside the 99.9% Cramér-Rao ellipsoid"
    );
    // NEES over 60 frames: mean of 60 χ²₃ draws, 99.9% interval about [2.0, 4.3]
    // (measured 3.07 at 50% outliers, 2.97 at 80%; none outside the ellipsoid).
    assert!(
        (1.9..4.4).contains(&nees),
        "NEES {nees:.2} is not consistent with the bound"
    );
    // A 3 px threshold keeps 98.9% of 1 px-noise inliers (χ²₂ at 9): allow 2%
    // (measured 1.11% missed at 50% outliers, 1.37% at 80%).
    assert!(missed_inliers as f64 <= 0.02 * true_inliers as f64);
    Outcome {
        iterations_mean,
        models_scored,
    }
}

/// The RANSAC before SPRT, lanes and PROSAC: every point scored one at a time.
fn baseline() -> PoseOptions {
    let mut o = PoseOptions {
        scoring: Scoring::Scalar,
        ..Default::default()
    };
    o.ransac.sprt = None;
    o
}

#[test]
fn baseline_recovers_the_pose_at_85_percent_outliers() {
    run_with(0.85, &baseline(), false);
}

#[test]
fn sprt_keeps_the_accuracy_at_85_percent_outliers() {
    let mut o = baseline();
    o.ransac.sprt = Some(SprtOptions::default());
    run_with(0.85, &o, false);
}

#[test]
fn lanes_keep_the_accuracy_at_85_percent_outliers() {
    for scoring in [Scoring::F64Lanes, Scoring::F32Lanes] {
        let o = PoseOptions {
            scoring,
            ..baseline()
        };
        run_with(0.85, &o, false);
    }
}

#[test]
fn prosac_keeps_the_accuracy_at_75_and_80_percent_outliers() {
    let mut o = PoseOptions::default();
    o.ransac.sampling = Sampling::PROGRESSIVE;
    for ratio in [0.75, 0.8] {
        run_with(ratio, &o, true);
    }
}

#[test]
fn prosac_keeps_the_accuracy_and_needs_fewer_samples_at_85_percent_outliers() {
    let mut o = PoseOptions::default();
    o.ransac.sampling = Sampling::PROGRESSIVE;
    let prosac = run_with(0.85, &o, true);
    let uniform = run_with(0.85, &PoseOptions::default(), true);
    println!("iterations: PROSAC {prosac:?}, uniform {uniform:?}");
    // With informative match ratios the top of the ranking is mostly
    // inliers, so PROSAC meets its termination with far fewer samples.
    assert!(
        prosac.iterations_mean * 3.0 <= uniform.iterations_mean,
        "PROSAC {:.0} against uniform {:.0} iterations",
        prosac.iterations_mean,
        uniform.iterations_mean
    );
}

#[test]
fn recovers_the_pose_at_50_percent_outliers() {
    run(0.5);
}

#[test]
fn recovers_the_pose_at_80_percent_outliers() {
    run(0.8);
}

#[test]
fn the_gate_cuts_iterations_at_least_five_fold() {
    let spec = SceneSpec::default();
    let mut rng = rng_for("gate_cuts_iterations");
    let (mut plain, mut gated) = (0usize, 0usize);
    let mut gated_fixes = 0;
    for frame in 0..FRAMES {
        let scene = generate_scene(&spec, &mut rng);
        let prior = noisy_prior(&scene.truth, 15.0, 0.5f64.to_radians(), 3.0, 1.0, &mut rng);
        let mut options = PoseOptions::default();
        options.ransac.seed = frame as u64;
        plain += estimate_pose(&scene.camera, &scene.pixels, &scene.points, &options, None)
            .unwrap()
            .iterations;
        if let Ok(fix) = estimate_pose(
            &scene.camera,
            &scene.pixels,
            &scene.points,
            &options,
            Some(&prior),
        ) {
            gated += fix.iterations;
            gated_fixes += 1;
            // Twice the largest 99.9% Cramér-Rao semi-axis at 50% outliers
            // (5.0 m, printed by run(0.5)): a gated fix is as good as a plain one.
            assert!(fix.pose.centre_distance_to(&scene.truth) < 10.0);
        }
    }
    let plain_mean = plain as f64 / FRAMES as f64;
    let gated_mean = gated as f64 / gated_fixes as f64;
    println!("iterations: {plain_mean:.1} without the gate, {gated_mean:.1} with it ({gated_fixes}/{FRAMES} gated fixes)");
    // What the gate is for (sec. 5): far fewer iterations. Measured 80.7
    // against 5.9 (13.7x); five-fold leaves 2.7x.
    assert!(gated_mean * 5.0 <= plain_mean);
    // A prior drawn from its own covariance is contradicted rarely (0.1% by
    // design, plus gate losses; measured 59 of 60).
    assert!(gated_fixes >= FRAMES - 2);
}

/// Regression: SPRT once verified every model from the same first point of
/// one shuffled order, so an order that opens with 32 outliers (as in the
/// fourth of these scenes) made it reject every model, good ones included,
/// and find no pose. Each model now starts at its own place in the order.
#[test]
fn sprt_survives_a_verification_order_that_opens_with_outliers() {
    for ratio in [0.8, 0.85] {
        let spec = SceneSpec {
            outlier_ratio: ratio,
            ..Default::default()
        };
        // The scenes of the PoseLib comparison (bench/src/pose_vs_poselib.rs).
        let mut rng = rng_for(&format!("pose_vs_poselib_500_{ratio}"));
        let scenes: Vec<Scene> = (0..4).map(|_| generate_scene(&spec, &mut rng)).collect();
        for (k, scene) in scenes.iter().enumerate() {
            let quality = match_ratios(scene, &mut rng);
            for sampling in [Sampling::Uniform, Sampling::PROGRESSIVE] {
                let mut o = PoseOptions::default();
                o.ransac.sampling = sampling;
                o.ransac.seed = k as u64;
                let fix = estimate_pose_ranked(
                    &scene.camera,
                    &scene.pixels,
                    &scene.points,
                    Some(&quality),
                    &o,
                    None,
                )
                .unwrap_or_else(|e| panic!("{ratio} outliers, scene {k}, {sampling:?}: {e}"));
                // Within the 99.9% Cramér-Rao semi-axis at 85% outliers (11.1 m, run_with).
                assert!(fix.pose.centre_distance_to(&scene.truth) < 11.1);
            }
        }
    }
}
