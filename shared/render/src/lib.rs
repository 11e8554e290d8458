//! The on-board camera: renders the frame a pinhole camera at a pose sees of
//! the world's camera-side orthophoto draped over its height model.
//!
//! Each pixel's ray `d = Aᵀ K⁻¹ [u; v; 1]` is marched with steps that can
//! never pass the first intersection. The height model is cut into blocks
//! of 16 x 16 posts, each with its highest height and a bound `s` on its
//! slope (the largest height difference between neighbouring posts over
//! their spacing, times √2 for bilinear interpolation). A ray above a
//! block's highest point crosses the block in one step; inside, a ray at
//! height `g` above the ground cannot meet it within `g / (|d_z| + s |d_xy|)`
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
    blocks_y: usize,
    top: f64,
}

/// Height bound and slope bound of one block of posts.
#[derive(Clone, Copy, Debug)]
struct Block {
    max: f64,
    slope: f64,
}

/// Posts per block side.
const BLOCK: usize = 16;
/// Rays stop within this height of the terrain, m.
const HIT_TOLERANCE: f64 = 0.01;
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
                let (mut max, mut diff) = (f64::NEG_INFINITY, 0f64);
                for r in r0..=r1 {
                    for c in c0..=c1 {
                        let h = dem.at(c, r) as f64;
                        max = max.max(h);
                        if c < c1 {
                            diff = diff.max((dem.at(c + 1, r) as f64 - h).abs());
                        }
                        if r < r1 {
                            diff = diff.max((dem.at(c, r + 1) as f64 - h).abs());
                        }
                    }
                }
                let slope = diff / dem.geo.pixel * std::f64::consts::SQRT_2 * 1.01;
                blocks.push(Block { max, slope });
            }
        }
        let (_, top) = world.height_range();
        Self {
            world,
            camera,
            width,
            height,
            blocks,
            blocks_x,
            blocks_y,
            top: top + 1.0,
        }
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
        if d.z >= 0.0 && origin.z >= self.top {
            return (None, 0);
        }
        let dem = &self.world.dem;
        let pixel = dem.geo.pixel;
        let (oe, on) = self.world.to_crs(origin.x, origin.y);
        // Ray in post coordinates: post (c, r) sits at (c, r).
        let (u0, v0) = (
            (oe - dem.geo.origin_e) / pixel - 0.5,
            (dem.geo.origin_n - on) / pixel - 0.5,
        );
        let (du, dv) = (d.x / pixel, -d.y / pixel);
        let horizontal = d.x.hypot(d.y);
        let mut t = if origin.z > self.top {
            (origin.z - self.top) / -d.z
        } else {
            0.0
        };
        let eps = 1e-6 * pixel;
        for step in 1..=MAX_STEPS {
            let (u, v) = (u0 + t * du, v0 + t * dv);
            if !(u >= 0.0 && v >= 0.0)
                || u >= (dem.width - 1) as f64
                || v >= (dem.height - 1) as f64
            {
                return (None, step);
            }
            let (bx, by) = ((u as usize) / BLOCK, (v as usize) / BLOCK);
            let block =
                self.blocks[by.min(self.blocks_y - 1) * self.blocks_x + bx.min(self.blocks_x - 1)];
            // Where the ray leaves this block.
            let exit = |pos: f64, dir: f64, b: usize| -> f64 {
                if dir > 0.0 {
                    (((b + 1) * BLOCK) as f64 - pos) / dir
                } else if dir < 0.0 {
                    ((b * BLOCK) as f64 - pos) / dir
                } else {
                    f64::INFINITY
                }
            };
            let t_exit = t + exit(u, du, bx).min(exit(v, dv, by)).max(0.0);
            let z = origin.z + t * d.z;
            let z_lowest = z + (t_exit - t).min(1e12) * d.z.min(0.0);
            if z_lowest > block.max + HIT_TOLERANCE {
                t = t_exit + eps; // over the whole block without touching it
                continue;
            }
            let p = origin + d * t;
            let Some(ground) = self.world.height(p.x, p.y) else {
                return (None, step);
            };
            let gap = p.z - ground;
            if gap < 0.0 && step == 1 {
                return (None, step); // the camera is under the terrain
            }
            if gap < HIT_TOLERANCE {
                return (Some(p), step);
            }
            let rate = (-d.z).max(0.0) + block.slope * horizontal;
            let safe = if rate > 0.0 {
                gap / rate
            } else {
                f64::INFINITY
            };
            t = (t + safe).min(t_exit + eps);
            if !t.is_finite() {
                return (None, step);
            }
        }
        (None, MAX_STEPS)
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
        let mut stats = RenderStats::default();
        let at = pose.rotation.transpose();
        for (row, line) in out.chunks_exact_mut(self.width).enumerate() {
            for (col, px) in line.iter_mut().enumerate() {
                let ray = at
                    * self
                        .camera
                        .back_project(&Vector2::new(col as f64, row as f64));
                let (hit, steps) = self.cast_ray(&pose.centre, &ray.normalize());
                stats.steps += steps;
                *px = match hit.and_then(|p| self.world.camera_value(p.x, p.y)) {
                    Some(v) => {
                        stats.hits += 1;
                        v.round().clamp(0.0, 255.0) as u8
                    }
                    None => {
                        stats.misses += 1;
                        0
                    }
                };
            }
        }
        Ok(stats)
    }
}
