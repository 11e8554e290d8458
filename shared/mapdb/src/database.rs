//! Building and querying the landmark database.

use lodestar_features::{DescriptorFamily, Detector, DetectorKind, FeatureError};
use lodestar_world::World;
use nalgebra::Vector3;
use opencv::core::{self as cv, Mat};
use opencv::prelude::*;

/// A ground rectangle in the local frame, m.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Area {
    /// West edge.
    pub x0: f64,
    /// South edge.
    pub y0: f64,
    /// East edge.
    pub x1: f64,
    /// North edge.
    pub y1: f64,
}

impl Area {
    /// True when `(x, y)` is inside.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.x0 && x <= self.x1 && y >= self.y0 && y <= self.y1
    }
}

/// One landmark: a template feature point lifted onto the terrain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Landmark {
    /// Local world position, m.
    pub position: Vector3<f64>,
    /// Detector response.
    pub response: f32,
}

/// How to build a map.
#[derive(Clone, Copy, Debug)]
pub struct BuildOptions {
    /// The detector (ASIFT by default: built offline).
    pub detector: DetectorKind,
    /// Features kept per square kilometre of area.
    pub features_per_km2: usize,
    /// Side of the index cells, m.
    pub cell_size: f64,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            detector: DetectorKind::Asift,
            features_per_km2: 4000,
            cell_size: 200.0,
        }
    }
}

/// Where a map's world lies on the Earth and what its template is like,
/// carried in the map file (format version 2), so that a map alone can
/// report a fix in WGS 84 (`lodestar locate`).
#[derive(Clone, Debug, PartialEq)]
pub struct MapGeoref {
    /// The world's CRS as `world.json` gives it (`EPSG:NNNN` or WKT).
    pub crs: String,
    /// CRS easting and northing of local (0, 0).
    pub local_origin: [f64; 2],
    /// Ground size of a template pixel, m.
    pub template_gsd: f64,
    /// Lowest and highest terrain height of the world, m.
    pub heights: (f64, f64),
}

impl MapGeoref {
    /// The geo-reference of `world`.
    pub fn of(world: &World) -> Self {
        Self {
            crs: world.manifest.crs.clone(),
            local_origin: world.manifest.local_origin,
            template_gsd: world.template.geo.pixel,
            heights: world.height_range(),
        }
    }
}

/// The map database in memory.
#[derive(Clone, PartialEq)]
pub struct MapDatabase {
    /// Detector the map was built with.
    pub detector: DetectorKind,
    /// Fingerprint of the world it was built from.
    pub world_fingerprint: u64,
    /// Landmarks, sorted by index cell.
    pub landmarks: Vec<Landmark>,
    /// Descriptors, one row per landmark, in the family's layout.
    pub descriptors: Vec<u8>,
    /// Index cell side, m.
    pub cell_size: f64,
    /// South-west corner of the index grid.
    pub grid_origin: (f64, f64),
    /// Cells along x and y.
    pub grid_size: (u32, u32),
    /// `cell_starts[c]..cell_starts[c+1]` are the landmarks of cell `c` (row-major from south-west).
    pub cell_starts: Vec<u32>,
    /// The world's geo-reference; `None` for a map file of format version 1.
    pub georef: Option<MapGeoref>,
}

impl std::fmt::Debug for MapDatabase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapDatabase")
            .field("detector", &self.detector)
            .field("landmarks", &self.landmarks.len())
            .field("grid_size", &self.grid_size)
            .finish()
    }
}

impl MapDatabase {
    /// Descriptor family of the landmarks.
    pub fn family(&self) -> DescriptorFamily {
        self.detector.family()
    }

    /// Builds the map of `areas` of `world`'s template orthophoto;
    /// `progress(done, total)` after each area.
    pub fn build(
        world: &World,
        areas: &[Area],
        options: &BuildOptions,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Self, FeatureError> {
        let family = options.detector.family();
        let mut landmarks = Vec::new();
        let mut descriptors: Vec<u8> = Vec::new();
        let t = &world.template;
        for (done, area) in areas.iter().enumerate() {
            // Template pixels covering the area.
            let (e0, n1) = world.to_crs(area.x0, area.y1);
            let (e1, n0) = world.to_crs(area.x1, area.y0);
            let (c0, r0) = t.to_pixel(e0, n1);
            let (c1, r1) = t.to_pixel(e1, n0);
            let (c0, r0) = (c0.floor().max(0.0) as usize, r0.floor().max(0.0) as usize);
            let (c1, r1) = (
                (c1.ceil() as usize).min(t.width),
                (r1.ceil() as usize).min(t.height),
            );
            if c1 <= c0 + 16 || r1 <= r0 + 16 {
                progress(done + 1, areas.len());
                continue;
            }
            let (w, h) = (c1 - c0, r1 - r0);
            let mut crop = Vec::with_capacity(w * h);
            for r in r0..r1 {
                crop.extend_from_slice(&t.data[r * t.width + c0..r * t.width + c1]);
            }
            let km2 = (area.x1 - area.x0) * (area.y1 - area.y0) / 1e6;
            let mut detector = Detector::new(
                options.detector,
                ((km2 * options.features_per_km2 as f64) as usize).max(100),
            )?;
            let features = detector.detect(&crop, w, h)?;
            for (i, p) in features.points.iter().enumerate() {
                // Pixel coordinates of OpenCV keypoints: (0, 0) is the centre of the first pixel.
                let (e, n) = t.to_crs(c0 as f64 + p.x + 0.5, r0 as f64 + p.y + 0.5);
                let (x, y) = world.to_local(e, n);
                let Some(z) = world.height(x, y) else {
                    continue;
                };
                if !area.contains(x, y) {
                    continue;
                }
                landmarks.push(Landmark {
                    position: Vector3::new(x, y, z),
                    response: features.responses[i],
                });
                descriptors.extend_from_slice(features.descriptor_bytes(i)?);
            }
            progress(done + 1, areas.len());
        }
        let mut map = Self::indexed(
            options.detector,
            crate::world_fingerprint(world),
            landmarks,
            descriptors,
            family.bytes(),
            options.cell_size,
        );
        map.georef = Some(MapGeoref::of(world));
        Ok(map)
    }

    /// Sorts landmarks into the grid index.
    pub(crate) fn indexed(
        detector: DetectorKind,
        world_fingerprint: u64,
        landmarks: Vec<Landmark>,
        descriptors: Vec<u8>,
        bytes: usize,
        cell_size: f64,
    ) -> Self {
        let (mut x0, mut y0, mut x1, mut y1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for l in &landmarks {
            x0 = x0.min(l.position.x);
            y0 = y0.min(l.position.y);
            x1 = x1.max(l.position.x);
            y1 = y1.max(l.position.y);
        }
        if landmarks.is_empty() {
            (x0, y0, x1, y1) = (0.0, 0.0, 0.0, 0.0);
        }
        let nx = (((x1 - x0) / cell_size).floor() as u32 + 1).max(1);
        let ny = (((y1 - y0) / cell_size).floor() as u32 + 1).max(1);
        let cell_of = |l: &Landmark| {
            let cx = (((l.position.x - x0) / cell_size) as u32).min(nx - 1);
            let cy = (((l.position.y - y0) / cell_size) as u32).min(ny - 1);
            (cy * nx + cx) as usize
        };
        let mut order: Vec<usize> = (0..landmarks.len()).collect();
        order.sort_by_key(|&i| cell_of(&landmarks[i]));
        let mut cell_starts = vec![0u32; (nx * ny) as usize + 1];
        for l in &landmarks {
            cell_starts[cell_of(l) + 1] += 1;
        }
        for c in 1..cell_starts.len() {
            cell_starts[c] += cell_starts[c - 1];
        }
        let sorted_landmarks = order.iter().map(|&i| landmarks[i]).collect();
        let mut sorted_descriptors = Vec::with_capacity(descriptors.len());
        for &i in &order {
            sorted_descriptors.extend_from_slice(&descriptors[i * bytes..(i + 1) * bytes]);
        }
        Self {
            detector,
            world_fingerprint,
            landmarks: sorted_landmarks,
            descriptors: sorted_descriptors,
            cell_size,
            grid_origin: (x0, y0),
            grid_size: (nx, ny),
            cell_starts,
            georef: None,
        }
    }

    /// Indices of the landmarks inside `area` (whole cells are scanned, then filtered).
    pub fn candidates(&self, area: &Area) -> Vec<usize> {
        let mut out = Vec::new();
        self.candidates_into(area, &mut out);
        out
    }

    /// [`MapDatabase::candidates`] into `out` (cleared first), reusing its capacity.
    pub fn candidates_into(&self, area: &Area, out: &mut Vec<usize>) {
        out.clear();
        let (nx, ny) = self.grid_size;
        let cell = |v: f64, o: f64, n: u32| {
            (((v - o) / self.cell_size).floor().max(0.0) as u32).min(n - 1)
        };
        if self.landmarks.is_empty() {
            return;
        }
        let (cx0, cx1) = (
            cell(area.x0, self.grid_origin.0, nx),
            cell(area.x1, self.grid_origin.0, nx),
        );
        let (cy0, cy1) = (
            cell(area.y0, self.grid_origin.1, ny),
            cell(area.y1, self.grid_origin.1, ny),
        );
        for cy in cy0..=cy1 {
            for cx in cx0..=cx1 {
                let c = (cy * nx + cx) as usize;
                for i in self.cell_starts[c] as usize..self.cell_starts[c + 1] as usize {
                    let p = self.landmarks[i].position;
                    if area.contains(p.x, p.y) {
                        out.push(i);
                    }
                }
            }
        }
    }

    /// The descriptors of `indices` as an OpenCV matrix, one row each.
    pub fn descriptor_mat(&self, indices: &[usize]) -> opencv::Result<Mat> {
        let family = self.family();
        let bytes = family.bytes();
        let mut data = Vec::with_capacity(indices.len() * bytes);
        for &i in indices {
            data.extend_from_slice(&self.descriptors[i * bytes..(i + 1) * bytes]);
        }
        let mut mat = Mat::new_rows_cols_with_default(
            indices.len() as i32,
            family.columns(),
            family.mat_type(),
            cv::Scalar::all(0.0),
        )?;
        mat.data_bytes_mut()?.copy_from_slice(&data);
        Ok(mat)
    }
}
