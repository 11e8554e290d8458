//! Patch refinement moves a match's landmark onto the ground its pixel sees.
//!
//! Frames rendered over the default world from known poses, matched against
//! the map with the prediction `frame_to_pose.rs` uses (20 m and 2 degrees
//! off); each match's error is the distance between its pixel and its
//! landmark's projection at the true pose. The refined landmarks must sit
//! closer: the descriptor match carries the detector's placement error of
//! both images (about a pixel each), the correlation only the difference of
//! the two orthophotos around the point.

mod common;

use common::{camera, guided_matches, orb_world_and_map, pose_and_prior};
use lodestar_features::{Detector, DetectorKind};
use lodestar_mapdb::refine::{GrayImage, PatchRefiner, RefineOptions};
use lodestar_render::FrameRenderer;
use lodestar_synthetic::rng_for;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn refined_landmarks_are_nearer_the_ground_their_pixels_see() {
    let (world, map) = orb_world_and_map();
    let kind = DetectorKind::Orb;
    let camera = camera();
    let renderer = FrameRenderer::new(&world, camera, 640, 480);
    let mut detector = Detector::new(kind.in_flight(), 1500).unwrap();
    let mut refiner = PatchRefiner::new(RefineOptions::default());
    let mut rng = rng_for("refine");
    let mut frame = vec![0u8; 640 * 480];
    let (mut before, mut after) = (Vec::new(), Vec::new());
    let (mut tried, mut refined) = (0usize, 0usize);
    for _ in 0..10 {
        let (truth, prior) = pose_and_prior(&world, &mut rng, 2.0);
        renderer.render(&truth, &mut frame).unwrap();
        let found = guided_matches(&mut detector, &map, &frame, &prior, world.height_range());
        let image = GrayImage {
            data: &frame,
            width: 640,
            height: 480,
            step: 1.0,
        };
        for c in &found.correspondences {
            let Some(seen) = camera.project(&truth, &c.landmark) else {
                continue;
            };
            let error = (seen - c.pixel).norm();
            if error > 3.0 {
                continue; // a wrong match: RANSAC's to reject
            }
            tried += 1;
            let r = refiner.refine(&image, &world, &camera, &prior.pose, &c.pixel, &c.landmark);
            let moved = r.map_or(c.landmark, |r| r.landmark);
            refined += r.is_some() as usize;
            before.push(error);
            after.push((camera.project(&truth, &moved).unwrap() - c.pixel).norm());
        }
    }
    let (b, a) = (median(&mut before), median(&mut after));
    println!("{refined} of {tried} right matches refined; error at the true pose, median {b:.2} px before, {a:.2} px after");
    assert!(tried > 300, "{tried} right matches");
    assert!(refined * 2 > tried, "only {refined} of {tried} refined");
    assert!(
        a < 0.75 * b,
        "median error {b:.2} px before, {a:.2} px after"
    );
}
