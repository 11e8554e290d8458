//! The default world, generated deterministically from a seed.
//!
//! Terrain: two fractal noise fields (broad hills and sharper ridges) give
//! several hundred metres of relief; the lowest ground holds lakes. Land
//! cover: fields as jittered Voronoi cells (each with its own brightness,
//! row direction and spacing, separated by darker hedges), forests where a
//! low-frequency noise field is high, a road network along the edges of
//! coarse Voronoi cells, villages of small buildings around some coarse
//! sites, and water. Texture therefore exists from metres (crop rows, roofs,
//! canopy) to kilometres (fields, forests, hills).
//!
//! The two orthophotos share the land cover and differ the way two
//! satellites' do: sun azimuth and elevation (hillshade), season (every field
//! brighter or darker, 15% of fields replanted with another crop and row
//! direction), sensor response (gain and gamma), blur, noise, and clouds with
//! their shadows on the camera side only.

use crate::io::epsg_wkt;
use crate::noise::{fbm, hash01, value_noise, voronoi};
use crate::raster::{GeoTransform, Raster};
use crate::world::{World, WorldManifest};

/// What world to make.
#[derive(Clone, Debug)]
pub struct WorldSpec {
    /// The seed.
    pub seed: u64,
    /// Local extent `(x0, y0, x1, y1)`, m.
    pub extent: (f64, f64, f64, f64),
    /// Pixel size, m.
    pub pixel: f64,
    /// Relief scale, m (heights span roughly 0.1 to 1.1 times this).
    pub relief: f64,
    /// CRS easting and northing of the local origin.
    pub local_origin: [f64; 2],
    /// EPSG code of the projected CRS.
    pub epsg: u32,
}

impl Default for WorldSpec {
    /// 12 km x 12 km at 2 m per pixel around the default route (local x from
    /// -1 to 11 km, y from -6 to 6 km), UTM zone 33N.
    fn default() -> Self {
        Self {
            seed: 1,
            extent: (-1000.0, -6000.0, 11_000.0, 6000.0),
            pixel: 2.0,
            relief: 400.0,
            local_origin: [400_000.0, 5_850_000.0],
            epsg: 32633,
        }
    }
}

/// Per-seed sub-streams, so each feature has its own noise.
struct Seeds {
    hills: u64,
    ridges: u64,
    forest: u64,
    roads: u64,
    fields: u64,
    canopy: u64,
    clouds: u64,
    texture: u64,
    noise: u64,
}

impl Seeds {
    fn new(seed: u64) -> Self {
        let s = |k: u64| crate::noise::hash(seed as i64, k as i64, 0x5eed);
        Self {
            hills: s(1),
            ridges: s(2),
            forest: s(3),
            roads: s(4),
            fields: s(5),
            canopy: s(6),
            clouds: s(7),
            texture: s(8),
            noise: s(9),
        }
    }
}

/// The continuous terrain the height model samples, at local `(x, y)`, m:
/// the ground truth that tests compare interpolated heights against.
pub fn terrain_height(spec: &WorldSpec, x: f64, y: f64) -> f64 {
    let seeds = Seeds::new(spec.seed);
    raw_height(x, y, spec.relief, &seeds).max(water_level(spec.relief))
}

/// Terrain height before lakes are flattened, m.
fn raw_height(x: f64, y: f64, relief: f64, seeds: &Seeds) -> f64 {
    let hills = fbm(x / 5000.0, y / 5000.0, seeds.hills, 5);
    let ridge = 1.0 - fbm(x / 2200.0, y / 2200.0, seeds.ridges, 4).abs();
    relief * (0.55 + 0.55 * hills + 0.35 * (ridge * ridge - 0.45))
}

fn water_level(relief: f64) -> f64 {
    0.18 * relief
}

/// Albedos `(template, camera)` of the land cover at `(x, y)`, in `[0, 1]`.
fn albedo(x: f64, y: f64, h_raw: f64, relief: f64, seeds: &Seeds) -> (f64, f64) {
    let fine = 0.03 * value_noise(x / 1.7, y / 1.7, seeds.texture);
    if h_raw < water_level(relief) {
        let ripple = 0.01 * value_noise(x / 25.0, y / 25.0, seeds.texture);
        return (0.07 + ripple, 0.09 + ripple);
    }
    // Roads along coarse cell edges, 7 m wide.
    let coarse = voronoi(x, y, 1800.0, seeds.roads);
    if coarse.d2 - coarse.d1 < 7.0 {
        return (0.72 + fine, 0.68 + fine);
    }
    // Villages around a third of the coarse sites.
    let village = hash01(coarse.id as i64, 17, seeds.roads) < 0.33;
    if village && coarse.d1 < 320.0 {
        let cell = 26.0;
        let (i, j) = ((x / cell).floor() as i64, (y / cell).floor() as i64);
        let (u, v) = (x / cell - i as f64, y / cell - j as f64);
        let size = 0.35 + 0.3 * hash01(i, j, seeds.texture);
        let roof = 0.25 + 0.65 * hash01(j, i, seeds.texture);
        let inside = (u - 0.5).abs() < size * 0.5 && (v - 0.5).abs() < size * 0.5 * 1.3;
        let a = if inside { roof } else { 0.45 + fine };
        return (a, a);
    }
    // Forests.
    if fbm(x / 1300.0, y / 1300.0, seeds.forest, 4) > 0.22 {
        let canopy = 0.08 * fbm(x / 6.0, y / 6.0, seeds.canopy, 3);
        return (0.16 + canopy, 0.19 + canopy);
    }
    // Fields with hedges.
    let field = voronoi(x, y, 260.0, seeds.fields);
    if field.d2 - field.d1 < 3.0 {
        return (0.22 + fine, 0.24 + fine);
    }
    let id = field.id as i64;
    let crop = |salt: i64| hash01(id, salt, seeds.fields);
    let rows = |theta: f64, period: f64| {
        let (s, c) = theta.sin_cos();
        0.06 * (std::f64::consts::TAU * (x * c + y * s) / period).sin()
    };
    let base = 0.3 + 0.4 * crop(1);
    let template = base + rows(std::f64::consts::PI * crop(2), 6.0 + 8.0 * crop(3)) + fine;
    let camera = if crop(4) < 0.15 {
        // Replanted: another crop, another row direction.
        0.3 + 0.4 * crop(5) + rows(std::f64::consts::PI * crop(6), 6.0 + 8.0 * crop(7)) + fine
    } else {
        // Same crop, another season.
        base * (0.85 + 0.3 * crop(8))
            + rows(std::f64::consts::PI * crop(2), 6.0 + 8.0 * crop(3))
            + fine
    };
    (template, camera)
}

/// Lambertian hillshade for a sun at `azimuth` (from north, clockwise) and
/// `elevation`, normalised so flat ground is 1.
fn hillshade(dzdx: f64, dzdy: f64, azimuth: f64, elevation: f64) -> f64 {
    let normal = [-dzdx, -dzdy, 1.0];
    let len = (normal[0] * normal[0] + normal[1] * normal[1] + 1.0).sqrt();
    let sun = [
        azimuth.sin() * elevation.cos(),
        azimuth.cos() * elevation.cos(),
        elevation.sin(),
    ];
    let cos = (normal[0] * sun[0] + normal[1] * sun[1] + normal[2] * sun[2]) / len;
    let ambient = 0.35;
    (ambient + (1.0 - ambient) * cos.max(0.0)) / (ambient + (1.0 - ambient) * elevation.sin())
}

/// Runs `f(row, row_slice)` over the rows of `data` on two threads.
fn rows_parallel<T: Send>(data: &mut [T], width: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let height = data.len() / width;
    let half = height.div_ceil(2);
    let (top, bottom) = data.split_at_mut((half * width).min(data.len()));
    std::thread::scope(|s| {
        let f = &f;
        s.spawn(move || {
            for (r, row) in top.chunks_mut(width).enumerate() {
                f(r, row);
            }
        });
        for (r, row) in bottom.chunks_mut(width).enumerate() {
            f(half + r, row);
        }
    });
}

/// Generates the world of `spec`; `progress(done, total)` is called after each step.
pub fn generate_world(spec: &WorldSpec, progress: &dyn Fn(usize, usize)) -> Result<World, String> {
    let (x0, y0, x1, y1) = spec.extent;
    if !(spec.pixel > 0.0 && x1 > x0 && y1 > y0) {
        return Err(format!(
            "invalid world extent {:?} or pixel size {}",
            spec.extent, spec.pixel
        ));
    }
    let width = ((x1 - x0) / spec.pixel).round() as usize;
    let height = ((y1 - y0) / spec.pixel).round() as usize;
    let geo = GeoTransform {
        origin_e: spec.local_origin[0] + x0,
        origin_n: spec.local_origin[1] + y1,
        pixel: spec.pixel,
    };
    let crs_wkt = epsg_wkt(spec.epsg)?;
    let seeds = Seeds::new(spec.seed);
    let relief = spec.relief;
    let p = spec.pixel;
    let local = |c: usize, r: usize| (x0 + (c as f64 + 0.5) * p, y1 - (r as f64 + 0.5) * p);
    let total = 4;

    // 1. Height model, lakes flat at the water level.
    let mut dem = vec![0f32; width * height];
    rows_parallel(&mut dem, width, |r, row| {
        for (c, v) in row.iter_mut().enumerate() {
            let (x, y) = local(c, r);
            *v = raw_height(x, y, relief, &seeds).max(water_level(relief)) as f32;
        }
    });
    progress(1, total);

    // 2. Both orthophotos: land cover albedo times each sun's hillshade.
    let (sun_t, sun_c) = (
        (135f64.to_radians(), 45f64.to_radians()),
        (225f64.to_radians(), 30f64.to_radians()),
    );
    let mut shaded = vec![(0f32, 0f32); width * height];
    let dem_ref = &dem;
    rows_parallel(&mut shaded, width, |r, row| {
        for (c, v) in row.iter_mut().enumerate() {
            let (x, y) = local(c, r);
            let at = |cc: usize, rr: usize| {
                dem_ref[rr.min(height - 1) * width + cc.min(width - 1)] as f64
            };
            let dzdx = (at(c + 1, r) - at(c.saturating_sub(1), r)) / (2.0 * p);
            let dzdy = (at(c, r.saturating_sub(1)) - at(c, r + 1)) / (2.0 * p);
            let (at_t, at_c) = albedo(x, y, raw_height(x, y, relief, &seeds), relief, &seeds);
            let t = at_t * hillshade(dzdx, dzdy, sun_t.0, sun_t.1);
            let cam = at_c * hillshade(dzdx, dzdy, sun_c.0, sun_c.1);
            *v = (t as f32, cam as f32);
        }
    });
    progress(2, total);

    // 3. Camera side: sensor response and clouds with their shadows.
    let to_u8 = |v: f64| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    let template: Vec<u8> = shaded
        .iter()
        .map(|&(t, _)| to_u8(t as f64 * 0.95))
        .collect();
    let mut camera_f = vec![0f32; width * height];
    let shaded_ref = &shaded;
    rows_parallel(&mut camera_f, width, |r, row| {
        for (c, v) in row.iter_mut().enumerate() {
            let (x, y) = local(c, r);
            let cloud_at = |x: f64, y: f64| {
                let n = fbm(x / 900.0, y / 900.0, seeds.clouds, 5);
                let t = ((n - 0.32) / 0.25).clamp(0.0, 1.0);
                t * t * (3.0 - 2.0 * t)
            };
            let base = (shaded_ref[r * width + c].1 as f64).max(0.0);
            let sensor = 1.08 * base.powf(0.85) - 0.02;
            let shadow = cloud_at(x + 260.0, y + 260.0);
            let cover = cloud_at(x, y);
            let lit = sensor * (1.0 - 0.45 * shadow);
            *v = (lit * (1.0 - cover)
                + (0.9 + 0.05 * fbm(x / 40.0, y / 40.0, seeds.clouds, 2)) * cover)
                as f32;
        }
    });
    progress(3, total);

    // 4. Blur (separable Gaussian, sigma 0.8 px) and sensor noise.
    let kernel = {
        let k: Vec<f64> = (-2..=2)
            .map(|i: i32| (-(i * i) as f64 / (2.0 * 0.64)).exp())
            .collect();
        let s: f64 = k.iter().sum();
        k.into_iter().map(|v| v / s).collect::<Vec<_>>()
    };
    let mut horizontal = vec![0f32; width * height];
    let cam_ref = &camera_f;
    rows_parallel(&mut horizontal, width, |r, row| {
        for (c, v) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (k, w) in kernel.iter().enumerate() {
                let cc = (c as i64 + k as i64 - 2).clamp(0, width as i64 - 1) as usize;
                acc += w * cam_ref[r * width + cc] as f64;
            }
            *v = acc as f32;
        }
    });
    let mut camera = vec![0u8; width * height];
    let hor_ref = &horizontal;
    rows_parallel(&mut camera, width, |r, row| {
        for (c, v) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (k, w) in kernel.iter().enumerate() {
                let rr = (r as i64 + k as i64 - 2).clamp(0, height as i64 - 1) as usize;
                acc += w * hor_ref[rr * width + c] as f64;
            }
            // Two uniform draws summed: roughly Gaussian, sigma about 3 DN.
            let n = hash01(c as i64, r as i64, seeds.noise)
                + hash01(r as i64, c as i64, seeds.noise)
                - 1.0;
            *v = to_u8(acc + n * 7.3 / 255.0);
        }
    });
    progress(4, total);

    let raster = |data| Raster {
        width,
        height,
        data,
        geo,
        crs_wkt: crs_wkt.clone(),
    };
    Ok(World {
        manifest: WorldManifest {
            version: 1,
            crs: format!("EPSG:{}", spec.epsg),
            local_origin: spec.local_origin,
            dem: "dem.tif".into(),
            template: "template.tif".into(),
            camera: "camera.tif".into(),
            seed: Some(spec.seed),
            description: format!(
                "lodestar generated world, seed {}, {:.1} x {:.1} km at {} m per pixel",
                spec.seed,
                (x1 - x0) / 1000.0,
                (y1 - y0) / 1000.0,
                spec.pixel
            ),
        },
        dem: Raster {
            width,
            height,
            data: dem,
            geo,
            crs_wkt: crs_wkt.clone(),
        },
        template: raster(template),
        camera: raster(camera),
    })
}
