//! Real imagery: a pass across the Sentinel-2 area north-west of Berlin.
//! The map comes from the 2016-06-08 image; the camera sees the ground as it
//! looked on 2016-05-29 (crops changed, clouds over the east half, a no-data
//! wedge in the west), over flat terrain at the area's height. The images
//! ship with the repository in `data/sentinel2-brandenburg/` (with their
//! attribution README).
//!
//! Held at what was measured (2026-12-13, SIFT map at 200 features per km²,
//! 30 frames 5000 m up, 9 m per pixel, both images stretched to 8 bits with
//! clouds left out of the percentiles, camera side as given): 30 of 30
//! frames gave a fix within 100 m (11 ground pixels), median error 22.8 m
//! (2.5 px; at this altitude 0.25 degree of tilt error is 22 m). The test
//! requires 28 of 30 and a median under 30 m. ORB over the same pass: 28 of
//! 30, median 26.4 m.

use std::path::PathBuf;

use lodestar_features::{Detector, DetectorKind};
use lodestar_geometry::{estimate_pose, CameraPose, PinholeCamera, PoseOptions, PosePrior};
use lodestar_mapdb::{
    frame_correspondences, pixels_and_points, Area, BuildOptions, FrameMatchOptions, MapDatabase,
};
use lodestar_render::FrameRenderer;
use lodestar_synthetic::{normal3, rng_for};
use lodestar_world::{read_geotiff, World};
use nalgebra::{Matrix3, Vector3};

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/sentinel2-brandenburg")
}

#[test]
fn a_pass_across_the_sentinel2_area() {
    let dir = data_dir();
    let (ref_path, tgt_path) = (dir.join("ref_20160608.tif"), dir.join("tgt_20160529.tif"));
    let template = read_geotiff::<f32>(&ref_path).unwrap();
    let camera_side = read_geotiff::<f32>(&tgt_path).unwrap();
    let world = World::from_orthophotos(
        &template,
        &camera_side,
        50.0,
        "Sentinel-2 Brandenburg, 2016-06-08 map, 2016-05-29 camera",
    )
    .unwrap();
    let (x0, y0, x1, y1) = world.local_extent();
    println!(
        "world {:.1} x {:.1} km",
        (x1 - x0) / 1000.0,
        (y1 - y0) / 1000.0
    );

    {
        let kind = DetectorKind::Sift;
        let area = Area { x0, y0, x1, y1 };
        let options = BuildOptions {
            detector: kind,
            features_per_km2: 200,
            cell_size: 1000.0,
        };
        let map = MapDatabase::build(&world, &[area], &options, &|_, _| {}).unwrap();
        let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
        let renderer = FrameRenderer::new(&world, camera, 640, 480);
        let mut detector = Detector::new(kind.in_flight(), 2000).unwrap();
        let mut rng = rng_for("sentinel2_pass");
        // A straight pass, south-west to north-east, 5000 m up (9 m per pixel).
        let (start, end): (Vector3<f64>, Vector3<f64>) = (
            Vector3::new(4000.0, 4000.0, 5050.0),
            Vector3::new(14500.0, 23000.0, 5050.0),
        );
        let heading = (end.y - start.y).atan2(end.x - start.x);
        let frames = 30;
        let (mut fixes, mut errors) = (0, Vec::new());
        let mut frame = vec![0u8; 640 * 480];
        for k in 0..frames {
            let centre = start + (end - start) * (k as f64 / (frames - 1) as f64);
            let truth = CameraPose::looking_down(centre, heading);
            renderer.render(&truth, &mut frame).unwrap();
            let prior = PosePrior {
                pose: CameraPose::new(truth.rotation, truth.centre + normal3(&mut rng) * 50.0),
                centre_covariance: Matrix3::identity() * 2500.0,
                landmark_covariance: Matrix3::identity() * 25.0,
                attitude_sigma: 2f64.to_radians(),
                pixel_sigma: 1.5,
            };
            let found = frame_correspondences(
                &mut detector,
                &map,
                &camera,
                &frame,
                (640, 480),
                Some(&prior),
                (50.0, 50.0),
                &FrameMatchOptions::default(),
            )
            .unwrap();
            let (pixels, points) = pixels_and_points(&found.correspondences);
            match estimate_pose(&camera, &pixels, &points, &PoseOptions::default(), None) {
                Ok(fix) => {
                    let e = fix.pose.centre_distance_to(&truth);
                    println!(
                        "{} frame {k}: {} features, {} matches, {} inliers, error {e:.1} m",
                        kind.name(),
                        found.features,
                        found.correspondences.len(),
                        fix.inliers.len()
                    );
                    if e < 100.0 {
                        fixes += 1;
                        errors.push(e);
                    }
                }
                Err(err) => println!(
                    "{} frame {k}: {} features, {} matches: {err}",
                    kind.name(),
                    found.features,
                    found.correspondences.len()
                ),
            }
        }
        errors.sort_by(f64::total_cmp);
        let median = errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN);
        println!(
            "{}: map {} landmarks, {fixes}/{frames} fixes within 100 m, median error {median:.1} m",
            kind.name(),
            map.landmarks.len()
        );
        assert!(fixes >= 28, "{fixes}/{frames} fixes");
        assert!(median < 30.0, "median error {median:.1} m");
    }
}
