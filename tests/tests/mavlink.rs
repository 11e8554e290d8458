//! The MAVLink bridge (`lodestar run --mavlink ADDR`) against a real peer:
//! pymavlink (pinned, in the venv `tests/python/venv.sh` makes) listens on a
//! loopback UDP port through a lockstep flight and must receive HEARTBEAT,
//! GPS_INPUT and ODOMETRY with valid CRCs at the configured rates, with
//! positions that pyproj converts back onto the estimates of `trace.csv` at
//! the same ticks; the mavlink crate's own parser reads the recorded stream
//! back to the same messages. A bridge swapped and SIGKILLed mid-flight, on a
//! link that refuses every connection, leaves the flight's estimates bit
//! for bit those of a flight without it. Bad settings are refused naming the
//! field.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use lodestar_autopilot::dialect::MavMessage;
use lodestar_autopilot::mavlink::MavlinkReader;
use lodestar_tests::flight::{
    default_scenario_with, default_world, estimates, report, run_command, run_name, scratch,
    succeed,
};
use lodestar_tests::{binary, lodestar};
use serde_json::Value;

/// Seconds of flight: 100 ticks, 50 GPS_INPUT at 5 Hz, and enough wall time
/// for several heartbeats.
const FLIGHT_S: f64 = 10.0;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The venv's python, made on first use (`tests/python/venv.sh`).
fn python() -> PathBuf {
    lodestar_bench::pyvenv::venv_python()
        .unwrap_or_else(|e| panic!("tests/python/venv.sh failed:\n{e}"))
}

/// The default scenario over the test world with a `[mavlink]` table.
fn scenario(dir: &Path, mavlink: &str) -> PathBuf {
    default_scenario_with(dir, mavlink)
}

/// `trace.csv` rows by tick, as named fields.
fn trace(out: &Path) -> BTreeMap<u64, BTreeMap<String, String>> {
    let text = std::fs::read_to_string(out.join("trace.csv")).expect("trace.csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            let row: BTreeMap<String, String> = header
                .iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect();
            (row["tick"].parse().unwrap(), row)
        })
        .collect()
}

fn field(row: &BTreeMap<String, String>, name: &str) -> Option<f64> {
    row[name].parse().ok()
}

fn num(m: &Value, key: &str) -> f64 {
    m[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} of {m} is not a number"))
}

/// The pymavlink peer: started, its port read, stopped by closing its stdin.
struct Peer {
    child: Child,
    port: u16,
    out: PathBuf,
    recording: PathBuf,
}

impl Peer {
    fn start(dir: &Path) -> Peer {
        let (world, _) = default_world();
        let out = dir.join("peer.json");
        let recording = dir.join("stream.bin");
        let mut child = Command::new(python())
            .arg(repo().join("tests/python/mavlink_peer.py"))
            .arg(world.join("world.json"))
            .arg(&recording)
            .arg(&out)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("the pymavlink peer starts");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let port = line
            .trim()
            .parse()
            .unwrap_or_else(|_| panic!("the peer printed {line:?}, not its port"));
        Peer {
            child,
            port,
            out,
            recording,
        }
    }

    /// Stops the peer; its decoded messages.
    fn finish(mut self) -> Value {
        drop(self.child.stdin.take());
        let status = self.child.wait().unwrap();
        assert!(status.success(), "the pymavlink peer failed: {status}");
        serde_json::from_str(&std::fs::read_to_string(&self.out).unwrap()).unwrap()
    }
}

#[test]
fn pymavlink_receives_heartbeat_gps_input_and_odometry_on_the_estimates() {
    let dir = scratch("mavlink-peer");
    let peer = Peer::start(&dir);
    let scenario = scenario(
        &dir,
        "[mavlink]\nmessages = [\"gps_input\", \"odometry\"]\nsystem_id = 7\ncomponent_id = 197\nrate_hz = 5.0\nfix_timeout_s = 1.0\n",
    );
    let out = dir.join("out");
    let address = format!("udpout:127.0.0.1:{}", peer.port);
    let run = run_command(
        &scenario,
        &out,
        &run_name("mavlink-peer"),
        FLIGHT_S,
        // Paced: the flight keeps the tick's wall-clock rate, so the
        // heartbeat's 1 Hz and the 5 Hz of the others meet the same clock.
        &["--mavlink", &address, "--paced"],
    )
    .output()
    .unwrap();
    succeed(run, "the flight with the MAVLink bridge");
    let recording = peer.recording.clone();
    let got = peer.finish();
    assert_eq!(
        got["bad"],
        serde_json::json!([]),
        "frames that failed pymavlink's checks"
    );
    let messages = got["messages"].as_array().unwrap();
    let of = |t: &str| -> Vec<&Value> { messages.iter().filter(|m| m["type"] == t).collect() };

    // Every message from our system and component, none lost (sequence numbers follow on).
    for m in messages {
        assert_eq!(
            (m["sys"].as_u64(), m["comp"].as_u64()),
            (Some(7), Some(197)),
            "{m}"
        );
    }
    for w in messages.windows(2) {
        let (a, b) = (w[0]["seq"].as_u64().unwrap(), w[1]["seq"].as_u64().unwrap());
        assert_eq!(
            b,
            (a + 1) % 256,
            "a message was lost between seq {a} and {b}"
        );
    }

    // GPS_INPUT and ODOMETRY at 5 Hz: every second tick that has an estimate.
    let trace = trace(&out);
    let ticks: Vec<u64> = trace
        .iter()
        .filter(|(t, r)| *t % 2 == 0 && field(r, "est_x").is_some())
        .map(|(t, _)| *t)
        .collect();
    assert!(
        ticks.len() >= 45,
        "only {} estimates at even ticks",
        ticks.len()
    );
    let gps = of("GPS_INPUT");
    let odo = of("ODOMETRY");
    assert_eq!(
        gps.len(),
        ticks.len(),
        "GPS_INPUT messages against estimates at even ticks"
    );
    assert_eq!(
        odo.len(),
        ticks.len(),
        "ODOMETRY messages against estimates at even ticks"
    );

    let first_fix = trace
        .iter()
        .find(|(_, r)| r["fix_status"] == "0")
        .map(|(t, _)| *t)
        .expect("the flight has a fix");
    let mut worst = 0.0f64;
    let mut fixed = 0;
    for ((tick, g), o) in ticks.iter().zip(&gps).zip(&odo) {
        let r = &trace[tick];
        let (x, y, z) = (
            field(r, "est_x").unwrap(),
            field(r, "est_y").unwrap(),
            field(r, "est_z").unwrap(),
        );
        // Latitude and longitude back through pyproj onto the estimate.
        let err = (num(g, "x") - x).hypot(num(g, "y") - y);
        worst = worst.max(err);
        assert!(
            err < 0.5,
            "tick {tick}: GPS_INPUT {err:.3} m off the estimate"
        );
        // f32 on the wire: a few millimetres at these coordinates.
        assert!((num(g, "alt") - z).abs() < 0.01, "tick {tick}: alt");
        let (pxx, pyy, pzz) = (
            field(r, "pxx").unwrap(),
            field(r, "pyy").unwrap(),
            field(r, "pzz").unwrap(),
        );
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1e-3);
        assert!(
            close(num(g, "horiz_accuracy"), (pxx + pyy).sqrt()),
            "tick {tick}: horiz_accuracy"
        );
        assert!(
            close(num(g, "vert_accuracy"), pzz.sqrt()),
            "tick {tick}: vert_accuracy"
        );
        assert_eq!(g["satellites_visible"].as_u64(), Some(0));
        if *tick < first_fix {
            assert_eq!(
                g["fix_type"].as_u64(),
                Some(1),
                "tick {tick}: a 3D fix before any fix"
            );
        }
        if g["fix_type"].as_u64() == Some(3) {
            fixed += 1;
        }
        // ODOMETRY: local NED (north = y, east = x, down = -z), covariance diagonal.
        assert!((num(o, "x") - y).abs() < 0.01 && (num(o, "y") - x).abs() < 0.01);
        assert!((num(o, "z") + z).abs() < 0.01, "tick {tick}: ODOMETRY z");
        assert_eq!(o["frame_id"].as_u64(), Some(1), "MAV_FRAME_LOCAL_NED");
        assert_eq!(
            o["estimator_type"].as_u64(),
            Some(3),
            "MAV_ESTIMATOR_TYPE_VIO"
        );
        let cov = o["pose_covariance"].as_array().unwrap();
        assert!(close(cov[0].as_f64().unwrap(), pyy) && close(cov[6].as_f64().unwrap(), pxx));
        assert!(close(cov[11].as_f64().unwrap(), pzz));
    }
    assert!(
        fixed * 2 >= gps.len(),
        "only {fixed} of {} GPS_INPUT with a 3D fix",
        gps.len()
    );
    eprintln!(
        "GPS_INPUT: {} messages, worst {worst:.3} m off the estimates",
        gps.len()
    );

    // HEARTBEAT at 1 Hz of wall time.
    let beats: Vec<f64> = of("HEARTBEAT").iter().map(|m| num(m, "t")).collect();
    assert!(beats.len() >= 3, "{} heartbeats", beats.len());
    let mut gaps: Vec<f64> = beats.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let median = gaps[gaps.len() / 2];
    assert!(
        (0.9..1.1).contains(&median),
        "heartbeat period {median:.3} s"
    );
    let hb = of("HEARTBEAT")[0];
    assert_eq!(hb["type"], "HEARTBEAT");
    assert_eq!(hb["autopilot"].as_u64(), Some(8), "MAV_AUTOPILOT_INVALID");

    // The mavlink crate's parser reads the recording back to the same messages.
    let bytes = std::fs::read(&recording).unwrap();
    let mut reader = MavlinkReader::new(bytes.as_slice());
    let mut parsed = Vec::new();
    while let Ok((header, msg)) = reader.read_any_message::<MavMessage>() {
        parsed.push((header, msg));
    }
    assert_eq!(
        parsed.len(),
        messages.len(),
        "messages the mavlink crate parsed"
    );
    let mut rust_gps = parsed.iter().filter_map(|(_, m)| match m {
        MavMessage::GPS_INPUT(g) => Some(g),
        _ => None,
    });
    for g in &gps {
        let r = rust_gps.next().expect("as many GPS_INPUT");
        assert_eq!(
            (i64::from(r.lat), i64::from(r.lon)),
            (g["lat"].as_i64().unwrap(), g["lon"].as_i64().unwrap())
        );
    }

    // The report: what went out, no link error, the latency to the wire.
    let report = report(&out);
    let b = &report["bridges"]["mavlink"];
    assert_eq!(
        b["sent"]["gps_input"].as_u64(),
        Some(gps.len() as u64),
        "{b}"
    );
    assert_eq!(b["sent"]["odometry"].as_u64(), Some(odo.len() as u64));
    assert_eq!(b["sent"]["heartbeat"].as_u64(), Some(beats.len() as u64));
    assert_eq!(
        (b["link_errors"].as_u64(), b["dropped"].as_u64()),
        (Some(0), Some(0))
    );
    // A UDP link to an IP binds its socket once; lockstep stays at the normal priority.
    assert_eq!(b["connects"].as_u64(), Some(1), "{b}");
    assert_eq!(
        b["scheduling"],
        serde_json::json!(["other (lockstep)"]),
        "{b}"
    );
    let lat = &b["send_latency"]["gps_input"];
    assert_eq!(lat["count"].as_u64(), Some(gps.len() as u64));
    assert!(num(lat, "p99_us") > 0.0 && num(lat, "max_us") >= num(lat, "p99_us"));
    eprintln!("estimate to GPS_INPUT on the wire (loaded machine): {lat}");
}

#[test]
fn a_swapped_and_killed_bridge_on_a_dead_link_leaves_the_flight_unchanged() {
    let dir = scratch("mavlink-swap");
    let plain = dir.join("plain");
    let bridged = dir.join("bridged");
    let scenario = scenario(&dir, "");
    succeed(
        run_command(&scenario, &plain, &run_name("mavlink-plain"), FLIGHT_S, &[])
            .output()
            .unwrap(),
        "the flight without a bridge",
    );
    // A TCP port nobody listens on: every connect is refused.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let address = format!("tcpout:127.0.0.1:{port}");
    let stderr = succeed(
        run_command(
            &scenario,
            &bridged,
            &run_name("mavlink-swap"),
            FLIGHT_S,
            &[
                "--mavlink",
                &address,
                "--swap-at",
                "mavlink@30",
                "--kill-at",
                "mavlink@60",
            ],
        )
        .output()
        .unwrap(),
        "the flight with a swapped and killed bridge",
    );
    assert!(stderr.contains("SIGKILL to mavlink"), "{stderr}");
    let a = estimates(&plain);
    let b = estimates(&bridged);
    assert!(a.len() >= 90, "{} estimates", a.len());
    assert_eq!(a, b, "the bridge changed the flight's estimates");
    let report = report(&bridged);
    let stage_of = |k: &str| -> Vec<String> {
        report[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["stage"].as_str().unwrap().to_string())
            .collect()
    };
    assert!(
        stage_of("swaps").contains(&"mavlink".to_string()),
        "{}",
        report["swaps"]
    );
    assert!(
        stage_of("restarts").contains(&"mavlink".to_string()),
        "{}",
        report["restarts"]
    );
    let m = &report["bridges"]["mavlink"];
    // Three instances flew (the first, the swap's, the restart's), but one
    // killed before its first once-a-second record leaves none behind (seen
    // under the full suite's load), so two records are also a pass.
    let instances = m["instances"].as_u64().unwrap();
    assert!((2..=3).contains(&instances), "{m}");
    // The refused link is counted, and the estimates it could not send dropped.
    assert!(m["link_errors"].as_u64().unwrap() >= 3, "{m}");
    assert!(m["dropped"].as_u64().unwrap() >= 40, "{m}");
    assert_eq!(m["sent"]["gps_input"].as_u64(), Some(0));
    // The stages never waited on it.
    assert_eq!(report["end_to_end"]["count"], {
        let r = lodestar_tests::flight::report(&plain);
        r["end_to_end"]["count"].clone()
    });
}

#[test]
fn bad_bridge_settings_are_refused_naming_the_field() {
    let dir = scratch("mavlink-bad");
    let refuse = |scenario_text: &str, extra: &[&str], expected: &str| {
        let scenario = scenario(&dir, scenario_text);
        let mut args = vec![
            "run".to_string(),
            "--mode".into(),
            "lockstep".into(),
            "--scenario".into(),
            scenario.display().to_string(),
            "--out".into(),
            dir.join("out").display().to_string(),
            "--run".into(),
            run_name("mavlink-bad"),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = lodestar(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "accepted {scenario_text} {extra:?}");
        assert!(stderr.contains(expected), "{expected:?} not in:\n{stderr}");
    };
    refuse(
        "",
        &["--mavlink", "udp:localhost"],
        "mavlink.address 'udp:localhost'",
    );
    refuse(
        "",
        &["--mavlink", "udpout:127.0.0.1:port"],
        "mavlink.address",
    );
    refuse(
        "[mavlink]\nrate_hz = 5.0\n",
        &[],
        "mavlink.address: the scenario's [mavlink] table needs an address",
    );
    refuse(
        "[mavlink]\naddress = \"udpout:127.0.0.1:14550\"\nrate_hz = 50.0\n",
        &[],
        "mavlink.rate_hz = 50",
    );
    refuse(
        "[mavlink]\naddress = \"udpout:127.0.0.1:14550\"\nmessages = [\"gps\"]\n",
        &[],
        "mavlink.messages[0] 'gps'",
    );
    refuse(
        "[mavlink]\naddress = \"udpout:127.0.0.1:14550\"\nsystem_id = 0\n",
        &[],
        "mavlink.system_id = 0",
    );
    refuse(
        "[mavlink]\naddress = \"udpout:127.0.0.1:14550\"\nrealtime_priority = 120\n",
        &[],
        "mavlink.realtime_priority = 120: must be within 0..=99",
    );
    refuse(
        "[mavlink]\naddress = \"udpout:127.0.0.1:14550\"\nfix_timeout = 3\n",
        &[],
        "unknown field `fix_timeout`",
    );
    refuse(
        "",
        &["--swap-at", "mavlink@5"],
        "--swap-at mavlink@5: no MAVLink bridge runs",
    );
    // The bridge binary is shipped beside the launcher.
    assert!(binary("lodestar-mavlink").exists());
}
