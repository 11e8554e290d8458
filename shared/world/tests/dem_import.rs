//! Height models in another CRS and resolution: an analytic height field
//! sampled on a 1 arc-second latitude/longitude grid (EPSG:4326, like SRTM
//! and Copernicus tiles), written with GDAL, imported under orthophotos in
//! UTM 33N (EPSG:32633, like the Sentinel-2 pair). The imported heights must
//! match the field at the same ground points within the bilinear bound, and
//! each bad model must be refused with a message that says what and where.

use std::path::{Path, PathBuf};

use gdal::raster::Buffer;
use gdal::spatial_ref::SpatialRef;
use gdal::DriverManager;
use lodestar_world::dem::{import_dem, DemError};
use lodestar_world::{GeoTransform, Raster, World};

/// Field amplitude, m, and angular wavenumber, rad/m, in local
/// equirectangular metres about (LAT0, LON0).
const A: f64 = 25.0;
const K: f64 = std::f64::consts::TAU / 2000.0;
const LAT0: f64 = 52.8;
const LON0: f64 = 12.6;
/// Source posts: 1 arc-second.
const STEP: f64 = 1.0 / 3600.0;
const NODATA: f64 = -32768.0;

fn metres(lat: f64, lon: f64) -> (f64, f64) {
    (
        (lon - LON0) * 111_320.0 * LAT0.to_radians().cos(),
        (lat - LAT0) * 110_574.0,
    )
}

fn field(lat: f64, lon: f64) -> f64 {
    let (x, y) = metres(lat, lon);
    60.0 + A * (K * x).sin() * (K * y).cos()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-dem-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Orthophotos: 300 x 240 px at 10 m in UTM 33N, a texture of positive counts.
fn ortho() -> Raster<f32> {
    let (w, h) = (300, 240);
    Raster {
        width: w,
        height: h,
        data: (0..w * h)
            .map(|k| 500.0 + 200.0 * (((k % w) as f32 * 0.3).sin() + ((k / w) as f32 * 0.2).cos()))
            .collect(),
        geo: GeoTransform {
            origin_e: 335_440.0,
            origin_n: 5_862_000.0,
            pixel: 10.0,
        },
        crs_wkt: SpatialRef::from_epsg(32633).unwrap().to_wkt().unwrap(),
    }
}

/// The field on a 1" grid from (lon0, lat1) at the north-west corner,
/// `w x h` posts; `hole` marks posts to write as no-data; `crs` false writes
/// no projection.
fn write_dem(
    path: &Path,
    (lon0, lat1): (f64, f64),
    (w, h): (usize, usize),
    hole: &dyn Fn(usize, usize) -> bool,
    crs: bool,
) {
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver
        .create_with_band_type::<f32, _>(path, w, h, 1)
        .unwrap();
    ds.set_geo_transform(&[lon0, STEP, 0.0, lat1, 0.0, -STEP])
        .unwrap();
    if crs {
        ds.set_projection(&SpatialRef::from_epsg(4326).unwrap().to_wkt().unwrap())
            .unwrap();
    }
    let mut data = vec![0f32; w * h];
    for r in 0..h {
        for c in 0..w {
            // Pixel centres carry the samples.
            let (lon, lat) = (
                lon0 + (c as f64 + 0.5) * STEP,
                lat1 - (r as f64 + 0.5) * STEP,
            );
            data[r * w + c] = if hole(c, r) {
                NODATA as f32
            } else {
                field(lat, lon) as f32
            };
        }
    }
    let mut band = ds.rasterband(1).unwrap();
    band.set_no_data_value(Some(NODATA)).unwrap();
    band.write((0, 0), (w, h), &mut Buffer::new((w, h), data))
        .unwrap();
}

/// The orthophotos' lat/lon bounds (corners through PROJ), grown by `grow` degrees.
fn ortho_bounds(o: &Raster<f32>, grow: f64) -> (f64, f64, f64, f64) {
    let frame = lodestar_world::geo::GeoFrame::new(
        &lodestar_world::geo::crs_label(&o.crs_wkt),
        World::orthophoto_origin(o),
    )
    .unwrap();
    let (w, h) = (o.width as f64 * 10.0, o.height as f64 * 10.0);
    let corners: Vec<(f64, f64, f64)> = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
        .iter()
        .map(|&(x, y)| frame.to_wgs84(x, y, 0.0).unwrap())
        .collect();
    let lat0 = corners.iter().map(|c| c.0).fold(f64::MAX, f64::min);
    let lat1 = corners.iter().map(|c| c.0).fold(f64::MIN, f64::max);
    let lon0 = corners.iter().map(|c| c.1).fold(f64::MAX, f64::min);
    let lon1 = corners.iter().map(|c| c.1).fold(f64::MIN, f64::max);
    (lon0 - grow, lat0 - grow, lon1 + grow, lat1 + grow)
}

/// A DEM over the orthophotos with a margin of 10 posts.
fn covering_dem(path: &Path, hole: &dyn Fn(usize, usize) -> bool) -> (f64, f64) {
    let (lon0, lat0, lon1, lat1) = ortho_bounds(&ortho(), 10.0 * STEP);
    let (w, h) = (
        ((lon1 - lon0) / STEP).ceil() as usize,
        ((lat1 - lat0) / STEP).ceil() as usize,
    );
    write_dem(path, (lon0, lat1), (w, h), hole, true);
    (lon0, lat1)
}

/// Source post of a WGS 84 point in a DEM whose north-west corner is (lon0, lat1).
fn post_of(lat: f64, lon: f64, (lon0, lat1): (f64, f64)) -> (usize, usize) {
    (
        ((lon - lon0) / STEP) as usize,
        ((lat1 - lat) / STEP) as usize,
    )
}

#[test]
fn heights_match_the_source_field_within_the_bilinear_bound() {
    let dir = scratch("match");
    let path = dir.join("dem.tif");
    covering_dem(&path, &|_, _| false);
    let o = ortho();
    let origin = World::orthophoto_origin(&o);
    let imported = import_dem(&path, &o, origin).unwrap();
    assert!(imported.filled.is_empty());
    let s = imported.dem.geo.pixel;
    // 1" at 52.8 N is about 18.8 m east by 30.7 m north: posts of 10 m.
    assert_eq!(s, 10.0);
    let world = World::from_orthophotos_and_dem(&o, &o, imported.dem, "test").unwrap();
    let frame = world.geo_frame().unwrap();

    // The bound. The field is A sin(Kx) cos(Ky) in equirectangular metres,
    // whose second derivative along any direction is at most A (|K u| +
    // |K v|)² <= 2 A K² (unit u, v; 4 A K² allowing for UTM's rotation and
    // scale against these axes is ample). Bilinear interpolation on posts
    // hx, hy apart errs by at most (hx² Mxx + hy² Myy) / 8. The source posts
    // (dx, dy) in metres carry exact values; GDAL's bilinear onto the 10 m
    // posts adds that error; the world's bilinear sampling between the 10 m
    // posts adds the posts' error (a convex combination) and its own.
    let (dx, dy) = (STEP * 111_320.0 * LAT0.to_radians().cos(), STEP * 110_574.0);
    let m_axis = A * K * K;
    let source = (dx * dx + dy * dy) * m_axis / 8.0;
    let posts = 2.0 * s * s * 4.0 * m_axis / 8.0;
    // f32 storage of ~85 m heights: about 1e-5 m.
    let bound = source + posts + 1e-4;
    let (mut worst, mut sum, mut n) = (0f64, 0f64, 0usize);
    let (x0, y0, x1, y1) = world.local_extent();
    let mut y = y0 + s;
    while y < y1 - s {
        let mut x = x0 + s;
        while x < x1 - s {
            let got = world.height(x, y).unwrap();
            let (lat, lon, _) = frame.to_wgs84(x, y, 0.0).unwrap();
            let e = (got - field(lat, lon)).abs();
            worst = worst.max(e);
            sum += e * e;
            n += 1;
            x += 7.3;
        }
        y += 7.3;
    }
    println!(
        "{n} points: max error {worst:.4} m, RMS {:.4} m, bound {bound:.4} m (field amplitude {A} m)",
        (sum / n as f64).sqrt()
    );
    assert!(n > 10_000);
    assert!(
        worst <= bound,
        "max error {worst} m over the bound {bound} m"
    );
}

#[test]
fn a_model_that_stops_short_is_refused_with_how_much_and_where() {
    let dir = scratch("short");
    let path = dir.join("dem.tif");
    let o = ortho();
    let (lon0, lat0, lon1, lat1) = ortho_bounds(&o, 10.0 * STEP);
    // Only the west 70% of the longitudes: the east ~30% of the area is missing.
    let w = (0.7 * (lon1 - lon0) / STEP) as usize;
    let h = ((lat1 - lat0) / STEP).ceil() as usize;
    write_dem(&path, (lon0, lat1), (w, h), &|_, _| false, true);
    let err = import_dem(&path, &o, World::orthophoto_origin(&o)).unwrap_err();
    let text = err.to_string();
    println!("{text}");
    match err {
        // The DEM's west 70% of its longitudes (which reach 10 posts beyond
        // the area) leaves about 26% of the area uncovered; 20-33% allows
        // for the margin and UTM's skew.
        DemError::Uncovered { percent, .. } => {
            assert!((20.0..33.0).contains(&percent), "{percent}")
        }
        other => panic!("expected Uncovered, got {other}"),
    }
    assert!(text.contains("east edge"), "{text}");
    assert!(text.contains(&path.display().to_string()), "{text}");
}

#[test]
fn small_holes_are_filled_and_reported_large_ones_refused_with_where() {
    let o = ortho();
    let origin = World::orthophoto_origin(&o);
    let frame = lodestar_world::geo::GeoFrame::new("EPSG:32633", origin).unwrap();
    // A ground point inside the area, 1500 m east and 1200 m north of the origin.
    let (lat, lon, _) = frame.to_wgs84(1500.0, 1200.0, 0.0).unwrap();

    // Small: 2 x 2 posts of no-data.
    let dir = scratch("holes");
    let small = dir.join("small.tif");
    let b = ortho_bounds(&o, 10.0 * STEP);
    let (hc, hr) = post_of(lat, lon, (b.0, b.3));
    covering_dem(&small, &|c, r| {
        (hc..hc + 2).contains(&c) && (hr..hr + 2).contains(&r)
    });
    let imported = import_dem(&small, &o, origin).unwrap();
    assert_eq!(imported.filled.len(), 1, "{:?}", imported.filled);
    assert_eq!(imported.filled[0].posts, 4);
    let (fx, fy) = imported.filled[0].local;
    // Its reported centre is the hole's, which lies within one source post
    // (a diagonal of 36 m) south-east of the point the hole starts at.
    assert!((fx - 1500.0).hypot(fy - 1200.0) < 40.0, "{fx}, {fy}");
    let world = World::from_orthophotos_and_dem(&o, &o, imported.dem, "test").unwrap();
    // Heights over the filled hole: linear interpolation across a gap of 3
    // posts (93 m) errs by at most 2 A K² (93 m)² / 8 = 0.54 m on top of the
    // bilinear bound above (0.1 m).
    let mut worst = 0f64;
    for dy in [-30.0, -15.0, 0.0, 15.0, 30.0] {
        for dx in [-20.0, -10.0, 0.0, 10.0, 20.0] {
            let (x, y) = (1500.0 + dx, 1200.0 + dy);
            let (la, lo, _) = frame.to_wgs84(x, y, 0.0).unwrap();
            worst = worst.max((world.height(x, y).unwrap() - field(la, lo)).abs());
        }
    }
    println!("over the filled hole: max error {worst:.3} m");
    assert!(worst < 0.65, "{worst}");

    // Large: 12 x 12 posts, about 225 x 370 m.
    let large = dir.join("large.tif");
    covering_dem(&large, &|c, r| {
        (hc..hc + 12).contains(&c) && (hr..hr + 12).contains(&r)
    });
    let err = import_dem(&large, &o, origin).unwrap_err();
    let text = err.to_string();
    println!("{text}");
    match err {
        DemError::Hole {
            centre, cols, rows, ..
        } => {
            assert_eq!((cols, rows), (12, 12));
            // The hole's centre is 5 to 6 posts east and south of the point
            // (1500, 1200) it starts at: 5.5 posts, give or take half a post
            // (18 m diagonally) and UTM's 2 degree rotation (7 m).
            let (ex, ey) = (1500.0 + 5.5 * 18.8, 1200.0 - 5.5 * 30.7);
            assert!((centre.0 - ex).hypot(centre.1 - ey) < 31.0, "{centre:?}");
        }
        other => panic!("expected Hole, got {other}"),
    }
    assert!(text.contains("local x"), "{text}");

    // A hole outside the area does not matter: no-data in the margin.
    let margin = dir.join("margin.tif");
    covering_dem(&margin, &|c, r| c < 3 && r < 3);
    assert!(import_dem(&margin, &o, origin).unwrap().filled.is_empty());
}

#[test]
fn a_model_without_a_crs_is_refused() {
    let dir = scratch("nocrs");
    let path = dir.join("dem.tif");
    let o = ortho();
    let (lon0, lat0, lon1, lat1) = ortho_bounds(&o, 10.0 * STEP);
    let (w, h) = (
        ((lon1 - lon0) / STEP).ceil() as usize,
        ((lat1 - lat0) / STEP).ceil() as usize,
    );
    write_dem(&path, (lon0, lat1), (w, h), &|_, _| false, false);
    let err = import_dem(&path, &o, World::orthophoto_origin(&o)).unwrap_err();
    assert!(matches!(err, DemError::NoCrs { .. }), "{err}");
    let text = err.to_string();
    assert!(text.contains("no coordinate reference system"), "{text}");
}
