//! The Kalman correction shared by the PKF and the EKF, in Joseph form.

use nalgebra::{Matrix2, Matrix2x6, SMatrix, SVector, Vector2};

use crate::{Estimate, Rejection};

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
    let (x, p) = joseph_step(&prior.x, &prior.p, h, innovation, r)?;
    Ok(Estimate { x, p })
}

/// [`joseph_update`] for a state of any (fixed) size `N`: the six-state
/// filter, and the PKF's joint update over the state augmented with the
/// frame's attitude error. Returns the corrected state and covariance, or
/// [`Rejection::SingularInnovation`] when `S` is not positive definite or the
/// result is not finite.
pub(crate) fn joseph_step<const N: usize>(
    x: &SVector<f64, N>,
    p: &SMatrix<f64, N, N>,
    h: &SMatrix<f64, 2, N>,
    innovation: &Vector2<f64>,
    r: &Matrix2<f64>,
) -> Result<(SVector<f64, N>, SMatrix<f64, N, N>), Rejection> {
    let pht = p * h.transpose();
    let s = h * pht + r;
    let s = (s + s.transpose()) * 0.5;
    // S must be positive definite: Cholesky tells, and inverts.
    let chol = s.cholesky().ok_or(Rejection::SingularInnovation)?;
    let det = s.determinant();
    if det.is_nan() || det <= 1e-300 {
        return Err(Rejection::SingularInnovation);
    }
    // Eq. 20.
    let k = pht * chol.inverse();
    let x = x + k * innovation;
    // Eq. 21, Joseph form.
    let i_kh = SMatrix::<f64, N, N>::identity() - k * h;
    let p = i_kh * p * i_kh.transpose() + k * r * k.transpose();
    let p = (p + p.transpose()) * 0.5;
    if x.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite()) {
        Ok((x, p))
    } else {
        Err(Rejection::SingularInnovation)
    }
}
