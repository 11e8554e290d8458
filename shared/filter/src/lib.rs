//! Position and velocity of the UAV from bearings to landmarks.
//!
//! The paper's pseudo-measurement Kalman filter ([`pkf::Pkf`], sec. 4) turns
//! each bearing pair `(phi, lambda)` to a landmark with known map position
//! into two equations linear in the state (eq. 6), whose noise variance
//! depends on the unknown position and is computed from the prediction
//! (eq. 19). The baselines run on exactly the same measurements: an EKF and
//! a UKF on the angles themselves ([`ekf`], [`ukf`]).
//!
//! Every filter is a pair of pure functions over an [`Estimate`] (state and
//! covariance in, state and covariance out, as adskalman does), so a
//! [`timeline::Timeline`] can keep a short history and apply a late fix at its
//! capture time by re-propagating from there. The prediction (eq. 10,
//! `P~ = F P^ Fᵀ + Q`) is shared: [`predict`].
#![deny(missing_docs)]

pub mod ekf;
pub mod measurement;
pub mod pkf;
pub mod shift;
pub mod timeline;
pub mod ukf;
mod update;

pub use measurement::{Bearing, BearingFrame, BearingNoise};
pub use pkf::{ElevationForm, Pkf};
pub use shift::{fit_fix_errors, FixErrorFit, FixSample, PersistentError, ShiftEstimate, ShiftPkf};
pub use timeline::{Timeline, TimelineError, TimelineFilter};

use lodestar_flight::MotionModel;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// State `(X, Y, Z, Vx, Vy, Vz)` and its mean-square error matrix `P` (eq. 9).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// The state estimate.
    pub x: Vector6<f64>,
    /// Its covariance.
    pub p: Matrix6<f64>,
}

impl Estimate {
    /// Position part.
    pub fn position(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(0).into_owned()
    }

    /// Velocity part.
    pub fn velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(3).into_owned()
    }

    /// Position block of the covariance.
    pub fn position_covariance(&self) -> Matrix3<f64> {
        self.p.fixed_view::<3, 3>(0, 0).into_owned()
    }

    /// `sqrt(Pxx + Pyy + Pzz)`, the averaged standard deviation of the paper's fig. 10.
    pub fn position_sigma(&self) -> f64 {
        (self.p[(0, 0)] + self.p[(1, 1)] + self.p[(2, 2)])
            .max(0.0)
            .sqrt()
    }

    /// True when every number is finite.
    pub fn is_finite(&self) -> bool {
        self.x.iter().all(|v| v.is_finite()) && self.p.iter().all(|v| v.is_finite())
    }
}

/// The prediction of eq. 10 for every filter: `X~ = F X^ + B a`, `P~ = F P^ Fᵀ + Q`.
pub fn predict(model: &MotionModel, estimate: &Estimate, accel: &Vector3<f64>) -> Estimate {
    Estimate {
        x: model.step(&estimate.x, accel),
        p: lodestar_flight::dynamics::propagate_covariance(model, &estimate.p),
    }
}

/// Why one bearing was not used.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// A NaN or infinite angle or landmark coordinate.
    #[error("bearing has a non-finite angle or landmark coordinate")]
    NonFinite,
    /// The landmark is (nearly) at the predicted camera position: no direction.
    #[error("landmark {distance:.3} m from the predicted position: no bearing is defined")]
    LandmarkAtCamera {
        /// Distance from the predicted position, m.
        distance: f64,
    },
    /// The innovation covariance is not positive definite.
    #[error("innovation covariance is singular or not positive definite")]
    SingularInnovation,
}

/// The result of correcting with one frame's bearings: the corrected state
/// (an [`Estimate`] for the six-state filters) and what was used.
#[derive(Clone, Debug)]
pub struct Correction<S = Estimate> {
    /// The corrected estimate (the prior when nothing was accepted).
    pub estimate: S,
    /// Bearings used.
    pub accepted: usize,
    /// Bearings not used, by index, with the reason.
    pub rejected: Vec<(usize, Rejection)>,
}

/// A filter over bearing measurements, as pure functions of the estimate.
pub trait BearingFilter {
    /// Short name, as in the Monte Carlo report (`pkf`, `ekf`, `ukf`).
    fn name(&self) -> &'static str;
    /// The motion model it predicts with.
    fn model(&self) -> &MotionModel;
    /// Prediction over one tick with the applied acceleration.
    fn predict(&self, estimate: &Estimate, accel: &Vector3<f64>) -> Estimate {
        predict(self.model(), estimate, accel)
    }
    /// Correction with all bearings of one frame, taken one landmark at a time.
    fn correct(&self, estimate: &Estimate, bearings: &[Bearing]) -> Correction;
    /// Correction with a frame whose bearings may share an attitude error;
    /// filters that do not model it treat the bearings as independent.
    fn correct_frame(&self, estimate: &Estimate, frame: &BearingFrame) -> Correction {
        self.correct(estimate, &frame.bearings)
    }
}

/// Corrects with each bearing in turn through `step`, collecting rejections:
/// the sequential processing of a frame's landmark pairs (docs/design.md).
pub(crate) fn correct_sequentially(
    estimate: &Estimate,
    bearings: &[Bearing],
    step: impl Fn(&Estimate, &Bearing) -> Result<Estimate, Rejection>,
) -> Correction {
    let mut current = *estimate;
    let mut accepted = 0;
    let mut rejected = Vec::new();
    for (i, b) in bearings.iter().enumerate() {
        match step(&current, b) {
            Ok(next) => {
                current = next;
                accepted += 1;
            }
            Err(reason) => rejected.push((i, reason)),
        }
    }
    Correction {
        estimate: current,
        accepted,
        rejected,
    }
}

/// The checks every filter makes first: finite numbers, and a landmark far
/// enough from the predicted position to define a direction. Returns the distance.
pub(crate) fn check_bearing(prior: &Estimate, b: &Bearing) -> Result<f64, Rejection> {
    if !b.is_finite() {
        return Err(Rejection::NonFinite);
    }
    let distance = (b.landmark - prior.position()).norm();
    if distance >= pkf::MIN_LANDMARK_DISTANCE {
        Ok(distance)
    } else {
        Err(Rejection::LandmarkAtCamera { distance })
    }
}

/// `P` made exactly symmetric.
pub(crate) fn symmetrize(p: &Matrix6<f64>) -> Matrix6<f64> {
    (p + p.transpose()) * 0.5
}
