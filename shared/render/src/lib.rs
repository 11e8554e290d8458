//! The on-board camera: renders the frame a pinhole camera at a pose sees of
//! the world's camera-side orthophoto draped over its height model.
//!
//! Each pixel's ray `d = Aᵀ K⁻¹ [u; v; 1]` is marched with steps that can
//! never pass the first intersection. Frames are rendered in tiles of 8 x 8
//! pixels: each tile gets the band of heights its rays can meet the terrain
//! in, and each row of a tile is marched as one packet of eight rays in
//! vector lanes (the [`packet`] module, with exact ray-patch roots). Rays
//! the packets cannot take (a tile leaving the model, the camera inside the
//! band, grazing rays) and [`FrameRenderer::cast`] use the scalar march
//! below, which [`FrameRenderer::render_reference`] applies to every pixel.
//!
//! The scalar march: the height model is cut into blocks
//! of 16 x 16 posts, each with its highest height and bounds `s_x`, `s_y` on
//! its slope along x and y (the largest height difference between
//! neighbouring posts along that axis over their spacing: a bilinear patch's
//! partial derivatives never exceed its edges'). A ray above a block's
//! highest point crosses the block in one step; inside, a ray at height `g`
//! above the ground cannot meet it within `g / (|d_z| + s_x |d_x| + s_y |d_y|)`
//! (sphere tracing for height fields), and never steps past the block's edge,
//! where another bound applies. Each step below a block's top also solves
//! for the ray's exact crossing of the cell it is over (the [`cell`]
//! module) and, without one, moves on at least to that cell's exit, so a
//! cliff, whose block's slope bound makes sphere steps tiny, costs at most a
//! step per cell. The first hit is the one returned, so occlusion is exact.
//! The hit point's camera-side orthophoto value is sampled bilinearly (both
//! paths).
//!
//! On the default route the packets take every ray, at 1.7 height lookups a
//! ray; `lodestar bench render` measures them against the scalar reference.
//!
//! Pixel `(col, row)` of a frame shows the scene at continuous image
//! coordinates `(col, row)`, the same convention as
//! [`PinholeCamera::project`](lodestar_geometry::PinholeCamera::project), so a world
//! point and the pixel that renders it agree.
#![deny(missing_docs)]

mod bands;
pub mod bounds;
pub mod cell;
pub mod packet;

use bands::BandPool;
use bounds::{BoundPyramid, BLOCK};
use cell::CellPoint;
use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_world::World;
use nalgebra::{Vector2, Vector3};
use packet::{Band, Heights, Packet, LANES};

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
    /// Rays the scalar march took (the rest went in packets).
    pub scalar: usize,
}

impl RenderStats {
    /// Counts one pixel, hit (`Some`) or not, and returns its value (0 for a miss).
    fn count(&mut self, value: Option<u8>) -> u8 {
        match value {
            Some(v) => {
                self.hits += 1;
                v
            }
            None => {
                self.misses += 1;
                0
            }
        }
    }
}

/// Renders frames of one world with one camera.
pub struct FrameRenderer<'w> {
    world: &'w World,
    camera: PinholeCamera,
    width: usize,
    height: usize,
    bounds: BoundPyramid,
    top: f64,
    bottom: f64,
    threads: usize,
    /// The render threads, started once (`with_threads`), reused by every frame.
    pool: Option<BandPool>,
    /// Height-model post coordinates to camera-raster pixel-centre coordinates: scale, offset u, offset v.
    post_to_camera: (f64, f64, f64),
}

/// The frame buffer, shared by the bands that each write their own rows.
struct FramePointer(*mut u8);

// SAFETY: the bands write disjoint rows (see `FrameRenderer::render`).
unsafe impl Sync for FramePointer {}

/// Most render threads a renderer uses (more buy nothing on a 640x480 frame).
pub const MAX_RENDER_THREADS: usize = 16;

/// Image rows per tile (a tile is `LANES` pixels wide).
const TILE_ROWS: usize = 8;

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
    /// Ray parameter of `NUDGE_POSTS` along the ray's faster axis.
    nudge: f64,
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
            nudge: NUDGE_POSTS / du.abs().max(dv.abs()).max(1e-12),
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
        let block = r.bounds.block(bx, by);
        // Where the ray leaves this block (branch-free: the edge is fixed per ray).
        let exit_u = (((bx + self.edge_u) * BLOCK) as f64 - u) * self.inv_du;
        let exit_v = (((by + self.edge_v) * BLOCK) as f64 - v) * self.inv_dv;
        let t_exit = self.t + exit_u.min(exit_v).max(0.0);
        let z = self.origin_z + self.t * self.dz;
        let z_lowest = z + (t_exit - self.t).min(1e12) * self.dz.min(0.0);
        if z_lowest > block.max {
            self.t = t_exit + self.nudge; // over the whole block without touching it
            return Step::Continue;
        }
        let i = row * width + c;
        let point = CellPoint {
            posts: [
                data[i] as f64,
                data[i + 1] as f64,
                data[i + width] as f64,
                data[i + width + 1] as f64,
            ],
            fu: u - c as f64,
            fv: v - row as f64,
            z,
        };
        let cell_exit_u = ((c + self.edge_u) as f64 - u) * self.inv_du;
        let cell_exit_v = ((row + self.edge_v) as f64 - v) * self.inv_dv;
        let cell_exit = cell_exit_u.min(cell_exit_v).max(0.0);
        let (gap, root) = cell::crossing(&point, [self.du, self.dv, self.dz], cell_exit);
        if gap <= 0.0 {
            // Under the surface: the camera itself on the first step, else
            // the crossing was within the last nudge.
            return if self.steps == 1 {
                Step::Miss
            } else {
                Step::Hit
            };
        }
        if root.is_finite() {
            self.t += root;
            return Step::Hit;
        }
        // No crossing in this cell: on to its exit, or further by the
        // block's sphere-tracing bound while that stays inside the block.
        let rate = self.descent + block.slope_x * self.abs_dx + block.slope_y * self.abs_dy;
        let safe = if rate > 0.0 {
            gap / rate
        } else {
            f64::INFINITY
        };
        let sphere = (self.t + safe).min(t_exit + self.nudge);
        self.t = sphere.max(self.t + cell_exit + self.nudge);
        if self.t.is_finite() {
            Step::Continue
        } else {
            Step::Miss
        }
    }
}

/// Posts a step goes past a cell's or block's edge, so that the next point
/// is in the next one (f64 keeps 1e-12 posts at these coordinates).
const NUDGE_POSTS: f64 = 1e-7;

/// A ray that needs more steps than this is called a miss (grazing rays).
const MAX_STEPS: usize = 400;

impl<'w> FrameRenderer<'w> {
    /// A renderer for `width` x `height` frames of `world` through `camera`.
    pub fn new(world: &'w World, camera: PinholeCamera, width: usize, height: usize) -> Self {
        let dem = &world.dem;
        let (bottom, top) = world.height_range();
        Self {
            world,
            camera,
            width,
            height,
            bounds: BoundPyramid::new(dem),
            top: top + 1.0,
            bottom,
            threads: 1,
            pool: None,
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
    /// The caller renders one band and `threads - 1` helper threads the
    /// others; they are started here and live as long as the
    /// renderer. Should the OS refuse them, frames are rendered on the
    /// caller's thread.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.clamp(1, MAX_RENDER_THREADS);
        self.pool = (self.threads > 1)
            .then(|| BandPool::new(self.threads))
            .flatten();
        self.threads = self.pool.as_ref().map_or(1, BandPool::bands);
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

    /// The band of heights in which the rays through the image points
    /// `corners` (and every ray between them) can first meet the terrain,
    /// with slope bounds over the region they cross there; `None` when the
    /// packet march cannot take them (a ray not descending, the region
    /// leaving the model, the camera not above the band).
    ///
    /// At any height the rays' footprint is the convex hull of the corner
    /// rays' points, so between two heights the bounding box of the corners'
    /// points at both holds every ray. Starting from the whole model's range,
    /// the terrain's range over that box narrows the band, which narrows the
    /// box: a few rounds bring the band to the terrain under the tile.
    fn tile_band(&self, centre: &Vector3<f64>, corners: &[Vector3<f64>; 4]) -> Option<Band> {
        if corners.iter().any(|d| d.z >= 0.0) || centre.z <= self.bottom {
            return None;
        }
        let dem = &self.world.dem;
        let o = self.origin(centre, self.top);
        let (last_u, last_v) = ((dem.width - 2) as f64, (dem.height - 2) as f64);
        let (mut top, mut bottom) = (self.top.min(centre.z), self.bottom);
        let mut slopes = (f64::INFINITY, f64::INFINITY);
        for _ in 0..6 {
            let (mut u0, mut v0, mut u1, mut v1) = (
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            );
            for d in corners {
                for z in [top, bottom] {
                    let t = (z - o.z) / d.z;
                    let (u, v) = (o.u0 + t * d.x * o.inv_pixel, o.v0 - t * d.y * o.inv_pixel);
                    u0 = u0.min(u);
                    v0 = v0.min(v);
                    u1 = u1.max(u);
                    v1 = v1.max(v);
                }
            }
            // The bilinear surface at u reads the post after it.
            if !(u0 >= 0.0 && v0 >= 0.0 && u1 < last_u && v1 < last_v) {
                return None;
            }
            let b = self.bounds.over_posts(u0, u1, v0, v1);
            slopes = (b.slope_x, b.slope_y);
            let (new_top, new_bottom) = (b.max.min(top), b.min.max(bottom));
            if new_top >= top && new_bottom <= bottom {
                break;
            }
            (top, bottom) = (new_top, new_bottom);
        }
        (centre.z > top && top >= bottom).then_some(Band {
            top,
            bottom,
            slope_x: slopes.0,
            slope_y: slopes.1,
        })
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
        self.check_buffer(out)?;
        let Some(pool) = self.pool.as_ref() else {
            return Ok(self.render_rows(pose, 0, out));
        };
        // Whole tiles per thread, so a frame does not depend on the thread count.
        let rows_per = self
            .height
            .div_ceil(self.threads)
            .next_multiple_of(TILE_ROWS);
        let band_len = rows_per * self.width;
        let len = out.len();
        let frame = FramePointer(out.as_mut_ptr());
        let frame = &frame;
        let parts = pool.run(&|k| {
            let start = k * band_len;
            if start >= len {
                return RenderStats::default();
            }
            let end = (start + band_len).min(len);
            // SAFETY: band k is rows [k rows_per, (k + 1) rows_per) of
            // `out`, which `run` gives to one thread only, and `out` is
            // borrowed until `run` returns.
            let part = unsafe { std::slice::from_raw_parts_mut(frame.0.add(start), end - start) };
            self.render_rows(pose, k * rows_per, part)
        });
        let mut total = RenderStats::default();
        for s in &parts {
            total.hits += s.hits;
            total.misses += s.misses;
            total.steps += s.steps;
            total.scalar += s.scalar;
        }
        Ok(total)
    }

    /// Renders every pixel with the scalar march, one ray at a time: the
    /// reference the tiled packet renderer is tested and benchmarked against.
    pub fn render_reference(
        &self,
        pose: &CameraPose,
        out: &mut [u8],
    ) -> Result<RenderStats, RenderError> {
        self.check_buffer(out)?;
        let mut stats = RenderStats::default();
        for (row, line) in out.chunks_exact_mut(self.width).enumerate() {
            for (col, pixel) in line.iter_mut().enumerate() {
                let d = pose.rotation.transpose()
                    * self
                        .camera
                        .back_project(&Vector2::new(col as f64, row as f64));
                *pixel = self.shade_scalar(&pose.centre, &d, &mut stats);
            }
        }
        Ok(stats)
    }

    fn check_buffer(&self, out: &[u8]) -> Result<(), RenderError> {
        let expected = self.width * self.height;
        if out.len() != expected {
            return Err(RenderError::BufferSize {
                got: out.len(),
                expected,
                width: self.width,
                height: self.height,
            });
        }
        Ok(())
    }

    /// One pixel by the scalar march along `d` from `centre`, counted in `stats`.
    fn shade_scalar(&self, centre: &Vector3<f64>, d: &Vector3<f64>, stats: &mut RenderStats) -> u8 {
        let mut ray = Ray::new(&self.origin(centre, self.top), d);
        let outcome = loop {
            match ray.step(self) {
                Step::Continue => {}
                done => break done,
            }
        };
        stats.steps += ray.steps;
        stats.scalar += 1;
        let value = match outcome {
            Step::Hit => {
                let (u, v) = ray.post();
                self.camera_at_post(u, v)
            }
            _ => None,
        };
        stats.count(value)
    }

    /// Renders the rows from `first_row` (a multiple of `TILE_ROWS`) into
    /// `out` (whole rows), with the widest vector unit the CPU has.
    fn render_rows(&self, pose: &CameraPose, first_row: usize, out: &mut [u8]) -> RenderStats {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, the one feature the function is compiled for.
            return unsafe { self.render_rows_avx2(pose, first_row, out) };
        }
        self.render_rows_portable(pose, first_row, out)
    }

    /// `render_rows_portable` compiled for AVX2 (8 lanes of f32 a register).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn render_rows_avx2(
        &self,
        pose: &CameraPose,
        first_row: usize,
        out: &mut [u8],
    ) -> RenderStats {
        self.render_rows_portable(pose, first_row, out)
    }

    /// Renders tile by tile: each row of a tile is one packet of rays.
    #[inline(always)]
    fn render_rows_portable(
        &self,
        pose: &CameraPose,
        first_row: usize,
        out: &mut [u8],
    ) -> RenderStats {
        let mut stats = RenderStats::default();
        let at = pose.rotation.transpose();
        // Ray directions are linear in the pixel: d = Aᵀ K⁻¹ [col; row; 1].
        let step_col = at.column(0) / self.camera.fx;
        let direction = |col: usize, row: usize| {
            at * self
                .camera
                .back_project(&Vector2::new(col as f64, row as f64))
        };
        let origin = self.origin(&pose.centre, self.top);
        let dem = &self.world.dem;
        let heights = Heights::new(&dem.data, dem.width, dem.height);
        let rows = out.len() / self.width;
        for tile_row in (0..rows).step_by(TILE_ROWS) {
            let tile_rows = TILE_ROWS.min(rows - tile_row);
            let (r0, r1) = (first_row + tile_row, first_row + tile_row + tile_rows - 1);
            for c0 in (0..self.width).step_by(LANES) {
                let n = LANES.min(self.width - c0);
                let c1 = c0 + n - 1;
                let corners = [
                    direction(c0, r0),
                    direction(c1, r0),
                    direction(c0, r1),
                    direction(c1, r1),
                ];
                let band = heights
                    .as_ref()
                    .and_then(|h| Some((h, self.tile_band(&pose.centre, &corners)?)));
                for r in 0..tile_rows {
                    let row = r0 + r;
                    let start = (tile_row + r) * self.width + c0;
                    let pixels = &mut out[start..start + n];
                    let first = direction(c0, row);
                    let ray = |k: usize| first + step_col * (k.min(n - 1) as f64);
                    let Some((heights, band)) = band else {
                        for (k, pixel) in pixels.iter_mut().enumerate() {
                            *pixel = self.shade_scalar(&pose.centre, &ray(k), &mut stats);
                        }
                        continue;
                    };
                    let packet = Packet {
                        origin: [origin.u0 as f32, origin.v0 as f32, origin.z as f32],
                        du: std::array::from_fn(|k| (ray(k).x * origin.inv_pixel) as f32),
                        dv: std::array::from_fn(|k| (-ray(k).y * origin.inv_pixel) as f32),
                        dz: std::array::from_fn(|k| ray(k).z as f32),
                    };
                    let hits = packet::march(heights, &packet, &band, dem.geo.pixel);
                    stats.steps += hits.lookups;
                    let shades = self.shade_packet(&hits);
                    for (k, pixel) in pixels.iter_mut().enumerate() {
                        *pixel = match shades[k] {
                            Some(v) => stats.count(Some(v)),
                            // Left by the packet march: the scalar one decides.
                            None if !hits.done[k] => {
                                self.shade_scalar(&pose.centre, &ray(k), &mut stats)
                            }
                            None => stats.count(None),
                        };
                    }
                }
            }
        }
        stats
    }

    /// The camera-side orthophoto, bilinear, at a packet's hits; `None` for
    /// rays not done and hits outside the orthophoto.
    #[inline(always)]
    fn shade_packet(&self, hits: &packet::PacketHits) -> [Option<u8>; LANES] {
        let (k, off_u, off_v) = self.post_to_camera;
        let image = &self.world.camera;
        let (last_x, last_y) = ((image.width - 2) as f32, (image.height - 2) as f32);
        let mut value = [0f32; LANES];
        let mut inside = [false; LANES];
        for l in 0..LANES {
            let x = hits.u[l] * k as f32 + off_u as f32;
            let y = hits.v[l] * k as f32 + off_v as f32;
            inside[l] =
                hits.done[l] && x >= 0.0 && y >= 0.0 && x < last_x + 1.0 && y < last_y + 1.0;
            let (c, r) = (x.clamp(0.0, last_x) as usize, y.clamp(0.0, last_y) as usize);
            let i = r * image.width + c;
            let data = &image.data;
            debug_assert!(i + image.width + 1 < data.len());
            // SAFETY: c <= width - 2 and r <= height - 2 keep all four pixels inside.
            let (a, b, cc, d) = unsafe {
                (
                    *data.get_unchecked(i) as f32,
                    *data.get_unchecked(i + 1) as f32,
                    *data.get_unchecked(i + image.width) as f32,
                    *data.get_unchecked(i + image.width + 1) as f32,
                )
            };
            let (fx, fy) = (x - c as f32, y - r as f32);
            let top = a + (b - a) * fx;
            value[l] = top + (cc + (d - cc) * fx - top) * fy;
        }
        std::array::from_fn(|l| inside[l].then(|| (value[l] + 0.5) as u8))
    }
}
