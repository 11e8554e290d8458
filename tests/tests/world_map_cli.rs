//! `lodestar world` and `lodestar map`, run as processes.

use lodestar_tests::{lodestar, lodestar_ok};

#[test]
fn generate_preview_and_build_a_map() {
    let dir = std::env::temp_dir().join(format!("lodestar-world-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let world = dir.join("world");
    lodestar_ok(&[
        "world",
        "generate",
        "--seed",
        "3",
        "--extent",
        "0,0,2000,1600",
        "--out",
        world.to_str().unwrap(),
    ]);
    for f in ["world.json", "dem.tif", "template.tif", "camera.tif"] {
        assert!(world.join(f).exists(), "{f} missing");
    }
    let png = dir.join("preview.png");
    lodestar_ok(&[
        "world",
        "preview",
        "--world",
        world.to_str().unwrap(),
        "--x",
        "1000",
        "--y",
        "800",
        "--altitude",
        "900",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let map = dir.join("map.ldmap");
    let out = lodestar_ok(&[
        "map",
        "build",
        "--world",
        world.to_str().unwrap(),
        "--out",
        map.to_str().unwrap(),
        "--detector",
        "orb",
        "--area",
        "200,200,1800,1400",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("landmarks (orb)"), "{stderr}");
    // Measured: 6,358 landmarks in 381,744 bytes (60 a landmark); under 10 kB
    // would be a map of fewer than about 170, one that found almost nothing.
    assert!(std::fs::metadata(&map).unwrap().len() > 10_000);

    // An area outside the world, and a world that is not there.
    let out = lodestar(&[
        "map",
        "build",
        "--world",
        world.to_str().unwrap(),
        "--out",
        map.to_str().unwrap(),
        "--area",
        "0,0,9000,9000",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("outside the world"));
    let missing = dir.join("no-world");
    let out = lodestar(&[
        "map",
        "build",
        "--world",
        missing.to_str().unwrap(),
        "--out",
        map.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no-world") && stderr.contains("world.json"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
