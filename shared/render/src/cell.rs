//! A ray against the bilinear patch of one height-model cell, solved exactly.
//!
//! Inside the cell with posts `a` (at the cell's origin), `b` (next along u),
//! `c` (next along v) and `d` (diagonal), the surface is
//! `h = a + (b - a) f_u + (c - a) f_v + (a - b - c + d) f_u f_v`. Along a ray
//! whose point is at `(f_u, f_v)` in the cell and `gap` above the surface,
//! moving `(d_u, d_v, d_z)` per unit of the ray parameter `s`, the gap is the
//! quadratic `gap + q_b s + q_a s²` with `q_a = -(a - b - c + d) d_u d_v` and
//! `q_b = d_z - (b - a + (a - b - c + d) f_v) d_u - (c - a + (a - b - c + d) f_u) d_v`;
//! its first root before the ray leaves the cell is the hit.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// The floating-point operations the crossing needs: `f32` for the packet
/// lanes, `f64` for the scalar march.
pub trait Real:
    Copy
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// 0.
    const ZERO: Self;
    /// 0.5.
    const HALF: Self;
    /// 4.
    const FOUR: Self;
    /// No root.
    const INFINITY: Self;
    /// Square root.
    fn sqrt(self) -> Self;
    /// `self`'s magnitude with `sign`'s sign.
    fn copysign(self, sign: Self) -> Self;
    /// The larger (the other one when either is NaN).
    fn max(self, other: Self) -> Self;
    /// The smaller (the other one when either is NaN).
    fn min(self, other: Self) -> Self;
}

macro_rules! real {
    ($t:ty) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const HALF: Self = 0.5;
            const FOUR: Self = 4.0;
            const INFINITY: Self = <$t>::INFINITY;
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn copysign(self, sign: Self) -> Self {
                <$t>::copysign(self, sign)
            }
            #[inline(always)]
            fn max(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn min(self, other: Self) -> Self {
                <$t>::min(self, other)
            }
        }
    };
}
real!(f32);
real!(f64);

/// A ray's point in a cell: the posts, where in the cell, how high.
#[derive(Clone, Copy, Debug)]
pub struct CellPoint<T> {
    /// Posts `[a, b, c, d]`: origin, next along u, next along v, diagonal.
    pub posts: [T; 4],
    /// Position in the cell along u, in [0, 1].
    pub fu: T,
    /// Position in the cell along v, in [0, 1].
    pub fv: T,
    /// Height of the ray's point, m.
    pub z: T,
}

/// The gap of the ray's point above the surface, and the ray parameter from
/// the point to its first crossing of the surface within `exit` (where the
/// ray leaves the cell), or `T::INFINITY` when it does not cross there.
/// `dir` is the ray's `(d_u, d_v, d_z)`. Branch-free, so that lanes vectorise.
#[inline(always)]
pub fn crossing<T: Real>(p: &CellPoint<T>, dir: [T; 3], exit: T) -> (T, T) {
    let [a, b, c, d] = p.posts;
    let [du, dv, dz] = dir;
    let (bb, cc, dd) = (b - a, c - a, a - b - c + d);
    let gap = p.z - (a + bb * p.fu + (cc + dd * p.fu) * p.fv);
    let qa = -(dd * du * dv);
    let qb = dz - (bb + dd * p.fv) * du - (cc + dd * p.fu) * dv;
    let disc = qb * qb - T::FOUR * qa * gap;
    // The cancellation-free pair of roots: q / qa and gap / q.
    let q = -(T::HALF * (qb + disc.max(T::ZERO).sqrt().copysign(qb)));
    let real = disc >= T::ZERO;
    let in_cell = |r: T| {
        if real && r >= T::ZERO && r <= exit {
            r
        } else {
            T::INFINITY
        }
    };
    (gap, in_cell(gap / q).min(in_cell(q / qa)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The root lies on the surface, and nothing earlier along the ray does.
    #[test]
    fn the_crossing_is_the_first_point_on_the_surface() {
        let posts = [10.0, 13.0, 8.0, 20.0];
        let surface = |fu: f64, fv: f64| {
            let [a, b, c, d] = posts;
            a + (b - a) * fu + (c - a) * fv + (a - b - c + d) * fu * fv
        };
        for (fu, fv, z, dir) in [
            (0.1, 0.2, 14.0, [0.3, 0.4, -5.0]),
            (0.9, 0.1, 16.0, [-0.5, 0.6, -6.0]),
            (0.5, 0.5, 13.5, [0.2, -0.3, -1.0]),
        ] {
            let p = CellPoint { posts, fu, fv, z };
            let exit = f64::min(
                if dir[0] > 0.0 {
                    (1.0 - fu) / dir[0]
                } else {
                    -fu / dir[0]
                },
                if dir[1] > 0.0 {
                    (1.0 - fv) / dir[1]
                } else {
                    -fv / dir[1]
                },
            );
            let (gap, s) = crossing(&p, dir, exit);
            // The same bilinear sum in another order: f64 rounding of 20 m heights.
            assert!((gap - (z - surface(fu, fv))).abs() < 1e-12);
            assert!(s.is_finite() && s <= exit, "a root inside the cell: {s}");
            let at = |s: f64| z + s * dir[2] - surface(fu + s * dir[0], fv + s * dir[1]);
            // A closed-form quadratic root: f64 rounding, amplified where the
            // ray meets the patch at a shallow angle, stays far below 1e-9 m.
            assert!(at(s).abs() < 1e-9, "on the surface: {}", at(s));
            for k in 0..100 {
                assert!(at(s * k as f64 / 100.0) > 0.0, "above before the root");
            }
        }
        // A ray leaving the cell before it comes down: no root.
        let p = CellPoint {
            posts,
            fu: 0.9,
            fv: 0.5,
            z: 40.0,
        };
        assert_eq!(crossing(&p, [1.0, 0.0, -1.0], 0.1).1, f64::INFINITY);
    }
}
