//! The camera attitude follows the flight: a strapped-down nadir camera whose
//! image x axis points along the heading (from the horizontal velocity), with
//! the attitude noise of the airframe (roll, pitch and yaw jitter).

use lodestar_geometry::CameraPose;
use nalgebra::{Rotation3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

/// Camera pose at `position` flying with `velocity`, its attitude perturbed by
/// independent N(0, `attitude_sigma`²) rotations about the three axes (rad).
pub fn camera_pose_from_flight(
    position: &Vector3<f64>,
    velocity: &Vector3<f64>,
    attitude_sigma: f64,
    rng: &mut impl Rng,
) -> CameraPose {
    let heading = if velocity.x.hypot(velocity.y) > 1e-6 {
        velocity.y.atan2(velocity.x)
    } else {
        0.0
    };
    let nadir = CameraPose::looking_down(*position, heading);
    if attitude_sigma == 0.0 {
        return nadir;
    }
    let mut draw = || -> f64 { StandardNormal.sample(rng) };
    let omega = Vector3::new(draw(), draw(), draw()) * attitude_sigma;
    CameraPose::new(
        Rotation3::new(omega).into_inner() * nadir.rotation,
        *position,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn image_x_follows_the_heading() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let pose = camera_pose_from_flight(
            &Vector3::new(0.0, 0.0, 500.0),
            &Vector3::new(0.0, 50.0, 3.0),
            0.0,
            &mut rng,
        );
        // A point ahead (north) images at positive x.
        let p = pose.to_camera(&Vector3::new(0.0, 100.0, 0.0));
        // A point in the flight's vertical plane images on y = 0, up to f64
        // rounding of 500 m coordinates (about 1e-13 m).
        assert!(p.x > 0.0 && p.y.abs() < 1e-9 && p.z > 0.0);
    }

    #[test]
    fn attitude_noise_has_its_spread() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let v = Vector3::new(50.0, 0.0, 0.0);
        let nominal = camera_pose_from_flight(&Vector3::zeros(), &v, 0.0, &mut rng);
        let n = 4000;
        let mean_sq: f64 = (0..n)
            .map(|_| {
                let noisy = camera_pose_from_flight(&Vector3::zeros(), &v, 0.01, &mut rng);
                noisy.rotation_angle_to(&nominal).powi(2)
            })
            .sum::<f64>()
            / n as f64;
        // |ω|² of three N(0, σ²) components has mean 3σ²; the mean of 4000
        // χ²₃/3 draws has a standard error of √(2/3) / √4000 = 0.013, so 0.1
        // is 7.7 of them (measured 1.017).
        assert!((mean_sq / 3e-4 - 1.0).abs() < 0.1, "{mean_sq}");
    }
}
