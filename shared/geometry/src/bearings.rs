//! Bearings from a pose fix, for the filter (docs/design.md: `d = Aᵀ K⁻¹ [c; 1]`,
//! azimuth and elevation of `d`), each with the standard deviations of its two
//! tangents (paper eq. 3, Remark 1) propagated from the fix's errors.
//!
//! A bearing's direction error has two parts: the pixel's own noise,
//! independent between bearings, and the fix's attitude error, common to all of
//! them. A filter that models the common part (the PKF's joint update) gets it
//! as a covariance beside the bearings, and `FixNoise::attitude_sigma` is 0
//! here. For a filter that takes the bearings one at a time as independent,
//! the common part would shrink with their number; so that `n` bearings
//! together carry the attitude error once, each gets `n` times its variance.

use nalgebra::Vector3;

use crate::camera::{azimuth_elevation, PinholeCamera};
use crate::pose::CameraPose;

/// One bearing of a fix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FixBearing {
    /// The landmark, world frame.
    pub landmark: Vector3<f64>,
    /// Azimuth, rad.
    pub phi: f64,
    /// Elevation, rad.
    pub lambda: f64,
    /// Standard deviations of `tan phi` and `tan lambda`.
    pub tan_sigma: [f64; 2],
}

/// Standard deviations of `(tan phi, tan lambda)` of the unit direction `d`
/// under an isotropic angular error of `sigma` rad (first order).
pub fn tangent_sigmas(d: &Vector3<f64>, sigma: f64) -> [f64; 2] {
    let d = d.normalize();
    let helper = if d.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let e1 = d.cross(&helper).normalize();
    let e2 = d.cross(&e1);
    let tangents = |v: &Vector3<f64>| [v.y / v.x, v.z / v.x.hypot(v.y)];
    let t0 = tangents(&d);
    let mut var = [0.0; 2];
    for e in [e1, e2] {
        let t = tangents(&(d + e * sigma));
        for i in 0..2 {
            var[i] += (t[i] - t0[i]).powi(2);
        }
    }
    [var[0].sqrt().min(1e6), var[1].sqrt().min(1e6)]
}

/// The errors of a fix that its bearings inherit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FixNoise {
    /// Pixel noise, px.
    pub pixel_sigma: f64,
    /// The fix's attitude error, rad per axis.
    pub attitude_sigma: f64,
}

/// Up to `max` bearings to the `inliers` of a fix `pose`, spread around the
/// image (every k-th by angle about the principal point), with the tangent
/// noise that `noise` gives them.
pub fn fix_bearings(
    camera: &PinholeCamera,
    pose: &CameraPose,
    correspondences: (&[nalgebra::Vector2<f64>], &[Vector3<f64>]),
    inliers: &[usize],
    max: usize,
    noise: FixNoise,
) -> Vec<FixBearing> {
    let mut picker = BearingPicker::default();
    picker.pick(camera, pose, correspondences, inliers, max, noise);
    picker.bearings
}

/// [`fix_bearings`] with its vectors kept from one fix to the next.
#[derive(Clone, Debug, Default)]
pub struct BearingPicker {
    /// The inliers by angle about the principal point.
    order: Vec<usize>,
    bearings: Vec<FixBearing>,
}

impl BearingPicker {
    /// A picker for fixes of at most `inliers` inliers, that never grows.
    pub fn with_capacity(inliers: usize) -> Self {
        Self {
            order: Vec::with_capacity(inliers),
            bearings: Vec::with_capacity(inliers),
        }
    }

    /// [`fix_bearings`] into the picker: the bearings, until the next pick.
    pub fn pick(
        &mut self,
        camera: &PinholeCamera,
        pose: &CameraPose,
        (pixels, points): (&[nalgebra::Vector2<f64>], &[Vector3<f64>]),
        inliers: &[usize],
        max: usize,
        noise: FixNoise,
    ) -> &[FixBearing] {
        let FixNoise {
            pixel_sigma,
            attitude_sigma,
        } = noise;
        let (order, out) = (&mut self.order, &mut self.bearings);
        out.clear();
        order.clear();
        order.extend_from_slice(inliers);
        // By angle, ties in inlier order (as a stable sort, with no scratch buffer).
        let angle = |i: usize| (pixels[i].y - camera.cy).atan2(pixels[i].x - camera.cx);
        order.sort_unstable_by(|&a, &b| angle(a).total_cmp(&angle(b)).then(a.cmp(&b)));
        let n = order.len().min(max);
        if n == 0 {
            return out;
        }
        let step = order.len() as f64 / n as f64;
        let f = camera.fx.min(camera.fy);
        // Independent pixel part, and the common attitude part counted n times.
        let sigma = ((pixel_sigma / f).powi(2) + n as f64 * attitude_sigma.powi(2)).sqrt();
        out.extend((0..n).map(|k| {
            let i = order[(k as f64 * step) as usize];
            let c = pixels[i];
            let ray = Vector3::new(
                (c.x - camera.cx) / camera.fx,
                (c.y - camera.cy) / camera.fy,
                1.0,
            );
            let d = pose.rotation.transpose() * ray;
            let (phi, lambda) = azimuth_elevation(&d);
            FixBearing {
                landmark: points[i],
                phi,
                lambda,
                tan_sigma: tangent_sigmas(&d, sigma),
            }
        }));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    #[test]
    fn tangent_sigmas_match_sampled_angular_noise() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for d in [
            Vector3::new(0.3, 0.2, -1.0),
            Vector3::new(-0.5, 0.05, -0.8),
            Vector3::new(0.1, -0.6, -0.7),
        ] {
            let d = d.normalize();
            let sigma = 2e-3;
            let predicted = tangent_sigmas(&d, sigma);
            let tangents = |v: &Vector3<f64>| [v.y / v.x, v.z / v.x.hypot(v.y)];
            let t0 = tangents(&d);
            let n = 20_000;
            let mut var = [0.0; 2];
            for _ in 0..n {
                let w = Vector3::new(
                    rng.sample::<f64, _>(StandardNormal),
                    rng.sample::<f64, _>(StandardNormal),
                    rng.sample::<f64, _>(StandardNormal),
                ) * sigma;
                // A small random rotation moves d by sigma in each perpendicular direction.
                let v = Rotation3::new(w) * d;
                let t = tangents(&v);
                for i in 0..2 {
                    var[i] += (t[i] - t0[i]).powi(2) / n as f64;
                }
            }
            for i in 0..2 {
                let ratio = var[i].sqrt() / predicted[i];
                // 20,000 samples give the standard deviation to 1/√(2n) = 0.5%:
                // 5% is ten of those, with room for the first-order model.
                assert!((ratio - 1.0).abs() < 0.05, "{d:?} axis {i}: ratio {ratio}");
            }
        }
    }

    #[test]
    fn bearings_of_an_exact_fix_point_at_their_landmarks() {
        let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
        let pose = CameraPose::looking_down(Vector3::new(100.0, 50.0, 1000.0), 0.4);
        let points: Vec<Vector3<f64>> = (0..40)
            .map(|i| {
                Vector3::new(
                    100.0 + (i % 7) as f64 * 60.0 - 180.0,
                    50.0 + (i / 7) as f64 * 50.0 - 140.0,
                    20.0,
                )
            })
            .collect();
        let pixels: Vec<_> = points
            .iter()
            .map(|p| camera.project(&pose, p).unwrap())
            .collect();
        let inliers: Vec<usize> = (0..points.len()).collect();
        let noise = FixNoise {
            pixel_sigma: 1.0,
            attitude_sigma: 0.0,
        };
        let b = fix_bearings(&camera, &pose, (&pixels, &points), &inliers, 8, noise);
        assert_eq!(b.len(), 8);
        for bearing in &b {
            let d = bearing.landmark - pose.centre;
            let (phi, lambda) = azimuth_elevation(&d);
            // Noise-free pixels back-projected through the true pose: f64
            // rounding of the round trip, orders below 1e-9 rad.
            assert!((phi - bearing.phi).abs() < 1e-9 && (lambda - bearing.lambda).abs() < 1e-9);
        }
    }
}
