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
//! the number of bearings and the covariance would be overconfident. It is
//! computed in the equivalent form that needs no stacking (and no heap):
//! the state augmented with the attitude error, the pairs then independent
//! and applied one after another with nine-state fixed-size matrices.

use lodestar_flight::MotionModel;
use nalgebra::{Matrix2, Matrix2x6, Matrix3, RowVector3, SMatrix, SVector, Vector2, Vector3};

use crate::update::{joseph_step, joseph_update};
use crate::{
    check_bearing, correct_sequentially, Bearing, BearingFilter, BearingFrame, BearingNoise,
    Correction, Estimate, Rejection,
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
    pub(crate) fn attitude_rows(&self, prior: &Estimate, b: &Bearing) -> [RowVector3<f64>; 2] {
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
    ///
    /// Computed without stacking: the state is augmented with `ω` (mean 0,
    /// covariance `Σ_ω`, uncorrelated with the state), so that given `ω`
    /// the pairs are independent, each with rows `[H_k  L_k]` and its own
    /// `R_k`; they are applied one after another with the Joseph update
    /// (eq. 20-21) on the nine-state error, and the six-state part is the
    /// result. This is the stacked update exactly (up to rounding), with
    /// fixed-size matrices and no heap. Every `H_k`, innovation and `R_k` is
    /// taken at `prior`, as the stacked update does.
    ///
    /// A bearing whose pseudo-measurement fails is rejected with its reason;
    /// a pair whose innovation covariance is not positive definite or whose
    /// update is not finite is rejected as
    /// [`Rejection::SingularInnovation`] and the others still apply (the
    /// pairs are conditionally independent: leaving one out is a valid
    /// update with the rest). With none accepted the estimate is `prior`.
    pub fn correct_jointly(
        &self,
        prior: &Estimate,
        bearings: &[Bearing],
        attitude_covariance: &Matrix3<f64>,
    ) -> Correction {
        // The error of the augmented state (X - X~, ω) and its covariance
        // blockdiag(P~, Σ_ω).
        let mut delta = SVector::<f64, 9>::zeros();
        let mut p = SMatrix::<f64, 9, 9>::zeros();
        p.fixed_view_mut::<6, 6>(0, 0).copy_from(&prior.p);
        p.fixed_view_mut::<3, 3>(6, 6)
            .copy_from(attitude_covariance);
        let mut accepted = 0;
        let mut rejected = Vec::new();
        for (i, b) in bearings.iter().enumerate() {
            let m = match self.pseudo_measurement(prior, b) {
                Ok(m) => m,
                Err(reason) => {
                    rejected.push((i, reason));
                    continue;
                }
            };
            let [l_phi, l_lambda] = self.attitude_rows(prior, b);
            let mut h = SMatrix::<f64, 2, 9>::zeros();
            h.fixed_view_mut::<2, 6>(0, 0).copy_from(&m.h);
            h.fixed_view_mut::<1, 3>(0, 6).copy_from(&l_phi);
            h.fixed_view_mut::<1, 3>(1, 6).copy_from(&l_lambda);
            // y_k = m_k - H_k X~ (eq. 19) less what the pairs before it explain.
            let innovation = m.innovation - h * delta;
            match joseph_step(&delta, &p, &h, &innovation, &m.r) {
                Ok((d, q)) => {
                    delta = d;
                    p = q;
                    accepted += 1;
                }
                Err(reason) => rejected.push((i, reason)),
            }
        }
        if accepted == 0 {
            return Correction {
                estimate: *prior,
                accepted,
                rejected,
            };
        }
        let estimate = Estimate {
            x: prior.x + delta.fixed_rows::<6>(0),
            p: p.fixed_view::<6, 6>(0, 0).into_owned(),
        };
        Correction {
            estimate,
            accepted,
            rejected,
        }
    }

    /// The position a frame's bearings give on their own, and its
    /// covariance: what one frame tells the filter, with no prediction and
    /// no motion. The pseudo-measurements (eq. 6) are linear in the
    /// position, so this is their generalised least squares, with each
    /// pair's `R` (eq. 19) and its attitude rows taken at `near` (the fix's
    /// centre) and the common attitude error `ω ~ N(0, Σ_ω)` marginalised:
    /// the information of `(X, ω)` summed over the pairs, `Σ_ω⁻¹` added to
    /// its `ω` block, inverted, and its position block kept (the Schur
    /// complement). The noise model of the fixes (`lodestar fix-noise`) is
    /// measured on this position, because it is what the filter takes.
    ///
    /// `None` when fewer than two pairs apply, or their information is
    /// singular or the result not finite and positive definite (bearings
    /// that do not fix the position).
    pub fn frame_position(
        &self,
        near: &Vector3<f64>,
        frame: &BearingFrame,
    ) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let mut at = Estimate {
            x: SVector::<f64, 6>::zeros(),
            p: SMatrix::<f64, 6, 6>::zeros(),
        };
        at.x.fixed_rows_mut::<3>(0).copy_from(near);
        let mut info = SMatrix::<f64, 6, 6>::zeros();
        let mut rhs = SVector::<f64, 6>::zeros();
        let mut pairs = 0;
        for b in &frame.bearings {
            let Ok(m) = self.pseudo_measurement(&at, b) else {
                continue;
            };
            let Some(w) = m.r.try_inverse() else {
                continue;
            };
            let [l_phi, l_lambda] = self.attitude_rows(&at, b);
            let mut h = SMatrix::<f64, 2, 6>::zeros();
            h.fixed_view_mut::<2, 3>(0, 0)
                .copy_from(&m.h.fixed_view::<2, 3>(0, 0));
            h.fixed_view_mut::<1, 3>(0, 3).copy_from(&l_phi);
            h.fixed_view_mut::<1, 3>(1, 3).copy_from(&l_lambda);
            info += h.transpose() * w * h;
            rhs += h.transpose() * w * m.innovation;
            pairs += 1;
        }
        if pairs < 2 {
            return None;
        }
        let covariance = match &frame.attitude_covariance {
            Some(sigma) => {
                let omega = sigma.try_inverse()?;
                let mut block = info.fixed_view_mut::<3, 3>(3, 3);
                block += omega;
                info.try_inverse()?
            }
            None => {
                // Independent bearings: the attitude is not a nuisance.
                let p = info.fixed_view::<3, 3>(0, 0).into_owned().try_inverse()?;
                let mut full = SMatrix::<f64, 6, 6>::zeros();
                full.fixed_view_mut::<3, 3>(0, 0).copy_from(&p);
                rhs.fixed_rows_mut::<3>(3).fill(0.0);
                full
            }
        };
        let delta = covariance * rhs;
        let p = covariance.fixed_view::<3, 3>(0, 0).into_owned();
        let p = (p + p.transpose()) * 0.5;
        let position = near + delta.fixed_rows::<3>(0);
        (position.iter().chain(p.iter()).all(|v| v.is_finite()) && p.cholesky().is_some())
            .then_some((position, p))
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

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector, Matrix6, Vector6};
    use rand::{Rng, SeedableRng};

    use super::*;

    /// The joint update as first written: every pair of the frame stacked
    /// into one measurement whose noise is `blockdiag(R_k) + L Σ_ω Lᵀ`
    /// (eq. 19-21 with dynamic matrices). The reference for the sequential
    /// augmented form.
    fn stacked(
        pkf: &Pkf,
        prior: &Estimate,
        bearings: &[Bearing],
        sigma: &Matrix3<f64>,
    ) -> Estimate {
        let rows: Vec<_> = bearings
            .iter()
            .map(|b| {
                let m = pkf.pseudo_measurement(prior, b).unwrap();
                (m, pkf.attitude_rows(prior, b))
            })
            .collect();
        let n = 2 * rows.len();
        let (mut h, mut y) = (DMatrix::zeros(n, 6), DVector::zeros(n));
        let (mut r, mut l) = (DMatrix::zeros(n, n), DMatrix::zeros(n, 3));
        for (k, (m, att)) in rows.iter().enumerate() {
            h.view_mut((2 * k, 0), (2, 6)).copy_from(&m.h);
            y.rows_mut(2 * k, 2).copy_from(&m.innovation);
            r.view_mut((2 * k, 2 * k), (2, 2)).copy_from(&m.r);
            l.row_mut(2 * k).copy_from(&att[0]);
            l.row_mut(2 * k + 1).copy_from(&att[1]);
        }
        let sigma = DMatrix::from_column_slice(3, 3, sigma.as_slice());
        r += &l * sigma * l.transpose();
        let p = DMatrix::from_column_slice(6, 6, prior.p.as_slice());
        let pht = &p * h.transpose();
        let s = &h * &pht + &r;
        let s = (&s + s.transpose()) * 0.5;
        let k = s.cholesky().unwrap().solve(&pht.transpose()).transpose();
        let x = prior.x + Vector6::from_iterator((&k * &y).iter().copied());
        let i_kh = DMatrix::identity(6, 6) - &k * &h;
        let p = &i_kh * p * i_kh.transpose() + &k * r * k.transpose();
        let p = Matrix6::from_iterator(p.iter().copied());
        Estimate {
            x,
            p: (p + p.transpose()) * 0.5,
        }
    }

    /// The PKF of these tests: landmark noise on every axis, the paper's
    /// tick and perturbation.
    fn test_pkf(elevation: ElevationForm) -> Pkf {
        Pkf {
            model: MotionModel {
                dt: 0.1,
                perturbation_sigma: 0.1,
            },
            noise: BearingNoise {
                landmark_sigma: Vector3::new(0.5, 0.7, 1.1),
                tan_phi_sigma: 2e-3,
                tan_lambda_sigma: 3e-3,
            },
            elevation,
        }
    }

    /// A random symmetric positive definite matrix with the given scale.
    fn spd<const N: usize>(rng: &mut impl Rng, scale: f64) -> SMatrix<f64, N, N> {
        let a = SMatrix::<f64, N, N>::from_fn(|_, _| rng.random_range(-1.0..1.0));
        (a * a.transpose() + SMatrix::identity() * 0.1) * scale
    }

    #[test]
    fn the_sequential_augmented_update_equals_the_stacked_one() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(15);
        for elevation in [ElevationForm::Paper, ElevationForm::Range] {
            for trial in 0..20 {
                let pkf = test_pkf(elevation);
                let truth = Vector3::new(120.0, -40.0, 800.0);
                let mut p = spd::<6>(&mut rng, 1.0);
                for i in 0..3 {
                    for j in 0..6 {
                        // Metres for the position, metres a second for the velocity.
                        p[(i, j)] *= 30.0;
                        p[(j, i)] *= 30.0;
                    }
                }
                let x = Vector6::from_fn(|i, _| {
                    let noise = rng.random_range(-20.0..20.0);
                    if i < 3 {
                        truth[i] + noise
                    } else {
                        noise * 0.1
                    }
                });
                let prior = Estimate { x, p };
                let sigma = spd::<3>(&mut rng, 1e-5);
                let bearings: Vec<Bearing> = (0..2 + trial % 12)
                    .map(|_| {
                        let landmark = Vector3::new(
                            truth.x + rng.random_range(-400.0..400.0),
                            truth.y + rng.random_range(-400.0..400.0),
                            rng.random_range(0.0..60.0),
                        );
                        let mut b = Bearing::exact(&truth, &landmark);
                        b.phi += rng.random_range(-3e-3..3e-3);
                        b.lambda += rng.random_range(-3e-3..3e-3);
                        if rng.random_bool(0.7) {
                            b.tan_sigma =
                                Some([rng.random_range(1e-3..5e-3), rng.random_range(1e-3..5e-3)]);
                        }
                        b
                    })
                    .collect();
                let c = pkf.correct_jointly(&prior, &bearings, &sigma);
                assert_eq!(c.accepted, bearings.len());
                assert!(c.rejected.is_empty());
                let reference = stacked(&pkf, &prior, &bearings, &sigma);
                let dx = (c.estimate.x - reference.x).norm() / (reference.x - prior.x).norm();
                let dp = (c.estimate.p - reference.p).norm() / reference.p.norm();
                assert!(
                    dx < 1e-9 && dp < 1e-9,
                    "{elevation:?} trial {trial}: relative differences x {dx:e}, P {dp:e}"
                );
            }
        }
    }

    #[test]
    fn a_bad_bearing_is_rejected_and_the_others_still_apply() {
        let pkf = Pkf {
            model: MotionModel {
                dt: 0.1,
                perturbation_sigma: 0.1,
            },
            noise: BearingNoise {
                landmark_sigma: Vector3::new(0.5, 0.5, 0.5),
                tan_phi_sigma: 2e-3,
                tan_lambda_sigma: 2e-3,
            },
            elevation: ElevationForm::Range,
        };
        let truth = Vector3::new(0.0, 0.0, 500.0);
        let prior = Estimate {
            x: Vector6::new(10.0, -5.0, 510.0, 0.0, 0.0, 0.0),
            p: Matrix6::from_diagonal(&Vector6::new(400.0, 400.0, 400.0, 1.0, 1.0, 1.0)),
        };
        let sigma = Matrix3::from_diagonal_element(1e-6);
        let good: Vec<Bearing> = [(300.0, 0.0), (0.0, 300.0), (-300.0, -200.0)]
            .iter()
            .map(|&(x, y)| Bearing::exact(&truth, &Vector3::new(x, y, 0.0)))
            .collect();
        let mut with_bad = good.clone();
        let mut bad = good[0];
        bad.phi = f64::NAN;
        with_bad.insert(1, bad);
        let c = pkf.correct_jointly(&prior, &with_bad, &sigma);
        assert_eq!(c.accepted, 3);
        assert_eq!(c.rejected, vec![(1, Rejection::NonFinite)]);
        assert_eq!(
            c.estimate,
            pkf.correct_jointly(&prior, &good, &sigma).estimate
        );
    }

    #[test]
    fn a_frame_position_is_the_least_squares_of_its_bearings_alone() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(21);
        let pkf = test_pkf(ElevationForm::Range);
        let truth = Vector3::new(120.0, -40.0, 800.0);
        for trial in 0..20 {
            let landmarks: Vec<Vector3<f64>> = (0..3 + trial % 8)
                .map(|_| {
                    Vector3::new(
                        truth.x + rng.random_range(-400.0..400.0),
                        truth.y + rng.random_range(-400.0..400.0),
                        rng.random_range(0.0..60.0),
                    )
                })
                .collect();
            let near = truth + Vector3::new(3.0, -2.0, 1.5);
            let sigma = spd::<3>(&mut rng, 1e-5);
            let frame = |noise: f64, rng: &mut rand::rngs::StdRng| BearingFrame {
                bearings: landmarks
                    .iter()
                    .map(|l| {
                        let mut b = Bearing::exact(&truth, l);
                        b.phi += noise * rng.random_range(-1.0..1.0);
                        b.lambda += noise * rng.random_range(-1.0..1.0);
                        b
                    })
                    .collect(),
                attitude_covariance: Some(sigma),
                fix_covariance: None,
            };
            // Exact bearings give back the true position.
            let (exact, _) = pkf.frame_position(&near, &frame(0.0, &mut rng)).unwrap();
            assert!((exact - truth).norm() < 1e-6, "trial {trial}: {exact}");
            // Noisy ones: the generalised least squares of the stacked
            // pairs, whose noise has the common attitude part, at `near`.
            let noisy = frame(3e-3, &mut rng);
            let (got, p) = pkf.frame_position(&near, &noisy).unwrap();
            let at = Estimate {
                x: Vector6::new(near.x, near.y, near.z, 0.0, 0.0, 0.0),
                p: Matrix6::zeros(),
            };
            let n = 2 * noisy.bearings.len();
            let (mut h, mut y) = (DMatrix::zeros(n, 3), DVector::zeros(n));
            let (mut r, mut l) = (DMatrix::zeros(n, n), DMatrix::zeros(n, 3));
            for (k, b) in noisy.bearings.iter().enumerate() {
                let m = pkf.pseudo_measurement(&at, b).unwrap();
                let att = pkf.attitude_rows(&at, b);
                h.view_mut((2 * k, 0), (2, 3))
                    .copy_from(&m.h.fixed_view::<2, 3>(0, 0));
                y.rows_mut(2 * k, 2).copy_from(&m.innovation);
                r.view_mut((2 * k, 2 * k), (2, 2)).copy_from(&m.r);
                l.row_mut(2 * k).copy_from(&att[0]);
                l.row_mut(2 * k + 1).copy_from(&att[1]);
            }
            let sigma = DMatrix::from_column_slice(3, 3, sigma.as_slice());
            let w = (r + &l * sigma * l.transpose()).try_inverse().unwrap();
            let cov = (h.transpose() * &w * &h).try_inverse().unwrap();
            let delta = &cov * h.transpose() * &w * y;
            let reference = near + Vector3::new(delta[0], delta[1], delta[2]);
            let reference_p = Matrix3::from_iterator(cov.iter().copied());
            let dx = (got - reference).norm() / (reference - near).norm();
            let dp = (p - reference_p).norm() / reference_p.norm();
            assert!(
                dx < 1e-6 && dp < 1e-6,
                "trial {trial}: relative differences x {dx:e}, P {dp:e}"
            );
        }
    }
}
