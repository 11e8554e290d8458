//! Lambda Twist P3P (M. Persson and K. Nordberg, "Lambda Twist: An Accurate
//! Fast Robust Perspective Three Point (P3P) Solver", ECCV 2018).
//!
//! With unit bearings `y_i` and unknown depths `λ_i`, the three distance
//! constraints `λ_i² + λ_j² - 2 b_ij λ_i λ_j = a_ij` (`b_ij = y_i·y_j`,
//! `a_ij = |x_i - x_j|²`) are three quadrics `Λᵀ M_ij Λ = a_ij` (paper eq. 3-4).
//! Eliminating the right-hand sides gives two homogeneous conics
//! `D1 = a23 M12 - a12 M23` and `D2 = a23 M13 - a13 M23` (eq. 5); a real root
//! `γ` of the cubic `det(D1 + γ D2) = 0` (eq. 7) makes `D0 = D1 + γ D2`
//! degenerate, and a degenerate conic is a pair of planes through the origin,
//! read off its eigen-decomposition with one known zero eigenvalue (sec. 3.3).
//! Each plane expresses one depth through the other two; with that, one of
//! the homogeneous conics becomes a quadratic in the depth ratio `τ`
//! (eq. 13-15), and one distance constraint fixes the scale. A few
//! Gauss-Newton steps on the original three constraints refine the depths
//! (sec. 3.5), and the pose follows from aligning the world triangle with the
//! camera-frame triangle (sec. 3.6).
//!
//! Two choices here are our own and documented where they are made: the plane
//! is solved for its largest coefficient instead of always for `λ1`, and the
//! ratio quadratic is taken from whichever of `D1`, `D2` is not dominated by
//! `D0`. Both avoid dividing by near-zero numbers in rare configurations.
//!
//! Input: unit bearings in the camera frame and three distinct, non-collinear
//! world points. Returns every real solution with positive depths (up to 4).

use nalgebra::{Matrix3, Vector3};

use crate::pose::CameraPose;

/// Most Gauss-Newton steps on the depths (sec. 3.5).
const REFINE_STEPS: usize = 2;
/// Relative residual of the distance constraints below which the closed-form
/// depths are kept as they are: 1e-10 in squared distance is 5e-11 in depth,
/// far below what any caller can observe. Most solutions stop here unrefined.
const REFINE_TOLERANCE: f64 = 1e-10;

/// Solve P3P by Lambda Twist. Clears `solutions`, pushes every real solution
/// and returns their number (0 for a degenerate triple).
pub fn solve(
    bearings: &[Vector3<f64>; 3],
    points: &[Vector3<f64>; 3],
    solutions: &mut Vec<CameraPose>,
) -> usize {
    solutions.clear();
    let y = bearings;
    let x = points;
    let d12 = x[0] - x[1];
    let d13 = x[0] - x[2];
    let d23 = x[1] - x[2];
    let a12 = d12.norm_squared();
    let a13 = d13.norm_squared();
    let a23 = d23.norm_squared();
    let b12 = y[0].dot(&y[1]);
    let b13 = y[0].dot(&y[2]);
    let b23 = y[1].dot(&y[2]);

    // World triangle frame [d12 d13 n], inverted once for every solution
    // (sec. 3.6). With n = d12 × d13 its determinant is |n|² and its inverse
    // has the rows (d13 × n, n × d12, n) / |n|².
    let normal = d12.cross(&d13);
    let normal_sq = normal.norm_squared();
    if normal_sq.is_nan() || normal_sq <= 1e-20 * a12 * a13 {
        return 0;
    }
    let inv_det = 1.0 / normal_sq;
    let world_frame_inv = Matrix3::from_rows(&[
        (d13.cross(&normal) * inv_det).transpose(),
        (normal.cross(&d12) * inv_det).transpose(),
        (normal * inv_det).transpose(),
    ]);

    // The homogeneous conics D1 = a23 M12 - a12 M23 and D2 = a23 M13 - a13 M23
    // (eq. 5), with M12 = [[1, -b12, 0], [-b12, 1, 0], [0, 0, 0]] and so on.
    let (d1, d2) = homogeneous_conics([a12, a13, a23], [b12, b13, b23]);

    // det(D1 + γ D2) = c3 γ³ + c2 γ² + c1 γ + c0 (eq. 7).
    let [c3, c2, c1, c0] = degeneracy_cubic(&d1, &d2);
    let Some(gamma) = largest_real_cubic_root(c3, c2, c1, c0) else {
        return 0;
    };
    let d0 = d1 + d2 * gamma;

    let Some(planes) = degenerate_conic_planes(&d0) else {
        return 0;
    };

    // Our choice: the ratio quadratic comes from the conic that D0 does not
    // dominate. For |γ| > 1, D0 ≈ γ D2 and the plane nearly satisfies D2 already.
    let ratio_conic = if gamma.abs() > 1.0 { d1 } else { d2 };

    let mut candidates: [Vector3<f64>; 4] = [Vector3::zeros(); 4];
    let mut count = 0;
    for plane_sign in [1.0, -1.0] {
        // Planes of the degenerate conic: (e1 ∓ s e2)·Λ = 0 (sec. 3.3).
        let n = planes.e1 - planes.e2 * (plane_sign * planes.s);
        // Our choice: eliminate the depth with the largest plane coefficient.
        // (Constant indices per case let the compiler keep everything in registers.)
        let abc = ([a12, a13, a23], [b12, b13, b23]);
        match n.iamax() {
            0 => depths_on_plane::<1, 2, 0>(&n, &ratio_conic, abc, &mut candidates, &mut count),
            1 => depths_on_plane::<0, 2, 1>(&n, &ratio_conic, abc, &mut candidates, &mut count),
            _ => depths_on_plane::<0, 1, 2>(&n, &ratio_conic, abc, &mut candidates, &mut count),
        }
    }

    for lambda in &candidates[..count] {
        let lambda = refine_depths(*lambda, [a12, a13, a23], [b12, b13, b23]);
        if !lambda.iter().all(|&l| l > 0.0) {
            continue;
        }
        // Pose from the camera-frame triangle (sec. 3.6): R [d12 d13 n] = [e12 e13 n'].
        let p1 = y[0] * lambda[0];
        let e12 = p1 - y[1] * lambda[1];
        let e13 = p1 - y[2] * lambda[2];
        let rotation = Matrix3::from_columns(&[e12, e13, e12.cross(&e13)]) * world_frame_inv;
        let centre = x[0] - rotation.transpose() * p1;
        // Positive (hence finite) depths and finite input give a finite pose.
        solutions.push(CameraPose::new(rotation, centre));
    }
    solutions.len()
}

/// Pushes the positive depth vectors on the plane `n·Λ = 0` that lie on the
/// ratio conic `d`, scaled by the best-conditioned distance constraint
/// (sec. 3.4). `K` is the eliminated depth, `I` and `J` the other two.
#[inline(always)]
fn depths_on_plane<const I: usize, const J: usize, const K: usize>(
    n: &Vector3<f64>,
    d: &Matrix3<f64>,
    (a, b): ([f64; 3], [f64; 3]),
    candidates: &mut [Vector3<f64>; 4],
    count: &mut usize,
) {
    let [a12, a13, a23] = a;
    let [b12, b13, b23] = b;
    // Λ = λ_J (τ u + w) with u = e_I + cu e_K, w = e_J + cw e_K: λ_I = τ λ_J
    // and λ_K from the plane. u and w have two non-zeros each, so the
    // conic's quadratic forms are written out.
    let inv_nk = -1.0 / n[K];
    let cu = n[I] * inv_nk;
    let cw = n[J] * inv_nk;
    let qa = d[(I, I)] + 2.0 * cu * d[(I, K)] + cu * cu * d[(K, K)];
    let qb = 2.0 * (d[(I, J)] + cu * d[(K, J)] + cw * d[(I, K)] + cu * cw * d[(K, K)]);
    let qc = d[(J, J)] + 2.0 * cw * d[(J, K)] + cw * cw * d[(K, K)];
    for tau in real_quadratic_roots(qa, qb, qc).into_iter().flatten() {
        let mut v = Vector3::zeros();
        v[I] = tau;
        v[J] = 1.0;
        v[K] = cu * tau + cw;
        // Depths share one sign (flip the whole vector if negative), else no solution.
        if v[I] < 0.0 && v[K] < 0.0 {
            v = -v;
        }
        if !(v[0] > 0.0 && v[1] > 0.0 && v[2] > 0.0) {
            continue;
        }
        // Scale from the best-conditioned distance constraint: λ_J² vᵀ M v = a.
        let q12 = v[0] * v[0] + v[1] * v[1] - 2.0 * b12 * v[0] * v[1];
        let q13 = v[0] * v[0] + v[2] * v[2] - 2.0 * b13 * v[0] * v[2];
        let q23 = v[1] * v[1] + v[2] * v[2] - 2.0 * b23 * v[1] * v[2];
        let (mut q, mut a) = (q12, a12);
        if q13 * a > q * a13 {
            (q, a) = (q13, a13);
        }
        if q23 * a > q * a23 {
            (q, a) = (q23, a23);
        }
        if q.is_nan() || q <= 0.0 {
            continue;
        }
        if *count < candidates.len() {
            candidates[*count] = v * (a / q).sqrt();
            *count += 1;
        }
    }
}

/// Gauss-Newton on `λ_i² + λ_j² - 2 b_ij λ_i λ_j = a_ij` (sec. 3.5).
#[inline(always)]
fn refine_depths(mut l: Vector3<f64>, a: [f64; 3], b: [f64; 3]) -> Vector3<f64> {
    let [a12, a13, a23] = a;
    let [b12, b13, b23] = b;
    for _ in 0..REFINE_STEPS {
        let r = Vector3::new(
            l[0] * l[0] + l[1] * l[1] - 2.0 * b12 * l[0] * l[1] - a12,
            l[0] * l[0] + l[2] * l[2] - 2.0 * b13 * l[0] * l[2] - a13,
            l[1] * l[1] + l[2] * l[2] - 2.0 * b23 * l[1] * l[2] - a23,
        );
        if r.amax() <= REFINE_TOLERANCE * a12.max(a13).max(a23) {
            break;
        }
        let jac = Matrix3::new(
            2.0 * (l[0] - b12 * l[1]),
            2.0 * (l[1] - b12 * l[0]),
            0.0,
            2.0 * (l[0] - b13 * l[2]),
            0.0,
            2.0 * (l[2] - b13 * l[0]),
            0.0,
            2.0 * (l[1] - b23 * l[2]),
            2.0 * (l[2] - b23 * l[1]),
        );
        match solve3(&jac, &r) {
            Some(step) => l -= step,
            None => break,
        }
    }
    l
}

/// `M x = r` by Cramer's rule; `None` when `M` is singular.
#[inline]
fn solve3(m: &Matrix3<f64>, r: &Vector3<f64>) -> Option<Vector3<f64>> {
    let c0 = m.column(0).into_owned();
    let c1 = m.column(1).into_owned();
    let c2 = m.column(2).into_owned();
    let c12 = c1.cross(&c2);
    let det = c0.dot(&c12);
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let inv = 1.0 / det;
    Some(Vector3::new(
        r.dot(&c12) * inv,
        c0.dot(&r.cross(&c2)) * inv,
        c0.dot(&c1.cross(r)) * inv,
    ))
}

/// `D1 = a23 M12 - a12 M23` and `D2 = a23 M13 - a13 M23` (eq. 5).
#[inline(always)]
fn homogeneous_conics(
    [a12, a13, a23]: [f64; 3],
    [b12, b13, b23]: [f64; 3],
) -> (Matrix3<f64>, Matrix3<f64>) {
    #[rustfmt::skip]
    let d1 = Matrix3::new(
        a23, -a23 * b12, 0.0,
        -a23 * b12, a23 - a12, a12 * b23,
        0.0, a12 * b23, -a12,
    );
    #[rustfmt::skip]
    let d2 = Matrix3::new(
        a23, 0.0, -a23 * b13,
        0.0, -a13, a13 * b23,
        -a23 * b13, a13 * b23, a23 - a13,
    );
    (d1, d2)
}

/// Coefficients `[c3, c2, c1, c0]` of `det(D1 + γ D2)`, written out for the
/// zero pattern of eq. 5 (`D1[0][2] = 0`, `D2[0][1] = 0`). For a symmetric
/// `[[p, q, r], [q, s, t], [r, t, u]]` the determinant is
/// `p s u + 2 q r t - p t² - s r² - u q²`; each entry is linear in γ.
#[inline(always)]
fn degeneracy_cubic(d1: &Matrix3<f64>, d2: &Matrix3<f64>) -> [f64; 4] {
    let (p1, q1, s1, t1, u1) = (d1[(0, 0)], d1[(0, 1)], d1[(1, 1)], d1[(1, 2)], d1[(2, 2)]);
    let (p2, r2, s2, t2, u2) = (d2[(0, 0)], d2[(0, 2)], d2[(1, 1)], d2[(1, 2)], d2[(2, 2)]);
    let c0 = p1 * s1 * u1 - p1 * t1 * t1 - u1 * q1 * q1;
    let c1 = p2 * s1 * u1 + p1 * s2 * u1 + p1 * s1 * u2 + 2.0 * q1 * r2 * t1
        - p2 * t1 * t1
        - 2.0 * p1 * t1 * t2
        - u2 * q1 * q1;
    let c2 = p1 * s2 * u2 + p2 * s1 * u2 + p2 * s2 * u1 + 2.0 * q1 * r2 * t2
        - p1 * t2 * t2
        - 2.0 * p2 * t1 * t2
        - s1 * r2 * r2;
    let c3 = p2 * s2 * u2 - p2 * t2 * t2 - s2 * r2 * r2;
    [c3, c2, c1, c0]
}

/// Adjugate (transposed cofactor matrix) of a 3x3 matrix.
#[cfg(test)]
fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c = |r0: usize, r1: usize, c0: usize, c1: usize| {
        m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
    };
    Matrix3::new(
        c(1, 2, 1, 2),
        -c(0, 2, 1, 2),
        c(0, 1, 1, 2),
        -c(1, 2, 0, 2),
        c(0, 2, 0, 2),
        -c(0, 1, 0, 2),
        c(1, 2, 0, 1),
        -c(0, 2, 0, 1),
        c(0, 1, 0, 1),
    )
}

/// `tr(A B)` without forming the product.
#[cfg(test)]
fn trace_of_product(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    a.component_mul(&b.transpose()).sum()
}

/// The largest real root of `c3 x³ + c2 x² + c1 x + c0`, polished by Newton.
#[inline(always)]
fn largest_real_cubic_root(c3: f64, c2: f64, c1: f64, c0: f64) -> Option<f64> {
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let root = if c3.abs() <= 1e-14 * scale {
        // Degenerate to a quadratic.
        real_quadratic_roots(c2, c1, c0)
            .into_iter()
            .flatten()
            .fold(None, |best: Option<f64>, r| {
                Some(best.map_or(r, |b| b.max(r)))
            })?
    } else {
        // Depressed cubic x = z - p/3 of z³ + p z² + q z + r.
        let inv_c3 = 1.0 / c3;
        let (p, q, r) = (c2 * inv_c3, c1 * inv_c3, c0 * inv_c3);
        let a = q - p * p * (1.0 / 3.0);
        let b = p * p * p * (2.0 / 27.0) - p * q * (1.0 / 3.0) + r;
        let disc = b * b * 0.25 + a * a * a * (1.0 / 27.0);
        let z = if disc > 0.0 {
            // One real root (Cardano).
            let sq = disc.sqrt();
            (-b / 2.0 + sq).cbrt() + (-b / 2.0 - sq).cbrt()
        } else {
            // Three real roots (trigonometric form); k = 0 is the largest.
            let m = 2.0 * (-a * (1.0 / 3.0)).max(0.0).sqrt();
            let arg = if m > 0.0 {
                (3.0 * b / (a * m)).clamp(-1.0, 1.0)
            } else {
                0.0
            };
            m * (arg.acos() / 3.0).cos()
        };
        z - p * (1.0 / 3.0)
    };
    // One Newton step on the original polynomial polishes the closed form.
    let mut x = root;
    for _ in 0..1 {
        let f = ((c3 * x + c2) * x + c1) * x + c0;
        let df = (3.0 * c3 * x + 2.0 * c2) * x + c1;
        if df == 0.0 {
            break;
        }
        let step = f / df;
        if !step.is_finite() {
            break;
        }
        x -= step;
    }
    x.is_finite().then_some(x)
}

/// Real roots of `a x² + b x + c`, numerically stable form.
#[inline(always)]
fn real_quadratic_roots(a: f64, b: f64, c: f64) -> [Option<f64>; 2] {
    if a == 0.0 {
        return if b != 0.0 {
            [Some(-c / b), None]
        } else {
            [None, None]
        };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return [None, None];
    }
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    if q == 0.0 {
        return [Some(0.0), None];
    }
    // One division for both roots: q / a = q² / (a q) and c / q = a c / (a q).
    let inv = 1.0 / (a * q);
    [Some(q * q * inv), Some(a * c * inv)]
}

/// The two planes of a degenerate conic `D0` (sec. 3.3): `(e1 ∓ s e2)·Λ = 0`.
struct ConicPlanes {
    e1: Vector3<f64>,
    e2: Vector3<f64>,
    s: f64,
}

/// Splits a symmetric rank-2 matrix into its two planes. With eigenpairs
/// `(σ1, ê1)`, `(σ2, ê2)`, `|σ1| >= |σ2|`, and the known zero eigenvalue,
/// `Λᵀ D0 Λ = σ1 (ê1·Λ)² + σ2 (ê2·Λ)²`, so the planes are
/// `(ê1 ∓ sqrt(-σ2/σ1) ê2)·Λ = 0`. The eigenvectors are left unnormalised:
/// `e1` is a cross product of rows of `D0 - σ1 I`, `null` one of rows of
/// `D0`, `e2 = null × e1` has length `|null| |e1|`, and only the planes'
/// directions matter, so `ê1 - s ê2 ∝ e1 - (s / |null|) e2`: one square
/// root and one division instead of three of each on the critical path.
#[inline(always)]
fn degenerate_conic_planes(m: &Matrix3<f64>) -> Option<ConicPlanes> {
    let (null, null_sq) = best_cross_of_rows(m)?;
    let trace = m.trace();
    let minors = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(0, 1)] + m[(0, 0)] * m[(2, 2)]
        - m[(0, 2)] * m[(0, 2)]
        + m[(1, 1)] * m[(2, 2)]
        - m[(1, 2)] * m[(1, 2)];
    // λ² - trace λ + minors = 0, σ1 the root of larger magnitude, σ2 = minors / σ1.
    let disc = (0.25 * trace * trace - minors).max(0.0).sqrt();
    let sigma1 = 0.5 * trace + if trace >= 0.0 { disc } else { -disc };
    if sigma1 == 0.0 {
        return None;
    }
    let (e1, _) = best_cross_of_rows(&(m - Matrix3::identity() * sigma1))?;
    let e2 = null.cross(&e1);
    // -σ2/σ1 = -minors/σ1², and the scale of e2 folded in: s / |null|.
    let ratio = -minors / (sigma1 * sigma1 * null_sq);
    if ratio.is_nan() || ratio < 0.0 {
        return None;
    }
    Some(ConicPlanes {
        e1,
        e2,
        s: ratio.sqrt(),
    })
}

/// The null vector of a rank-2 matrix, unnormalised: the longest cross
/// product of two rows, with its squared length.
#[inline(always)]
fn best_cross_of_rows(m: &Matrix3<f64>) -> Option<(Vector3<f64>, f64)> {
    let r0 = m.row(0).transpose();
    let r1 = m.row(1).transpose();
    let r2 = m.row(2).transpose();
    let mut best = r0.cross(&r1);
    let mut best_sq = best.norm_squared();
    for c in [r0.cross(&r2), r1.cross(&r2)] {
        let sq = c.norm_squared();
        if sq > best_sq {
            (best, best_sq) = (c, sq);
        }
    }
    (best_sq > 0.0 && best_sq.is_finite()).then_some((best, best_sq))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_roots() {
        // (x-1)(x-2)(x-3) = x³ - 6x² + 11x - 6. Simple roots of O(1)
        // coefficients: f64 rounding, a few ulps of 3 (4e-16 each), well below 1e-12.
        let r = largest_real_cubic_root(1.0, -6.0, 11.0, -6.0).unwrap();
        assert!((r - 3.0).abs() < 1e-12);
        // x³ + x + 1: one real root near -0.6823.
        let r = largest_real_cubic_root(1.0, 0.0, 1.0, 1.0).unwrap();
        assert!((r + 0.682_327_803_828_019_3).abs() < 1e-12);
    }

    #[test]
    fn degeneracy_cubic_matches_the_general_expansion() {
        // det(A + γB) = det A + γ tr(adj(A) B) + γ² tr(A adj(B)) + γ³ det B.
        let (d1, d2) = homogeneous_conics([2.0, 3.5, 1.7], [0.3, -0.2, 0.6]);
        let [c3, c2, c1, c0] = degeneracy_cubic(&d1, &d2);
        // The same coefficients two ways from O(1) entries: f64 rounding only;
        // the cubic's value at |γ| up to 3 grows by 27x, hence 1e-10 there.
        assert!((c0 - d1.determinant()).abs() < 1e-12);
        assert!((c1 - trace_of_product(&adjugate(&d1), &d2)).abs() < 1e-12);
        assert!((c2 - trace_of_product(&d1, &adjugate(&d2))).abs() < 1e-12);
        assert!((c3 - d2.determinant()).abs() < 1e-12);
        for g in [-2.0, 0.5, 3.0] {
            let direct = (d1 + d2 * g).determinant();
            assert!((((c3 * g + c2) * g + c1) * g + c0 - direct).abs() < 1e-10);
        }
    }

    #[test]
    fn adjugate_times_matrix_is_determinant() {
        let m = Matrix3::new(2.0, 1.0, 0.5, 1.0, 3.0, -1.0, 0.5, -1.0, 4.0);
        let p = adjugate(&m) * m;
        // Exact in real arithmetic; f64 rounding of O(10) products.
        assert!((p - Matrix3::identity() * m.determinant()).norm() < 1e-12);
    }
}
