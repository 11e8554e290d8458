//! Restarts that lose nothing: every stage has a warm spare in standby, and
//! when the active instance is SIGKILLed in a realtime flight the launcher
//! promotes the spare with the swap's hand-over. From `report.json`, per
//! restart: serving again within 100 ms of the SIGKILL, at most one frame
//! lost (never captured or never fixed) from the kill to five ticks after
//! the take-over, and no deadline miss in any other stage meanwhile.

use std::process::{Command, Stdio};

use lodestar_tests::binary;
use lodestar_tests::flight::{default_scenario, num, report, run_name, scratch, succeed, STAGES};

#[test]
fn each_stage_killed_in_a_realtime_flight_is_serving_again_within_100_ms() {
    let dir = scratch("restart");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    // 45 s, one kill every 7 s: each new spare has loaded before the next kill.
    let kills: Vec<String> = STAGES
        .iter()
        .enumerate()
        .flat_map(|(i, s)| ["--kill-at".to_string(), format!("{s}@{}", 80 + 70 * i)])
        .collect();
    let child = Command::new(binary("lodestar"))
        .args([
            "run",
            "--mode",
            "realtime",
            "--seed",
            "1",
            "--duration",
            "45",
        ])
        .arg("--scenario")
        .arg(&scenario)
        .arg("--out")
        .arg(&out)
        .arg("--run")
        .arg(run_name("restart"))
        .args(&kills)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("lodestar run starts");
    let stderr = succeed(child.wait_with_output().unwrap(), "the realtime run");
    let r = report(&out);
    let restarts = r["restarts"].as_array().expect("restarts");
    let stages: Vec<&str> = restarts
        .iter()
        .map(|e| e["stage"].as_str().unwrap())
        .collect();
    assert_eq!(stages, STAGES, "one restart per stage killed:\n{stderr}");
    for e in restarts {
        let stage = e["stage"].as_str().unwrap();
        assert_eq!(e["cause"], "signal 9", "{e}");
        assert_eq!(e["promoted_spare"], true, "{stage}: {e}\n{stderr}");
        // Serving again within 100 ms of the SIGKILL (the launcher notices
        // the death through SIGCHLD, so detection is part of it).
        let ms = num(&e["kill_to_serving_ms"]);
        assert!(ms <= 100.0, "{stage}: {ms} ms from SIGKILL to serving: {e}");
        assert!(num(&e["detect_to_serving_ms"]) <= ms, "{e}");
        let outage = &e["outage"];
        assert!(num(&outage["lost_frames"]) <= 1.0, "{stage}: {outage}");
        for other in STAGES.iter().filter(|s| **s != stage) {
            assert_eq!(
                outage["misses"][*other], 0,
                "{stage} killed: {other} missed deadlines: {outage}"
            );
        }
    }
    // The flight flew every tick of 45 s.
    assert_eq!(r["ticks"], 451, "{r}");
}
