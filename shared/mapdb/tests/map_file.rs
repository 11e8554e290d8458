//! The map file: round trip, and a clear error for every way it can be wrong.

use lodestar_features::DetectorKind;
use lodestar_mapdb::{world_fingerprint, Area, BuildOptions, MapDatabase, MapFileError};
use lodestar_world::generate::{generate_world, WorldSpec};

fn small_world(seed: u64) -> lodestar_world::World {
    let spec = WorldSpec {
        seed,
        extent: (0.0, 0.0, 1200.0, 1000.0),
        ..Default::default()
    };
    generate_world(&spec, &|_, _| {}).unwrap()
}

fn map_of(world: &lodestar_world::World) -> MapDatabase {
    let area = Area {
        x0: 100.0,
        y0: 100.0,
        x1: 1100.0,
        y1: 900.0,
    };
    let options = BuildOptions {
        detector: DetectorKind::Orb,
        ..Default::default()
    };
    MapDatabase::build(world, &[area], &options, &|_, _| {}).unwrap()
}

fn temp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("lodestar-map-{name}-{}.ldmap", std::process::id()))
}

#[test]
fn round_trip_and_spatial_index() {
    let world = small_world(11);
    let map = map_of(&world);
    // Measured 2,438 landmarks on this world and area; 500 still gives the
    // index query below a few hundred to return.
    assert!(map.landmarks.len() > 500);
    let path = temp("roundtrip");
    map.save(&path).unwrap();
    let back = MapDatabase::load(&path, Some(world_fingerprint(&world))).unwrap();
    assert_eq!(back.landmarks, map.landmarks);
    assert_eq!(back.descriptors, map.descriptors);
    assert_eq!(back.cell_starts, map.cell_starts);
    // The map carries its world's geo-reference, so it alone can report WGS 84.
    let georef = back.georef.clone().expect("a version 2 map has its georef");
    assert_eq!(georef, lodestar_mapdb::MapGeoref::of(&world));
    assert_eq!(georef.crs, "EPSG:32633");
    // The index returns exactly the landmarks inside a query box.
    let q = Area {
        x0: 300.0,
        y0: 250.0,
        x1: 640.0,
        y1: 700.0,
    };
    let mut got = back.candidates(&q);
    got.sort();
    let expected: Vec<usize> = (0..back.landmarks.len())
        .filter(|&i| q.contains(back.landmarks[i].position.x, back.landmarks[i].position.y))
        .collect();
    assert_eq!(got, expected);
    let _ = std::fs::remove_file(&path);
}

#[test]
fn corrupt_truncated_foreign_and_mismatched_files_are_refused() {
    let world = small_world(12);
    let map = map_of(&world);
    let path = temp("bad");
    map.save(&path).unwrap();
    let good = std::fs::read(&path).unwrap();

    let mut flipped = good.clone();
    let middle = flipped.len() / 2;
    flipped[middle] ^= 0x40;
    std::fs::write(&path, &flipped).unwrap();
    assert!(matches!(
        MapDatabase::load(&path, None),
        Err(MapFileError::Checksum { .. })
    ));

    std::fs::write(&path, &good[..good.len() - 1000]).unwrap();
    let e = MapDatabase::load(&path, None).unwrap_err();
    assert!(matches!(e, MapFileError::Truncated { .. }), "{e}");
    assert!(e.to_string().contains("truncated"));

    std::fs::write(&path, b"GIF89a not a map at all, not at all").unwrap();
    assert!(matches!(
        MapDatabase::load(&path, None),
        Err(MapFileError::BadMagic { .. })
    ));

    std::fs::write(&path, &good).unwrap();
    let other = small_world(13);
    let e = MapDatabase::load(&path, Some(world_fingerprint(&other))).unwrap_err();
    assert!(matches!(e, MapFileError::WorldMismatch { .. }), "{e}");

    let missing = temp("missing-file");
    assert!(matches!(
        MapDatabase::load(&missing, None),
        Err(MapFileError::Io { .. })
    ));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn version_1_files_still_load_without_a_georef() {
    let world = small_world(14);
    let map = map_of(&world);
    let path = temp("v1");
    map.save(&path).unwrap();
    let v2 = std::fs::read(&path).unwrap();
    // Version 1 is version 2 without the georef block (44 bytes and the CRS
    // text) after the 64-byte header, with its own CRC.
    let crs = map.georef.as_ref().unwrap().crs.len();
    let mut v1 = v2[..64].to_vec();
    v1[8..12].copy_from_slice(&1u32.to_le_bytes());
    v1.extend_from_slice(&v2[64 + 44 + crs..v2.len() - 4]);
    let crc = crc32fast::hash(&v1);
    v1.extend_from_slice(&crc.to_le_bytes());
    std::fs::write(&path, &v1).unwrap();
    let back = MapDatabase::load(&path, Some(world_fingerprint(&world))).unwrap();
    assert_eq!(back.georef, None);
    assert_eq!(back.cell_starts, map.cell_starts);
    assert_eq!(back.landmarks, map.landmarks);
    assert_eq!(back.descriptors, map.descriptors);
    let _ = std::fs::remove_file(&path);
}
