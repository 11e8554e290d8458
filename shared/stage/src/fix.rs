//! A ransac stage's fix as the filter takes it: the wire `Fix` turned into
//! the bearings and shared attitude error of the joint update (paper sec. 4),
//! and the covariance the noise model's parts are scaled to: that of the
//! position the bearings give on their own (docs/accuracy.md, "What the
//! filter takes").

use lodestar_filter::{Bearing, BearingFrame, Pkf};
use lodestar_messages::Fix;
use nalgebra::{Matrix3, Vector3};

/// The bearings of `fix` with their tangent sigmas, its attitude covariance
/// (`None` when the fix carries none, an all-zero matrix) and, as the
/// frame's `fix_covariance`, the covariance of the position they give on
/// their own at unit white scale ([`frame_position`]; `None` when they do
/// not fix it). `pkf` and `white_scale` are the pkf stage's filter and
/// `fix_noise.white_scale`.
pub fn bearing_frame(fix: &Fix, pkf: &Pkf, white_scale: f64) -> BearingFrame {
    let mut frame = BearingFrame {
        bearings: Vec::new(),
        attitude_covariance: None,
        fix_covariance: None,
    };
    fill_bearing_frame(&mut frame, fix, pkf, white_scale);
    frame
}

/// [`bearing_frame`] into `frame`, reusing its bearings' capacity (the pkf
/// stage's loop allocates nothing this way).
pub fn fill_bearing_frame(frame: &mut BearingFrame, fix: &Fix, pkf: &Pkf, white_scale: f64) {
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
    frame.fix_covariance = frame_position(pkf, white_scale, fix, frame).map(|(_, p)| p);
}

/// The position `frame`'s bearings (filled from `fix`) give on their own,
/// near the fix's centre ([`Pkf::frame_position`]), and its covariance at
/// unit white scale: the ransac stage gave the bearings' noise the factor
/// `c_w` (`fix_noise.white_scale`), so their covariance over `c_w²` is the
/// one the noise model's scales multiply. `None` when the bearings do not
/// fix the position.
pub fn frame_position(
    pkf: &Pkf,
    white_scale: f64,
    fix: &Fix,
    frame: &BearingFrame,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let (position, covariance) = pkf.frame_position(&Vector3::from(fix.centre), frame)?;
    Some((position, covariance / white_scale.powi(2)))
}
