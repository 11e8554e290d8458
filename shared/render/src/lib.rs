//! The on-board camera: renders the frame a pinhole camera at a pose sees of
//! the world's camera-side orthophoto draped over its height model.
//!
//! Each pixel's ray `d = Aᵀ K⁻¹ [u; v; 1]` is marched with steps that can
//! never pass the first intersection. The height model is cut into blocks
//! of 16 x 16 posts, each with its highest height and bounds `s_x`, `s_y` on
//! its slope along x and y (the largest height difference between
//! neighbouring posts along that axis over their spacing: a bilinear patch's
//! partial derivatives never exceed its edges'). A ray above a block's
//! highest point crosses the block in one step; inside, a ray at height `g`
//! above the ground cannot meet it within `g / (|d_z| + s_x |d_x| + s_y |d_y|)`
//! (sphere tracing for height fields), and never steps past the block's edge,
//! where another bound applies. The first hit is the one returned, so
//! occlusion is exact, and a cliff slows only the rays that pass it. About
//! ten height lookups per ray at the nominal altitude. The hit point's
//! camera-side orthophoto value is sampled bilinearly.
//!
//! Pixel `(col, row)` of a frame shows the scene at continuous image
//! coordinates `(col, row)`, the same convention as
//! [`PinholeCamera::project`](lodestar_geometry::PinholeCamera::project), so a world
//! point and the pixel that renders it agree.
#![deny(missing_docs)]

use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_world::World;
use nalgebra::{Vector2, Vector3};

/// A rendered frame's size or buffer is wrong.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RenderError {
    /// The output buffer does not hold `width * height` bytes.
    #[error("frame buffer holds {got} bytes, a {width}x{height} frame needs {expected}")]
    BufferSize {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        expected: usize,
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
    },
}

/// What a render did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Pixels whose ray met the terrain.
    pub hits: usize,
    /// Pixels that saw sky or left the world (written as 0).
    pub misses: usize,
    /// Height lookups, all rays together.
    pub steps: usize,
}

/// Renders frames of one world with one camera.
pub struct FrameRenderer<'w> {
    world: &'w World,
    camera: PinholeCamera,
    width: usize,
    height: usize,
    blocks: Vec<Block>,
    blocks_x: usize,
    top: f64,
    bottom: f64,
    threads: usize,
    /// Height-model post coordinates to camera-raster pixel-centre coordinates: scale, offset u, offset v.
    post_to_camera: (f64, f64, f64),
}

/// Height bound and slope bounds (along x and y) of one block of posts.
#[derive(Clone, Copy, Debug)]
struct Block {
    max: f64,
    slope_x: f64,
    slope_y: f64,
}

/// Rays marched together by `render`.
const LANES: usize = 4;

/// What one marching step found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Step {
    Continue,
    Hit,
    Miss,
}

/// What all rays of a frame share: the camera centre in post coordinates
/// and the height they start descending from.
struct Origin {
    u0: f64,
    v0: f64,
    z: f64,
    start: f64,
    inv_pixel: f64,
}

/// One ray being marched through the height model, in post coordinates.
#[derive(Clone, Copy)]
struct Ray {
    origin_z: f64,
    dz: f64,
    u0: f64,
    v0: f64,
    du: f64,
    dv: f64,
    inv_du: f64,
    inv_dv: f64,
    /// 1 when the ray moves towards higher u (v), else 0: which block edge it leaves by.
    edge_u: usize,
    edge_v: usize,
    descent: f64,
    abs_dx: f64,
    abs_dy: f64,
    t: f64,
    steps: usize,
    done: bool,
}

impl Ray {
    /// A ray from `o` along `d` (any length: the march is invariant to the
    /// scale of `d`), starting where it descends through `o.start`.
    #[inline]
    fn new(o: &Origin, d: &Vector3<f64>) -> Self {
        let (du, dv) = (d.x * o.inv_pixel, -d.y * o.inv_pixel);
        // Reciprocals, so that no step divides by the direction; a huge finite
        // value for a zero component keeps 0 * inv finite.
        let inv = |x: f64| if x != 0.0 { 1.0 / x } else { 1e300 };
        Self {
            origin_z: o.z,
            dz: d.z,
            u0: o.u0,
            v0: o.v0,
            du,
            dv,
            inv_du: inv(du),
            inv_dv: inv(dv),
            edge_u: usize::from(du >= 0.0),
            edge_v: usize::from(dv >= 0.0),
            descent: (-d.z).max(0.0),
            abs_dx: d.x.abs(),
            abs_dy: d.y.abs(),
            t: if o.z > o.start && d.z < 0.0 {
                (o.z - o.start) / -d.z
            } else {
                0.0
            },
            steps: 0,
            done: d.z >= 0.0 && o.z >= o.start,
        }
    }

    /// Post coordinates of the current point.
    #[inline]
    fn post(&self) -> (f64, f64) {
        (self.u0 + self.t * self.du, self.v0 + self.t * self.dv)
    }

    /// The first crossing of the terrain between `lo` (above) and `hi` (below).
    fn bisect(&self, r: &FrameRenderer<'_>, mut lo: f64, mut hi: f64) -> f64 {
        for _ in 0..30 {
            let mid = 0.5 * (lo + hi);
            let (u, v) = (self.u0 + mid * self.du, self.v0 + mid * self.dv);
            if self.origin_z + mid * self.dz - r.height_at(u, v) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
            if (hi - lo) * self.descent.max(1e-3) < 0.5 * HIT_TOLERANCE {
                break;
            }
        }
        0.5 * (lo + hi)
    }

    /// One step of the march (see the crate doc).
    #[inline(always)]
    fn step(&mut self, r: &FrameRenderer<'_>) -> Step {
        if self.done {
            return Step::Miss;
        }
        self.steps += 1;
        let dem = &r.world.dem;
        let (width, data) = (dem.width, &dem.data[..]);
        let (u, v) = (self.u0 + self.t * self.du, self.v0 + self.t * self.dv);
        if !(u >= 0.0 && v >= 0.0 && u < (dem.width - 1) as f64 && v < (dem.height - 1) as f64)
            || self.steps > MAX_STEPS
        {
            return Step::Miss;
        }
        let (c, row) = (u as usize, v as usize);
        let (bx, by) = (c / BLOCK, row / BLOCK);
        let block = r.blocks[by * r.blocks_x + bx];
        // Where the ray leaves this block (branch-free: the edge is fixed per ray).
        let exit_u = (((bx + self.edge_u) * BLOCK) as f64 - u) * self.inv_du;
        let exit_v = (((by + self.edge_v) * BLOCK) as f64 - v) * self.inv_dv;
        let t_exit = self.t + exit_u.min(exit_v).max(0.0);
        let eps = 1e-6;
        let z = self.origin_z + self.t * self.dz;
        let z_lowest = z + (t_exit - self.t).min(1e12) * self.dz.min(0.0);
        if z_lowest > block.max + HIT_TOLERANCE {
            self.t = t_exit + eps; // over the whole block without touching it
            return Step::Continue;
        }
        // Bilinear height at (u, v), inline: this is the hot loop.
        let (fu, fv) = (u - c as f64, v - row as f64);
        let i = row * width + c;
        let (a, b) = (data[i] as f64, data[i + 1] as f64);
        let (e, f) = (data[i + width] as f64, data[i + width + 1] as f64);
        let top = a + (b - a) * fu;
        let ground = top + (e + (f - e) * fu - top) * fv;
        let gap = z - ground;
        if gap < 0.0 && self.steps == 1 {
            return Step::Miss; // the camera is under the terrain
        }
        if gap < HIT_TOLERANCE {
            return Step::Hit;
        }
        let rate = self.descent + block.slope_x * self.abs_dx + block.slope_y * self.abs_dy;
        let safe = if rate > 0.0 {
            gap / rate
        } else {
            f64::INFINITY
        };
        // Close to the ground, a Newton step on the exact bilinear patch
        // finishes in one or two steps where the safe step would take several.
        // It may overshoot only into the patch the ray already stands on, so
        // if it lands below ground the hit is bracketed and bisected.
        if gap < NEWTON_GAP {
            let dh = ((b - a) + (a - b - e + f) * fv) * self.du
                + ((e - a) + (a - b - e + f) * fu) * self.dv;
            let closing = self.descent + dh;
            if closing > 0.0 {
                let t_new = self.t + gap / closing;
                let (un, vn) = (self.u0 + t_new * self.du, self.v0 + t_new * self.dv);
                if un as usize == c && vn as usize == row {
                    let g = self.origin_z + t_new * self.dz - r.height_at(un, vn);
                    if g.abs() < HIT_TOLERANCE {
                        self.t = t_new;
                        return Step::Hit;
                    }
                    if g < 0.0 {
                        self.t = self.bisect(r, self.t, t_new);
                        return Step::Hit;
                    }
                    self.t = t_new.max(self.t + safe);
                    return Step::Continue;
                }
            }
        }
        self.t = (self.t + safe).min(t_exit + eps);
        if self.t.is_finite() {
            Step::Continue
        } else {
            Step::Miss
        }
    }
}

/// Below this gap (m) the march finishes with Newton steps.
const NEWTON_GAP: f64 = 2.0;

/// Posts per block side.
const BLOCK: usize = 16;
/// Rays stop within this height of the terrain, m (5 cm: a hundredth of a
/// pixel at the nominal altitude).
const HIT_TOLERANCE: f64 = 0.05;
/// A ray that needs more steps than this is called a miss (grazing rays).
const MAX_STEPS: usize = 400;

impl<'w> FrameRenderer<'w> {
    /// A renderer for `width` x `height` frames of `world` through `camera`.
    pub fn new(world: &'w World, camera: PinholeCamera, width: usize, height: usize) -> Self {
        let dem = &world.dem;
        let blocks_x = dem.width.div_ceil(BLOCK);
        let blocks_y = dem.height.div_ceil(BLOCK);
        let mut blocks = Vec::with_capacity(blocks_x * blocks_y);
        for by in 0..blocks_y {
            for bx in 0..blocks_x {
                // Bilinear values inside the block use posts up to one past it.
                let (c0, c1) = (bx * BLOCK, ((bx + 1) * BLOCK).min(dem.width - 1));
                let (r0, r1) = (by * BLOCK, ((by + 1) * BLOCK).min(dem.height - 1));
                let (mut max, mut diff_x, mut diff_y) = (f64::NEG_INFINITY, 0f64, 0f64);
                for r in r0..=r1 {
                    for c in c0..=c1 {
                        let h = dem.at(c, r) as f64;
                        max = max.max(h);
                        if c < c1 {
                            diff_x = diff_x.max((dem.at(c + 1, r) as f64 - h).abs());
                        }
                        if r < r1 {
                            diff_y = diff_y.max((dem.at(c, r + 1) as f64 - h).abs());
                        }
                    }
                }
                // 1% over the bound for rounding.
                let (slope_x, slope_y) =
                    (diff_x / dem.geo.pixel * 1.01, diff_y / dem.geo.pixel * 1.01);
                blocks.push(Block {
                    max,
                    slope_x,
                    slope_y,
                });
            }
        }
        let (bottom, top) = world.height_range();
        Self {
            world,
            camera,
            width,
            height,
            blocks,
            blocks_x,
            top: top + 1.0,
            bottom,
            threads: 1,
            post_to_camera: {
                let (d, c) = (&dem.geo, &world.camera.geo);
                let k = d.pixel / c.pixel;
                // Same CRS point: (u + 0.5) d.pixel + d.origin_e = (x + 0.5) c.pixel + c.origin_e.
                (
                    k,
                    (d.origin_e - c.origin_e) / c.pixel + 0.5 * k - 0.5,
                    (c.origin_n - d.origin_n) / c.pixel + 0.5 * k - 0.5,
                )
            },
        }
    }

    /// Frame width, px.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Frame height, px.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Renders with `threads` threads (rows split between them); 1 by default.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// The camera.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Frame size `(width, height)`.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Where the ray through image point `c` first meets the terrain, and how
    /// many height lookups it took; `None` for sky or leaving the world.
    pub fn cast(&self, pose: &CameraPose, c: &Vector2<f64>) -> (Option<Vector3<f64>>, usize) {
        let d = (pose.rotation.transpose() * self.camera.back_project(c)).normalize();
        self.cast_ray(&pose.centre, &d)
    }

    fn cast_ray(&self, origin: &Vector3<f64>, d: &Vector3<f64>) -> (Option<Vector3<f64>>, usize) {
        let mut ray = Ray::new(&self.origin(origin, self.top), d);
        loop {
            match ray.step(self) {
                Step::Continue => {}
                Step::Hit => return (Some(origin + d * ray.t), ray.steps),
                Step::Miss => return (None, ray.steps),
            }
        }
    }

    /// The frame's shared ray origin.
    fn origin(&self, centre: &Vector3<f64>, start: f64) -> Origin {
        let dem = &self.world.dem;
        let (e, n) = self.world.to_crs(centre.x, centre.y);
        Origin {
            u0: (e - dem.geo.origin_e) / dem.geo.pixel - 0.5,
            v0: (dem.geo.origin_n - n) / dem.geo.pixel - 0.5,
            z: centre.z,
            start,
            inv_pixel: 1.0 / dem.geo.pixel,
        }
    }

    /// The camera-side orthophoto, bilinear, at height-model post coordinates.
    #[inline]
    fn camera_at_post(&self, u: f64, v: f64) -> Option<u8> {
        let (k, du, dv) = self.post_to_camera;
        let value = self.world.camera.sample_centres(u * k + du, v * k + dv)?;
        Some((value + 0.5) as u8)
    }

    /// Bilinear height at post coordinates `(u, v)` inside the model.
    #[inline]
    fn height_at(&self, u: f64, v: f64) -> f64 {
        self.world
            .dem
            .sample_centres(u, v)
            .unwrap_or(f64::NEG_INFINITY)
    }

    /// The highest terrain any ray through the image points `corners` (and
    /// the convex hull between them) can meet: the highest block under the
    /// footprint between the top and the bottom of the terrain. At any height
    /// the rays' footprint is the polygon of the corner rays, so the bounding
    /// box of the corners at the two heights holds every ray. Rays start there
    /// instead of at the world's highest point, which saves the steps over
    /// empty blocks; `render` asks it per image row, a thin strip.
    fn top_under(&self, pose: &CameraPose, corners: &[(f64, f64)]) -> f64 {
        let dem = &self.world.dem;
        let bottom = self.bottom;
        let (mut u0, mut v0, mut u1, mut v1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for &(x, y) in corners {
            let d = pose.rotation.transpose() * self.camera.back_project(&Vector2::new(x, y));
            if d.z >= 0.0 || pose.centre.z <= self.top {
                return self.top;
            }
            for z in [self.top, bottom] {
                let p = pose.centre + d * ((z - pose.centre.z) / d.z);
                let (e, n) = self.world.to_crs(p.x, p.y);
                let (u, v) = (
                    (e - dem.geo.origin_e) / dem.geo.pixel - 0.5,
                    (dem.geo.origin_n - n) / dem.geo.pixel - 0.5,
                );
                u0 = u0.min(u);
                v0 = v0.min(v);
                u1 = u1.max(u);
                v1 = v1.max(v);
            }
        }
        let blocks_y = self.blocks.len() / self.blocks_x;
        let clamp_block = |v: f64, n: usize| ((v.max(0.0) as usize) / BLOCK).min(n - 1);
        let (bx0, bx1) = (
            clamp_block(u0, self.blocks_x),
            clamp_block(u1 + 1.0, self.blocks_x),
        );
        let (by0, by1) = (clamp_block(v0, blocks_y), clamp_block(v1 + 1.0, blocks_y));
        let mut top = f64::NEG_INFINITY;
        for by in by0..=by1 {
            for bx in bx0..=bx1 {
                top = top.max(self.blocks[by * self.blocks_x + bx].max);
            }
        }
        (top + 1.0).min(self.top)
    }

    /// True when the world point `r` (on or near the terrain) is seen from
    /// `pose`: it projects into the frame and its pixel's ray meets the
    /// terrain within `tolerance` metres of it.
    pub fn is_visible(&self, pose: &CameraPose, r: &Vector3<f64>, tolerance: f64) -> bool {
        let Some(c) = self.camera.project(pose, r) else {
            return false;
        };
        if c.x < 0.0 || c.y < 0.0 || c.x > (self.width - 1) as f64 || c.y > (self.height - 1) as f64
        {
            return false;
        }
        match self.cast(pose, &c).0 {
            Some(hit) => (hit - r).norm() <= tolerance,
            None => false,
        }
    }

    /// Renders the frame seen from `pose` into `out` (`width * height` bytes,
    /// row-major), the caller's buffer: the source stage passes a loaned
    /// shared-memory sample here.
    pub fn render(&self, pose: &CameraPose, out: &mut [u8]) -> Result<RenderStats, RenderError> {
        let expected = self.width * self.height;
        if out.len() != expected {
            return Err(RenderError::BufferSize {
                got: out.len(),
                expected,
                width: self.width,
                height: self.height,
            });
        }
        if self.threads == 1 {
            return Ok(self.render_rows(pose, 0, out));
        }
        let rows_per = self.height.div_ceil(self.threads);
        let mut total = RenderStats::default();
        std::thread::scope(|scope| {
            let handles: Vec<_> = out
                .chunks_mut(rows_per * self.width)
                .enumerate()
                .map(|(k, part)| scope.spawn(move || self.render_rows(pose, k * rows_per, part)))
                .collect();
            for h in handles {
                let s = h.join().expect("render thread");
                total.hits += s.hits;
                total.misses += s.misses;
                total.steps += s.steps;
            }
        });
        Ok(total)
    }

    /// Renders the rows from `first_row` into `out` (whole rows).
    fn render_rows(&self, pose: &CameraPose, first_row: usize, out: &mut [u8]) -> RenderStats {
        let mut stats = RenderStats::default();
        let at = pose.rotation.transpose();
        let last_col = (self.width - 1) as f64;
        // Ray directions are linear in the pixel: d = at (K⁻¹ [col; row; 1]), so
        // a row starts at one direction and adds a constant per column.
        let step_col = at.column(0) / self.camera.fx;
        // March LANES rays of a row together: each ray's steps form a chain of
        // dependent loads and arithmetic, and interleaving independent chains
        // lets the processor overlap them.
        for (k, line) in out.chunks_exact_mut(self.width).enumerate() {
            let row = first_row + k;
            let start = self.top_under(pose, &[(0.0, row as f64), (last_col, row as f64)]);
            let origin = self.origin(&pose.centre, start);
            let row_start = at * self.camera.back_project(&Vector2::new(0.0, row as f64));
            for (chunk, pixels) in line.chunks_mut(LANES).enumerate() {
                let mut rays: [Ray; LANES] = std::array::from_fn(|k| {
                    Ray::new(
                        &origin,
                        &(row_start + step_col * ((chunk * LANES + k) as f64)),
                    )
                });
                let mut outcome = [Step::Continue; LANES];
                let mut pending = pixels.len();
                while pending > 0 {
                    for k in 0..pixels.len() {
                        if outcome[k] == Step::Continue {
                            outcome[k] = rays[k].step(self);
                            if outcome[k] != Step::Continue {
                                pending -= 1;
                            }
                        }
                    }
                }
                for k in 0..pixels.len() {
                    stats.steps += rays[k].steps;
                    let value = match outcome[k] {
                        Step::Hit => {
                            let (u, v) = rays[k].post();
                            self.camera_at_post(u, v)
                        }
                        _ => None,
                    };
                    pixels[k] = match value {
                        Some(v) => {
                            stats.hits += 1;
                            v
                        }
                        None => {
                            stats.misses += 1;
                            0
                        }
                    };
                }
            }
        }
        stats
    }
}
