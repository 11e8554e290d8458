//! The pseudo-measurement Kalman filter of the paper's section 4.
//!
//! For a bearing `(phi, lambda)` to a landmark at `(X_i, Y_i, Z_i)`, eq. 6 gives
//! two observable quantities linear in the position:
//!
//! ```text
//! m_phi    = Y_i cos(phi) - X_i sin(phi)
//!          = Y cos(phi) - X sin(phi) + n_phi
//! m_lambda = Z_i sin(phi) cos(lambda) - Y_i sin(lambda)
//!          = Z sin(phi) cos(lambda) - Y sin(lambda) + n_lambda
//! ```
//!
//! with `n_phi = -ε_y cos(phi) + ε_x sin(phi) + ε_phi (X_i + ε_x - X) cos(phi)`
//! and `n_lambda = -ε_z sin(phi) cos(lambda) + ε_y sin(lambda)
//! + ε_lambda (Y_i + ε_y - Y) cos(lambda)`. The noise variance depends on the
//! unknown `X`; following docs/design.md, `E[(X_i - X)²] = (X_i - X~)² + P~xx`
//! with the predicted state (eq. 19). The cross-covariances of eq. 13-18 are
//! `P~ Hᵀ`, the innovation covariance of eq. 19 is `H P~ Hᵀ + R`, and the
//! correction is eq. 20-21 (Joseph form). Eq. 19 as printed omits one term of
//! `R`: `n_phi` and `n_lambda` share `ε_y`, so their covariance is
//! `E[n_phi n_lambda] = -σ_y² cos(phi) sin(lambda)`; it is included here.
//!
//! The paper's elevation equation comes from eq. 4, which replaces the
//! horizontal range by `(Y_i - Y) / sin(phi)`; it carries no information on
//! `Z` when the landmark is due east or west (`sin(phi) = 0`), and with a noisy
//! `phi` it is exact only to first order. [`ElevationForm::Range`] is our
//! alternative from the same eq. 3 without that substitution:
//! `Z_i cos(lambda) - (X_i cos(phi) + Y_i sin(phi)) sin(lambda)
//! = Z cos(lambda) - (X cos(phi) + Y sin(phi)) sin(lambda) + n`, whose row of
//! `H` is the unit vector normal to the line of sight in its vertical plane,
//! and whose azimuth error enters only at second order. The Monte Carlo runs
//! report both.
//!
//! Bearings made from one camera fix are not independent: each is a
//! keypoint's ray turned by the fix's attitude, whose error turns all of
//! them together. [`Pkf::correct_jointly`] takes such a frame in one update
//! whose noise covariance adds that shared part, `L Σ_ω Lᵀ`, to the pairs'
//! own `R` (the paper's filter, eq. 19-21, with the frame's pairs stacked).
//! Taken one at a time as independent, the shared error would shrink with
//! the number of bearings and the covariance would be overconfident.

use lodestar_flight::MotionModel;
use nalgebra::{DMatrix, DVector, Matrix2, Matrix2x6, Matrix3, RowVector3, Vector2, Vector3};

use crate::update::joseph_update;
use crate::{
    check_bearing, correct_sequentially, symmetrize, Bearing, BearingFilter, BearingFrame,
    BearingNoise, Correction, Estimate, Rejection,
};

/// Which pseudo-measurement carries the elevation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ElevationForm {
    /// The paper's eq. 6: `Z_i sin(phi) cos(lambda) - Y_i sin(lambda)`.
    #[default]
    Paper,
    /// The horizontal-range form (see the module doc).
    Range,
}

/// Landmarks closer than this to the predicted position are rejected, m.
pub const MIN_LANDMARK_DISTANCE: f64 = 1.0;

/// One bearing's pseudo-measurement pair at a prior (eq. 6, 10, 19).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PseudoMeasurement {
    /// The two rows of `H`: the pseudo-measurements are linear in the state.
    pub h: Matrix2x6<f64>,
    /// `m - m~ = m - H X~`.
    pub innovation: Vector2<f64>,
    /// `R`, the state-dependent noise covariance of the pair.
    pub r: Matrix2<f64>,
}

/// The PKF: motion model, bearing noise and the elevation form.
#[derive(Clone, Copy, Debug)]
pub struct Pkf {
    /// Eq. 2.
    pub model: MotionModel,
    /// Eq. 3.
    pub noise: BearingNoise,
    /// Which elevation pseudo-measurement.
    pub elevation: ElevationForm,
}

impl Pkf {
    /// The pseudo-measurement pair of one bearing at `prior` (eq. 6, 10, 19).
    pub fn pseudo_measurement(
        &self,
        prior: &Estimate,
        b: &Bearing,
    ) -> Result<PseudoMeasurement, Rejection> {
        check_bearing(prior, b)?;
        let (sp, cp) = b.phi.sin_cos();
        let (sl, cl) = b.lambda.sin_cos();
        let (xi, yi, zi) = (b.landmark.x, b.landmark.y, b.landmark.z);
        let (sx2, sy2, sz2) = (
            self.noise.landmark_sigma.x.powi(2),
            self.noise.landmark_sigma.y.powi(2),
            self.noise.landmark_sigma.z.powi(2),
        );
        let [sphi, slam] = b
            .tan_sigma
            .unwrap_or([self.noise.tan_phi_sigma, self.noise.tan_lambda_sigma]);
        let (sphi2, slam2) = (sphi * sphi, slam * slam);
        let x = &prior.x;
        let p = &prior.p;
        // E[(X_i + ε_x - X)²] = (X_i - X~)² + P~xx + σ_x², and the same for Y.
        let ex2 = (xi - x[0]).powi(2) + p[(0, 0)] + sx2;
        let ey2 = (yi - x[1]).powi(2) + p[(1, 1)] + sy2;

        let mut h = Matrix2x6::zeros();
        // Azimuth row (eq. 6, first line).
        h[(0, 0)] = -sp;
        h[(0, 1)] = cp;
        let m_phi = yi * cp - xi * sp;
        let r_phi = sy2 * cp * cp + sx2 * sp * sp + sphi2 * cp * cp * ex2;

        let (m_lambda, r_lambda, r_cross) = match self.elevation {
            ElevationForm::Paper => {
                // Eq. 6, second line.
                h[(1, 1)] = -sl;
                h[(1, 2)] = sp * cl;
                let m = zi * sp * cl - yi * sl;
                let r = sz2 * sp * sp * cl * cl + sy2 * sl * sl + slam2 * cl * cl * ey2;
                (m, r, -sy2 * cp * sl)
            }
            ElevationForm::Range => {
                h[(1, 0)] = -cp * sl;
                h[(1, 1)] = -sp * sl;
                h[(1, 2)] = cl;
                let m = zi * cl - (xi * cp + yi * sp) * sl;
                // E[ρ²] with ρ the horizontal range, from the prediction.
                let rho2 = ex2 + ey2;
                let r = sz2 * cl * cl
                    + (sx2 * cp * cp + sy2 * sp * sp) * sl * sl
                    + slam2 * cl * cl * rho2;
                (m, r, sl * sp * cp * (sx2 - sy2))
            }
        };
        let predicted = h * x;
        let innovation = Vector2::new(m_phi - predicted[0], m_lambda - predicted[1]);
        let r = Matrix2::new(r_phi, r_cross, r_cross, r_lambda);
        Ok(PseudoMeasurement { h, innovation, r })
    }

    /// How a small world-frame rotation `ω` of the bearing's direction
    /// (`d → d + d × ω`) moves the pair's noise `n = m - H X`, at `prior`:
    /// the rows `∂n/∂ω`. To first order the azimuth pair moves by `-D δφ cos λ`
    /// and the elevation pair by `-D δλ` (range form) or `-D sin φ δλ` (eq. 6),
    /// `D` the predicted distance to the landmark, with `δφ cos λ = e_φ · δd`
    /// and `δλ = e_λ · δd` along the unit vectors of growing azimuth and
    /// elevation.
    fn attitude_rows(&self, prior: &Estimate, b: &Bearing) -> [RowVector3<f64>; 2] {
        let (sp, cp) = b.phi.sin_cos();
        let (sl, cl) = b.lambda.sin_cos();
        let d = Vector3::new(cl * cp, cl * sp, sl);
        let distance = (b.landmark - prior.position()).norm();
        let e_phi = Vector3::new(-sp, cp, 0.0);
        let e_lambda = Vector3::new(-sl * cp, -sl * sp, cl);
        // e · (d × ω) = (e × d) · ω
        let along = |e: Vector3<f64>| -distance * e.cross(&d).transpose();
        let lambda_row = match self.elevation {
            ElevationForm::Paper => along(e_lambda) * sp,
            ElevationForm::Range => along(e_lambda),
        };
        [along(e_phi), lambda_row]
    }

    /// All bearings of a frame in one update whose noise covariance has,
    /// beside each pair's own `R` (eq. 19), the part their common attitude
    /// error gives every pair and every two pairs: `L Σ_ω Lᵀ`, with `L` the
    /// stacked [`Pkf::attitude_rows`]. Taken one at a time as independent,
    /// the shared error would shrink as if each bearing had its own.
    pub fn correct_jointly(
        &self,
        prior: &Estimate,
        bearings: &[Bearing],
        attitude_covariance: &Matrix3<f64>,
    ) -> Correction {
        let mut rows = Vec::with_capacity(bearings.len());
        let mut rejected = Vec::new();
        for (i, b) in bearings.iter().enumerate() {
            match self.pseudo_measurement(prior, b) {
                Ok(m) => rows.push((i, m, self.attitude_rows(prior, b))),
                Err(reason) => rejected.push((i, reason)),
            }
        }
        let n = 2 * rows.len();
        let unchanged = |rejected| Correction {
            estimate: *prior,
            accepted: 0,
            rejected,
        };
        if n == 0 {
            return unchanged(rejected);
        }
        let (mut h, mut y) = (DMatrix::zeros(n, 6), DVector::zeros(n));
        let (mut r, mut l) = (DMatrix::zeros(n, n), DMatrix::zeros(n, 3));
        for (k, (_, m, att)) in rows.iter().enumerate() {
            h.view_mut((2 * k, 0), (2, 6)).copy_from(&m.h);
            y.rows_mut(2 * k, 2).copy_from(&m.innovation);
            r.view_mut((2 * k, 2 * k), (2, 2)).copy_from(&m.r);
            l.row_mut(2 * k).copy_from(&att[0]);
            l.row_mut(2 * k + 1).copy_from(&att[1]);
        }
        let sigma = DMatrix::from_column_slice(3, 3, attitude_covariance.as_slice());
        r += &l * sigma * l.transpose();
        let p = DMatrix::from_column_slice(6, 6, prior.p.as_slice());
        let pht = &p * h.transpose();
        let s = &h * &pht + &r;
        let s = (&s + s.transpose()) * 0.5;
        let Some(chol) = s.cholesky() else {
            let all = rows
                .iter()
                .map(|(i, ..)| (*i, Rejection::SingularInnovation));
            return unchanged(all.chain(rejected).collect());
        };
        // K = P Hᵀ S⁻¹ (eq. 20), P = (I - K H) P (I - K H)ᵀ + K R Kᵀ (eq. 21, Joseph).
        let k = chol.solve(&pht.transpose()).transpose();
        let x = prior.x + nalgebra::Vector6::from_iterator((&k * &y).iter().copied());
        let i_kh = DMatrix::identity(6, 6) - &k * &h;
        let p = &i_kh * p * i_kh.transpose() + &k * r * k.transpose();
        let estimate = Estimate {
            x,
            p: symmetrize(&nalgebra::Matrix6::from_iterator(p.iter().copied())),
        };
        if !estimate.is_finite() {
            let all = rows
                .iter()
                .map(|(i, ..)| (*i, Rejection::SingularInnovation));
            return unchanged(all.chain(rejected).collect());
        }
        Correction {
            estimate,
            accepted: rows.len(),
            rejected,
        }
    }
}

impl BearingFilter for Pkf {
    fn name(&self) -> &'static str {
        match self.elevation {
            ElevationForm::Paper => "pkf",
            ElevationForm::Range => "pkf_range",
        }
    }

    fn model(&self) -> &MotionModel {
        &self.model
    }

    fn correct(&self, estimate: &Estimate, bearings: &[Bearing]) -> Correction {
        // Each landmark's noise is computed from the estimate it updates.
        correct_sequentially(estimate, bearings, |current, b| {
            let m = self.pseudo_measurement(current, b)?;
            joseph_update(current, &m.h, &m.innovation, &m.r)
        })
    }

    fn correct_frame(&self, estimate: &Estimate, frame: &BearingFrame) -> Correction {
        match &frame.attitude_covariance {
            Some(sigma) => self.correct_jointly(estimate, &frame.bearings, sigma),
            None => self.correct(estimate, &frame.bearings),
        }
    }
}
