//! Worlds on disk: round trip through GDAL, and clear errors for missing,
//! unreadable or mismatched rasters.

use std::path::PathBuf;

use lodestar_world::generate::{generate_world, WorldSpec};
use lodestar_world::{write_geotiff, RasterFileError, World, WorldError};

fn small_spec(seed: u64) -> WorldSpec {
    WorldSpec {
        seed,
        extent: (0.0, 0.0, 1600.0, 1200.0),
        ..Default::default()
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lodestar-world-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_generated_world_round_trips_through_geotiff() {
    let world = generate_world(&small_spec(4), &|_, _| {}).unwrap();
    assert_eq!((world.dem.width, world.dem.height), (800, 600));
    let dir = temp_dir("roundtrip");
    world.save(&dir).unwrap();
    let back = World::load(&dir).unwrap();
    assert_eq!(back.dem.data, world.dem.data);
    assert_eq!(back.template.data, world.template.data);
    assert_eq!(back.camera.data, world.camera.data);
    assert_eq!(back.dem.geo, world.dem.geo);
    assert_eq!(back.manifest, world.manifest);
    // Local frame: the extent is where it was asked to be (pixel centres).
    let (x0, y0, x1, y1) = back.local_extent();
    assert!(
        (x0 - 1.0).abs() < 1e-9
            && (y0 - 1.0).abs() < 1e-9
            && (x1 - 1599.0).abs() < 1e-9
            && (y1 - 1199.0).abs() < 1e-9
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn generation_is_deterministic_and_seed_dependent() {
    let a = generate_world(&small_spec(5), &|_, _| {}).unwrap();
    let b = generate_world(&small_spec(5), &|_, _| {}).unwrap();
    let c = generate_world(&small_spec(6), &|_, _| {}).unwrap();
    assert_eq!(a.camera.data, b.camera.data);
    assert_ne!(a.dem.data, c.dem.data);
}

#[test]
fn the_default_world_has_real_relief_and_two_different_orthophotos() {
    // A 6 km square of the default world: relief of several hundred metres.
    let spec = WorldSpec {
        extent: (0.0, -3000.0, 6000.0, 3000.0),
        pixel: 8.0,
        ..Default::default()
    };
    let w = generate_world(&spec, &|_, _| {}).unwrap();
    let (lo, hi) = w.height_range();
    assert!(hi - lo > 250.0, "relief {:.0} m", hi - lo);
    // The two sides correlate (same ground) but are far from identical.
    let (t, c) = (&w.template.data, &w.camera.data);
    let n = t.len() as f64;
    let mean = |v: &[u8]| v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let (mt, mc) = (mean(t), mean(c));
    let cov: f64 = t
        .iter()
        .zip(c)
        .map(|(&a, &b)| (a as f64 - mt) * (b as f64 - mc))
        .sum::<f64>()
        / n;
    let sd = |v: &[u8], m: f64| (v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n).sqrt();
    let corr = cov / (sd(t, mt) * sd(c, mc));
    assert!(
        (0.3..0.95).contains(&corr),
        "template/camera correlation {corr:.2}"
    );
    let mad = t
        .iter()
        .zip(c)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .sum::<f64>()
        / n;
    assert!(mad > 10.0, "mean absolute difference {mad:.1} DN");
}

#[test]
fn missing_and_unreadable_rasters_are_named() {
    let world = generate_world(&small_spec(7), &|_, _| {}).unwrap();
    let dir = temp_dir("missing");
    world.save(&dir).unwrap();
    std::fs::remove_file(dir.join("camera.tif")).unwrap();
    match World::load(&dir) {
        Err(WorldError::Raster(RasterFileError::Missing { path })) => {
            assert!(path.ends_with("camera.tif"))
        }
        other => panic!("{other:?}"),
    }
    std::fs::write(dir.join("camera.tif"), b"this is not a GeoTIFF").unwrap();
    match World::load(&dir) {
        Err(e @ WorldError::Raster(RasterFileError::Unreadable { .. })) => {
            assert!(e.to_string().contains("camera.tif"), "{e}")
        }
        other => panic!("{other:?}"),
    }
    std::fs::remove_file(dir.join("world.json")).unwrap();
    assert!(matches!(
        World::load(&dir),
        Err(WorldError::Manifest { .. })
    ));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn mismatched_crs_or_extent_is_refused() {
    let world = generate_world(&small_spec(8), &|_, _| {}).unwrap();
    let dir = temp_dir("mismatch");
    world.save(&dir).unwrap();
    // Camera side in another CRS (WGS 84 geographic).
    let mut other = world.camera.clone();
    other.crs_wkt = gdal::spatial_ref::SpatialRef::from_epsg(4326)
        .unwrap()
        .to_wkt()
        .unwrap();
    write_geotiff(&dir.join("camera.tif"), &other).unwrap();
    assert!(matches!(
        World::load(&dir),
        Err(WorldError::CrsMismatch { .. })
    ));
    // Camera side shifted 500 m east.
    let mut shifted = world.camera.clone();
    shifted.geo.origin_e += 500.0;
    write_geotiff(&dir.join("camera.tif"), &shifted).unwrap();
    match World::load(&dir) {
        Err(e @ WorldError::ExtentMismatch { .. }) => {
            assert!(e.to_string().contains("camera"), "{e}")
        }
        other => panic!("{other:?}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_raster_too_large_to_hold_is_refused_before_it_is_read() {
    use gdal::raster::RasterCreationOptions;
    use gdal::DriverManager;
    // 40000 x 30000 = 1.2e9 pixels, over the 2^30 cap; sparse, so the file
    // holds no tiles and costs nothing to make.
    let dir = temp_dir("huge");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("huge.tif");
    let options = RasterCreationOptions::from_iter(["TILED=YES", "SPARSE_OK=TRUE", "BIGTIFF=YES"]);
    {
        let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
        let mut ds = driver
            .create_with_band_type_with_options::<u8, _>(&path, 40_000, 30_000, 1, &options)
            .unwrap();
        ds.set_geo_transform(&[500_000.0, 1.0, 0.0, 5_800_000.0, 0.0, -1.0])
            .unwrap();
        ds.set_projection(
            &gdal::spatial_ref::SpatialRef::from_epsg(32633)
                .unwrap()
                .to_wkt()
                .unwrap(),
        )
        .unwrap();
    }
    assert!(std::fs::metadata(&path).unwrap().len() < 10_000_000);
    let err = lodestar_world::read_geotiff::<u8>(&path).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, RasterFileError::Unsupported { .. }), "{text}");
    assert!(
        text.contains("huge.tif") && text.contains("40000 x 30000") && text.contains("crop"),
        "{text}"
    );
}
