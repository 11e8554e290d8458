//! Frames rendered over an observation area of the default world give pose
//! fixes: render, detect, match against the map near the predicted
//! footprint, P3P-RANSAC. And the map's landmarks lie on the terrain.
//!
//! Tolerance of a fix: centre within 15 m and attitude within 1 degree.
//! Derivation: ORB keypoints of the camera-side frame and of the template
//! differ by a reprojection RMS of about 1.3 px (measured: two suns, blur,
//! sensor response); with about 100 inliers the least-squares covariance of
//! the centre has a standard deviation of 3 to 5 m, and nadir geometry couples
//! it to tilt (1000 m times the attitude error). The keypoint shifts are
//! correlated across a frame (the same hillshade change moves many corners
//! alike), so errors reach 2 to 2.5 times that sigma; 15 m is 3 times the
//! largest sigma, and 1 degree is 15 m over the 1000 m range with margin.

mod common;

use common::{camera, guided_matches, orb_world_and_map, pose_and_prior, spec, AREA};
use lodestar_features::{Detector, DetectorKind};
use lodestar_geometry::{estimate_pose, PoseOptions};
use lodestar_mapdb::{
    frame_correspondences, pixels_and_points, BuildOptions, FrameMatchOptions, MapDatabase,
};
use lodestar_render::FrameRenderer;
use lodestar_synthetic::rng_for;
use lodestar_world::generate::{generate_world, terrain_height};

#[test]
fn rendered_frames_give_fixes_at_the_nominal_altitude() {
    let (world, map) = orb_world_and_map();
    let kind = DetectorKind::Orb;
    let camera = camera();
    let renderer = FrameRenderer::new(&world, camera, 640, 480);
    let mut detector = Detector::new(kind.in_flight(), 1500).unwrap();
    let mut rng = rng_for("frame_to_pose");
    let heights = world.height_range();
    let frames = 30;
    let (mut ok, mut worst) = (0, 0.0f64);
    let mut frame = vec![0u8; 640 * 480];
    for _ in 0..frames {
        let (truth, prior) = pose_and_prior(&world, &mut rng, 2.0);
        renderer.render(&truth, &mut frame).unwrap();
        let found = guided_matches(&mut detector, &map, &frame, &prior, heights);
        let (pixels, points) = pixels_and_points(&found.correspondences);
        if let Ok(fix) = estimate_pose(&camera, &pixels, &points, &PoseOptions::default(), None) {
            let e = fix.pose.centre_distance_to(&truth);
            let a = fix.pose.rotation_angle_to(&truth).to_degrees();
            worst = worst.max(e);
            if e < 15.0 && a < 1.0 {
                ok += 1;
            }
        }
    }
    println!(
        "{}: {ok}/{frames} fixes within 15 m and 1 degree, worst error {worst:.1} m",
        kind.name()
    );
    // Measured 30 of 30 (worst 10.0 m) with this honest prior; one frame of
    // margin. A prior that claims 0.2 degrees for its 2-degree attitude error
    // gives 27 of 30 (worst 80.9 m), which this must catch.
    assert!(ok + 1 >= frames, "{ok}/{frames}");
}

/// Guided matching's variants on the same frames and priors: the prior 20 m
/// off per axis, its attitude off by 2 degrees per axis (so coarse to
/// fine's strongest points must first find a shift, a turn and the keystone
/// a tilt makes), stated at 3 degrees.
/// - Coarse to fine (`FrameMatchOptions::coarse_features`) must find as many
///   right matches (within 3 px of the landmark seen from the true pose) and
///   as many fixes as one pass, in a window a few pixels wide instead of
///   about 130.
/// - `distinct_px` (the ratio test compares a feature's best candidate with
///   the best of another place) must find more right matches without
///   letting in more wrong ones than right ones it adds.
#[test]
fn guided_matching_variants_find_what_one_pass_finds() {
    let (world, map) = orb_world_and_map();
    let camera = camera();
    let renderer = FrameRenderer::new(&world, camera, 640, 480);
    let mut detector = Detector::new(DetectorKind::Orb, 1500).unwrap();
    let mut rng = rng_for("coarse_to_fine");
    let heights = world.height_range();
    let variants = [
        ("one pass", FrameMatchOptions::default()),
        (
            "coarse to fine",
            FrameMatchOptions {
                coarse_features: lodestar_mapdb::matching::COARSE_FEATURES,
                ..Default::default()
            },
        ),
        (
            "distinct places",
            FrameMatchOptions {
                distinct_px: 3.0,
                ..Default::default()
            },
        ),
    ];
    let frames = 20;
    // Per variant: fixes within 15 m and 1 degree, right matches, all matches.
    let mut tally = [(0usize, 0usize, 0usize); 3];
    let mut frame = vec![0u8; 640 * 480];
    for _ in 0..frames {
        let (truth, prior) = pose_and_prior(&world, &mut rng, 1.0);
        renderer.render(&truth, &mut frame).unwrap();
        for ((_, options), t) in variants.iter().zip(&mut tally) {
            let found = frame_correspondences(
                &mut detector,
                &map,
                &camera,
                &frame,
                (640, 480),
                Some(&prior),
                heights,
                options,
            )
            .unwrap();
            t.2 += found.correspondences.len();
            t.1 += found
                .correspondences
                .iter()
                .filter(|c| {
                    camera
                        .project(&truth, &c.landmark)
                        .is_some_and(|p| (p - c.pixel).norm() < 3.0)
                })
                .count();
            let (pixels, points) = pixels_and_points(&found.correspondences);
            if let Ok(fix) = estimate_pose(&camera, &pixels, &points, &PoseOptions::default(), None)
            {
                let e = fix.pose.centre_distance_to(&truth);
                let a = fix.pose.rotation_angle_to(&truth).to_degrees();
                if e < 15.0 && a < 1.0 {
                    t.0 += 1;
                }
            }
        }
    }
    for ((name, _), (fixes, right, all)) in variants.iter().zip(&tally) {
        println!("{name}: {fixes}/{frames} fixes, {right} right of {all} matches");
    }
    let [(fix1, right1, all1), (fix2, right2, _), (fix3, right3, all3)] = tally;
    assert!(
        fix2 + 1 >= fix1,
        "fixes: one pass {fix1}, coarse to fine {fix2}"
    );
    assert!(
        right2 as f64 >= 0.95 * right1 as f64,
        "right matches: one pass {right1}, coarse to fine {right2}"
    );
    assert!(fix3 + 1 >= fix1, "fixes: one pass {fix1}, distinct {fix3}");
    assert!(
        right3 as f64 >= 1.2 * right1 as f64,
        "right matches: one pass {right1}, distinct places {right3}"
    );
    let (wrong1, wrong3) = (all1 - right1, all3 - right3);
    assert!(
        wrong3 - wrong1.min(wrong3) <= right3 - right1,
        "distinct places: {} more wrong matches for {} more right ones",
        wrong3 as i64 - wrong1 as i64,
        right3 - right1
    );
}

#[test]
fn landmarks_lie_on_the_terrain_within_interpolation_error() {
    let spec = spec();
    let world = generate_world(&spec, &|_, _| {}).unwrap();
    let options = BuildOptions {
        detector: DetectorKind::Orb,
        ..Default::default()
    };
    let map = MapDatabase::build(&world, &[AREA], &options, &|_, _| {}).unwrap();
    assert!(map.landmarks.len() > 1000);
    let p = spec.pixel;
    let h = |x: f64, y: f64| terrain_height(&spec, x, y);
    let mut worst_ratio: f64 = 0.0;
    for l in &map.landmarks {
        let (x, y, z) = (l.position.x, l.position.y, l.position.z);
        assert!(AREA.contains(x, y));
        // Bilinear interpolation error bound: p²/8 (|h_xx| + |h_yy|) + p²/4 |h_xy|,
        // second derivatives by central differences, worst over the post cell,
        // plus the f32 rounding of the stored heights.
        let mut bound: f64 = 0.0;
        for (dx, dy) in [
            (-p, -p),
            (-p, 0.0),
            (-p, p),
            (0.0, -p),
            (0.0, 0.0),
            (0.0, p),
            (p, -p),
            (p, 0.0),
            (p, p),
        ] {
            let (cx, cy, s) = (x + dx, y + dy, p / 2.0);
            let hxx = (h(cx + s, cy) - 2.0 * h(cx, cy) + h(cx - s, cy)) / (s * s);
            let hyy = (h(cx, cy + s) - 2.0 * h(cx, cy) + h(cx, cy - s)) / (s * s);
            let hxy = (h(cx + s, cy + s) - h(cx + s, cy - s) - h(cx - s, cy + s)
                + h(cx - s, cy - s))
                / (4.0 * s * s);
            bound = bound.max(p * p / 8.0 * (hxx.abs() + hyy.abs()) + p * p / 4.0 * hxy.abs());
        }
        let bound = bound + 1e-4 * z.abs().max(1.0);
        let err = (z - h(x, y)).abs();
        assert!(
            err <= bound,
            "landmark at ({x:.1}, {y:.1}): {err:.4} m off the terrain, bound {bound:.4} m"
        );
        worst_ratio = worst_ratio.max(err / bound);
    }
    println!(
        "{} landmarks, worst error at {:.0}% of its bound",
        map.landmarks.len(),
        worst_ratio * 100.0
    );
}
