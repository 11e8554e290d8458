//! `lodestar bench mavlink`: the bridges' cost and the MAVLink bridge's
//! speed. The same realtime flight four times on the given cores: without
//! any bridge; with the MAVLink bridge sending GPS_INPUT and ODOMETRY to a
//! UDP sink on loopback (this process reads and counts the datagrams); with
//! it sending to a loopback port nobody listens on; and with every bridge on
//! (`--mavlink` to the sink, `--foxglove` on a free loopback port, `--record`
//! an MCAP file). Per case: deadline misses, end-to-end p50/p99/max and the
//! p99's ratio to the flight without bridges; for the MAVLink bridge:
//! messages sent, link errors, drops and the estimate-publish-to-wire latency
//! p50/p99/max of each message. Writes `mavlink.json` beside the table.

use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::{json, Value};

use super::stages::run_pipeline;

/// `lodestar bench mavlink`
#[derive(Args, Clone, Debug)]
pub struct MavlinkBenchArgs {
    /// Seconds of flight per case.
    #[arg(long, default_value_t = 40.0)]
    pub seconds: f64,
    /// CPUs to pin the pipeline to.
    #[arg(long, value_delimiter = ',', default_value = "0,1")]
    pub cores: Vec<usize>,
    /// Scenario TOML (the built-in default scenario without it).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "out/bench")]
    pub out: PathBuf,
}

/// A count of the report as text for the table (`-` when missing).
fn count(v: &Value) -> String {
    v.as_u64().map_or("-".into(), |n| n.to_string())
}

/// One flight of the benchmark.
struct Case {
    name: &'static str,
    /// The UDP port the MAVLink bridge sends to (none: no MAVLink bridge).
    mavlink: Option<u16>,
    /// The Foxglove bridge serves and records too.
    foxglove: bool,
}

/// The cases, in the order they fly.
fn cases(heard: u16, unheard: u16) -> [Case; 4] {
    let case = |name, mavlink, foxglove| Case {
        name,
        mavlink,
        foxglove,
    };
    [
        case("without", None, false),
        case("heard", Some(heard), false),
        case("unheard", Some(unheard), false),
        case("all", Some(heard), true),
    ]
}

/// A loopback TCP port free now (for the Foxglove server).
fn free_tcp_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Runs the benchmark.
pub fn run(args: &MavlinkBenchArgs) -> Result<()> {
    let sink = UdpSocket::bind("127.0.0.1:0").context("binding the UDP sink")?;
    let port = sink.local_addr()?.port();
    // A port bound and let go: nobody listens there.
    let unheard = UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port();
    let received = Arc::new(AtomicU64::new(0));
    let counter = received.clone();
    // Blocking reads on its own thread: the sink sleeps between datagrams.
    std::thread::spawn(move || {
        let mut buf = [0u8; 2048];
        while sink.recv(&mut buf).is_ok() {
            counter.fetch_add(1, Ordering::Relaxed);
        }
    });
    let cores = args
        .cores
        .iter()
        .map(|c| c.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let mut reports = serde_json::Map::new();
    for Case {
        name,
        mavlink,
        foxglove,
    } in cases(port, unheard)
    {
        let out = args.out.join(format!("mavlink-{name}"));
        let mut flags: Vec<String> = vec![
            "--mode".into(),
            "realtime".into(),
            "--duration".into(),
            args.seconds.to_string(),
            "--cores".into(),
            cores.clone(),
            "--run".into(),
            format!("bench-mavlink-{name}-{}", std::process::id()),
        ];
        if let Some(scenario) = &args.scenario {
            flags.extend(["--scenario".into(), scenario.display().to_string()]);
        }
        if let Some(port) = mavlink {
            flags.extend(["--mavlink".into(), format!("udpout:127.0.0.1:{port}")]);
        }
        if foxglove {
            std::fs::create_dir_all(&out)?;
            flags.extend([
                "--foxglove".into(),
                format!("127.0.0.1:{}", free_tcp_port()?),
                "--record".into(),
                std::path::absolute(out.join("flight.mcap"))?
                    .display()
                    .to_string(),
            ]);
        }
        let report = run_pipeline(&flags, &out)?;
        reports.insert(name.into(), report);
    }
    let e2e = |r: &Value, k: &str| r["end_to_end"][k].as_f64().unwrap_or(f64::NAN);
    let p99_without = e2e(&reports["without"], "p99_us");
    println!(
        "{:<8} {:>7} {:>9} {:>9} {:>9} {:>10}",
        "bridge", "misses", "e2e p50", "e2e p99", "e2e max", "p99 ratio"
    );
    for Case { name, .. } in cases(port, unheard) {
        let r = &reports[name];
        println!(
            "{:<8} {:>7} {:>7.2}ms {:>7.2}ms {:>7.2}ms {:>10.3}",
            name,
            count(&r["end_to_end"]["deadline_misses"]),
            e2e(r, "p50_us") / 1e3,
            e2e(r, "p99_us") / 1e3,
            e2e(r, "max_us") / 1e3,
            e2e(r, "p99_us") / p99_without
        );
    }
    println!(
        "\n{:<8} {:<10} {:>6} {:>8} {:>7} {:>10} {:>10} {:>10}",
        "bridge", "message", "sent", "dropped", "errors", "wire p50", "wire p99", "wire max"
    );
    let mut summary = serde_json::Map::new();
    for Case { name, mavlink, .. } in cases(port, unheard) {
        let r = &reports[name];
        let mut case = json!({
            "deadline_misses": r["end_to_end"]["deadline_misses"],
            "e2e_p50_us": e2e(r, "p50_us"),
            "e2e_p99_us": e2e(r, "p99_us"),
            "e2e_p99_ratio": e2e(r, "p99_us") / p99_without,
        });
        if mavlink.is_some() {
            let b = &r["bridges"]["mavlink"];
            for kind in ["gps_input", "odometry"] {
                let l = &b["send_latency"][kind];
                let f = |k: &str| l[k].as_f64().unwrap_or(f64::NAN);
                println!(
                    "{:<8} {:<10} {:>6} {:>8} {:>7} {:>8.3}ms {:>8.3}ms {:>8.3}ms",
                    name,
                    kind,
                    count(&b["sent"][kind]),
                    count(&b["dropped"]),
                    count(&b["link_errors"]),
                    f("p50_us") / 1e3,
                    f("p99_us") / 1e3,
                    f("max_us") / 1e3
                );
            }
            case["bridge"] = json!({
                "sent": b["sent"], "link_errors": b["link_errors"], "dropped": b["dropped"],
                "send_latency": b["send_latency"],
            });
        }
        summary.insert(name.into(), case);
    }
    let received = received.load(Ordering::Relaxed);
    println!("\ndatagrams the sink received: {received}");
    let summary = json!({
        "seconds": args.seconds,
        "cores": args.cores,
        "cases": summary,
        "datagrams_received": received,
    });
    std::fs::create_dir_all(&args.out)?;
    let path = args.out.join("mavlink.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!("wrote {}", path.display());
    Ok(())
}
