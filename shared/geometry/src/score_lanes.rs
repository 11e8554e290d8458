//! Inlier scoring of a pose in vector lanes.
//!
//! RANSAC spends most of its time verifying models: projecting every world
//! point and comparing with its pixel. Here the correspondences are stored
//! as separate arrays (x, y, z, u, v), centred on their centroid `μ`, and a
//! pose becomes the 3x4 projection `P = K [A | A (μ - b)]` (the paper's
//! `c = (K A (r - b))_xy / (.)_z`, sec. 2, with `r = r̃ + μ`). A chunk of
//! [`CHUNK`] points is then scored by straight-line arithmetic with no branch
//! (the behind-the-camera case is a select), which the compiler turns into
//! SIMD over f64 or f32 lanes. Centring keeps f32 exact enough: coordinates
//! of a few km lose about 0.1 mm in f32, far below a pixel at any range the
//! camera sees.
//!
//! The score is MSAC's `Σ min(e², d²)` with the inlier count; after each
//! chunk the caller's sequential test (SPRT) and the cost bound may stop it.

use std::ops::{Add, Div, Mul, Sub};

use nalgebra::{Vector2, Vector3};

use crate::camera::PinholeCamera;
use crate::pose::CameraPose;
use crate::ransac::Score;

/// Points verified between two looks at the sequential test and the cost bound.
pub const CHUNK: usize = 16;

/// How the absolute-pose estimator verifies a model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scoring {
    /// One point at a time through [`PinholeCamera::project`] (the reference).
    Scalar,
    /// Chunks of [`CHUNK`] points in f64 lanes.
    F64Lanes,
    /// Chunks of [`CHUNK`] points in f32 lanes (twice as many per register).
    F32Lanes,
}

/// The arithmetic a lane needs.
pub trait Lane:
    Copy
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
{
    /// Zero.
    const ZERO: Self;
    /// One.
    const ONE: Self;
    /// Positive infinity.
    const INFINITY: Self;
    /// Conversion from f64 (rounding for f32).
    fn from_f64(v: f64) -> Self;
    /// Conversion to f64.
    fn to_f64(self) -> f64;
}

impl Lane for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const INFINITY: Self = f64::INFINITY;
    fn from_f64(v: f64) -> Self {
        v
    }
    fn to_f64(self) -> f64 {
        self
    }
}

impl Lane for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const INFINITY: Self = f32::INFINITY;
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn to_f64(self) -> f64 {
        self as f64
    }
}

/// Correspondences as separate coordinate arrays, world points centred.
#[derive(Clone, Debug, Default)]
pub struct LaneData<T> {
    x: Vec<T>,
    y: Vec<T>,
    z: Vec<T>,
    u: Vec<T>,
    v: Vec<T>,
}

impl<T: Lane> LaneData<T> {
    /// The correspondences `order[k]`, in that order, points minus `origin`.
    pub fn new(
        pixels: &[Vector2<f64>],
        points: &[Vector3<f64>],
        order: &[usize],
        origin: &Vector3<f64>,
    ) -> Self {
        let mut lanes = Self {
            x: Vec::new(),
            y: Vec::new(),
            z: Vec::new(),
            u: Vec::new(),
            v: Vec::new(),
        };
        lanes.fill(pixels, points, order, origin);
        lanes
    }

    /// [`LaneData::new`] into these lanes, reusing their capacity.
    pub fn fill(
        &mut self,
        pixels: &[Vector2<f64>],
        points: &[Vector3<f64>],
        order: &[usize],
        origin: &Vector3<f64>,
    ) {
        let pick = |lane: &mut Vec<T>, f: &dyn Fn(usize) -> f64| {
            lane.clear();
            lane.extend(order.iter().map(|&i| T::from_f64(f(i))));
        };
        pick(&mut self.x, &|i| points[i].x - origin.x);
        pick(&mut self.y, &|i| points[i].y - origin.y);
        pick(&mut self.z, &|i| points[i].z - origin.z);
        pick(&mut self.u, &|i| pixels[i].x);
        pick(&mut self.v, &|i| pixels[i].y);
    }

    /// Lanes holding `n` correspondences without growing.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            u: Vec::with_capacity(n),
            v: Vec::with_capacity(n),
        }
    }

    /// No correspondences (the capacity is kept).
    pub fn clear(&mut self) {
        for lane in [
            &mut self.x,
            &mut self.y,
            &mut self.z,
            &mut self.u,
            &mut self.v,
        ] {
            lane.clear();
        }
    }

    /// Number of correspondences.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// `P = K [A | A (μ - b)]`: the projection of centred points `r - μ`.
pub fn projection(
    camera: &PinholeCamera,
    pose: &CameraPose,
    origin: &Vector3<f64>,
) -> [[f64; 4]; 3] {
    let a = pose.rotation;
    let t = a * (origin - pose.centre);
    let k = camera.k();
    let mut p = [[0.0; 4]; 3];
    for (i, row) in p.iter_mut().enumerate() {
        for (j, entry) in row.iter_mut().take(3).enumerate() {
            *entry = (0..3).map(|m| k[(i, m)] * a[(m, j)]).sum();
        }
        row[3] = (0..3).map(|m| k[(i, m)] * t[m]).sum();
    }
    p
}

/// Squared reprojection errors of `N` points, infinite behind the camera.
#[inline(always)]
fn errors<T: Lane, const N: usize>(
    p: &[[T; 4]; 3],
    x: &[T; N],
    y: &[T; N],
    z: &[T; N],
    u: &[T; N],
    v: &[T; N],
    out: &mut [T; N],
) {
    for l in 0..N {
        let a = p[0][0] * x[l] + p[0][1] * y[l] + p[0][2] * z[l] + p[0][3];
        let b = p[1][0] * x[l] + p[1][1] * y[l] + p[1][2] * z[l] + p[1][3];
        let c = p[2][0] * x[l] + p[2][1] * y[l] + p[2][2] * z[l] + p[2][3];
        let inv = T::ONE / c;
        let du = a * inv - u[l];
        let dv = b * inv - v[l];
        let e = du * du + dv * dv;
        out[l] = if c > T::ZERO { e } else { T::INFINITY };
    }
}

/// Inliers (`e² < d²`) and `Σ min(e², d²)` of a chunk of errors.
#[inline(always)]
fn tally<T: Lane>(e: &[T], threshold_sq: T) -> (usize, T) {
    let mut inliers = 0usize;
    let mut cost = T::ZERO;
    for &e in e {
        let inside = e < threshold_sq;
        inliers += usize::from(inside);
        cost = cost + if inside { e } else { threshold_sq };
    }
    (inliers, cost)
}

/// The MSAC score of the projection `p` over `data`, chunk by chunk from
/// chunk `start_chunk` on, wrapping round: after each chunk
/// `keep(consistent, tested)` may reject the model (`None`), and the scoring
/// stops with a worse-than-bound score once the cost passes `bound_cost`.
pub fn score<T: Lane>(
    data: &LaneData<T>,
    p: &[[f64; 4]; 3],
    threshold_sq: f64,
    bound_cost: f64,
    start_chunk: usize,
    keep: &mut dyn FnMut(usize, usize) -> bool,
) -> Option<Score> {
    let p: [[T; 4]; 3] = p.map(|row| row.map(T::from_f64));
    let thr = T::from_f64(threshold_sq);
    let n = data.len();
    let chunks = n.div_ceil(CHUNK);
    let start_chunk = if chunks == 0 { 0 } else { start_chunk % chunks };
    let mut inliers = 0usize;
    let mut cost = 0.0f64;
    let mut e = [T::ZERO; CHUNK];
    for c in (start_chunk..chunks).chain(0..start_chunk) {
        let start = c * CHUNK;
        let len = CHUNK.min(n - start);
        let range = start..start + len;
        let (c_in, c_cost) = if len == CHUNK {
            let arr = |s: &[T]| -> [T; CHUNK] { s.try_into().expect("a full chunk") };
            errors(
                &p,
                &arr(&data.x[range.clone()]),
                &arr(&data.y[range.clone()]),
                &arr(&data.z[range.clone()]),
                &arr(&data.u[range.clone()]),
                &arr(&data.v[range]),
                &mut e,
            );
            tally(&e, thr)
        } else {
            // The tail: the same arithmetic, one point at a time.
            for (k, i) in range.enumerate() {
                let mut one = [T::ZERO; 1];
                errors(
                    &p,
                    &[data.x[i]],
                    &[data.y[i]],
                    &[data.z[i]],
                    &[data.u[i]],
                    &[data.v[i]],
                    &mut one,
                );
                e[k] = one[0];
            }
            tally(&e[..len], thr)
        };
        inliers += c_in;
        cost += c_cost.to_f64();
        if !keep(c_in, len) {
            return None;
        }
        if cost > bound_cost {
            break;
        }
    }
    Some(Score { inliers, cost })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// Points over a 4 km area 1 km below a slightly tilted camera, pixels
    /// exact for a quarter of them and off by 2-40 px for the rest.
    fn data() -> (
        PinholeCamera,
        CameraPose,
        Vec<Vector2<f64>>,
        Vec<Vector3<f64>>,
    ) {
        let camera = PinholeCamera::new(554.0, 554.0, 320.0, 240.0);
        let centre = Vector3::new(1200.0, -800.0, 1000.0);
        let nadir = CameraPose::looking_down(centre, 0.4);
        let tilt = Rotation3::new(Vector3::new(0.05, -0.03, 0.0)).into_inner();
        let pose = CameraPose::new(tilt * nadir.rotation, centre);
        let (mut pixels, mut points) = (Vec::new(), Vec::new());
        for i in 0..203 {
            let f = i as f64;
            let c = Vector2::new((f * 37.0) % 640.0, (f * 53.0) % 480.0);
            let dir = pose.rotation.transpose() * camera.back_project(&c);
            let depth = 900.0 + (f * 7.0) % 300.0;
            let p = centre + dir.normalize() * depth;
            let off = if i % 4 == 0 {
                0.0
            } else {
                2.0 + (f * 3.1) % 38.0
            };
            pixels.push(c + Vector2::new(off, -0.5 * off));
            points.push(p);
        }
        // One point behind the camera.
        points.push(centre + Vector3::new(0.0, 0.0, 50.0));
        pixels.push(Vector2::new(320.0, 240.0));
        (camera, pose, pixels, points)
    }

    fn scalar_score(
        camera: &PinholeCamera,
        pose: &CameraPose,
        pixels: &[Vector2<f64>],
        points: &[Vector3<f64>],
        thr: f64,
    ) -> Score {
        let (mut inliers, mut cost) = (0, 0.0);
        for (c, r) in pixels.iter().zip(points) {
            let e = camera
                .project(pose, r)
                .map_or(f64::INFINITY, |p| (c - p).norm_squared());
            if e < thr {
                inliers += 1;
                cost += e;
            } else {
                cost += thr;
            }
        }
        Score { inliers, cost }
    }

    #[test]
    fn lanes_agree_with_the_scalar_projection() {
        let (camera, pose, pixels, points) = data();
        let order: Vec<usize> = (0..pixels.len()).collect();
        let origin = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
        let p = projection(&camera, &pose, &origin);
        for thr in [4.0, 9.0, 100.0] {
            let want = scalar_score(&camera, &pose, &pixels, &points, thr);
            let d64 = LaneData::<f64>::new(&pixels, &points, &order, &origin);
            let d32 = LaneData::<f32>::new(&pixels, &points, &order, &origin);
            let s64 = score(&d64, &p, thr, f64::INFINITY, 5, &mut |_, _| true).unwrap();
            let s32 = score(&d32, &p, thr, f64::INFINITY, 0, &mut |_, _| true).unwrap();
            assert_eq!(s64.inliers, want.inliers, "f64 at d² = {thr}");
            assert_eq!(s32.inliers, want.inliers, "f32 at d² = {thr}");
            assert!((s64.cost - want.cost).abs() < 1e-9 * want.cost);
            // f32: each error to about 1e-3 px² at these magnitudes.
            assert!((s32.cost - want.cost).abs() < 1e-3 * pixels.len() as f64);
        }
    }

    #[test]
    fn the_test_sees_every_chunk_and_can_stop_the_scoring() {
        let (camera, pose, pixels, points) = data();
        let order: Vec<usize> = (0..pixels.len()).collect();
        let origin = Vector3::zeros();
        let p = projection(&camera, &pose, &origin);
        let d = LaneData::<f32>::new(&pixels, &points, &order, &origin);
        let (mut tested, mut chunks) = (0, 0);
        score(&d, &p, 9.0, f64::INFINITY, 3, &mut |_, t| {
            tested += t;
            chunks += 1;
            true
        })
        .unwrap();
        assert_eq!(tested, pixels.len());
        assert_eq!(chunks, pixels.len().div_ceil(CHUNK));
        let mut calls = 0;
        let rejected = score(&d, &p, 9.0, f64::INFINITY, 3, &mut |_, _| {
            calls += 1;
            calls < 3
        });
        assert!(rejected.is_none());
        assert_eq!(calls, 3);
    }
}
