//! The Kalman correction shared by the PKF and the EKF, in Joseph form.

use nalgebra::{Matrix2, Matrix2x6, Matrix6, Vector2};

use crate::{symmetrize, Estimate, Rejection};

/// Corrects `prior` with a two-row linear(ised) measurement:
/// `K = P Hᵀ S⁻¹` with `S = H P Hᵀ + R` (eq. 19-20), then
/// `P = (I - K H) P (I - K H)ᵀ + K R Kᵀ` (eq. 21 in Joseph form, which stays
/// symmetric positive semi-definite under rounding).
pub(crate) fn joseph_update(
    prior: &Estimate,
    h: &Matrix2x6<f64>,
    innovation: &Vector2<f64>,
    r: &Matrix2<f64>,
) -> Result<Estimate, Rejection> {
    let pht = prior.p * h.transpose();
    let s = h * pht + r;
    let s = (s + s.transpose()) * 0.5;
    // S must be positive definite: Cholesky tells, and inverts.
    let chol = s.cholesky().ok_or(Rejection::SingularInnovation)?;
    let det = s.determinant();
    if det.is_nan() || det <= 1e-300 {
        return Err(Rejection::SingularInnovation);
    }
    let k = pht * chol.inverse();
    let x = prior.x + k * innovation;
    let i_kh = Matrix6::identity() - k * h;
    let p = symmetrize(&(i_kh * prior.p * i_kh.transpose() + k * r * k.transpose()));
    let posterior = Estimate { x, p };
    if posterior.is_finite() {
        Ok(posterior)
    } else {
        Err(Rejection::SingularInnovation)
    }
}
