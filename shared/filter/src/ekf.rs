//! Baseline: the extended Kalman filter on the angles themselves.
//!
//! `h(X) = (atan2(d_y, d_x), atan2(d_z, hypot(d_x, d_y)))` with `d = L_i - X`,
//! linearised at the prediction. Its measurement noise is the same error model
//! as the PKF's (eq. 3), carried to the angles to first order: the tangent
//! errors give `var(phi) = σ_phi² cos⁴(phi)` (since `d phi = cos²(phi) d tan(phi)`),
//! and the landmark error gives `J_L diag(σ²) J_Lᵀ` with `J_L = ∂h/∂L`.

use lodestar_flight::MotionModel;
use nalgebra::{Matrix2, Matrix2x3, Matrix2x6, Matrix3, Vector2, Vector3};

use crate::update::joseph_update;
use crate::{
    check_bearing, correct_sequentially, Bearing, BearingFilter, BearingNoise, Correction,
    Estimate, Rejection,
};

/// Wraps an angle difference into `(-pi, pi]`.
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let w = a - two_pi * (a / two_pi).round();
    if w <= -std::f64::consts::PI {
        w + two_pi
    } else {
        w
    }
}

/// Predicted angles of a landmark from `position` and their Jacobian with
/// respect to the landmark (`∂h/∂X = -∂h/∂L`). `None` when the landmark is
/// straight above or below, where the azimuth is undefined.
pub fn angles_and_jacobian(
    landmark: &Vector3<f64>,
    position: &Vector3<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
    let d = landmark - position;
    let rho2 = d.x * d.x + d.y * d.y;
    let rho = rho2.sqrt();
    let r2 = rho2 + d.z * d.z;
    if !(rho > 1e-9 && r2 > 0.0) {
        return None;
    }
    let angles = Vector2::new(d.y.atan2(d.x), d.z.atan2(rho));
    let jac = Matrix2x3::new(
        -d.y / rho2,
        d.x / rho2,
        0.0,
        -d.z * d.x / (rho * r2),
        -d.z * d.y / (rho * r2),
        rho / r2,
    );
    Some((angles, jac))
}

/// Angle-domain measurement noise of a bearing under the eq. 3 error model.
pub fn angle_noise(
    noise: &BearingNoise,
    bearing: &Bearing,
    jac_landmark: &Matrix2x3<f64>,
) -> Matrix2<f64> {
    let sigma_l =
        Matrix3::from_diagonal(&noise.landmark_sigma.component_mul(&noise.landmark_sigma));
    let cp2 = bearing.phi.cos().powi(2);
    let cl2 = bearing.lambda.cos().powi(2);
    jac_landmark * sigma_l * jac_landmark.transpose()
        + Matrix2::new(
            noise.tan_phi_sigma.powi(2) * cp2 * cp2,
            0.0,
            0.0,
            noise.tan_lambda_sigma.powi(2) * cl2 * cl2,
        )
}

/// The angle EKF.
#[derive(Clone, Copy, Debug)]
pub struct Ekf {
    /// Eq. 2.
    pub model: MotionModel,
    /// Eq. 3.
    pub noise: BearingNoise,
}

impl BearingFilter for Ekf {
    fn name(&self) -> &'static str {
        "ekf"
    }

    fn model(&self) -> &MotionModel {
        &self.model
    }

    fn correct(&self, estimate: &Estimate, bearings: &[Bearing]) -> Correction {
        correct_sequentially(estimate, bearings, |current, b| {
            let distance = check_bearing(current, b)?;
            let (predicted, jac_l) = angles_and_jacobian(&b.landmark, &current.position())
                .ok_or(Rejection::LandmarkAtCamera { distance })?;
            let mut h = Matrix2x6::zeros();
            h.fixed_view_mut::<2, 3>(0, 0).copy_from(&(-jac_l));
            let innovation =
                Vector2::new(wrap_angle(b.phi - predicted[0]), b.lambda - predicted[1]);
            let r = angle_noise(&self.noise, b, &jac_l);
            joseph_update(current, &h, &innovation, &r)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobian_matches_finite_differences() {
        let l = Vector3::new(120.0, -40.0, 10.0);
        let x = Vector3::new(0.0, 0.0, 800.0);
        let (a0, j) = angles_and_jacobian(&l, &x).unwrap();
        let h = 1e-5;
        for k in 0..3 {
            let mut lp = l;
            lp[k] += h;
            let (a1, _) = angles_and_jacobian(&lp, &x).unwrap();
            let num = (a1 - a0) / h;
            // Forward differences at h = 1e-5 m and 800 m range: truncation
            // h / (2 r²) = 8e-12, rounding eps π / h = 7e-11; 1e-7 is far above.
            assert!((num[0] - j[(0, k)]).abs() < 1e-7 && (num[1] - j[(1, k)]).abs() < 1e-7);
        }
    }

    #[test]
    fn wraps_angles() {
        // f64 rounding: a few ulps of π (4e-16 each), and of 0.1 unchanged.
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.1) + 0.1).abs() < 1e-15);
    }
}
