//! Every bad input gives its own error, never a panic.

use lodestar_geometry::gate::check_fix_against_prior;
use lodestar_geometry::{
    estimate_pose, CameraPose, PinholeCamera, PoseError, PoseOptions, PosePrior,
};
use lodestar_synthetic::{generate_scene, rng_for, SceneSpec};
use nalgebra::{Matrix3, Vector2, Vector3};
use rand::Rng;

fn camera() -> PinholeCamera {
    PinholeCamera::new(554.0, 554.0, 320.0, 240.0)
}

fn scene() -> lodestar_synthetic::Scene {
    generate_scene(&SceneSpec::default(), &mut rng_for("bad_input"))
}

#[test]
fn fewer_than_three_correspondences() {
    let s = scene();
    let e = estimate_pose(
        &s.camera,
        &s.pixels[..2],
        &s.points[..2],
        &PoseOptions::default(),
        None,
    )
    .unwrap_err();
    assert_eq!(e, PoseError::TooFewCorrespondences { given: 2 });
    let e = estimate_pose(&s.camera, &[], &[], &PoseOptions::default(), None).unwrap_err();
    assert_eq!(e, PoseError::TooFewCorrespondences { given: 0 });
}

#[test]
fn mismatched_lengths() {
    let s = scene();
    let e = estimate_pose(
        &s.camera,
        &s.pixels[..10],
        &s.points[..9],
        &PoseOptions::default(),
        None,
    )
    .unwrap_err();
    assert_eq!(
        e,
        PoseError::LengthMismatch {
            pixels: 10,
            points: 9
        }
    );
}

#[test]
fn nan_and_infinite_input() {
    let s = scene();
    let mut pixels = s.pixels.clone();
    pixels[7].y = f64::NAN;
    let e =
        estimate_pose(&s.camera, &pixels, &s.points, &PoseOptions::default(), None).unwrap_err();
    assert_eq!(
        e,
        PoseError::NonFinite {
            index: 7,
            what: "pixel"
        }
    );
    let mut points = s.points.clone();
    points[3].z = f64::INFINITY;
    let e =
        estimate_pose(&s.camera, &s.pixels, &points, &PoseOptions::default(), None).unwrap_err();
    assert_eq!(
        e,
        PoseError::NonFinite {
            index: 3,
            what: "world point"
        }
    );
    let bad_camera = PinholeCamera::new(f64::NAN, 554.0, 320.0, 240.0);
    let e = estimate_pose(
        &bad_camera,
        &s.pixels,
        &s.points,
        &PoseOptions::default(),
        None,
    )
    .unwrap_err();
    assert_eq!(e, PoseError::InvalidCamera);
}

#[test]
fn collinear_world_points_are_degenerate() {
    let cam = camera();
    let pose = CameraPose::looking_down(Vector3::new(0.0, 0.0, 1000.0), 0.2);
    let points: Vec<Vector3<f64>> = (0..40)
        .map(|i| Vector3::new(i as f64 * 7.0 - 140.0, i as f64 * 3.0 - 60.0, 100.0))
        .collect();
    let pixels: Vec<Vector2<f64>> = points
        .iter()
        .map(|p| cam.project(&pose, p).unwrap())
        .collect();
    let e = estimate_pose(&cam, &pixels, &points, &PoseOptions::default(), None).unwrap_err();
    assert!(matches!(e, PoseError::Degenerate { .. }), "{e:?}");
}

#[test]
fn coincident_world_points_are_degenerate() {
    let cam = camera();
    let points = vec![Vector3::new(5.0, 5.0, 100.0); 12];
    let pixels: Vec<Vector2<f64>> = (0..12)
        .map(|i| Vector2::new(300.0 + i as f64, 200.0))
        .collect();
    let e = estimate_pose(&cam, &pixels, &points, &PoseOptions::default(), None).unwrap_err();
    assert!(matches!(e, PoseError::Degenerate { .. }), "{e:?}");
}

#[test]
fn random_matches_have_no_consensus() {
    let s = scene();
    let mut rng = rng_for("no_consensus");
    let pixels: Vec<Vector2<f64>> = (0..s.points.len())
        .map(|_| Vector2::new(rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)))
        .collect();
    let mut options = PoseOptions::default();
    options.ransac.max_iterations = 2000;
    let e = estimate_pose(&s.camera, &pixels, &s.points, &options, None).unwrap_err();
    assert!(matches!(e, PoseError::NoConsensus { .. }), "{e:?}");
}

#[test]
fn invalid_options_are_named() {
    let s = scene();
    let mut options = PoseOptions {
        threshold_px: -1.0,
        ..Default::default()
    };
    let e = estimate_pose(&s.camera, &s.pixels, &s.points, &options, None).unwrap_err();
    assert!(
        matches!(
            e,
            PoseError::InvalidOption {
                name: "threshold",
                ..
            }
        ),
        "{e:?}"
    );
    options.threshold_px = 3.0;
    options.ransac.confidence = 1.0;
    let e = estimate_pose(&s.camera, &s.pixels, &s.points, &options, None).unwrap_err();
    assert!(
        matches!(
            e,
            PoseError::InvalidOption {
                name: "confidence",
                ..
            }
        ),
        "{e:?}"
    );
}

fn honest_prior(truth: &CameraPose) -> PosePrior {
    PosePrior {
        pose: *truth,
        centre_covariance: Matrix3::identity() * 100.0,
        landmark_covariance: Matrix3::identity() * 9.0,
        attitude_sigma: 0.01,
        pixel_sigma: 1.0,
    }
}

#[test]
fn invalid_prior_is_rejected() {
    let s = scene();
    let mut prior = honest_prior(&s.truth);
    prior.centre_covariance[(0, 0)] = -50.0;
    let e = estimate_pose(
        &s.camera,
        &s.pixels,
        &s.points,
        &PoseOptions::default(),
        Some(&prior),
    )
    .unwrap_err();
    assert!(matches!(e, PoseError::InvalidPrior { .. }), "{e:?}");
    let mut prior = honest_prior(&s.truth);
    prior.pose.centre.x = f64::NAN;
    let e = estimate_pose(
        &s.camera,
        &s.pixels,
        &s.points,
        &PoseOptions::default(),
        Some(&prior),
    )
    .unwrap_err();
    assert!(matches!(e, PoseError::InvalidPrior { .. }), "{e:?}");
}

#[test]
fn a_prior_far_from_the_frame_leaves_too_few_correspondences() {
    let s = scene();
    let mut prior = honest_prior(&s.truth);
    prior.pose.centre += Vector3::new(3000.0, 0.0, 0.0);
    let e = estimate_pose(
        &s.camera,
        &s.pixels,
        &s.points,
        &PoseOptions::default(),
        Some(&prior),
    )
    .unwrap_err();
    assert!(
        matches!(
            e,
            PoseError::TooFewAfterGate { .. } | PoseError::NoConsensus { .. }
        ),
        "{e:?}"
    );
}

#[test]
fn a_fix_that_contradicts_the_prediction_is_rejected() {
    let truth = CameraPose::looking_down(Vector3::new(0.0, 0.0, 1000.0), 0.0);
    let prior = honest_prior(&truth);
    // 10 m sigma per axis: a fix 8 m away is fine, 80 m away is not.
    let fix_cov = Matrix3::identity() * 1.0;
    assert!(check_fix_against_prior(
        &prior,
        &(truth.centre + Vector3::new(8.0, 0.0, 0.0)),
        &fix_cov,
        0.999
    )
    .is_ok());
    let e = check_fix_against_prior(
        &prior,
        &(truth.centre + Vector3::new(80.0, 0.0, 0.0)),
        &fix_cov,
        0.999,
    )
    .unwrap_err();
    match e {
        PoseError::ContradictsPrediction {
            mahalanobis_sq,
            threshold,
        } => {
            // 80² / (100 + 1): prior plus fix covariance, exact up to f64 rounding.
            assert!((mahalanobis_sq - 6400.0 / 101.0).abs() < 1e-9);
            // χ²₃ at 0.999 is 16.266 (tables give three decimals).
            assert!((threshold - 16.266).abs() < 1e-2);
        }
        other => panic!("{other:?}"),
    }
}

/// The whole-fix check takes the fix's error as `S P_b* S` with the noise
/// model's scale `S` (`PoseOptions::fix_error_scale`): the same fix is
/// nearer a prediction it is checked against with its whole error, by
/// exactly that covariance; a scale that is not positive is refused.
#[test]
fn the_fix_check_takes_the_fix_error_scale() {
    let s = scene();
    let mut prior = honest_prior(&s.truth);
    // Close enough for every correspondence to pass the gate.
    prior.pose.centre += Vector3::new(6.0, -4.0, 2.0);
    prior.centre_covariance = Matrix3::identity() * 4.0;
    let at = |scale: Vector3<f64>| {
        let options = PoseOptions {
            fix_error_scale: scale,
            ..PoseOptions::default()
        };
        estimate_pose(&s.camera, &s.pixels, &s.points, &options, Some(&prior)).unwrap()
    };
    let plain = at(Vector3::repeat(1.0));
    let scale = Vector3::new(1.5, 2.0, 3.0);
    let scaled = at(scale);
    // The scale changes the check, not the fix.
    assert_eq!(plain.pose.centre, scaled.pose.centre);
    let fix_cov = scaled
        .covariance
        .unwrap()
        .fixed_view::<3, 3>(3, 3)
        .into_owned();
    let s_m = Matrix3::from_diagonal(&scale);
    let diff = scaled.pose.centre - prior.pose.centre;
    let expected = (diff.transpose()
        * (prior.centre_covariance + s_m * fix_cov * s_m)
            .try_inverse()
            .unwrap()
        * diff)[(0, 0)];
    let d2 = scaled.prior_mahalanobis_sq.unwrap();
    assert!(
        (d2 - expected).abs() < 1e-9 * expected,
        "{d2} vs {expected}"
    );
    assert!(d2 < plain.prior_mahalanobis_sq.unwrap());
    for bad in [0.0, -1.0, f64::NAN] {
        let options = PoseOptions {
            fix_error_scale: Vector3::new(1.0, bad, 1.0),
            ..PoseOptions::default()
        };
        let e = estimate_pose(&s.camera, &s.pixels, &s.points, &options, Some(&prior)).unwrap_err();
        assert!(
            matches!(
                e,
                PoseError::InvalidOption {
                    name: "fix error scale",
                    ..
                }
            ),
            "{e:?}"
        );
    }
}

/// With `check_fix` off (the ransac stage's recovery after a run of
/// contradictions), a fix the prediction contradicts is returned, the same
/// fix, with no distance from the prediction; with it on, it is refused.
#[test]
fn a_fix_the_prediction_contradicts_is_taken_when_the_check_is_off() {
    let s = scene();
    let mut prior = honest_prior(&s.truth);
    // 25 m off with a 2 m sigma: every correspondence still passes the
    // gate (its radius grows with the distance to the ground), the fix's
    // centre does not pass the check.
    prior.pose.centre += Vector3::new(25.0, 0.0, 0.0);
    prior.centre_covariance = Matrix3::identity() * 4.0;
    let with = |check_fix: bool| {
        let options = PoseOptions {
            check_fix,
            ..PoseOptions::default()
        };
        estimate_pose(&s.camera, &s.pixels, &s.points, &options, Some(&prior))
    };
    let e = with(true).unwrap_err();
    assert!(
        matches!(e, PoseError::ContradictsPrediction { .. }),
        "{e:?}"
    );
    let fix = with(false).unwrap();
    assert!(fix.prior_mahalanobis_sq.is_none());
    // Where the frame puts it (the scene's noise leaves a fix 2-4 m from the
    // truth), not pulled towards the prediction 25 m away.
    let off = (fix.pose.centre - s.truth.centre).norm();
    assert!(off < 5.0, "{off} m from the truth");
    assert!((fix.pose.centre - prior.pose.centre).norm() > 20.0);
}
