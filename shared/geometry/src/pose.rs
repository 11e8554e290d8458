//! Camera pose in the paper's convention `r' = A (r - b)`.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// A camera pose: `rotation` is the paper's `A` (orthogonal, world to camera),
/// `centre` is `b`, the camera centre in the world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    /// `A`: rotates world-frame vectors into the camera frame.
    pub rotation: Matrix3<f64>,
    /// `b`: the camera centre in world coordinates, metres.
    pub centre: Vector3<f64>,
}

impl CameraPose {
    /// A pose from `A` and `b`.
    pub fn new(rotation: Matrix3<f64>, centre: Vector3<f64>) -> Self {
        Self { rotation, centre }
    }

    /// A nadir camera at `centre` (optical axis straight down, world z up),
    /// turned by `heading` radians about the vertical. Image x points along the
    /// heading, image y to its right, so the frame is right-handed.
    pub fn looking_down(centre: Vector3<f64>, heading: f64) -> Self {
        let (s, c) = heading.sin_cos();
        // Camera axes expressed in the world frame: x_c = forward, z_c = down, y_c = z_c × x_c.
        let x_c = Vector3::new(c, s, 0.0);
        let z_c = Vector3::new(0.0, 0.0, -1.0);
        let y_c = z_c.cross(&x_c);
        let rotation = Matrix3::from_rows(&[x_c.transpose(), y_c.transpose(), z_c.transpose()]);
        Self { rotation, centre }
    }

    /// The world point `r` in the camera frame: `r' = A (r - b)`.
    #[inline]
    pub fn to_camera(&self, r: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * (r - self.centre)
    }

    /// Translation `t = -A b` of the equivalent `r' = A r + t` form.
    pub fn translation(&self) -> Vector3<f64> {
        -(self.rotation * self.centre)
    }

    /// The pose of `r' = R r + t` form, converted to `A = R`, `b = -Rᵀ t`.
    pub fn from_rotation_translation(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            centre: -(rotation.transpose() * translation),
        }
    }

    /// Angle of the relative rotation `A₁ A₂ᵀ`, radians.
    pub fn rotation_angle_to(&self, other: &CameraPose) -> f64 {
        rotation_angle(&(self.rotation * other.rotation.transpose()))
    }

    /// Distance between the two camera centres, metres.
    pub fn centre_distance_to(&self, other: &CameraPose) -> f64 {
        (self.centre - other.centre).norm()
    }

    /// This pose with `A` replaced by `exp([omega]x) A` and `b` by `b + delta_b`
    /// (the left perturbation used by the refinement and the gate).
    pub fn perturbed(&self, omega: &Vector3<f64>, delta_b: &Vector3<f64>) -> Self {
        let exp = Rotation3::new(*omega).into_inner();
        Self {
            rotation: exp * self.rotation,
            centre: self.centre + delta_b,
        }
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.rotation.iter().all(|v| v.is_finite()) && self.centre.iter().all(|v| v.is_finite())
    }
}

/// Angle of a rotation matrix, radians, robust near 0 and pi.
pub fn rotation_angle(r: &Matrix3<f64>) -> f64 {
    // atan2(|axis·sin|, cos) stays accurate for small angles where acos does not.
    let s = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    )
    .norm()
        * 0.5;
    let c = (r.trace() - 1.0) * 0.5;
    s.atan2(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn looking_down_is_a_proper_rotation_with_axis_down() {
        let pose = CameraPose::looking_down(Vector3::new(1.0, 2.0, 3.0), 0.7);
        let a = pose.rotation;
        // Built from cos and sin of one angle: f64 rounding, a few ulps of 1.
        assert!((a * a.transpose() - Matrix3::identity()).norm() < 1e-14);
        assert!((a.determinant() - 1.0).abs() < 1e-14);
        // A point straight below is on the optical axis, in front.
        let p = pose.to_camera(&Vector3::new(1.0, 2.0, 0.0));
        assert!(p.x.abs() < 1e-14 && p.y.abs() < 1e-14 && p.z > 0.0);
    }

    #[test]
    fn translation_round_trip() {
        let pose = CameraPose::looking_down(Vector3::new(5.0, -2.0, 300.0), -1.2);
        let back = CameraPose::from_rotation_translation(pose.rotation, pose.translation());
        // f64 rounding of a 300 m centre through two rotations (ulp 5.7e-14).
        assert!(back.centre_distance_to(&pose) < 1e-12);
    }

    #[test]
    fn rotation_angle_small_and_large() {
        let r = Rotation3::new(Vector3::new(1e-9, 0.0, 0.0)).into_inner();
        // 1e-9 relative: atan2 keeps it, where acos of the trace would give 0
        // (1 - θ²/2 rounds to 1 for θ below about 1.5e-8).
        assert!((rotation_angle(&r) - 1e-9).abs() < 1e-18);
        let r = Rotation3::new(Vector3::new(0.0, 3.0, 0.0)).into_inner();
        assert!((rotation_angle(&r) - 3.0).abs() < 1e-12);
    }
}
