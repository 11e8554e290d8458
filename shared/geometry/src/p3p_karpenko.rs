//! P3P the way the paper's section 2 solves it (Karpenko et al. 2015).
//!
//! Solves, for the depths `t1, t2, t3` along the unit rays `a_i`, the system
//!
//! ```text
//! |a2 t2 - a3 t3|² = rho1²,   |a3 t3 - a1 t1|² = rho2²,   |a1 t1 - a2 t2|² = rho3²
//! ```
//!
//! with `rho_i` the sides of the world triangle. For a given `t1` the second
//! and third equations are quadratics in `t3` and `t2` with closed-form roots;
//! the first is then a residual in `t1` alone, whose zeros are found by
//! bisection (the paper: "a determination of t1 can be done numerically, for
//! example by the bisection method"). The camera centre `b` is the
//! intersection of the three spheres `|r_i - b| = t_i` (two candidates), and
//! `A = [r'1 r'2 r'3] [r1-b r2-b r3-b]⁻¹`; the candidate whose `A` satisfies
//! `a_1 = a_2 × a_3` (a proper rotation) is kept: the handedness check.
//!
//! Bisection needs sign changes, and the closed-form `t2(t1)` has a square-root
//! branch point at the largest admissible `t1`, where the two branches meet. We
//! substitute `t1 = T (1 - u²)`, `u ∈ [-1, 1]`, which turns both branches into
//! one smooth curve (`u < 0` is one branch, `u > 0` the other), so every
//! transversal root shows up as a sign change on a grid in `u`.
//!
//! Input: unit bearings in the camera frame and three distinct, non-collinear
//! world points. Returns every real solution with positive depths (up to 4).

use nalgebra::{Matrix3, Vector3};

use crate::pose::CameraPose;

/// Grid cells over `u ∈ [-1, 1]` searched for sign changes before bisection.
const GRID_CELLS: usize = 96;
/// Bisection steps: enough to shrink an interval of width 2/96 below 1e-17.
const BISECTION_STEPS: usize = 60;
/// Golden-section steps: shrink two cells (0.042) below 1e-12.
const GOLDEN_STEPS: usize = 56;
/// A residual extremum this close to zero (relative to `rho_jk²`) is a double root.
const DOUBLE_ROOT_TOLERANCE: f64 = 1e-12;

/// The three depth functions of one branch, parametrised by `u` (see module doc).
struct DepthCurve {
    /// `T`, the largest admissible depth of the first point.
    t_max: f64,
    c_ij: f64,
    rho_ij: f64,
    c_ik: f64,
    s_ik_sq: f64,
    rho_ik_sq: f64,
    c_jk: f64,
    rho_jk_sq: f64,
}

impl DepthCurve {
    /// Depths `(t_i, t_j, t_k)` at `u` on the branch `sign` of `t_k`.
    #[inline]
    fn depths(&self, u: f64, sign: f64) -> (f64, f64, f64) {
        let t_i = self.t_max * (1.0 - u * u);
        let t_j = self.c_ij * t_i + self.rho_ij * u * (2.0 - u * u).max(0.0).sqrt();
        let disc = (self.rho_ik_sq - t_i * t_i * self.s_ik_sq).max(0.0);
        let t_k = self.c_ik * t_i + sign * disc.sqrt();
        (t_i, t_j, t_k)
    }

    /// The first equation's residual, relative to `rho_jk²`.
    #[inline]
    fn residual(&self, u: f64, sign: f64) -> f64 {
        let (_, t_j, t_k) = self.depths(u, sign);
        (t_j * t_j + t_k * t_k - 2.0 * self.c_jk * t_j * t_k) / self.rho_jk_sq - 1.0
    }
}

/// Solve P3P by the paper's method. Clears `solutions`, pushes every real
/// solution and returns their number (0 for a degenerate triple).
pub fn solve(
    bearings: &[Vector3<f64>; 3],
    points: &[Vector3<f64>; 3],
    solutions: &mut Vec<CameraPose>,
) -> usize {
    solutions.clear();
    let a = bearings;
    let r = points;
    let dist_sq = |p: usize, q: usize| (r[p] - r[q]).norm_squared();
    let cos = |p: usize, q: usize| a[p].dot(&a[q]);

    // The bound on t1 from the equation pairing point 1 with point q is rho_1q / sin(angle 1q).
    let bound = |q: usize| {
        let c = cos(0, q);
        (dist_sq(0, q) / (1.0 - c * c).max(1e-300)).sqrt()
    };
    // The point whose equation bounds t1 more tightly takes the smooth (u) branch.
    let (j, k) = if bound(1) <= bound(2) { (1, 2) } else { (2, 1) };
    let c_ij = cos(0, j);
    let c_ik = cos(0, k);
    let curve = DepthCurve {
        t_max: bound(j),
        c_ij,
        rho_ij: dist_sq(0, j).sqrt(),
        c_ik,
        s_ik_sq: 1.0 - c_ik * c_ik,
        rho_ik_sq: dist_sq(0, k),
        c_jk: cos(j, k),
        rho_jk_sq: dist_sq(j, k),
    };
    if !(curve.t_max.is_finite()
        && curve.rho_jk_sq > 0.0
        && curve.rho_ij > 0.0
        && curve.rho_ik_sq > 0.0)
    {
        return 0;
    }

    let mut roots: [(f64, f64); 8] = [(0.0, 0.0); 8];
    let mut found = 0;
    let mut push = |u: f64, sign: f64| {
        if found < roots.len() {
            roots[found] = (u, sign);
            found += 1;
        }
    };
    let grid = |m: usize| -1.0 + 2.0 * m as f64 / GRID_CELLS as f64;
    for sign in [1.0, -1.0] {
        let mut f = [0.0; GRID_CELLS + 1];
        for (m, value) in f.iter_mut().enumerate() {
            *value = curve.residual(grid(m), sign);
        }
        // Transversal roots: a sign change within a cell.
        for m in 0..GRID_CELLS {
            if (f[m] < 0.0) != (f[m + 1] < 0.0) {
                push(bisect(&curve, sign, grid(m), f[m], grid(m + 1)), sign);
            }
        }
        // Roots the grid cannot see: two roots within one cell, or a double
        // root where the residual only touches zero (the camera near the
        // danger cylinder). Both show as a local extremum of the residual
        // towards zero; find the extremum and look at its value.
        for m in 1..GRID_CELLS {
            let same_side = (f[m - 1] < 0.0) == (f[m] < 0.0) && (f[m] < 0.0) == (f[m + 1] < 0.0);
            if !(same_side && f[m].abs() <= f[m - 1].abs() && f[m].abs() <= f[m + 1].abs()) {
                continue;
            }
            let side = if f[m] < 0.0 { -1.0 } else { 1.0 };
            let (lo, hi) = (grid(m - 1), grid(m + 1));
            let u_min = golden_section_min(|u| side * curve.residual(u, sign), lo, hi);
            let f_min = curve.residual(u_min, sign);
            if (f_min < 0.0) != (f[m] < 0.0) {
                push(bisect(&curve, sign, lo, f[m - 1], u_min), sign);
                push(bisect(&curve, sign, u_min, f_min, hi), sign);
            } else if f_min.abs() < DOUBLE_ROOT_TOLERANCE {
                push(u_min, sign);
            }
        }
    }

    let mut depth_triples: [(f64, f64, f64); 8] = [(0.0, 0.0, 0.0); 8];
    let mut kept = 0;
    for &(u, sign) in &roots[..found] {
        let (t_i, t_j, t_k) = curve.depths(u, sign);
        if t_i > 0.0 && t_j > 0.0 && t_k > 0.0 {
            let mut t = [0.0; 3];
            t[0] = t_i;
            t[j] = t_j;
            t[k] = t_k;
            depth_triples[kept] = (t[0], t[1], t[2]);
            kept += 1;
        }
    }
    for &(t1, t2, t3) in &depth_triples[..kept] {
        let t = polish_depths(a, r, [t1, t2, t3]);
        if let Some(pose) = pose_from_depths(a, r, &t) {
            solutions.push(pose);
        }
    }
    solutions.len()
}

/// Bisection of the residual on `[lo, hi]` where it changes sign.
fn bisect(curve: &DepthCurve, sign: f64, mut lo: f64, f_lo: f64, mut hi: f64) -> f64 {
    let lo_negative = f_lo < 0.0;
    for _ in 0..BISECTION_STEPS {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if (curve.residual(mid, sign) < 0.0) == lo_negative {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Minimum of a unimodal function on `[lo, hi]` by golden-section search.
fn golden_section_min(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
    let ratio = 0.5 * (5f64.sqrt() - 1.0);
    let mut x1 = hi - ratio * (hi - lo);
    let mut x2 = lo + ratio * (hi - lo);
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..GOLDEN_STEPS {
        if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - ratio * (hi - lo);
            f1 = f(x1);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + ratio * (hi - lo);
            f2 = f(x2);
        }
    }
    if f1 <= f2 {
        x1
    } else {
        x2
    }
}

/// Two Newton steps on the full three-equation system, to remove the rounding
/// left by the one-dimensional parametrisation.
fn polish_depths(a: &[Vector3<f64>; 3], r: &[Vector3<f64>; 3], mut t: [f64; 3]) -> [f64; 3] {
    let pairs = [(1, 2), (2, 0), (0, 1)];
    for _ in 0..2 {
        let mut f = Vector3::zeros();
        let mut jac = Matrix3::zeros();
        for (row, &(p, q)) in pairs.iter().enumerate() {
            let diff = a[p] * t[p] - a[q] * t[q];
            f[row] = diff.norm_squared() - (r[p] - r[q]).norm_squared();
            jac[(row, p)] = 2.0 * diff.dot(&a[p]);
            jac[(row, q)] = -2.0 * diff.dot(&a[q]);
        }
        match jac.try_inverse() {
            Some(inv) => {
                let step = inv * f;
                for (ti, si) in t.iter_mut().zip(step.iter()) {
                    *ti -= si;
                }
            }
            None => break,
        }
    }
    t
}

/// The camera centre from three spheres, then `A` from the three points, with
/// the handedness check (paper sec. 2).
fn pose_from_depths(
    a: &[Vector3<f64>; 3],
    r: &[Vector3<f64>; 3],
    t: &[f64; 3],
) -> Option<CameraPose> {
    // Camera-frame points r'_i = a_i t_i.
    let cam = Matrix3::from_columns(&[a[0] * t[0], a[1] * t[1], a[2] * t[2]]);

    // Spheres |r_i - b|² = t_i², written relative to r_1 for accuracy:
    // b' = b - r_1 has |b'|² = t_1² and p_q·b' = (|p_q|² + t_1² - t_q²) / 2, p_q = r_q - r_1.
    let p2 = r[1] - r[0];
    let p3 = r[2] - r[0];
    let h2 = 0.5 * (p2.norm_squared() + t[0] * t[0] - t[1] * t[1]);
    let h3 = 0.5 * (p3.norm_squared() + t[0] * t[0] - t[2] * t[2]);
    let g22 = p2.norm_squared();
    let g23 = p2.dot(&p3);
    let g33 = p3.norm_squared();
    let det = g22 * g33 - g23 * g23;
    let normal = p2.cross(&p3);
    if det <= 1e-24 * g22 * g33 {
        return None; // collinear world points
    }
    let alpha = (h2 * g33 - h3 * g23) / det;
    let beta = (h3 * g22 - h2 * g23) / det;
    let in_plane = p2 * alpha + p3 * beta;
    let height = ((t[0] * t[0] - in_plane.norm_squared()).max(0.0)).sqrt() / normal.norm();

    for side in [1.0, -1.0] {
        let b = r[0] + in_plane + normal * (side * height);
        let world = Matrix3::from_columns(&[r[0] - b, r[1] - b, r[2] - b]);
        let Some(world_inv) = world.try_inverse() else {
            continue;
        };
        let rotation = cam * world_inv;
        // Handedness: the first column must equal the cross product of the other two.
        let c0 = rotation.column(0).into_owned();
        let c12 = rotation.column(1).cross(&rotation.column(2));
        if c0.dot(&c12) > 0.0 {
            let pose = CameraPose::new(rotation, b);
            return pose.is_finite().then_some(pose);
        }
    }
    None
}
