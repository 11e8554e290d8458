//! Synthetic absolute-pose problems with known truth.
//!
//! Tests, benchmarks and the demo draw their data here so that they agree on
//! what a "well-posed problem" and "the benchmark scene" are. Randomness is
//! reproducible: [`rng_for`] seeds a generator from the suite seed and the
//! test's name (PoseLib's habit), so a failing case replays with
//! `LODESTAR_TEST_SEED=<seed>`.
#![deny(missing_docs)]

use lodestar_geometry::{CameraPose, PinholeCamera, PosePrior};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector2, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// The suite seed: `LODESTAR_TEST_SEED` if set, else a fixed default.
pub fn suite_seed() -> u64 {
    std::env::var("LODESTAR_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_151_127)
}

/// A generator seeded from the suite seed and `name` (FNV-1a of the name).
pub fn rng_for(name: &str) -> StdRng {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    StdRng::seed_from_u64(h ^ suite_seed())
}

/// A standard normal draw.
pub fn normal(rng: &mut impl Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// A vector of three independent standard normal draws.
pub fn normal3(rng: &mut impl Rng) -> Vector3<f64> {
    Vector3::new(normal(rng), normal(rng), normal(rng))
}

/// A rotation drawn uniformly from SO(3) (normalised Gaussian quaternion).
pub fn random_rotation(rng: &mut impl Rng) -> Matrix3<f64> {
    let q = nalgebra::Quaternion::new(normal(rng), normal(rng), normal(rng), normal(rng));
    UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .into_inner()
}

/// One minimal problem: three unit bearings, three world points, the truth.
#[derive(Clone, Debug)]
pub struct P3pProblem {
    /// Unit bearings in the camera frame.
    pub bearings: [Vector3<f64>; 3],
    /// World points.
    pub points: [Vector3<f64>; 3],
    /// The pose that generated them.
    pub truth: CameraPose,
}

/// A random well-posed P3P problem.
///
/// The camera has a uniformly random attitude and a centre in a 20 m cube; the
/// three points lie in front of it inside a 120° field of view at depths of 1
/// to 20 m. "Well-posed" excludes what no P3P solver can resolve accurately:
/// rays closer than 2°, and world triangles with an angle under 5°.
pub fn random_p3p_problem(rng: &mut impl Rng) -> P3pProblem {
    loop {
        let rotation = random_rotation(rng);
        let centre = Vector3::new(
            rng.random_range(-10.0..10.0),
            rng.random_range(-10.0..10.0),
            rng.random_range(-10.0..10.0),
        );
        let truth = CameraPose::new(rotation, centre);
        let max_tan = 60f64.to_radians().tan();
        let mut bearings = [Vector3::zeros(); 3];
        let mut points = [Vector3::zeros(); 3];
        for k in 0..3 {
            let ray = loop {
                let v = Vector3::new(
                    rng.random_range(-max_tan..max_tan),
                    rng.random_range(-max_tan..max_tan),
                    1.0,
                );
                if v.x.hypot(v.y) <= max_tan {
                    break v.normalize();
                }
            };
            let depth = rng.random_range(1.0..20.0);
            bearings[k] = ray;
            points[k] = rotation.transpose() * (ray * depth) + centre;
        }
        if is_well_posed(&bearings, &points) {
            return P3pProblem {
                bearings,
                points,
                truth,
            };
        }
    }
}

fn is_well_posed(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> bool {
    let min_ray = 2f64.to_radians().cos();
    for (p, q) in [(0, 1), (0, 2), (1, 2)] {
        if bearings[p].dot(&bearings[q]) > min_ray {
            return false;
        }
    }
    let min_angle = 5f64.to_radians();
    for k in 0..3 {
        let u = points[(k + 1) % 3] - points[k];
        let v = points[(k + 2) % 3] - points[k];
        if u.angle(&v) < min_angle {
            return false;
        }
    }
    true
}

/// Smooth terrain with about `relief` metres between valleys and ridges:
/// a few sinusoids of 1.5 to 9 km wavelength, heights in `[0, relief]`.
pub fn terrain_height(x: f64, y: f64, relief: f64) -> f64 {
    let w = |l: f64| 2.0 * std::f64::consts::PI / l;
    let s = (w(9000.0) * x + 0.3).sin() * (w(7000.0) * y - 1.1).cos() * 0.5
        + (w(3100.0) * (x + 0.6 * y)).sin() * 0.3
        + (w(1500.0) * (0.8 * x - y) + 2.0).sin() * 0.2;
    // s lies in [-1, 1].
    relief * 0.5 * (s + 1.0)
}

/// The scene of the pose benchmark: a camera over relief, with matches.
#[derive(Clone, Debug)]
pub struct SceneSpec {
    /// Image width, px.
    pub width: f64,
    /// Image height, px.
    pub height: f64,
    /// Focal length, px.
    pub focal: f64,
    /// Camera height above the lowest ground, m.
    pub altitude: f64,
    /// Terrain relief, m.
    pub relief: f64,
    /// Correspondences in all.
    pub correspondences: usize,
    /// Fraction of them that are wrong matches.
    pub outlier_ratio: f64,
    /// Pixel noise of a correct match, px per axis (standard deviation).
    pub pixel_noise: f64,
    /// Largest tilt of the optical axis from nadir, degrees.
    pub max_tilt_deg: f64,
}

impl Default for SceneSpec {
    /// The benchmark scene: 640x480, f = 554 px, 1000 m over 300 m of
    /// relief, 500 correspondences, 50% outliers, 1 px noise.
    fn default() -> Self {
        Self {
            width: 640.0,
            height: 480.0,
            focal: 554.0,
            altitude: 1000.0,
            relief: 300.0,
            correspondences: 500,
            outlier_ratio: 0.5,
            pixel_noise: 1.0,
            max_tilt_deg: 10.0,
        }
    }
}

/// Correspondences of one frame with their truth.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The camera.
    pub camera: PinholeCamera,
    /// The true pose.
    pub truth: CameraPose,
    /// Observed pixels.
    pub pixels: Vec<Vector2<f64>>,
    /// Matched world points (landmarks).
    pub points: Vec<Vector3<f64>>,
    /// Whether each match is correct.
    pub is_inlier: Vec<bool>,
}

/// Where the ray from `origin` along `dir` (pointing down) meets the terrain.
pub fn intersect_terrain(
    origin: &Vector3<f64>,
    dir: &Vector3<f64>,
    relief: f64,
) -> Option<Vector3<f64>> {
    if dir.z >= 0.0 {
        return None;
    }
    let above = |t: f64| {
        let p = origin + dir * t;
        p.z - terrain_height(p.x, p.y, relief)
    };
    // March in steps of 10 m of ray length, then bisect the crossing.
    let step = 10.0;
    let mut t0 = 0.0;
    let limit = (origin.z + relief) / -dir.z * 1.5 + step;
    while t0 < limit {
        let t1 = t0 + step;
        if above(t1) <= 0.0 {
            let (mut lo, mut hi) = (t0, t1);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if above(mid) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return Some(origin + dir * (0.5 * (lo + hi)));
        }
        t0 = t1;
    }
    None
}

/// The camera of a scene spec: square pixels, principal point at the centre.
pub fn scene_camera(spec: &SceneSpec) -> PinholeCamera {
    PinholeCamera::new(spec.focal, spec.focal, spec.width / 2.0, spec.height / 2.0)
}

/// A camera pose over the scene's terrain at `centre` (x, y; z from the spec):
/// random heading, tilt from nadir up to `spec.max_tilt_deg`.
pub fn random_scene_pose(spec: &SceneSpec, x: f64, y: f64, rng: &mut impl Rng) -> CameraPose {
    let heading = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
    let centre = Vector3::new(x, y, spec.altitude);
    let nadir = CameraPose::looking_down(centre, heading);
    let tilt_axis = Vector3::new(normal(rng), normal(rng), 0.0).normalize();
    let tilt = rng.random_range(0.0..spec.max_tilt_deg.to_radians());
    CameraPose::new(
        Rotation3::new(tilt_axis * tilt).into_inner() * nadir.rotation,
        centre,
    )
}

/// Draws a benchmark scene at a random place and attitude.
pub fn generate_scene(spec: &SceneSpec, rng: &mut impl Rng) -> Scene {
    let x = rng.random_range(-2000.0..2000.0);
    let y = rng.random_range(-2000.0..2000.0);
    let truth = random_scene_pose(spec, x, y, rng);
    generate_scene_at(spec, &truth, rng)
}

/// Draws the matches of one frame seen from `truth`: correct matches are
/// terrain points seen at noisy pixels, wrong matches pair a random pixel with
/// a terrain point seen elsewhere in the frame.
pub fn generate_scene_at(spec: &SceneSpec, truth: &CameraPose, rng: &mut impl Rng) -> Scene {
    let camera = scene_camera(spec);
    let truth = *truth;
    let random_pixel = |rng: &mut dyn rand::RngCore| {
        Vector2::new(
            rng.random_range(0.0..spec.width),
            rng.random_range(0.0..spec.height),
        )
    };
    let ground_point = |c: &Vector2<f64>| {
        let dir = truth.rotation.transpose() * camera.back_project(c);
        intersect_terrain(&truth.centre, &dir, spec.relief)
    };
    let outliers = (spec.correspondences as f64 * spec.outlier_ratio).round() as usize;
    let mut scene = Scene {
        camera,
        truth,
        pixels: Vec::with_capacity(spec.correspondences),
        points: Vec::with_capacity(spec.correspondences),
        is_inlier: Vec::with_capacity(spec.correspondences),
    };
    while scene.pixels.len() < spec.correspondences {
        let inlier = scene.pixels.len() >= outliers;
        let c = random_pixel(rng);
        let Some(point) = ground_point(&c) else {
            continue;
        };
        let observed = if inlier {
            c + Vector2::new(normal(rng), normal(rng)) * spec.pixel_noise
        } else {
            random_pixel(rng)
        };
        scene.pixels.push(observed);
        scene.points.push(point);
        scene.is_inlier.push(inlier);
    }
    scene
}

/// A prediction for `truth` as the filter would give it: centre off by a draw
/// of N(0, σ² I), attitude off by a draw of N(0, σ_att² I) rad.
pub fn noisy_prior(
    truth: &CameraPose,
    centre_sigma: f64,
    attitude_sigma: f64,
    landmark_sigma: f64,
    pixel_sigma: f64,
    rng: &mut impl Rng,
) -> PosePrior {
    let omega = normal3(rng) * attitude_sigma;
    let pose = truth.perturbed(&omega, &(normal3(rng) * centre_sigma));
    PosePrior {
        pose,
        centre_covariance: Matrix3::identity() * centre_sigma * centre_sigma,
        landmark_covariance: Matrix3::identity() * landmark_sigma * landmark_sigma,
        attitude_sigma,
        pixel_sigma,
    }
}

/// Ratio-test distance ratios (lower is better) for a scene's matches, as
/// a detector's matcher would report them: Lowe (2004, fig. 11) measured the
/// ratio of nearest to second-nearest descriptor distance peaking near 0.4
/// for correct matches and near 0.9 for wrong ones, with a wide overlap.
/// Correct matches draw from N(0.45, 0.15²), wrong ones from N(0.8, 0.12²),
/// clamped to [0.05, 1]. Drawn from `rng` after the scene, so the scene's own
/// draws do not change.
pub fn match_ratios(scene: &Scene, rng: &mut impl Rng) -> Vec<f64> {
    scene
        .is_inlier
        .iter()
        .map(|&inlier| {
            let (mean, sd) = if inlier { (0.45, 0.15) } else { (0.8, 0.12) };
            (mean + sd * normal(rng)).clamp(0.05, 1.0)
        })
        .collect()
}
