//! A ransac stage's fix as the filter takes it: the wire `Fix` turned into
//! the bearings and shared attitude error of the joint update (paper sec. 4).

use lodestar_filter::{Bearing, BearingFrame};
use lodestar_messages::Fix;
use nalgebra::{Matrix3, Vector3};

/// The bearings of `fix` with their tangent sigmas, and its attitude
/// covariance (`None` when the fix carries none, an all-zero matrix).
pub fn bearing_frame(fix: &Fix) -> BearingFrame {
    let bearings = fix
        .entries()
        .iter()
        .map(|b| Bearing {
            landmark: Vector3::from(b.landmark),
            phi: b.phi,
            lambda: b.lambda,
            tan_sigma: Some(b.tan_sigma),
        })
        .collect();
    let a = &fix.attitude_covariance;
    let attitude = Matrix3::from_fn(|i, j| a[i][j]);
    BearingFrame {
        bearings,
        attitude_covariance: (attitude != Matrix3::zeros()).then_some(attitude),
    }
}
