//! Bearings to landmarks and their noise (paper sec. 3.2, eq. 3).

use nalgebra::{Matrix3, Vector3};

/// One bearing: the landmark's map position and the measured azimuth and
/// elevation from the camera to it (docs/design.md: `phi = atan2(d_y, d_x)`,
/// `lambda = atan2(d_z, hypot(d_x, d_y))`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bearing {
    /// `(X_i, Y_i, Z_i)`: where the map says the landmark is, m.
    pub landmark: Vector3<f64>,
    /// Azimuth `phi`, rad.
    pub phi: f64,
    /// Elevation `lambda`, rad (negative below the horizon).
    pub lambda: f64,
    /// This bearing's own standard deviations of `tan phi` and `tan lambda`,
    /// when the sensor knows them (a camera fix propagates its pixel and
    /// attitude errors); `None` uses the filter's [`BearingNoise`].
    pub tan_sigma: Option<[f64; 2]>,
}

impl Bearing {
    /// The noise-free bearing of `landmark` seen from `position`.
    pub fn exact(position: &Vector3<f64>, landmark: &Vector3<f64>) -> Self {
        let d = landmark - position;
        Self {
            landmark: *landmark,
            phi: d.y.atan2(d.x),
            lambda: d.z.atan2(d.x.hypot(d.y)),
            tan_sigma: None,
        }
    }

    /// True when the angles and the landmark are finite.
    pub fn is_finite(&self) -> bool {
        self.phi.is_finite()
            && self.lambda.is_finite()
            && self
                .tan_sigma
                .is_none_or(|s| s.iter().all(|v| v.is_finite() && *v > 0.0))
            && self.landmark.iter().all(|v| v.is_finite())
    }
}

/// The error model of eq. 3: the landmark's true position is its map position
/// plus `(ε_x, ε_y, ε_z)`, and the tangents of the measured angles carry
/// additive errors `ε_phi`, `ε_lambda` (Remark 1: a camera measures tangents).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BearingNoise {
    /// `(σ_x, σ_y, σ_z)`: standard deviation of the landmark position error, m.
    pub landmark_sigma: Vector3<f64>,
    /// `σ_phi`: standard deviation of the error of `tan phi`.
    pub tan_phi_sigma: f64,
    /// `σ_lambda`: standard deviation of the error of `tan lambda`.
    pub tan_lambda_sigma: f64,
}

/// One frame's bearings and the error they share: a camera fix turns every
/// keypoint into a bearing with the fix's attitude, so the attitude's error
/// moves all of them together.
#[derive(Debug, Default, PartialEq)]
pub struct BearingFrame {
    /// The bearings; their `tan_sigma` holds their own (independent) part.
    pub bearings: Vec<Bearing>,
    /// Covariance of the small world-frame rotation `ω` that turns every
    /// true direction `d` into the measured `d + d × ω`, rad²; `None` when
    /// the bearings' errors are independent.
    pub attitude_covariance: Option<Matrix3<f64>>,
    /// The covariance the noise model's parts are scaled to, m²
    /// ([`crate::ShiftPkf`]): that of the position the frame's bearings give
    /// on their own at unit white scale (`lodestar_stage::bearing_frame`);
    /// `None` when the frame is not a camera fix or it is unknown.
    pub fix_covariance: Option<Matrix3<f64>>,
}

impl Clone for BearingFrame {
    fn clone(&self) -> Self {
        Self {
            bearings: self.bearings.clone(),
            attitude_covariance: self.attitude_covariance,
            fix_covariance: self.fix_covariance,
        }
    }

    /// Reuses `self`'s storage: no allocation when it holds as many bearings.
    fn clone_from(&mut self, source: &Self) {
        self.bearings.clone_from(&source.bearings);
        self.attitude_covariance = source.attitude_covariance;
        self.fix_covariance = source.fix_covariance;
    }
}

impl BearingFrame {
    /// Bearings with independent errors.
    pub fn independent(bearings: Vec<Bearing>) -> Self {
        Self {
            bearings,
            attitude_covariance: None,
            fix_covariance: None,
        }
    }
}
