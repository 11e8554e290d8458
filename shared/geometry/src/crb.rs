//! The Cramér-Rao bound of a fix's camera centre from its own inliers.
//!
//! With independent Gaussian pixel errors of standard deviation `σ` on each
//! image coordinate, the Fisher information of the six pose parameters
//! `[ω; δb]` (the perturbation of [`crate::refine`]) is `JᵀJ / σ²`, `J` the
//! Jacobian of the inliers' reprojections; its inverse `σ² (JᵀJ)⁻¹` bounds the
//! covariance of any unbiased estimate, and least squares reaches it. The
//! centre's block of it is the bound of the fix's centre.
//!
//! Evaluated at the *true* pose with `σ²` taken from the inliers' residuals at
//! that pose (`Σ |e_i|² / 2n`: the noise itself, no parameter fitted), it is
//! the best a fix from exactly these correspondences could do; a fix error
//! well above it means the error comes from elsewhere (matches that are wrong
//! but consistent, errors shared between points, a poor optimum), not from
//! the pixel noise.

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::camera::PinholeCamera;
use crate::pose::CameraPose;
use crate::refine::{refine_pose, RefineOptions};

/// The bound of one fix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CentreBound {
    /// Bound on the centre's covariance, m².
    pub covariance: Matrix3<f64>,
    /// Pixel noise per coordinate the bound assumes (the residuals' RMS at the true pose), px.
    pub pixel_sigma: f64,
    /// Points used.
    pub points: usize,
}

/// The Cramér-Rao bound of the centre of a pose from `indices` of the
/// correspondences, at `truth` (see the module doc). `None` with fewer than
/// four usable points or an undetermined geometry.
pub fn centre_bound(
    camera: &PinholeCamera,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    indices: &[usize],
    truth: &CameraPose,
) -> Option<CentreBound> {
    let n = indices.len();
    if n < 4 {
        return None;
    }
    // Zero iterations: JᵀJ and the cost at the true pose, the covariance scaled by cost / (2n - 6).
    let at_truth = refine_pose(
        camera,
        pixels,
        points,
        indices,
        truth,
        &RefineOptions {
            max_iterations: 0,
            relative_tolerance: 0.0,
        },
    );
    let centre = at_truth.centre_covariance()?;
    let dof = 2.0 * n as f64 - 6.0;
    let sigma_sq = at_truth.cost / (2.0 * n as f64);
    if !(sigma_sq.is_finite() && sigma_sq > 0.0) {
        return None;
    }
    // Rescale σ² from cost / dof (what refine_pose used) to cost / 2n.
    Some(CentreBound {
        covariance: centre * (dof / (2.0 * n as f64)),
        pixel_sigma: sigma_sq.sqrt(),
        points: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::refine::refine_pose;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    /// Over many noisy frames of the same geometry, the least-squares centre's
    /// spread matches the bound (least squares is efficient for Gaussian noise).
    #[test]
    fn least_squares_reaches_the_bound() {
        let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
        let truth = CameraPose::looking_down(Vector3::new(0.0, 0.0, 1000.0), 0.3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let points: Vec<Vector3<f64>> = (0..60)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-500.0..500.0),
                    rng.random_range(-400.0..400.0),
                    rng.random_range(0.0..200.0),
                )
            })
            .collect();
        let clean: Vec<Vector2<f64>> = points
            .iter()
            .map(|p| camera.project(&truth, p).expect("in front"))
            .collect();
        let indices: Vec<usize> = (0..points.len()).collect();
        let sigma = 1.5;
        let (mut nees, mut bound_sigma, frames) = (0.0, 0.0, 300);
        for _ in 0..frames {
            let pixels: Vec<Vector2<f64>> = clean
                .iter()
                .map(|c| {
                    let (a, b): (f64, f64) =
                        (rng.sample(StandardNormal), rng.sample(StandardNormal));
                    c + Vector2::new(a, b) * sigma
                })
                .collect();
            let bound = centre_bound(&camera, &pixels, &points, &indices, &truth).unwrap();
            bound_sigma += bound.pixel_sigma / frames as f64;
            let fit = refine_pose(
                &camera,
                &pixels,
                &points,
                &indices,
                &truth,
                &RefineOptions::default(),
            );
            let e = fit.pose.centre - truth.centre;
            nees += (e.transpose() * bound.covariance.try_inverse().unwrap() * e)[(0, 0)];
        }
        let nees = nees / frames as f64;
        // E = 3 for an efficient estimator; 300 frames put the mean within about ±0.5 of it.
        assert!(
            (2.5..3.6).contains(&nees),
            "mean NEES under the bound {nees}"
        );
        assert!(
            (bound_sigma - sigma).abs() < 0.05,
            "σ from residuals {bound_sigma}"
        );
    }
}
