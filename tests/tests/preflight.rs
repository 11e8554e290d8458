//! The scenario checks before take-off: `lodestar run --check` over the
//! shared test world and the shipped Sentinel-2 scenario, and each way a
//! scenario is refused (route under the terrain, route off the world, an
//! observation area off the map, a route over an area that leaves the map, a
//! tick the renderer cannot feed), by `--check` and by a plain `run`, which
//! must refuse before any stage starts; and a noise model that is out of
//! range or the factor it replaced, refused naming the field. No stage flies here: the whole file
//! takes seconds.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use lodestar_tests::binary;
use lodestar_tests::flight::{default_world, scratch, sentinel2_scenario};

/// `lodestar run --check` of `scenario`, writing into `dir/out`.
fn check(scenario: &Path, dir: &Path) -> Output {
    Command::new(binary("lodestar"))
        .args(["run", "--check", "--scenario"])
        .arg(scenario)
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .expect("lodestar starts")
}

/// A scenario over the shared test world with `extra` TOML lines.
fn scenario(dir: &Path, name: &str, extra: &str) -> PathBuf {
    let (world, map) = default_world();
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(
        &path,
        format!(
            "name = \"{name}\"\nworld = \"{}\"\nmap = \"{}\"\n{extra}\n",
            world.display(),
            map.display()
        ),
    )
    .unwrap();
    path
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A check that must pass: its stdout.
fn passes(out: Output, what: &str) -> String {
    let stdout = text(&out.stdout);
    assert!(
        out.status.success(),
        "{what}: the check failed:\n{stdout}\n{}",
        text(&out.stderr)
    );
    assert!(stdout.contains("result            pass"), "{stdout}");
    stdout
}

/// A check that must refuse (exit 1): its stderr, which holds the errors.
fn refused(out: Output, what: &str) -> String {
    let stderr = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(1),
        "{what}: expected a refusal (exit 1):\n{}\n{stderr}",
        text(&out.stdout)
    );
    assert!(stderr.contains("refused before take-off"), "{stderr}");
    stderr
}

/// The number after `key` in `text`.
fn number_after(text: &str, key: &str) -> f64 {
    let at = text
        .find(key)
        .unwrap_or_else(|| panic!("'{key}' not in:\n{text}"));
    let rest = text[at + key.len()..].trim_start();
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .unwrap_or(rest.len());
    rest[..end]
        .parse()
        .unwrap_or_else(|_| panic!("no number after '{key}' in:\n{text}"))
}

/// The `(t, tick, waypoint, [x, y, z])` of the first route point named after `key`.
fn route_point(text: &str, key: &str) -> (f64, u64, usize, [f64; 3]) {
    let at = text
        .find(key)
        .unwrap_or_else(|| panic!("'{key}' not in:\n{text}"));
    let rest = &text[at..];
    let t = number_after(rest, "t = ");
    let tick = number_after(rest, "(tick ") as u64;
    let waypoint = number_after(rest, "near waypoint ") as usize;
    let after = &rest[rest.find("near waypoint ").unwrap()..];
    let xyz = &after[after.find(", at ").unwrap() + 5..after.find(" m)").unwrap()];
    let v: Vec<f64> = xyz.split(", ").map(|s| s.parse().unwrap()).collect();
    (t, tick, waypoint, [v[0], v[1], v[2]])
}

/// The default route's waypoints and speed (the built-in default scenario).
const DEFAULT_WAYPOINTS: [[f64; 3]; 5] = [
    [0.0, 0.0, 1000.0],
    [2500.0, 600.0, 1300.0],
    [5000.0, -400.0, 900.0],
    [7500.0, 300.0, 1250.0],
    [10_000.0, 0.0, 1000.0],
];

fn chords(waypoints: &[[f64; 3]]) -> f64 {
    waypoints
        .windows(2)
        .map(|w| {
            ((w[1][0] - w[0][0]).powi(2)
                + (w[1][1] - w[0][1]).powi(2)
                + (w[1][2] - w[0][2]).powi(2))
            .sqrt()
        })
        .sum()
}

#[test]
fn the_default_scenario_passes_and_the_check_prints_its_figures() {
    let dir = scratch("preflight-default");
    let (world_dir, _) = default_world();
    let stdout = passes(
        check(&scenario(&dir, "default", ""), &dir),
        "default scenario",
    );
    println!("{stdout}");
    // A curve through the waypoints in order is at least as long as the
    // polyline through them; the spline bends about 1% beyond it here, 5% is
    // a sharper route than the default's.
    let length = number_after(&stdout, "route length");
    let polyline = chords(&DEFAULT_WAYPOINTS);
    assert!(
        (polyline..polyline * 1.05).contains(&length),
        "route length {length} m against the polyline's {polyline} m"
    );
    // Flight time is the ticks flown times the 0.1 s tick.
    let time = number_after(&stdout, "flight time");
    let ticks = number_after(&stdout, &format!("{time:.1} s (")) as u64;
    assert!(
        (time - ticks as f64 * 0.1).abs() < 0.05,
        "{time} s, {ticks} ticks"
    );
    // The lowest height above ground: the world's terrain under the printed
    // point, within 3 m (the point is printed to the metre, the height to the
    // metre, and the generated terrain is nowhere steeper than 1 m per m).
    let world = lodestar_world::World::load(&world_dir).unwrap();
    let lowest = number_after(&stdout, "height over ground min");
    let (_, _, _, at) = route_point(&stdout, "height over ground min");
    let ground = world.height(at[0], at[1]).unwrap();
    assert!(
        (at[2] - ground - lowest).abs() < 3.0,
        "printed {lowest} m, the world says {} m",
        at[2] - ground
    );
    assert!(lowest > 100.0, "the default route keeps above the floor");
    // Every frame over the four observation areas sees map landmarks (the
    // map is built over the areas grown by a footprint).
    assert!(
        stdout.contains("100.0% of the") && stdout.contains("over the 4 observation areas"),
        "{stdout}"
    );
    assert!(stdout.contains("needs at most 50.0 ms"), "{stdout}");
    // --check flies nothing: no stage wrote its histograms, no report.
    assert!(!dir.join("out/report.json").exists());
    assert!(!dir.join("out/stages").exists());
}

#[test]
fn the_sentinel2_scenario_passes_the_check() {
    let dir = scratch("preflight-s2");
    let (path, _) = sentinel2_scenario(&dir);
    let stdout = passes(check(&path, &dir), "sentinel2 scenario");
    println!("{stdout}");
    // Flat ground at 50 m under waypoints 5100-5500 m up: the lowest point
    // is the 5100 m start, 5050 m above the ground; the spline stays within
    // 50 m of the waypoints' heights.
    let lowest = number_after(&stdout, "height over ground min");
    assert!((5000.0..=5100.0).contains(&lowest), "{lowest}");
    let highest = number_after(&stdout, "    max");
    assert!((5400.0..=5500.0).contains(&highest), "{highest}");
    // Its one observation area is the whole world: every frame sees landmarks.
    assert!(stdout.contains("100.0% of the"), "{stdout}");
    let length = number_after(&stdout, "route length");
    let waypoints = [
        [5000.0, 5000.0, 5100.0],
        [6000.0, 13000.0, 5300.0],
        [8500.0, 19500.0, 5500.0],
        [12500.0, 20500.0, 5400.0],
        [13500.0, 13000.0, 5250.0],
        [10000.0, 6500.0, 5100.0],
    ];
    let polyline = chords(&waypoints);
    // As in the default test: at least the polyline, a few percent beyond.
    assert!(
        (polyline..polyline * 1.05).contains(&length),
        "{length} against {polyline}"
    );
}

#[test]
fn a_route_under_the_terrain_is_refused_naming_the_waypoint_and_the_time() {
    let dir = scratch("preflight-low");
    // The route: 100 m up over 72-460 m of relief.
    let low = scenario(
        &dir,
        "low",
        "waypoints = [[0, 0, 100], [2500, 600, 100], [5000, -400, 100]]",
    );
    let stderr = refused(check(&low, &dir), "route at 100 m");
    assert!(stderr.contains("below min_height_agl = 100 m"), "{stderr}");
    let (t, tick, waypoint, _) = route_point(&stderr, "below min_height_agl");
    assert!(
        t >= 0.0 && tick as f64 == (t * 10.0).round() && waypoint < 3,
        "{stderr}"
    );

    // The floor is the scenario's: the default route's lowest point (about
    // 540 m above the ground) passes 500 m and fails 600 m, named near the
    // 900 m waypoint 2 over the highest ground.
    let high_floor = scenario(&dir, "floor600", "min_height_agl = 600");
    let stderr = refused(check(&high_floor, &dir), "floor 600 m");
    let (_, _, waypoint, _) = route_point(&stderr, "lowest");
    assert_eq!(waypoint, 2, "{stderr}");
    passes(
        check(&scenario(&dir, "floor500", "min_height_agl = 500"), &dir),
        "floor 500 m",
    );

    // A plain run refuses it the same way, before any stage starts.
    let out = Command::new(binary("lodestar"))
        .args(["run", "--mode", "lockstep", "--scenario"])
        .arg(&low)
        .arg("--out")
        .arg(dir.join("flown"))
        .args(["--run", &format!("t{}-preflight", std::process::id())])
        .output()
        .unwrap();
    let stderr = refused(out, "run of the route at 100 m");
    assert!(stderr.contains("below min_height_agl = 100 m"), "{stderr}");
    assert!(!dir.join("flown/stages").exists(), "a stage started");
    assert!(!dir.join("flown/report.json").exists());
}

#[test]
fn a_route_that_leaves_the_world_is_refused() {
    let dir = scratch("preflight-leave");
    // The default route, on to x = 14 km: the test world ends at 11 km.
    let path = scenario(
        &dir,
        "leave",
        "waypoints = [[0, 0, 1000], [2500, 600, 1300], [5000, -400, 900], [7500, 300, 1250], [10000, 0, 1000], [14000, 0, 1000]]",
    );
    let stderr = refused(check(&path, &dir), "route off the world");
    assert!(stderr.contains("the route leaves the world"), "{stderr}");
    let (_, _, waypoint, at) = route_point(&stderr, "the route leaves the world");
    // First off the world on the last leg, just past the east edge.
    assert!(waypoint >= 4, "{stderr}");
    assert!((10_999.0..11_100.0).contains(&at[0]), "{stderr}");
    // The camera sees past the edge before the UAV gets there.
    let (_, _, _, seen) = route_point(&stderr, "footprint leaves the world");
    assert!(seen[0] < at[0], "{stderr}");
}

#[test]
fn an_observation_area_off_the_map_is_refused() {
    let dir = scratch("preflight-area");
    // 3-4 km north of the route, where the map holds nothing.
    let path = scenario(&dir, "area", "areas = [[3000, 3000, 4000, 4000]]");
    let stderr = refused(check(&path, &dir), "area off the map");
    assert!(
        stderr.contains("areas[0] = [3000.0, 3000.0, 4000.0, 4000.0]")
            && stderr.contains("not covered by the map"),
        "{stderr}"
    );
}

#[test]
fn a_route_over_an_area_that_leaves_the_map_is_refused() {
    let dir = scratch("preflight-partial");
    let (world, _) = default_world();
    // A map of the area's west part only (x up to 1 km).
    let map = dir.join("west.ldmap");
    lodestar_tests::lodestar_ok(&[
        "map",
        "build",
        "--world",
        world.to_str().unwrap(),
        "--out",
        map.to_str().unwrap(),
        "--detector",
        "orb",
        "--area",
        "0,-600,1000,1200",
    ]);
    let path = dir.join("partial.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"partial\"\nworld = \"{}\"\nmap = \"{}\"\nareas = [[0, -600, 2400, 1200]]\n",
            world.display(),
            map.display()
        ),
    )
    .unwrap();
    let stderr = refused(check(&path, &dir), "area half off the map");
    assert!(
        stderr.contains("over areas[0]") && stderr.contains("leaves the map"),
        "{stderr}"
    );
    // The first frame without landmarks sees past the map's east edge: its
    // footprint (about 1.2 km by 0.9 km at 1.1 km above the ground) starts
    // more than 1 km east.
    let (_, _, _, at) = route_point(&stderr, "over areas[0]");
    assert!(at[0] > 1000.0, "{stderr}");
}

#[test]
fn a_tick_the_renderer_cannot_feed_is_refused() {
    let dir = scratch("preflight-tick");
    // 100 Hz: a 10 ms frame period against a render of about 14 ms.
    let stderr = refused(
        check(&scenario(&dir, "fast", "dt = 0.01"), &dir),
        "100 Hz frames",
    );
    assert!(
        stderr.contains("dt = 0.01 s with frame_every = 1"),
        "{stderr}"
    );
    // The same tick with a frame every fifth tick (20 Hz frames) is fed.
    passes(
        check(
            &scenario(&dir, "every5", "dt = 0.01\nframe_every = 5"),
            &dir,
        ),
        "100 Hz ticks, 20 Hz frames",
    );
    // Lockstep is not paced by the clock: no rate is too fast for it.
    let out = Command::new(binary("lodestar"))
        .args(["run", "--check", "--mode", "lockstep", "--scenario"])
        .arg(scenario(&dir, "fast-lockstep", "dt = 0.01"))
        .arg("--out")
        .arg(dir.join("out"))
        .output()
        .unwrap();
    passes(out, "100 Hz in lockstep");
}

#[test]
fn a_replayed_flight_skips_the_route_checks_and_says_so() {
    let dir = scratch("preflight-replay");
    let (world, map) = default_world();
    // The smallest dataset the loader takes: one second of motion and two
    // frames that are not there (replay counts them as missing).
    let data = dir.join("dataset");
    std::fs::create_dir_all(&data).unwrap();
    std::fs::write(
        data.join("dataset.json"),
        format!(
            "{{\"version\": 1, \"world\": \"{}\", \"map\": \"{}\", \"camera\": \"camera.yaml\", \
             \"initial\": {{\"position\": [0, 0, 100], \"velocity\": [50, 0, 0], \
             \"sigma\": [20, 20, 20, 2, 2, 2]}}}}",
            world.display(),
            map.display()
        ),
    )
    .unwrap();
    std::fs::write(
        data.join("camera.yaml"),
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n\
         camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 554., 0., 320., 0., 554., 240., 0., 0., 1. ]\n\
         distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0., 0., 0., 0., 0. ]\n",
    )
    .unwrap();
    std::fs::write(data.join("frames.csv"), "t,file\n0,f0.png\n0.1,f1.png\n").unwrap();
    let motion: String = (0..=10)
        .map(|i| format!("{:.1},0,0,0\n", i as f64 * 0.1))
        .collect();
    std::fs::write(data.join("motion.csv"), format!("t,ax,ay,az\n{motion}")).unwrap();
    // The route under the terrain that a flown scenario is refused for.
    let path = scenario(
        &dir,
        "replayed",
        &format!(
            "waypoints = [[0, 0, 100], [2500, 600, 100], [5000, -400, 100]]\nreplay = \"{}\"",
            data.display()
        ),
    );
    let stdout = passes(check(&path, &dir), "replay of a route under the terrain");
    assert!(stdout.contains("skipped: replay"), "{stdout}");
}

/// A scenario error that stops `run` before anything else (exit 1): its stderr.
fn rejected(out: Output, what: &str) -> String {
    let stderr = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(1),
        "{what}: expected exit 1:\n{}\n{stderr}",
        text(&out.stdout)
    );
    stderr
}

#[test]
fn the_replaced_noise_factor_is_refused_naming_its_replacement() {
    let dir = scratch("preflight-factor");
    let s = scenario(&dir, "factor", "bearing_sigma_scale = 4.0");
    let stderr = rejected(check(&s, &dir), "bearing_sigma_scale");
    assert!(
        stderr.contains("bearing_sigma_scale was replaced by the fix_noise table")
            && stderr.contains("lodestar fix-noise")
            && stderr.contains("factor.toml"),
        "{stderr}"
    );
}

#[test]
fn a_fix_noise_table_out_of_range_is_refused_naming_the_field() {
    let dir = scratch("preflight-fix-noise");
    for (table, field) in [
        (
            "white_scale = 1.2\npersistent_scale = [0.8, 0.9, 0.9]\ntime_constant_s = [0.0, 3.0, 3.0]",
            "fix_noise.time_constant_s x = 0",
        ),
        (
            "white_scale = 1.2\npersistent_scale = [0.8, -1.0, 0.9]\ntime_constant_s = [3.0, 3.0, 3.0]",
            "fix_noise.persistent_scale y = -1",
        ),
        (
            "white_scale = nan\npersistent_scale = [0.8, 0.9, 0.9]\ntime_constant_s = [3.0, 3.0, 3.0]",
            "fix_noise.white_scale = NaN",
        ),
        (
            "white_scale = 0.8\ncommon_scale = [0.9, inf, 0.0]\npersistent_scale = [0.8, 0.9, 0.3]\ntime_constant_s = [3.0, 3.0, 3.0]",
            "fix_noise.common_scale y = inf",
        ),
        (
            "white_scale = 0.8\npersistent_scale = [0.8, 0.9, 0.3]\ntime_constant_s = [3.0, 3.0, 3.0]\ncheck_scale = [1.5, 1.5, 0.0]",
            "fix_noise.check_scale z = 0",
        ),
        // A table missing a key is malformed, and says which.
        (
            "white_scale = 1.2\npersistent_scale = [0.8, 0.9, 0.9]",
            "missing field `time_constant_s`",
        ),
    ] {
        let s = scenario(&dir, "bad-noise", &format!("[fix_noise]\n{table}"));
        let stderr = rejected(check(&s, &dir), field);
        assert!(stderr.contains(field), "expected '{field}' in:\n{stderr}");
    }
}
