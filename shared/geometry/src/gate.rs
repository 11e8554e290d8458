//! The prediction gate of the paper's section 5.
//!
//! After the filter's prediction, an inlier's camera-frame point is taken as
//! Gaussian, `r'_i ~ N(A_k (r_i - X~), A_k (P~ + P_rr) A_kᵀ)`, with `A_k` the
//! last attitude, `X~ = X~(t_{k+1})` the predicted position, `P~` its
//! covariance and `P_rr` the landmark position covariance. The paper's test
//! `||r'_i - A_k (r_i - X~)|| >= 2 Sp[...]` mixes a norm with a trace; what it
//! means (docs/design.md) is a 95% chi-square test on the Mahalanobis distance.
//!
//! We observe a pixel, not `r'_i`, so the test is applied where the data
//! live: the Gaussian is pushed through the projection (first order,
//! `J = ∂c/∂r'`), with the attitude's own uncertainty (`δr' = -[r']× ω`) and
//! the pixel noise added, and a correspondence is kept when
//! `eᵀ S⁻¹ e <= χ²₂(p)` for the pixel residual `e`. The whole fix is then
//! checked against the prediction: `(b* - X~)ᵀ (P~ + P_b*)⁻¹ (b* - X~) <= χ²₃(p)`.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

use crate::camera::PinholeCamera;
use crate::error::PoseError;
use crate::pose::CameraPose;

/// The filter's prediction for the frame being solved.
#[derive(Clone, Copy, Debug)]
pub struct PosePrior {
    /// `A_k`, the attitude of the last fix (world to camera), with `X~` as centre.
    pub pose: CameraPose,
    /// `P~`, covariance of the predicted camera centre, m².
    pub centre_covariance: Matrix3<f64>,
    /// `P_rr`, covariance of a landmark's position, m².
    pub landmark_covariance: Matrix3<f64>,
    /// Standard deviation of each attitude angle since `A_k`, rad.
    pub attitude_sigma: f64,
    /// Standard deviation of a pixel coordinate, px.
    pub pixel_sigma: f64,
}

impl PosePrior {
    /// Checks that every number is finite and both covariances are symmetric
    /// positive semi-definite.
    pub fn validate(&self) -> Result<(), PoseError> {
        let bad = |reason: &str| {
            Err(PoseError::InvalidPrior {
                reason: reason.to_string(),
            })
        };
        if !self.pose.is_finite() {
            return bad("pose is not finite");
        }
        for (name, m) in [
            ("centre covariance", &self.centre_covariance),
            ("landmark covariance", &self.landmark_covariance),
        ] {
            if !m.iter().all(|v| v.is_finite()) {
                return bad(&format!("{name} is not finite"));
            }
            if (m - m.transpose()).amax() > 1e-9 * m.amax().max(1.0) {
                return bad(&format!("{name} is not symmetric"));
            }
            if m.symmetric_eigenvalues().min() < -1e-9 * m.amax().max(1.0) {
                return bad(&format!("{name} is not positive semi-definite"));
            }
        }
        if !(self.attitude_sigma.is_finite() && self.attitude_sigma >= 0.0) {
            return bad("attitude sigma must be finite and non-negative");
        }
        if !(self.pixel_sigma.is_finite() && self.pixel_sigma > 0.0) {
            return bad("pixel sigma must be finite and positive");
        }
        Ok(())
    }

    /// `A (P~ + P_rr) Aᵀ`: the part of a camera-frame point's covariance that
    /// is the same for every correspondence of a frame.
    pub fn camera_frame_covariance(&self) -> Matrix3<f64> {
        let a = &self.pose.rotation;
        a * (self.centre_covariance + self.landmark_covariance) * a.transpose()
    }

    /// Squared Mahalanobis distance of one correspondence from its predicted
    /// pixel; `None` when the landmark is behind the predicted camera.
    pub fn pixel_mahalanobis_sq(
        &self,
        camera: &PinholeCamera,
        pixel: &Vector2<f64>,
        point: &Vector3<f64>,
    ) -> Option<f64> {
        self.mahalanobis_with(camera, &self.camera_frame_covariance(), pixel, point)
    }

    /// As [`Self::pixel_mahalanobis_sq`], with the shared covariance computed once per frame.
    fn mahalanobis_with(
        &self,
        camera: &PinholeCamera,
        shared: &Matrix3<f64>,
        pixel: &Vector2<f64>,
        point: &Vector3<f64>,
    ) -> Option<f64> {
        let p = self.pose.to_camera(point);
        let predicted = camera.project_camera_point(&p)?;
        let jac = camera.projection_jacobian(&p);
        // Covariance of r': A (P~ + P_rr) Aᵀ plus the attitude term σ² [r']× [r']×ᵀ.
        let skew = p.cross_matrix();
        let cov_r = shared + skew * skew.transpose() * (self.attitude_sigma * self.attitude_sigma);
        let s = jac * cov_r * jac.transpose()
            + Matrix2::identity() * (self.pixel_sigma * self.pixel_sigma);
        let e = pixel - predicted;
        let s_inv = s.try_inverse()?;
        Some((e.transpose() * s_inv * e)[(0, 0)])
    }
}

/// Indices of the correspondences inside the `confidence` region of the prior.
pub fn gate_correspondences(
    camera: &PinholeCamera,
    prior: &PosePrior,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    confidence: f64,
) -> Vec<usize> {
    let mut kept = Vec::new();
    gate_correspondences_into(camera, prior, pixels, points, confidence, &mut kept);
    kept
}

/// [`gate_correspondences`] into `kept` (cleared first), reusing its capacity.
pub fn gate_correspondences_into(
    camera: &PinholeCamera,
    prior: &PosePrior,
    pixels: &[Vector2<f64>],
    points: &[Vector3<f64>],
    confidence: f64,
    kept: &mut Vec<usize>,
) {
    let threshold = lodestar_stats::chi2_quantile(confidence, 2.0);
    let shared = prior.camera_frame_covariance();
    kept.clear();
    kept.extend((0..pixels.len()).filter(|&i| {
        prior
            .mahalanobis_with(camera, &shared, &pixels[i], &points[i])
            .is_some_and(|d2| d2 <= threshold)
    }));
}

/// Rejects a fix whose centre contradicts the prediction at `confidence`.
/// `fix_centre_covariance` is the fix's own uncertainty (zero if unknown).
/// Returns the squared Mahalanobis distance when the fix is accepted.
pub fn check_fix_against_prior(
    prior: &PosePrior,
    fix_centre: &Vector3<f64>,
    fix_centre_covariance: &Matrix3<f64>,
    confidence: f64,
) -> Result<f64, PoseError> {
    let threshold = lodestar_stats::chi2_quantile(confidence, 3.0);
    let diff = fix_centre - prior.pose.centre;
    let cov = prior.centre_covariance + fix_centre_covariance;
    let d2 = match cov.try_inverse() {
        Some(inv) => (diff.transpose() * inv * diff)[(0, 0)],
        None => {
            if diff.norm() == 0.0 {
                0.0
            } else {
                f64::INFINITY
            }
        }
    };
    if d2 <= threshold {
        Ok(d2)
    } else {
        Err(PoseError::ContradictsPrediction {
            mahalanobis_sq: d2,
            threshold,
        })
    }
}
