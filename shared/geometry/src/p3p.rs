//! One calling shape for every P3P solver, and the degeneracy test of a sample.
//!
//! Every solver takes three unit bearings (camera frame) and three world
//! points, clears a caller-owned buffer, pushes each real solution as a
//! [`CameraPose`] and returns how many it found, so RANSAC never needs to know
//! which solver it runs.

use nalgebra::Vector3;

use crate::pose::CameraPose;
use crate::{p3p_karpenko, p3p_lambda_twist};

/// Which minimal solver RANSAC runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum P3pSolver {
    /// The paper's method: bisection over `t1`, three spheres, handedness check.
    Paper,
    /// Lambda Twist (Persson and Nordberg 2018), closed form.
    #[default]
    Fast,
}

impl P3pSolver {
    /// Solve one minimal problem into `solutions`; returns the number found.
    #[inline]
    pub fn solve(
        self,
        bearings: &[Vector3<f64>; 3],
        points: &[Vector3<f64>; 3],
        solutions: &mut Vec<CameraPose>,
    ) -> usize {
        match self {
            P3pSolver::Paper => p3p_karpenko::solve(bearings, points, solutions),
            P3pSolver::Fast => p3p_lambda_twist::solve(bearings, points, solutions),
        }
    }

    /// The name used on the command line (`paper` or `fast`).
    pub fn name(self) -> &'static str {
        match self {
            P3pSolver::Paper => "paper",
            P3pSolver::Fast => "fast",
        }
    }
}

impl std::str::FromStr for P3pSolver {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "paper" => Ok(P3pSolver::Paper),
            "fast" => Ok(P3pSolver::Fast),
            other => Err(format!(
                "unknown P3P solver '{other}': expected 'paper' or 'fast'"
            )),
        }
    }
}

/// Why a three-point sample cannot define a pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleDegeneracy {
    /// Two world points coincide (closer than 1e-9 of the triangle's size).
    CoincidentPoints,
    /// The three world points lie on a line.
    CollinearPoints,
    /// Two bearings are the same ray.
    CoincidentBearings,
}

/// Checks a sample before solving. Relative tolerances: a triangle whose
/// smallest height is under 1e-6 of its longest side is called collinear.
pub fn check_sample(
    bearings: &[Vector3<f64>; 3],
    points: &[Vector3<f64>; 3],
) -> Result<(), SampleDegeneracy> {
    let d12 = points[1] - points[0];
    let d13 = points[2] - points[0];
    let d23 = points[2] - points[1];
    let longest_sq = d12
        .norm_squared()
        .max(d13.norm_squared())
        .max(d23.norm_squared());
    let shortest_sq = d12
        .norm_squared()
        .min(d13.norm_squared())
        .min(d23.norm_squared());
    if longest_sq == 0.0 || shortest_sq.is_nan() || shortest_sq <= 1e-18 * longest_sq {
        return Err(SampleDegeneracy::CoincidentPoints);
    }
    // Twice the area over the longest side is the smallest height.
    let twice_area = d12.cross(&d13).norm();
    if twice_area <= 1e-6 * longest_sq {
        return Err(SampleDegeneracy::CollinearPoints);
    }
    let same_ray = |p: usize, q: usize| bearings[p].cross(&bearings[q]).norm_squared() < 1e-24;
    if same_ray(0, 1) || same_ray(0, 2) || same_ray(1, 2) {
        return Err(SampleDegeneracy::CoincidentBearings);
    }
    Ok(())
}
