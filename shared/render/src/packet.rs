//! Eight neighbouring rays of an image row marched together, in `f32` lanes
//! written branch-free so that the compiler turns each line into one vector
//! instruction.
//!
//! The packet starts where its rays descend through the top of the band of
//! heights the terrain under the packet's tile can have (see
//! [`Band`]), and each iteration does, per ray:
//! 1. the bilinear height of the cell under the ray's point, and the gap;
//! 2. the first root of `z(s) - h(u(s), v(s)) = 0` inside that cell: along a
//!    ray the bilinear patch is a quadratic in the ray parameter, so the hit
//!    is solved for exactly, with no tolerance ([`crate::cell`]);
//! 3. without a root in the cell, an advance by the larger of the distance to
//!    the cell's exit and the sphere-tracing step `gap / rate`, where `rate`
//!    bounds how fast the gap can close over the band's region (descent plus
//!    the slope bounds times the horizontal speed). Neither can pass the
//!    first hit, so occlusion is exact.
//!
//! A ray that is not done after [`MAX_ITERATIONS`] is handed back to the
//! general scalar march.

/// Rays in a packet.
pub const LANES: usize = 8;

/// Iterations before a ray is left to the scalar march (grazing rays).
pub const MAX_ITERATIONS: usize = 48;

use crate::cell::{crossing, CellPoint};

type Lanes = [f32; LANES];

/// Heights the terrain can have under a tile of the image, and slope bounds
/// valid wherever the tile's rays pass between those heights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Band {
    /// No ray of the tile meets the terrain above this height, m.
    pub top: f64,
    /// Every ray of the tile meets the terrain above this height, m.
    pub bottom: f64,
    /// Bound on |dh/dx| over the region, m per m.
    pub slope_x: f64,
    /// Bound on |dh/dy| over the region, m per m.
    pub slope_y: f64,
}

/// The height model as the packet march reads it.
pub struct Heights<'a> {
    data: &'a [f32],
    width: usize,
    height: usize,
}

impl<'a> Heights<'a> {
    /// Row-major `data` of `width` x `height` posts; `None` unless at least
    /// 2 x 2 posts, all indexable in `i32` lanes.
    pub fn new(data: &'a [f32], width: usize, height: usize) -> Option<Self> {
        let fits = width >= 2 && height >= 2 && data.len() == width * height;
        (fits && data.len() < i32::MAX as usize).then_some(Self {
            data,
            width,
            height,
        })
    }
}

/// A packet's rays: the shared origin and each ray's direction, in post
/// coordinates (u along columns, v along rows) and metres up.
pub struct Packet {
    /// Origin, post coordinates and height.
    pub origin: [f32; 3],
    /// Direction per unit ray parameter: posts along u.
    pub du: Lanes,
    /// Posts along v.
    pub dv: Lanes,
    /// Metres up (negative: descending).
    pub dz: Lanes,
}

/// Where a packet's rays met the terrain.
pub struct PacketHits {
    /// Post coordinates of each hit (valid where `done`).
    pub u: Lanes,
    /// Post coordinates of each hit (valid where `done`).
    pub v: Lanes,
    /// True for the rays that found their hit.
    pub done: [bool; LANES],
    /// Height lookups, all rays together.
    pub lookups: usize,
}

/// Marches `packet` within `band` over `heights`; `post_spacing` is the
/// height model's post spacing, m. Requires the band's region (every point
/// of the rays between its top and bottom, plus one post) to lie inside the
/// model and the origin to be above the band (`tile_band` checks both).
#[inline(always)]
pub fn march(heights: &Heights<'_>, packet: &Packet, band: &Band, post_spacing: f64) -> PacketHits {
    let [u0, v0, z0] = packet.origin;
    let (du, dv, dz) = (&packet.du, &packet.dv, &packet.dz);
    // Per-ray constants: the band's closing-rate bound, the reciprocals for
    // the cell exits, the side of the cell each ray leaves by, and a nudge
    // past a cell edge of 2e-3 posts (4 ulp at the largest coordinates).
    let mut inv_rate = [0f32; LANES];
    let (mut inv_du, mut inv_dv) = ([0f32; LANES], [0f32; LANES]);
    let (mut edge_u, mut edge_v, mut nudge) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
    let mut t = [0f32; LANES];
    for k in 0..LANES {
        let (a, b, c) = (du[k] as f64, dv[k] as f64, dz[k] as f64);
        let rate = -c + (band.slope_x * a.abs() + band.slope_y * b.abs()) * post_spacing;
        inv_rate[k] = (1.0 / rate) as f32;
        let inv = |x: f64| if x != 0.0 { (1.0 / x) as f32 } else { 1e30 };
        inv_du[k] = inv(a);
        inv_dv[k] = inv(b);
        edge_u[k] = if a >= 0.0 { 1.0 } else { 0.0 };
        edge_v[k] = if b >= 0.0 { 1.0 } else { 0.0 };
        nudge[k] = (2e-3 / a.abs().max(b.abs()).max(1e-9)) as f32;
        t[k] = ((z0 as f64 - band.top) / -c) as f32;
    }
    let (last_u, last_v) = ((heights.width - 2) as f32, (heights.height - 2) as f32);
    // Post indices fit i32: `Heights::new` checks the model's size.
    let (data, width) = (heights.data, heights.width as i32);
    let mut hit_t = [0f32; LANES];
    let mut done = [false; LANES];
    let mut lookups = 0;
    for _ in 0..MAX_ITERATIONS {
        for k in 0..LANES {
            let u = u0 + t[k] * du[k];
            let v = v0 + t[k] * dv[k];
            let z = z0 + t[k] * dz[k];
            // Clamping only guards memory: the band keeps every ray inside.
            // (`max` first: it maps NaN to 0.)
            // SAFETY: the clamped values are finite and within i32.
            let (col, row) = unsafe {
                (
                    u.max(0.0).min(last_u).to_int_unchecked::<i32>(),
                    v.max(0.0).min(last_v).to_int_unchecked::<i32>(),
                )
            };
            let i = (row * width + col) as usize;
            let w = width as usize;
            debug_assert!(i + w + 1 < data.len());
            // SAFETY: col <= width - 2 and row <= height - 2, so the four
            // posts i, i + 1, i + width, i + width + 1 are inside `data`.
            let (a, b, c, d) = unsafe {
                (
                    *data.get_unchecked(i),
                    *data.get_unchecked(i + 1),
                    *data.get_unchecked(i + w),
                    *data.get_unchecked(i + w + 1),
                )
            };
            let point = CellPoint {
                posts: [a, b, c, d],
                fu: u - col as f32,
                fv: v - row as f32,
                z,
            };
            // Parameter distance to the cell's exit.
            let exit_u = (col as f32 + edge_u[k] - u) * inv_du[k];
            let exit_v = (row as f32 + edge_v[k] - v) * inv_dv[k];
            let exit = exit_u.min(exit_v).max(0.0);
            let (gap, root) = crossing(&point, [du[k], dv[k], dz[k]], exit);
            // Already under the surface: the hit was within the last nudge.
            let below = gap <= 0.0;
            let hit = below || root != f32::INFINITY;
            let fresh = hit && !done[k];
            lookups += usize::from(!done[k]);
            hit_t[k] = if fresh {
                t[k] + if below { 0.0 } else { root }
            } else {
                hit_t[k]
            };
            let advance = (gap * inv_rate[k]).max(exit + nudge[k]);
            t[k] = if done[k] || hit { t[k] } else { t[k] + advance };
            done[k] |= hit;
        }
        if done.iter().all(|&d| d) {
            break;
        }
    }
    let mut hits = PacketHits {
        u: [0.0; LANES],
        v: [0.0; LANES],
        done,
        lookups,
    };
    for k in 0..LANES {
        hits.u[k] = u0 + hit_t[k] * du[k];
        hits.v[k] = v0 + hit_t[k] * dv[k];
    }
    hits
}
