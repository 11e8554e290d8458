//! Sub-pixel refinement of frame-to-map matches by patch correlation.
//!
//! A descriptor match pairs a frame corner with a template corner, each
//! placed by its own detector to about a pixel of its own pyramid level. The
//! refinement keeps the frame pixel (the measurement) and moves the landmark
//! to the ground point whose template patch best agrees with the frame's
//! patch around that pixel: the frame patch is resampled onto the template's
//! ground grid through the local affine map of the predicted pose (ground
//! metres to frame pixels: sec. 2's projection linearised at the landmark),
//! compared with the template at every whole-pixel shift within a small
//! window by normalised cross-correlation, and the peak is placed between
//! pixels by a parabola through its neighbours on each axis.
//!
//! The affine map needs the attitude, not the position: the prediction's
//! position error shifts the whole patch, which is what is searched for,
//! while its attitude (nadir along the heading) scales and turns it by the
//! camera's jitter only.

use lodestar_geometry::{CameraPose, PinholeCamera};
use lodestar_world::raster::bilinear_centres;
use lodestar_world::World;
use nalgebra::{Matrix2, Vector2, Vector3};

/// A borrowed 8-bit gray image, row-major, possibly a shrunk copy of the
/// frame: `step` full-frame pixels to one of its pixels.
#[derive(Clone, Copy, Debug)]
pub struct GrayImage<'a> {
    /// `width * height` values.
    pub data: &'a [u8],
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Full-frame pixels per pixel of this image (1 for the frame itself).
    pub step: f64,
}

impl GrayImage<'_> {
    /// This image's centre coordinates of a full-frame pixel (pixel centres at
    /// whole numbers in both).
    #[inline]
    fn position_of(&self, p: &Vector2<f64>) -> Vector2<f64> {
        p.add_scalar(0.5) / self.step - Vector2::repeat(0.5)
    }

    /// Bilinear value at centre coordinates `q`; `None` off the image.
    #[inline]
    fn sample(&self, q: &Vector2<f64>) -> Option<f32> {
        bilinear_centres(self.data, self.width, self.height, q.x, q.y).map(|v| v as f32)
    }
}

/// Settings of the refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineOptions {
    /// Half the patch side, template pixels (the patch is `2 h + 1` square).
    pub half_patch: usize,
    /// Largest shift searched on each axis, template pixels.
    pub search: usize,
    /// Lowest peak correlation accepted; a match below it keeps its landmark.
    pub min_correlation: f32,
}

impl Default for RefineOptions {
    /// An 11 x 11 patch (22 m at 2 m a pixel), shifts up to 3 pixels, peaks
    /// of at least 0.6.
    fn default() -> Self {
        Self {
            half_patch: 5,
            search: 3,
            min_correlation: 0.6,
        }
    }
}

/// A refined landmark.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refined {
    /// The ground point the frame pixel sees, local world frame, m.
    pub landmark: Vector3<f64>,
    /// How far it moved on the ground, m.
    pub shift_m: f64,
    /// The peak's normalised cross-correlation.
    pub correlation: f32,
}

/// Refines matches; holds the patch buffers, reused from match to match.
#[derive(Clone, Debug)]
pub struct PatchRefiner {
    options: RefineOptions,
    frame_patch: Vec<f32>,
    template_patch: Vec<f32>,
    scores: Vec<f32>,
}

impl PatchRefiner {
    /// A refiner with `options`, its buffers sized once.
    pub fn new(options: RefineOptions) -> Self {
        let side = 2 * options.half_patch + 1;
        let wide = side + 2 * options.search;
        let shifts = 2 * options.search + 1;
        Self {
            options,
            frame_patch: Vec::with_capacity(side * side),
            template_patch: Vec::with_capacity(wide * wide),
            scores: Vec::with_capacity(shifts * shifts),
        }
    }

    /// The settings.
    pub fn options(&self) -> &RefineOptions {
        &self.options
    }

    /// The ground point seen at frame pixel `pixel`, found around `landmark`
    /// in the world's template; `None` when the patch leaves the frame or the
    /// map, the correlation is weak, or its peak lies on the search window's
    /// edge (a shift larger than searched, or a wrong match).
    pub fn refine(
        &mut self,
        image: &GrayImage,
        world: &World,
        camera: &PinholeCamera,
        pose: &CameraPose,
        pixel: &Vector2<f64>,
        landmark: &Vector3<f64>,
    ) -> Option<Refined> {
        let g = world.template.geo.pixel;
        let h = self.options.half_patch as i64;
        let s = self.options.search as i64;
        let ground = |x: f64, y: f64| Vector3::new(x, y, world.height(x, y).unwrap_or(landmark.z));
        // Frame pixels per ground metre at the landmark (sec. 2's projection, linearised).
        let project = |x: f64, y: f64| camera.project(pose, &ground(x, y));
        let (east, west) = (
            project(landmark.x + g, landmark.y)?,
            project(landmark.x - g, landmark.y)?,
        );
        let (north, south) = (
            project(landmark.x, landmark.y + g)?,
            project(landmark.x, landmark.y - g)?,
        );
        let per_metre =
            Matrix2::from_columns(&[(east - west) / (2.0 * g), (north - south) / (2.0 * g)]);
        let to_image = per_metre / image.step;
        let centre = image.position_of(pixel);
        // The frame patch on the template's ground grid: offset (i, j)
        // template pixels east and north of the landmark.
        self.frame_patch.clear();
        for j in -h..=h {
            for i in -h..=h {
                let d = Vector2::new(i as f64 * g, j as f64 * g);
                self.frame_patch
                    .push(image.sample(&(centre + to_image * d))?);
            }
        }
        if !normalise(&mut self.frame_patch) {
            return None;
        }
        let wide = h + s;
        self.template_patch.clear();
        for j in -wide..=wide {
            for i in -wide..=wide {
                let (x, y) = (landmark.x + i as f64 * g, landmark.y + j as f64 * g);
                self.template_patch.push(world.template_value(x, y)? as f32);
            }
        }
        let (side, wide_side) = ((2 * h + 1) as usize, (2 * wide + 1) as usize);
        let shifts = (2 * s + 1) as usize;
        self.scores.clear();
        for b in 0..shifts {
            for a in 0..shifts {
                self.scores.push(correlation(
                    &self.frame_patch,
                    &self.template_patch,
                    side,
                    wide_side,
                    a + b * wide_side,
                ));
            }
        }
        let (best, &peak) = self
            .scores
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.total_cmp(y.1))?;
        let (a, b) = (best % shifts, best / shifts);
        if peak < self.options.min_correlation
            || a == 0
            || b == 0
            || a + 1 == shifts
            || b + 1 == shifts
        {
            return None;
        }
        let at = |a: usize, b: usize| self.scores[a + b * shifts];
        let da = vertex(at(a - 1, b), peak, at(a + 1, b));
        let db = vertex(at(a, b - 1), peak, at(a, b + 1));
        let shift = Vector2::new(
            (a as f64 - s as f64 + da) * g,
            (b as f64 - s as f64 + db) * g,
        );
        let (x, y) = (landmark.x + shift.x, landmark.y + shift.y);
        Some(Refined {
            landmark: Vector3::new(x, y, world.height(x, y)?),
            shift_m: shift.norm(),
            correlation: peak,
        })
    }
}

/// Makes `v` zero-mean with unit norm; `false` when it is flat.
fn normalise(v: &mut [f32]) -> bool {
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    let norm = v
        .iter()
        .map(|x| (x - mean) * (x - mean))
        .sum::<f32>()
        .sqrt();
    if norm.is_nan() || norm <= 1e-3 {
        return false;
    }
    v.iter_mut().for_each(|x| *x = (*x - mean) / norm);
    true
}

/// Normalised cross-correlation of the zero-mean unit `patch` (`side`
/// square) with the window of `wide` (rows of `wide_side`) whose first
/// value is at `origin`.
fn correlation(patch: &[f32], wide: &[f32], side: usize, wide_side: usize, origin: usize) -> f32 {
    let (mut sum, mut sum_sq, mut dot) = (0f32, 0f32, 0f32);
    for r in 0..side {
        let row = &wide[origin + r * wide_side..][..side];
        for (t, f) in row.iter().zip(&patch[r * side..][..side]) {
            sum += t;
            sum_sq += t * t;
            dot += t * f;
        }
    }
    let n = (side * side) as f32;
    let var = sum_sq - sum * sum / n;
    if var <= 1e-6 {
        return -1.0;
    }
    // The patch is zero-mean, so the window's mean drops out of the dot.
    dot / var.sqrt()
}

/// Offset of a parabola's vertex through `(-1, l)`, `(0, c)`, `(1, r)`,
/// within half a step.
fn vertex(l: f32, c: f32, r: f32) -> f64 {
    let curvature = l - 2.0 * c + r;
    if curvature >= 0.0 {
        return 0.0;
    }
    (0.5 * (l - r) / curvature).clamp(-0.5, 0.5) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parabola_vertex_is_found_between_samples() {
        // y = -(x - 0.3)²: at -1, 0, 1.
        let f = |x: f32| -(x - 0.3) * (x - 0.3);
        assert!((vertex(f(-1.0), f(0.0), f(1.0)) - 0.3).abs() < 1e-6);
        assert_eq!(vertex(1.0, 0.0, 1.0), 0.0, "a minimum is no peak");
    }

    #[test]
    fn correlation_of_a_patch_with_itself_is_one() {
        let mut patch: Vec<f32> = (0..9).map(|i| ((i * 7) % 5) as f32).collect();
        let wide = patch.clone();
        assert!(normalise(&mut patch));
        let c = correlation(&patch, &wide, 3, 3, 0);
        assert!((c - 1.0).abs() < 1e-5, "{c}");
    }
}
