//! A ransac stage's fix as the filter takes it: the wire `Fix` turned into
//! the bearings and shared attitude error of the joint update (paper sec. 4),
//! and the centre covariance the persistent error is scaled to.

use lodestar_filter::{Bearing, BearingFrame};
use lodestar_messages::Fix;
use nalgebra::{Matrix3, Vector3};

/// The bearings of `fix` with their tangent sigmas, its attitude covariance
/// and its centre covariance (each `None` when the fix carries none, an
/// all-zero matrix).
pub fn bearing_frame(fix: &Fix) -> BearingFrame {
    let mut frame = BearingFrame {
        bearings: Vec::new(),
        attitude_covariance: None,
        fix_covariance: None,
    };
    fill_bearing_frame(&mut frame, fix);
    frame
}

/// [`bearing_frame`] into `frame`, reusing its bearings' capacity (the pkf
/// stage's loop allocates nothing this way).
pub fn fill_bearing_frame(frame: &mut BearingFrame, fix: &Fix) {
    frame.bearings.clear();
    frame.bearings.extend(fix.entries().iter().map(|b| Bearing {
        landmark: Vector3::from(b.landmark),
        phi: b.phi,
        lambda: b.lambda,
        tan_sigma: Some(b.tan_sigma),
    }));
    let a = &fix.attitude_covariance;
    let attitude = Matrix3::from_fn(|i, j| a[i][j]);
    frame.attitude_covariance = (attitude != Matrix3::zeros()).then_some(attitude);
    let c = &fix.centre_covariance;
    let centre = Matrix3::from_fn(|i, j| c[i][j]);
    frame.fix_covariance = (centre != Matrix3::zeros()).then_some(centre);
}
