//! Levenberg-Marquardt refinement of the reprojection error (paper sec. 2:
//! `{A*, b*} = argmin Σ_i ||c_i - c_i(A, b)||²` over the inliers).
//!
//! The pose is perturbed on the left, `A ← exp([ω]×) A`, `b ← b + δb`, so the
//! six parameters are `[ω; δb]`. For `r' = A (r - b)`:
//! `∂r'/∂ω = -[r']×`, `∂r'/∂δb = -A`, and the pinhole projection has
//! `∂c/∂r' = [[fx/z, 0, -fx x/z²], [0, fy/z, -fy y/z²]]`.

use nalgebra::{Matrix3, Matrix6, Vector2, Vector3, Vector6};

use crate::camera::PinholeCamera;
use crate::pose::CameraPose;

/// Stopping rules of the refinement.
#[derive(Clone, Copy, Debug)]
pub struct RefineOptions {
    /// Most LM iterations.
    pub max_iterations: usize,
    /// Stop when the relative decrease of the cost falls below this.
    pub relative_tolerance: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            max_iterations: 25,
            relative_tolerance: 1e-10,
        }
    }
}

/// The refined pose and what the least-squares problem says about its accuracy.
#[derive(Clone, Debug)]
pub struct Refinement {
    /// The refined pose.
    pub pose: CameraPose,
    /// Sum of squared reprojection errors over the points used, px².
    pub cost: f64,
    /// LM iterations run.
    pub iterations: usize,
    /// Covariance of `[ω; δb]` (rad, m): `σ² (JᵀJ)⁻¹` with `σ²` estimated from the
    /// residuals. `None` with fewer than four points or a singular `JᵀJ`.
    pub covariance: Option<Matrix6<f64>>,
}

impl Refinement {
    /// The 3x3 covariance of the camera centre, m², when known.
    pub fn centre_covariance(&self) -> Option<Matrix3<f64>> {
        self.covariance
            .map(|c| c.fixed_view::<3, 3>(3, 3).into_owned())
    }

    /// Root mean square reprojection error over `n` points, px.
    pub fn rms(&self, n: usize) -> f64 {
        if n == 0 {
            0.0
        } else {
            (self.cost / n as f64).sqrt()
        }
    }
}

/// Normal equations `JᵀJ`, `Jᵀe` and the cost at `pose` over `indices`.
fn normal_equations(
    camera: &PinholeCamera,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    indices: &[usize],
    pose: &CameraPose,
) -> (Matrix6<f64>, Vector6<f64>, f64) {
    let mut jtj = Matrix6::zeros();
    let mut jte = Vector6::zeros();
    let mut cost = 0.0;
    for &i in indices {
        let p = pose.to_camera(&points[i]);
        if p.z <= 0.0 {
            continue;
        }
        let inv_z = 1.0 / p.z;
        let predicted = Vector2::new(
            camera.fx * p.x * inv_z + camera.cx,
            camera.fy * p.y * inv_z + camera.cy,
        );
        let e = pixels[i] - predicted;
        cost += e.norm_squared();
        let d_proj = camera.projection_jacobian(&p);
        // ∂c/∂ω = ∂c/∂r' · (-[r']×) and ∂c/∂δb = ∂c/∂r' · (-A).
        let d_omega = d_proj * (-p.cross_matrix());
        let d_b = d_proj * (-pose.rotation);
        let mut j = nalgebra::Matrix2x6::zeros();
        j.fixed_view_mut::<2, 3>(0, 0).copy_from(&d_omega);
        j.fixed_view_mut::<2, 3>(0, 3).copy_from(&d_b);
        jtj += j.transpose() * j;
        jte += j.transpose() * e;
    }
    (jtj, jte, cost)
}

/// Sum of squared reprojection errors of `pose` over `indices`, px².
pub fn reprojection_cost(
    camera: &PinholeCamera,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    indices: &[usize],
    pose: &CameraPose,
) -> f64 {
    indices
        .iter()
        .map(|&i| match camera.project(pose, &points[i]) {
            Some(c) => (pixels[i] - c).norm_squared(),
            None => f64::INFINITY,
        })
        .sum()
}

/// Levenberg-Marquardt on the reprojection error of `indices`, from `initial`.
pub fn refine_pose(
    camera: &PinholeCamera,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    indices: &[usize],
    initial: &CameraPose,
    options: &RefineOptions,
) -> Refinement {
    let mut pose = *initial;
    let (mut jtj, mut jte, mut cost) = normal_equations(camera, pixels, points, indices, &pose);
    let mut damping = 1e-4;
    let mut iterations = 0;
    while iterations < options.max_iterations {
        iterations += 1;
        let mut damped = jtj;
        for d in 0..6 {
            damped[(d, d)] += damping * jtj[(d, d)].max(1e-12);
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&jte)) else {
            damping *= 10.0;
            continue;
        };
        let omega = Vector3::new(step[0], step[1], step[2]);
        let delta_b = Vector3::new(step[3], step[4], step[5]);
        let candidate = pose.perturbed(&omega, &delta_b);
        let candidate_cost = reprojection_cost(camera, pixels, points, indices, &candidate);
        if candidate_cost < cost {
            let decrease = (cost - candidate_cost) / cost.max(1e-300);
            pose = candidate;
            (jtj, jte, cost) = normal_equations(camera, pixels, points, indices, &pose);
            damping = (damping * 0.1).max(1e-12);
            if decrease < options.relative_tolerance {
                break;
            }
        } else {
            damping *= 10.0;
            if damping > 1e8 {
                break;
            }
        }
    }
    let dof = 2 * indices.len() as isize - 6;
    let covariance = if dof > 0 {
        let sigma_sq = cost / dof as f64;
        jtj.try_inverse().map(|inv| inv * sigma_sq)
    } else {
        None
    };
    Refinement {
        pose,
        cost,
        iterations,
        covariance,
    }
}
