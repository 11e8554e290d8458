//! What the map tests share: a part of the default world, its observation
//! area, a camera pose with the filter's prediction of it, and a rendered
//! frame's matches guided by that prediction.

use lodestar_features::{Detector, DetectorKind};
use lodestar_geometry::PinholeCamera;
use lodestar_geometry::{CameraPose, PosePrior};
use lodestar_mapdb::{
    frame_correspondences, Area, BuildOptions, FrameMatchOptions, FrameMatches, MapDatabase,
};
use lodestar_synthetic::normal3;
use lodestar_world::generate::{generate_world, WorldSpec};
use lodestar_world::World;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::Rng;

/// A part of the default world (same seed and grid, so the same pixels).
pub fn spec() -> WorldSpec {
    WorldSpec {
        extent: (1000.0, -1200.0, 4000.0, 1200.0),
        ..Default::default()
    }
}

/// The observation area the maps are built over.
pub const AREA: Area = Area {
    x0: 1700.0,
    y0: -900.0,
    x1: 3300.0,
    y1: 900.0,
};

/// A camera 1000 m above the ground of the area's middle, heading anywhere,
/// tilted by `tilt_deg` per axis; and the filter's prediction of it: 20 m off
/// per axis, and an attitude that is itself off by 2 degrees per axis (what
/// the stage has: the commanded attitude, not the true one), with a stated
/// uncertainty of 3 degrees.
pub fn pose_and_prior(world: &World, rng: &mut impl Rng, tilt_deg: f64) -> (CameraPose, PosePrior) {
    let (x, y) = (
        rng.random_range(2300.0..2700.0),
        rng.random_range(-200.0..200.0),
    );
    let ground = world.height(x, y).unwrap();
    let nadir = CameraPose::looking_down(
        Vector3::new(x, y, ground + 1000.0),
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
    );
    let tilt = Rotation3::new(normal3(rng) * tilt_deg.to_radians()).into_inner();
    let truth = CameraPose::new(tilt * nadir.rotation, nadir.centre);
    let attitude_error = Rotation3::new(normal3(rng) * 2f64.to_radians()).into_inner();
    let prior = PosePrior {
        pose: CameraPose::new(
            attitude_error * truth.rotation,
            truth.centre + normal3(rng) * 20.0,
        ),
        centre_covariance: Matrix3::identity() * 400.0,
        landmark_covariance: Matrix3::identity() * 4.0,
        attitude_sigma: 3f64.to_radians(),
        pixel_sigma: 1.5,
    };
    (truth, prior)
}

/// [`spec`]'s world and its ORB map over [`AREA`].
pub fn orb_world_and_map() -> (World, MapDatabase) {
    let world = generate_world(&spec(), &|_, _| {}).unwrap();
    let options = BuildOptions {
        detector: DetectorKind::Orb,
        ..Default::default()
    };
    let map = MapDatabase::build(&world, &[AREA], &options, &|_, _| {}).unwrap();
    (world, map)
}

/// The default scenario's 640 x 480 camera.
pub fn camera() -> PinholeCamera {
    PinholeCamera::new(554.0, 554.0, 320.0, 240.0)
}

/// The matches of a 640 x 480 `frame` from [`camera`] against `map`, guided
/// by `prior` with the default options, over terrain between `heights`.
pub fn guided_matches(
    detector: &mut Detector,
    map: &MapDatabase,
    frame: &[u8],
    prior: &PosePrior,
    heights: (f64, f64),
) -> FrameMatches {
    frame_correspondences(
        detector,
        map,
        &camera(),
        frame,
        (640, 480),
        Some(prior),
        heights,
        &FrameMatchOptions::default(),
    )
    .unwrap()
}
