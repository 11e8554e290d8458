//! Baseline: the unscented Kalman filter on the angles (Julier and Uhlmann).
//!
//! Sigma points `X^ ± sqrt(n P)` (α = 1, κ = 0: the 2n equally weighted
//! cubature points) are pushed through the angle function of [`crate::ekf`];
//! the azimuth residuals are wrapped; measurement noise is the EKF's, at the
//! predicted position. Landmarks are processed one at a time like the others.

use lodestar_flight::MotionModel;
use nalgebra::{Matrix2, Matrix6, Matrix6x2, Vector2, Vector3, Vector6};

use crate::ekf::{angle_noise, angles_and_jacobian, wrap_angle};
use crate::{
    check_bearing, correct_sequentially, symmetrize, Bearing, BearingFilter, BearingNoise,
    Correction, Estimate, Rejection,
};

/// The angle UKF.
#[derive(Clone, Copy, Debug)]
pub struct Ukf {
    /// Eq. 2.
    pub model: MotionModel,
    /// Eq. 3.
    pub noise: BearingNoise,
}

fn unscented_update(
    noise: &BearingNoise,
    prior: &Estimate,
    b: &Bearing,
) -> Result<Estimate, Rejection> {
    let distance = check_bearing(prior, b)?;
    let n = 6.0;
    let sqrt = (prior.p * n)
        .cholesky()
        .ok_or(Rejection::SingularInnovation)?
        .l();
    let mut points: [Vector6<f64>; 12] = [Vector6::zeros(); 12];
    for k in 0..6 {
        let col = sqrt.column(k).into_owned();
        points[2 * k] = prior.x + col;
        points[2 * k + 1] = prior.x - col;
    }
    let (centre, jac_l) = angles_and_jacobian(&b.landmark, &prior.position())
        .ok_or(Rejection::LandmarkAtCamera { distance })?;
    let mut z: [Vector2<f64>; 12] = [Vector2::zeros(); 12];
    for (zk, xk) in z.iter_mut().zip(&points) {
        let pos = Vector3::new(xk[0], xk[1], xk[2]);
        let (a, _) = angles_and_jacobian(&b.landmark, &pos)
            .ok_or(Rejection::LandmarkAtCamera { distance })?;
        // Unwrap the azimuth around the central prediction before averaging.
        *zk = Vector2::new(centre[0] + wrap_angle(a[0] - centre[0]), a[1]);
    }
    let w = 1.0 / 12.0;
    let z_mean = z.iter().fold(Vector2::zeros(), |s, zk| s + zk) * w;
    let mut s = angle_noise(noise, b, &jac_l);
    let mut cross = Matrix6x2::zeros();
    for (zk, xk) in z.iter().zip(&points) {
        let dz = zk - z_mean;
        s += dz * dz.transpose() * w;
        cross += (xk - prior.x) * dz.transpose() * w;
    }
    let s = (s + s.transpose()) * 0.5;
    let s_inv: Matrix2<f64> = s.cholesky().ok_or(Rejection::SingularInnovation)?.inverse();
    let k = cross * s_inv;
    let innovation = Vector2::new(wrap_angle(b.phi - z_mean[0]), b.lambda - z_mean[1]);
    let x = prior.x + k * innovation;
    let p: Matrix6<f64> = symmetrize(&(prior.p - k * s * k.transpose()));
    let posterior = Estimate { x, p };
    if posterior.is_finite() && p.cholesky().is_some() {
        Ok(posterior)
    } else {
        Err(Rejection::SingularInnovation)
    }
}

impl BearingFilter for Ukf {
    fn name(&self) -> &'static str {
        "ukf"
    }

    fn model(&self) -> &MotionModel {
        &self.model
    }

    fn correct(&self, estimate: &Estimate, bearings: &[Bearing]) -> Correction {
        correct_sequentially(estimate, bearings, |current, b| {
            unscented_update(&self.noise, current, b)
        })
    }
}
