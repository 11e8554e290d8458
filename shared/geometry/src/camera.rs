//! The pinhole camera of the paper's section 2 and docs/design.md's conventions.
//!
//! A world point `r` maps to the camera frame as `r' = A (r - b)` and to the
//! pixel `c = (K r')_xy / (K r')_z`. The bearing of a pixel in the world frame
//! is `d = Aᵀ K⁻¹ [c; 1]`, with azimuth `phi = atan2(d_y, d_x)` and elevation
//! `lambda = atan2(d_z, hypot(d_x, d_y))`.

use nalgebra::{Matrix2x3, Matrix3, Vector2, Vector3};

use crate::pose::CameraPose;

/// Pinhole intrinsics `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`, no skew, no distortion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeCamera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl PinholeCamera {
    /// A camera from its four intrinsics.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// True when the focal lengths are positive and all four numbers finite.
    pub fn is_valid(&self) -> bool {
        self.fx.is_finite()
            && self.fy.is_finite()
            && self.cx.is_finite()
            && self.cy.is_finite()
            && self.fx > 0.0
            && self.fy > 0.0
    }

    /// The calibration matrix `K`.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Pixel of a point given in the camera frame, `None` when it is not in front (z <= 0).
    #[inline]
    pub fn project_camera_point(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        let inv_z = 1.0 / p.z;
        Some(Vector2::new(
            self.fx * p.x * inv_z + self.cx,
            self.fy * p.y * inv_z + self.cy,
        ))
    }

    /// Pixel of a world point seen from `pose` (paper sec. 2: `c = (K A (r - b))_xy / (.)_z`).
    #[inline]
    pub fn project(&self, pose: &CameraPose, r: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.project_camera_point(&pose.to_camera(r))
    }

    /// Jacobian `∂c/∂r'` of the pixel with respect to a camera-frame point in
    /// front of the camera: `[[fx/z, 0, -fx x/z²], [0, fy/z, -fy y/z²]]`.
    #[inline]
    pub fn projection_jacobian(&self, p: &Vector3<f64>) -> Matrix2x3<f64> {
        let inv_z = 1.0 / p.z;
        Matrix2x3::new(
            self.fx * inv_z,
            0.0,
            -self.fx * p.x * inv_z * inv_z,
            0.0,
            self.fy * inv_z,
            -self.fy * p.y * inv_z * inv_z,
        )
    }

    /// The ray `a = K⁻¹ [c; 1]` of a pixel in the camera frame (z component 1).
    #[inline]
    pub fn back_project(&self, c: &Vector2<f64>) -> Vector3<f64> {
        Vector3::new((c.x - self.cx) / self.fx, (c.y - self.cy) / self.fy, 1.0)
    }

    /// Unit bearing of a pixel in the camera frame.
    #[inline]
    pub fn unit_bearing(&self, c: &Vector2<f64>) -> Vector3<f64> {
        self.back_project(c).normalize()
    }

    /// Bearing of a pixel in the world frame, `d = Aᵀ K⁻¹ [c; 1]` (not normalised).
    pub fn world_bearing(&self, pose: &CameraPose, c: &Vector2<f64>) -> Vector3<f64> {
        pose.rotation.transpose() * self.back_project(c)
    }
}

/// Azimuth and elevation of a world-frame direction, radians (docs/design.md).
///
/// `phi = atan2(d_y, d_x)`, `lambda = atan2(d_z, hypot(d_x, d_y))`.
pub fn azimuth_elevation(d: &Vector3<f64>) -> (f64, f64) {
    (d.y.atan2(d.x), d.z.atan2(d.x.hypot(d.y)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_and_bearing_are_inverse() {
        let cam = PinholeCamera::new(554.0, 550.0, 320.0, 240.0);
        let pose = CameraPose::looking_down(Vector3::new(10.0, -5.0, 1000.0), 0.3);
        let r = Vector3::new(120.0, 80.0, 150.0);
        let c = cam.project(&pose, &r).expect("in front");
        let d = cam.world_bearing(&pose, &c).normalize();
        let expected = (r - pose.centre).normalize();
        // Unit vectors through a projection and back: f64 rounding only.
        assert!((d - expected).norm() < 1e-12);
    }

    #[test]
    fn azimuth_elevation_of_axes() {
        // atan2 of exact axes: within a few ulps of π/2 (2.2e-16 each).
        let (phi, lambda) = azimuth_elevation(&Vector3::new(0.0, 1.0, 0.0));
        assert!((phi - std::f64::consts::FRAC_PI_2).abs() < 1e-15 && lambda.abs() < 1e-15);
        let (_, lambda) = azimuth_elevation(&Vector3::new(1.0, 0.0, -1.0));
        assert!((lambda + std::f64::consts::FRAC_PI_4).abs() < 1e-15);
    }

    #[test]
    fn point_behind_camera_does_not_project() {
        let cam = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
        let pose = CameraPose::looking_down(Vector3::new(0.0, 0.0, 100.0), 0.0);
        assert!(cam.project(&pose, &Vector3::new(0.0, 0.0, 200.0)).is_none());
    }
}
