//! OpenCV's `solveP3P` and `solvePnPRansac` (calib3d, 4.6 here) on lodestar's
//! pixels, world points and poses.
//!
//! OpenCV's pose is `x_cam = R x_world + t` with `R = Rodrigues(rvec)`, which
//! is the paper's `A = R`, `b = -Rᵀ t`.

use lodestar_geometry::{CameraPose, PinholeCamera};
use nalgebra::{Matrix3, Vector2, Vector3};
use opencv::calib3d;
use opencv::core::{self, Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;

/// Which RANSAC of OpenCV's to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OpenCvRansac {
    /// Classic RANSAC with the Gao P3P minimal solver (`SOLVEPNP_P3P`).
    P3p,
    /// USAC with MAGSAC++ scoring (`USAC_MAGSAC`).
    Magsac,
}

/// Input converted once to OpenCV containers, so a benchmark times only the solve.
pub struct OpenCvProblem {
    object_points: Vector<Point3d>,
    image_points: Vector<Point2d>,
    camera_matrix: Mat,
    dist_coeffs: Mat,
}

impl OpenCvProblem {
    /// Converts pixels, world points and intrinsics.
    pub fn new(
        camera: &PinholeCamera,
        pixels: &[Vector2<f64>],
        points: &[Vector3<f64>],
    ) -> opencv::Result<Self> {
        let object_points = points.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        let image_points = pixels.iter().map(|c| Point2d::new(c.x, c.y)).collect();
        let k = camera.k();
        let camera_matrix = Mat::from_slice_2d(&[
            [k[(0, 0)], k[(0, 1)], k[(0, 2)]],
            [k[(1, 0)], k[(1, 1)], k[(1, 2)]],
            [k[(2, 0)], k[(2, 1)], k[(2, 2)]],
        ])?;
        Ok(Self {
            object_points,
            image_points,
            camera_matrix,
            dist_coeffs: Mat::default(),
        })
    }
}

/// A pose from OpenCV's rotation vector and translation.
fn pose_from_rvec_tvec(rvec: &Mat, tvec: &Mat) -> opencv::Result<CameraPose> {
    let mut r = Mat::default();
    calib3d::rodrigues(rvec, &mut r, &mut core::no_array())?;
    let mut rotation = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            rotation[(i, j)] = *r.at_2d::<f64>(i as i32, j as i32)?;
        }
    }
    let t = Vector3::new(
        *tvec.at::<f64>(0)?,
        *tvec.at::<f64>(1)?,
        *tvec.at::<f64>(2)?,
    );
    Ok(CameraPose::from_rotation_translation(rotation, t))
}

/// `cv::solveP3P` (Gao's solver) on the first three correspondences: every solution.
pub fn solve_p3p(problem: &OpenCvProblem) -> opencv::Result<Vec<CameraPose>> {
    let object: Vector<Point3d> = problem.object_points.iter().take(3).collect();
    let image: Vector<Point2d> = problem.image_points.iter().take(3).collect();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let n = calib3d::solve_p3p(
        &object,
        &image,
        &problem.camera_matrix,
        &problem.dist_coeffs,
        &mut rvecs,
        &mut tvecs,
        calib3d::SOLVEPNP_P3P,
    )?;
    (0..n as usize)
        .map(|i| pose_from_rvec_tvec(&rvecs.get(i)?, &tvecs.get(i)?))
        .collect()
}

/// What one `solvePnPRansac` call returned.
pub struct OpenCvFix {
    /// The pose, `None` when OpenCV reported failure.
    pub pose: Option<CameraPose>,
    /// Inlier indices.
    pub inliers: Vec<usize>,
}

/// `cv::solvePnPRansac` with the given method, threshold (px) and confidence.
pub fn solve_pnp_ransac(
    problem: &OpenCvProblem,
    method: OpenCvRansac,
    threshold_px: f64,
    confidence: f64,
    max_iterations: i32,
) -> opencv::Result<OpenCvFix> {
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    let mut inliers = Mat::default();
    let flags = match method {
        OpenCvRansac::P3p => calib3d::SOLVEPNP_P3P,
        OpenCvRansac::Magsac => calib3d::USAC_MAGSAC,
    };
    let ok = calib3d::solve_pnp_ransac(
        &problem.object_points,
        &problem.image_points,
        &problem.camera_matrix,
        &problem.dist_coeffs,
        &mut rvec,
        &mut tvec,
        false,
        max_iterations,
        threshold_px as f32,
        confidence,
        &mut inliers,
        flags,
    )?;
    let pose = if ok {
        Some(pose_from_rvec_tvec(&rvec, &tvec)?)
    } else {
        None
    };
    let inliers = (0..inliers.rows())
        .map(|i| inliers.at::<i32>(i).map(|v| *v as usize))
        .collect::<opencv::Result<_>>()?;
    Ok(OpenCvFix { pose, inliers })
}
