//! Bounds on the height model over blocks of posts, and a pyramid of them so
//! that any rectangle is bounded with at most four lookups.
//!
//! A block's bounds hold for the bilinear surface over it: the surface
//! between posts never leaves their range, and its partial derivatives never
//! exceed the largest difference between neighbouring posts along that axis
//! (over the post spacing).

use lodestar_world::Raster;

/// Posts per block side (level 0 of the pyramid).
pub const BLOCK: usize = 16;

/// Height range and slope bounds of a region of the height model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bound {
    /// Highest height, m.
    pub max: f64,
    /// Lowest height, m.
    pub min: f64,
    /// Bound on |dh/dx| (m per m).
    pub slope_x: f64,
    /// Bound on |dh/dy| (m per m).
    pub slope_y: f64,
}

impl Bound {
    const EMPTY: Bound = Bound {
        max: f64::NEG_INFINITY,
        min: f64::INFINITY,
        slope_x: 0.0,
        slope_y: 0.0,
    };

    fn join(self, o: Bound) -> Bound {
        Bound {
            max: self.max.max(o.max),
            min: self.min.min(o.min),
            slope_x: self.slope_x.max(o.slope_x),
            slope_y: self.slope_y.max(o.slope_y),
        }
    }
}

/// One level: `nx` x `ny` cells, each `BLOCK << level` posts wide.
struct Level {
    nx: usize,
    ny: usize,
    cells: Vec<Bound>,
}

/// Block bounds at level 0 and their 2x2 unions above, up to one cell.
pub struct BoundPyramid {
    levels: Vec<Level>,
}

impl BoundPyramid {
    /// Bounds of `dem`'s blocks and the pyramid above them.
    pub fn new(dem: &Raster<f32>) -> Self {
        let (nx, ny) = (dem.width.div_ceil(BLOCK), dem.height.div_ceil(BLOCK));
        let mut cells = Vec::with_capacity(nx * ny);
        for by in 0..ny {
            for bx in 0..nx {
                // Bilinear values inside the block use posts up to one past it.
                let (c0, c1) = (bx * BLOCK, ((bx + 1) * BLOCK).min(dem.width - 1));
                let (r0, r1) = (by * BLOCK, ((by + 1) * BLOCK).min(dem.height - 1));
                let mut b = Bound::EMPTY;
                let (mut diff_x, mut diff_y) = (0f64, 0f64);
                for r in r0..=r1 {
                    for c in c0..=c1 {
                        let h = dem.at(c, r) as f64;
                        b.max = b.max.max(h);
                        b.min = b.min.min(h);
                        if c < c1 {
                            diff_x = diff_x.max((dem.at(c + 1, r) as f64 - h).abs());
                        }
                        if r < r1 {
                            diff_y = diff_y.max((dem.at(c, r + 1) as f64 - h).abs());
                        }
                    }
                }
                // 1% over the bound for rounding.
                b.slope_x = diff_x / dem.geo.pixel * 1.01;
                b.slope_y = diff_y / dem.geo.pixel * 1.01;
                cells.push(b);
            }
        }
        let mut levels = vec![Level { nx, ny, cells }];
        while levels.last().is_some_and(|l| l.nx > 1 || l.ny > 1) {
            let below = levels.last().expect("a level");
            let (nx, ny) = (below.nx.div_ceil(2), below.ny.div_ceil(2));
            let mut cells = Vec::with_capacity(nx * ny);
            for y in 0..ny {
                for x in 0..nx {
                    let mut b = Bound::EMPTY;
                    for (cx, cy) in [(2 * x, 2 * y), (2 * x + 1, 2 * y), (2 * x, 2 * y + 1)] {
                        if cx < below.nx && cy < below.ny {
                            b = b.join(below.cells[cy * below.nx + cx]);
                        }
                    }
                    if 2 * x + 1 < below.nx && 2 * y + 1 < below.ny {
                        b = b.join(below.cells[(2 * y + 1) * below.nx + 2 * x + 1]);
                    }
                    cells.push(b);
                }
            }
            levels.push(Level { nx, ny, cells });
        }
        Self { levels }
    }

    /// The bounds of block `(bx, by)` (level 0).
    #[inline]
    pub fn block(&self, bx: usize, by: usize) -> Bound {
        let l = &self.levels[0];
        l.cells[by * l.nx + bx]
    }

    /// Blocks along x and y.
    pub fn blocks(&self) -> (usize, usize) {
        (self.levels[0].nx, self.levels[0].ny)
    }

    /// Bounds over the blocks `bx0..=bx1` by `by0..=by1` (clamped to the
    /// model), from the lowest level at which they span at most 2 x 2 cells.
    pub fn over_blocks(&self, bx0: usize, bx1: usize, by0: usize, by1: usize) -> Bound {
        let (nx, ny) = self.blocks();
        let (bx1, by1) = (bx1.min(nx - 1), by1.min(ny - 1));
        let (bx0, by0) = (bx0.min(bx1), by0.min(by1));
        let mut level = 0;
        while (bx1 >> level) - (bx0 >> level) > 1 || (by1 >> level) - (by0 >> level) > 1 {
            level += 1;
        }
        let l = &self.levels[level];
        let mut b = Bound::EMPTY;
        for y in (by0 >> level)..=(by1 >> level) {
            for x in (bx0 >> level)..=(bx1 >> level) {
                b = b.join(l.cells[y * l.nx + x]);
            }
        }
        b
    }

    /// Bounds over every post in `[u0, u1] x [v0, v1]` (post coordinates,
    /// inside the model) and the posts the bilinear surface there uses.
    pub fn over_posts(&self, u0: f64, u1: f64, v0: f64, v1: f64) -> Bound {
        let block = |x: f64| (x.max(0.0) as usize) / BLOCK;
        self.over_blocks(block(u0), block(u1 + 1.0), block(v0), block(v1 + 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lodestar_world::GeoTransform;

    fn dem(width: usize, height: usize, f: impl Fn(usize, usize) -> f32) -> Raster<f32> {
        Raster {
            width,
            height,
            data: (0..width * height)
                .map(|i| f(i % width, i / width))
                .collect(),
            geo: GeoTransform {
                origin_e: 0.0,
                origin_n: 0.0,
                pixel: 2.0,
            },
            crs_wkt: String::new(),
        }
    }

    /// Every query's bounds hold the brute-force bounds of the same posts.
    #[test]
    fn pyramid_queries_bound_the_posts_they_cover() {
        let d = dem(203, 157, |c, r| {
            ((c as f32 * 0.37).sin() * 40.0 + (r as f32 * 0.11).cos() * 90.0) + (c * r % 7) as f32
        });
        let p = BoundPyramid::new(&d);
        for (u0, u1, v0, v1) in [
            (0.0, 0.5, 0.0, 0.5),
            (3.0, 150.0, 10.0, 20.0),
            (40.5, 41.5, 120.2, 155.0),
            (0.0, 201.9, 0.0, 155.9),
        ] {
            let b = p.over_posts(u0, u1, v0, v1);
            for r in (v0 as usize)..=((v1 as usize + 1).min(156)) {
                for c in (u0 as usize)..=((u1 as usize + 1).min(202)) {
                    let h = d.at(c, r) as f64;
                    assert!(h <= b.max && h >= b.min, "post ({c}, {r}) outside {b:?}");
                    if c <= u1 as usize {
                        let s = (d.at(c + 1, r) as f64 - h).abs() / 2.0;
                        assert!(s <= b.slope_x, "x slope at ({c}, {r})");
                    }
                }
            }
            // Not vacuous: the whole-model query is the model's range.
            if u1 > 200.0 {
                let (lo, hi) = d
                    .data
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                        (lo.min(v as f64), hi.max(v as f64))
                    });
                assert_eq!((b.min, b.max), (lo, hi));
            }
        }
    }
}
