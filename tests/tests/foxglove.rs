//! The Foxglove bridge (`lodestar run --foxglove`, `--record`), checked with
//! Foxglove's own Python tools: the `mcap` package reads the recording, and a
//! `websockets` client speaking the Foxglove WebSocket protocol (foxglove.websocket.v1, which
//! the SDK 0.30 server negotiates as `foxglove.sdk.v1`) subscribes during a
//! flight; both decode every message with the schema the file or server
//! published (tests/python/). The bridge must never change the flight.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use lodestar_tests::flight::{
    default_scenario, estimates, fly_together, report, run_command, run_name, scratch, succeed,
    Flight,
};
use lodestar_tests::lodestar;
use serde_json::Value;

/// The channels of a recording: topic, schema, message encoding.
const CHANNELS: [(&str, &str, &str); 11] = [
    ("/camera/image", "foxglove.RawImage", "protobuf"),
    ("/camera/inliers", "foxglove.ImageAnnotations", "protobuf"),
    ("/estimate/pose", "foxglove.PoseInFrame", "protobuf"),
    ("/estimate/location", "foxglove.LocationFix", "protobuf"),
    ("/fix/pose", "foxglove.PoseInFrame", "protobuf"),
    ("/fix/location", "foxglove.LocationFix", "protobuf"),
    ("/truth/pose", "foxglove.PoseInFrame", "protobuf"),
    ("/truth/location", "foxglove.LocationFix", "protobuf"),
    ("/reference/location", "foxglove.LocationFix", "protobuf"),
    ("/accuracy", "lodestar.Accuracy", "json"),
    ("/stats", "lodestar.StageLatency", "json"),
];

/// The venv's python, made on first use (`tests/python/venv.sh`).
fn python() -> PathBuf {
    lodestar_bench::pyvenv::venv_python()
        .unwrap_or_else(|e| panic!("tests/python/venv.sh failed:\n{e}"))
}

fn python_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python")
}

/// Runs a script of tests/python and parses what it prints.
fn script(python: &Path, name: &str, args: &[&str]) -> Value {
    let out = Command::new(python)
        .arg(python_dir().join(name))
        .args(args)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "{name} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the script prints JSON")
}

/// A port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The trace's estimate per tick: (tick, x, y, z, pxx).
fn trace_estimates(out: &Path) -> Vec<(u64, f64, f64, f64, f64)> {
    estimates(out)
        .iter()
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let v = |i: usize| f[i].parse::<f64>().ok();
            Some((f[0].parse().ok()?, v(1)?, v(2)?, v(3)?, v(7)?))
        })
        .collect()
}

/// A double the scripts print as its exact text (`foxglove_schemas.exact`).
fn exact(v: &Value) -> f64 {
    v.as_str()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{v} is not a number's text"))
}

fn ticks_of(channel: &Value) -> Vec<u64> {
    channel["messages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["tick"].as_u64().expect("a tick in the metadata"))
        .collect()
}

#[test]
fn an_mcap_recording_of_a_lockstep_flight_holds_every_channel_and_the_trace_s_estimates() {
    let python = python();
    let dir = scratch("foxglove-mcap");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    let mcap = dir.join("rec").join("flight.mcap");
    let o = run_command(
        &scenario,
        &out,
        &run_name("fox-mcap"),
        15.0,
        &["--record", mcap.to_str().unwrap()],
    )
    .output()
    .unwrap();
    succeed(o, "lockstep run with --record");
    let files = script(&python, "mcap_summary.py", &[mcap.to_str().unwrap()]);
    let file = &files[mcap.to_str().unwrap()];
    assert!(file["truncated"].is_null(), "{}", file["truncated"]);
    let channels = &file["channels"];
    for (topic, schema, encoding) in CHANNELS {
        let c = &channels[topic];
        assert_eq!(c["schema_name"], schema, "{topic}");
        assert_eq!(c["message_encoding"], encoding, "{topic}");
        assert!(c["count"].as_u64().unwrap() > 0, "{topic} has no message");
        assert_eq!(c["monotonic"], true, "{topic}: log times go back");
    }
    // One estimate a tick, the trace's own numbers bit for bit.
    let trace = trace_estimates(&out);
    let poses = channels["/estimate/pose"]["messages"].as_array().unwrap();
    let fixes = channels["/estimate/location"]["messages"]
        .as_array()
        .unwrap();
    assert_eq!(poses.len(), trace.len(), "estimates recorded vs traced");
    assert_eq!(
        ticks_of(&channels["/estimate/location"]),
        trace.iter().map(|t| t.0).collect::<Vec<_>>()
    );
    for ((tick, x, y, z, pxx), (p, f)) in trace.iter().zip(poses.iter().zip(fixes)) {
        assert_eq!(
            (exact(&p["x"]), exact(&p["y"]), exact(&p["z"])),
            (*x, *y, *z),
            "tick {tick}"
        );
        assert_eq!(p["frame_id"], "world");
        // The covariance rides along for the Map panel (type 3: known).
        assert_eq!(exact(&f["covariance"][0]), *pxx, "tick {tick}");
        assert_eq!(f["covariance_type"], 3);
    }
    // Images at the default 2 Hz: at most every 5th tick of a 10 Hz flight
    // (the frames are latest-only, so one the bridge is too late for is skipped).
    let images = channels["/camera/image"]["messages"].as_array().unwrap();
    let most = trace.len().div_ceil(5);
    assert!(
        images.len() <= most && images.len() * 4 >= most * 3,
        "{} images for {} ticks",
        images.len(),
        trace.len()
    );
    for im in images {
        assert_eq!(im["encoding"], "mono8");
        assert_eq!(
            im["bytes"].as_u64(),
            Some(im["width"].as_u64().unwrap() * im["height"].as_u64().unwrap())
        );
    }
    // The fixes that found a pose have most of their correspondences green.
    let inliers: Vec<u64> = channels["/camera/inliers"]["messages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["inliers"].as_u64().unwrap())
        .collect();
    assert!(
        inliers.iter().any(|&n| n >= 6),
        "inliers per fix: {inliers:?}"
    );
    // The report says where the recording is and what it holds.
    let r = report(&out);
    let rec = &r["recording"];
    assert_eq!(rec["path"], mcap.to_str().unwrap());
    assert_eq!(rec["gaps"].as_array().map(Vec::len), Some(0), "{rec}");
    assert_eq!(rec["segments"][0]["complete"], true);
    assert_eq!(
        rec["messages"]["/estimate/pose"].as_u64(),
        Some(trace.len() as u64)
    );
}

#[test]
fn a_websocket_client_receives_decodable_estimates_and_images_during_a_flight() {
    let python = python();
    let dir = scratch("foxglove-ws");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    let port = free_port();
    let address = format!("127.0.0.1:{port}");
    // Paced lockstep: the same flight at the tick rate, long enough to connect.
    let child = run_command(
        &scenario,
        &out,
        &run_name("fox-ws"),
        20.0,
        &["--paced", "--foxglove", &address],
    )
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let got = script(
        &python,
        "ws_client.py",
        &[
            &format!("ws://{address}"),
            "3",
            "120",
            "/estimate/pose",
            "/camera/image",
        ],
    );
    let o = child.wait_with_output().unwrap();
    succeed(o, "paced run with --foxglove");
    assert_eq!(got["server"], "lodestar");
    // foxglove.websocket.v1's message set, as the SDK's server names it.
    assert_eq!(got["subprotocol"], "foxglove.sdk.v1");
    let pose = &got["topics"]["/estimate/pose"];
    assert_eq!(pose["schema_name"], "foxglove.PoseInFrame");
    assert_eq!(pose["schema_encoding"], "protobuf");
    assert_eq!(pose["count"], 3);
    // The trace holds every estimate of the flight: the ones received are among them.
    let trace = trace_estimates(&out);
    for m in pose["messages"].as_array().unwrap() {
        let p = (exact(&m["x"]), exact(&m["y"]), exact(&m["z"]));
        assert!(
            trace.iter().any(|t| (t.1, t.2, t.3) == p),
            "received estimate {p:?} is not in the trace"
        );
    }
    let image = &got["topics"]["/camera/image"];
    assert_eq!(image["schema_name"], "foxglove.RawImage");
    assert_eq!(image["count"], 3);
    for m in image["messages"].as_array().unwrap() {
        assert_eq!(m["encoding"], "mono8");
        assert_eq!(
            (m["width"].as_u64(), m["height"].as_u64()),
            (Some(640), Some(480))
        );
        assert_eq!(m["bytes"].as_u64(), Some(640 * 480));
    }
}

#[test]
fn a_swapped_and_killed_bridge_leaves_the_flight_bit_identical_and_the_recording_marks_its_gap() {
    let python = python();
    let dir = scratch("foxglove-kill");
    let scenario = default_scenario(&dir);
    let (plain, bridged) = (dir.join("plain"), dir.join("bridged"));
    let mcap = dir.join("flight.mcap");
    let address = format!("127.0.0.1:{}", free_port());
    let seconds = 20.0; // 201 ticks
    let extra = [
        "--foxglove",
        &address,
        "--record",
        mcap.to_str().unwrap(),
        "--swap-at",
        "foxglove@50",
        "--kill-at",
        "foxglove@120",
        // No warm spare: a promoted spare would record what its
        // subscriptions buffered while it waited in standby (64 estimates),
        // which covers the kill, and leave no gap to mark.
        "--spares",
        "off",
    ];
    fly_together(
        &scenario,
        seconds,
        &[
            Flight {
                out: &plain,
                run: run_name("fox-plain"),
                extra: &[],
                what: "plain run",
            },
            Flight {
                out: &bridged,
                run: run_name("fox-bridged"),
                extra: &extra,
                what: "run with the bridge",
            },
        ],
    );
    assert_eq!(
        estimates(&plain),
        estimates(&bridged),
        "the bridge changed the flight"
    );
    let r = report(&bridged);
    assert_eq!(r["swaps"][0]["stage"], "foxglove", "{}", r["swaps"]);
    assert_eq!(r["restarts"][0]["stage"], "foxglove", "{}", r["restarts"]);
    let rec = &r["recording"];
    let segments = rec["segments"].as_array().unwrap();
    assert_eq!(segments.len(), 3, "{rec}");
    // The instance killed left a file without its summary.
    assert_eq!(
        segments.iter().filter(|s| s["complete"] == false).count(),
        1,
        "{rec}"
    );
    let gaps: Vec<(u64, u64)> = rec["gaps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| {
            (
                g["from_tick"].as_u64().unwrap(),
                g["to_tick"].as_u64().unwrap(),
            )
        })
        .collect();
    assert!(!gaps.is_empty(), "a kill leaves a gap: {rec}");
    // Every tick the files lack lies in a gap the report names, and the
    // gaps are no wider than what the files lack plus what the killed
    // bridge flushed after its last record (records and flushes each come
    // once a second: two seconds of this flight's ticks bound it).
    let paths: Vec<String> = segments
        .iter()
        .map(|s| s["path"].as_str().unwrap().to_string())
        .collect();
    let args: Vec<&str> = paths.iter().map(String::as_str).collect();
    let files = script(&python, "mcap_summary.py", &args);
    let mut recorded = BTreeSet::new();
    for p in &paths {
        let c = &files[p.as_str()]["channels"]["/estimate/location"];
        recorded.extend(ticks_of(c));
    }
    let last = trace_estimates(&bridged).last().unwrap().0;
    let in_gap = |t: u64| gaps.iter().any(|&(a, b)| (a..=b).contains(&t));
    let missing: Vec<u64> = (0..=last).filter(|t| !recorded.contains(t)).collect();
    assert!(!missing.is_empty());
    for t in &missing {
        assert!(
            in_gap(*t),
            "tick {t} is missing from the recording but in no gap {gaps:?}"
        );
    }
    // A bridge killed before its first flush has reported no recorded
    // tick (its once-a-second record can come before the flush: seen on a
    // quiet machine, the instance swapped in at tick 50 and killed at 120
    // reported none), so the gap can span its whole life: at most the
    // ticks from the swap to the kill beyond the two seconds.
    let reported: u64 = gaps.iter().map(|(a, b)| b - a + 1).sum();
    let ticks_per_s = r["ticks"].as_f64().unwrap() / r["wall_s"].as_f64().unwrap();
    let killed_life = 120.0 - 50.0;
    assert!(
        reported as f64 <= missing.len() as f64 + killed_life + 2.0 * ticks_per_s + 1.0,
        "gaps {gaps:?} for {} missing ticks",
        missing.len()
    );
}

#[test]
fn bad_foxglove_flags_and_keys_are_refused_naming_them() {
    let dir = scratch("foxglove-bad");
    let scenario = default_scenario(&dir);
    let s = scenario.to_str().unwrap();
    let out = dir.join("out");
    let o = out.to_str().unwrap();
    let run = run_name("fox-bad");
    let cases: [(&[&str], &str); 4] = [
        (&["--foxglove", "localhost"], "foxglove.address"),
        (&["--record", "flight.txt"], "foxglove.record"),
        (&["--kill-at", "foxglove@5"], "--kill-at foxglove"),
        (&["--swap-at", "foxgolve@5"], "not a stage"),
    ];
    for (flags, expected) in cases {
        let mut args = vec![
            "run",
            "--scenario",
            s,
            "--out",
            o,
            "--run",
            &run,
            "--duration",
            "1",
        ];
        args.extend_from_slice(flags);
        let r = lodestar(&args);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{flags:?} was accepted");
        assert!(stderr.contains(expected), "{flags:?}: {stderr}");
    }
    let bad = dir.join("bad.toml");
    let text = std::fs::read_to_string(&scenario).unwrap();
    std::fs::write(
        &bad,
        format!("{text}\n[foxglove]\naddress = \"127.0.0.1:8765\"\nimage_rate_hz = 0\n"),
    )
    .unwrap();
    let r = lodestar(&[
        "run",
        "--scenario",
        bad.to_str().unwrap(),
        "--out",
        o,
        "--run",
        &run,
    ]);
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success());
    assert!(stderr.contains("foxglove.image_rate_hz"), "{stderr}");
}
