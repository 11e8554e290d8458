//! Messages and configs that are well-formed but absurd must not wedge the
//! pipeline: an absurd tick is rejected and counted by every stage it
//! reaches, a flood of future fixes leaves the PKF's buffer bounded, an
//! absurd scenario is refused naming the field, and a stage that stops
//! serving ends a lockstep run with a message naming it instead of a hang.

use std::path::Path;
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

use lodestar_messages::{
    CorrespondenceMsg, EstimateMsg, Fix, FixStatus, FrameHeader, Matches, Role, StageStats, Stamp,
    Tick, Truth, MAX_CORRESPONDENCES,
};
use lodestar_stage::metrics::Metrics;
use lodestar_stage::{Bus, Topic};
use lodestar_tests::flight::{default_scenario, run_command, run_name, scratch};
use lodestar_tests::lodestar;
use serde_json::Value;

/// `lodestar run` in lockstep, in its own process group (so that a test that
/// gives up can kill the launcher and every stage at once).
fn lockstep(scenario: &Path, out: &Path, run: &str, seconds: f64, extra: &[&str]) -> Child {
    use std::os::unix::process::CommandExt;
    run_command(scenario, out, run, seconds, extra)
        .process_group(0)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("lodestar run starts")
}

fn report(out: &Path) -> Value {
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json");
    serde_json::from_str(&text).expect("report.json is JSON")
}

/// The newest tick of the run's truth once it reaches `tick`.
fn wait_for_tick(run: &str, tick: u64, child: &mut Child) -> u64 {
    let bus = Bus::new(run, "watcher", 9998).expect("bus");
    let truth = bus.input::<Truth>(Topic::Truth, 512).unwrap();
    let mut metrics = Metrics::new("watcher", 0, 1);
    let start = Instant::now();
    loop {
        if let Some(t) = truth.drain(&mut metrics).iter().map(|t| t.stamp.tick).max() {
            if t >= tick {
                return t;
            }
        }
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = std::io::Read::read_to_string(&mut e, &mut err);
            }
            panic!("the run ended ({status}) before tick {tick}:\n{err}");
        }
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "tick {tick} never came"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits for `child` at most `limit`; on time-out kills its process group
/// (and `also`) and panics.
fn wait_bounded(mut child: Child, limit: Duration, also: &[u32]) -> (Output, Duration) {
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return (child.wait_with_output().unwrap(), start.elapsed());
        }
        if start.elapsed() > limit {
            // SAFETY: kill(2) on the process group `lockstep` created for the run.
            unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
            for pid in also {
                // SAFETY: kill(2) on a stage process of the run this test started.
                unsafe { libc::kill(*pid as i32, libc::SIGKILL) };
            }
            let out = child.wait_with_output().unwrap();
            panic!(
                "the run did not end within {limit:?}:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stage(r: &Value, s: &str) -> Value {
    r["stages"][s].clone()
}

fn reasons(r: &Value, s: &str) -> String {
    r["stages"][s]["rejections"].to_string()
}

fn figure(r: &Value, s: &str, key: &str) -> u64 {
    r["stages"][s]["extra"]
        .as_array()
        .expect("per-instance figures")
        .iter()
        .map(|e| {
            e["figures"][key]
                .as_u64()
                .unwrap_or_else(|| panic!("{s}: no figure {key}: {e}"))
        })
        .max()
        .expect("one instance at least")
}

#[test]
fn absurd_ticks_are_rejected_and_counted_and_the_flight_completes() {
    let dir = scratch("ticks");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    let run = run_name("ticks");
    let seconds = 25.0; // ticks 0..=250
    let mut child = lockstep(&scenario, &out, &run, seconds, &[]);
    let now = wait_for_tick(&run, 30, &mut child);

    let bus = Bus::new(&run, "injector", 9999).expect("bus");
    let ok = |tick| Stamp::new(0, tick, 0);
    let huge = 1u64 << 60;
    // Inside the flight (251 ticks) but some 200 ticks ahead of every stage.
    let ahead = 245;
    assert!(
        ahead > now + 100,
        "the flight went too fast for the test: at {now}"
    );
    // Ticks for the PKF (without a frame: the launcher's own frame count stays exact).
    let ticks = bus.output::<Tick>(Topic::Ticks).unwrap();
    for t in [huge, ahead] {
        ticks
            .send_raw(Tick {
                stamp: ok(t),
                ..Default::default()
            })
            .unwrap();
    }
    // Estimates for control, features and ransac.
    let estimates = bus.output::<EstimateMsg>(Topic::Estimates).unwrap();
    for t in [huge, ahead] {
        estimates
            .send_raw(EstimateMsg {
                stamp: ok(t),
                ..Default::default()
            })
            .unwrap();
    }
    // A frame for features and matches for ransac.
    let frames = bus.frame_output(640 * 480).unwrap();
    let mut f = frames.loan(640 * 480).unwrap();
    *f.user_header_mut() = FrameHeader {
        stamp: ok(huge),
        width: 640,
        height: 480,
        intrinsics: [554.0, 554.0, 320.0, 240.0],
    };
    frames.send(f).unwrap();
    let matches = bus.output::<Matches>(Topic::Matches).unwrap();
    matches
        .send_raw(Matches {
            stamp: ok(huge),
            count: 0,
            correspondences: [CorrespondenceMsg::default(); MAX_CORRESPONDENCES],
            ..Default::default()
        })
        .unwrap();
    // A flood of future fixes inside the window: four for each of 60 ticks
    // ahead, in bursts the PKF's 64-sample buffer holds.
    let fixes = bus.output::<Fix>(Topic::Fixes).unwrap();
    let mut sent = 0;
    for _ in 0..4 {
        for k in 0..60 {
            fixes
                .send_raw(Fix {
                    stamp: ok(now + 3 + k),
                    status: FixStatus::NoConsensus as u32,
                    ..Default::default()
                })
                .unwrap();
            sent += 1;
            if sent % 30 == 0 {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }

    // A hang would end in the watchdog's error (10 s without progress), not here.
    let (output, _) = wait_bounded(child, Duration::from_secs(600), &[]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "the run failed:\n{stderr}");
    let r = report(&out);
    // The flight completed: every tick estimated and commanded.
    assert_eq!(r["frames"], 251, "{r}");
    assert_eq!(stage(&r, "pkf")["count"], 251, "{r}");
    assert_eq!(stage(&r, "control")["count"], 251, "control silenced: {r}");
    assert!(r["stalled"].is_null(), "{r}");
    // Each stage rejected each absurd tick under its own reason.
    let pkf = reasons(&r, "pkf");
    assert!(
        pkf.contains("ticks: stamp.tick is past the end of the flight"),
        "{pkf}"
    );
    assert!(
        pkf.contains("ticks: stamp.tick is too far ahead of the ticks seen"),
        "{pkf}"
    );
    for s in ["control", "features", "ransac"] {
        let why = reasons(&r, s);
        assert!(
            why.contains("estimates: stamp.tick is past the end of the flight"),
            "{s}: {why}"
        );
        assert!(
            why.contains("estimates: stamp.tick is too far ahead of the ticks seen"),
            "{s}: {why}"
        );
        assert!(
            stage(&r, s)["rejected_inputs"].as_u64().unwrap() >= 2,
            "{s}: {r}"
        );
    }
    assert!(
        reasons(&r, "features").contains("frames: frame.stamp.tick is past the end of the flight"),
        "{}",
        reasons(&r, "features")
    );
    assert!(
        reasons(&r, "ransac").contains("matches: stamp.tick is past the end of the flight"),
        "{}",
        reasons(&r, "ransac")
    );
    // The flood: at most 64 early fixes kept (one a tick of the window's lead),
    // the duplicates dropped and counted. Of the 180 duplicates, those of
    // ticks the filter passes during the flood are discarded as applied
    // already (not early) and a burst may overflow the subscriber's buffer:
    // a third of them is the floor.
    let peak = figure(&r, "pkf", "early_fixes_peak");
    assert!(peak <= 64, "early buffer grew to {peak}");
    let dropped = figure(&r, "pkf", "early_fixes_dropped");
    assert!(dropped >= 60, "{dropped} early fixes dropped: {r}");
    assert!(stage(&r, "pkf")["dropped_inputs"].as_u64().unwrap() >= dropped);
}

#[test]
fn absurd_scenarios_are_refused_naming_the_field() {
    let dir = scratch("scenarios");
    // No world needed: validation comes first, and a scenario that passed it
    // would fail on the missing world with another message.
    let cases = [
        ("initial_sigma = [20, 20, nan, 2, 2, 2]", "initial_sigma[2]"),
        ("initial_sigma = [20, 20, 20, 2, 2, -1]", "initial_sigma[5]"),
        ("perturbation_sigma = inf", "perturbation_sigma"),
        ("perturbation_sigma = -0.1", "perturbation_sigma"),
        ("camera = { cx = nan }", "camera.cx"),
        ("camera = { cy = 1e9 }", "camera.cy"),
        ("camera = { attitude_sigma = nan }", "camera.attitude_sigma"),
        ("camera = { width = 100000 }", "camera.width"),
        ("areas = [[0, 0, 10, 10], [0, 0, nan, 10]]", "areas[1][2]"),
        ("areas = [[0, 0, 10, 10], [50, 0, 10, 10]]", "areas[1]"),
        ("dt = -inf", "dt"),
        ("speed = nan", "speed"),
        ("landmark_sigma = [2, inf, 3]", "landmark_sigma[1]"),
        ("accel_limits = [nan, 2]", "accel_limits[0]"),
        (
            "waypoints = [[0, 0, 1000], [5000, 0, inf]]",
            "waypoints[1][2]",
        ),
        ("pixel_sigma = 0", "pixel_sigma"),
        ("[scheduling]\npkf = 120", "scheduling.pkf"),
        ("match_distinct_px = -1.0", "match_distinct_px"),
    ];
    for (i, (line, field)) in cases.iter().enumerate() {
        let path = dir.join(format!("bad{i}.toml"));
        std::fs::write(
            &path,
            format!("name = \"bad\"\nworld = \"/no/such/world\"\n{line}\n"),
        )
        .unwrap();
        let out = lodestar(&[
            "run",
            "--scenario",
            path.to_str().unwrap(),
            "--out",
            dir.join("out").to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{line}: accepted");
        assert!(
            err.contains(&format!("{field} = ")) && err.contains(&format!("bad{i}.toml")),
            "{line}: the error does not name {field} and the file:\n{err}"
        );
    }
}

/// The pid of the active instance of `stage`, from the stats every stage publishes each second.
fn stage_pid(run: &str, name: &str) -> u32 {
    let bus = Bus::new(run, "pid-watcher", 9997).expect("bus");
    let stats = bus.input::<StageStats>(Topic::Stats, 512).unwrap();
    let mut metrics = Metrics::new("pid-watcher", 0, 1);
    let start = Instant::now();
    loop {
        if let Some(s) = stats
            .drain(&mut metrics)
            .iter()
            .find(|s| s.name() == name && s.role == Role::Active as u32)
        {
            return s.pid;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no stats from {name}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_stopped_stage_ends_a_lockstep_run_naming_it_within_the_stall_timeout() {
    let dir = scratch("stall");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    let run = run_name("stall");
    let mut child = lockstep(&scenario, &out, &run, 60.0, &["--stall-timeout", "3"]);
    wait_for_tick(&run, 20, &mut child);
    let pid = stage_pid(&run, "pkf");
    // SAFETY: kill(2) on the PKF process of the run this test started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGSTOP) }, 0);
    // 3 s without progress, then up to 6 s for the stages to stop (a stopped
    // one needs the SIGKILL after the SIGTERM) and the report: 30 s is ample
    // and bounds the test should the watchdog not fire.
    let (output, elapsed) = wait_bounded(child, Duration::from_secs(30), &[pid]);
    // SAFETY: as above; the process is gone by now, at worst this fails with ESRCH.
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "a stalled run must fail:\n{stderr}"
    );
    assert!(
        stderr.contains("waiting on pkf") && stderr.contains("stopped"),
        "the message does not name the stopped pkf:\n{stderr}"
    );
    assert!(
        elapsed >= Duration::from_secs(3),
        "stopped before the timeout: {elapsed:?}"
    );
    let r = report(&out);
    assert_eq!(r["stalled"]["stage"], "pkf", "{r}");
    assert!(r["stalled"]["tick"].as_u64().unwrap() >= 20, "{r}");
    assert!(
        r["frames"].as_u64().unwrap() >= 20,
        "what it had is written: {r}"
    );
}

#[test]
fn a_swap_whose_successor_never_comes_up_ends_the_run_naming_the_stage() {
    use std::os::unix::fs::PermissionsExt;
    let dir = scratch("swap-stall");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    let run = run_name("swapstall");
    // A "stage binary" that starts and never attaches: exec keeps one pid for the launcher's signals.
    let mute = dir.join("mute-stage.sh");
    std::fs::write(&mute, "#!/bin/sh\nexec sleep 120\n").unwrap();
    std::fs::set_permissions(&mute, std::fs::Permissions::from_mode(0o755)).unwrap();
    let mut child = lockstep(&scenario, &out, &run, 60.0, &["--stall-timeout", "2"]);
    wait_for_tick(&run, 20, &mut child);
    let asked = Instant::now();
    // The answer never comes; the launcher's own watchdog is what is tested.
    let _ = lodestar(&[
        "swap",
        "pkf",
        "--run",
        &run,
        "--binary",
        mute.to_str().unwrap(),
        "--timeout",
        "1",
    ]);
    // 2 s (or thrice the PKF's start-up, well under a second) for the
    // successor to come up, then the stop and the report: 30 s bounds it.
    let (output, _) = wait_bounded(child, Duration::from_secs(30), &[]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "a stalled swap must fail the run:\n{stderr}"
    );
    assert!(
        stderr.contains("waiting on pkf") && stderr.contains("did not come up in standby"),
        "the message does not name the swap of pkf:\n{stderr}"
    );
    assert!(
        asked.elapsed() >= Duration::from_secs(2),
        "{:?}",
        asked.elapsed()
    );
    let r = report(&out);
    assert_eq!(r["stalled"]["stage"], "pkf", "{r}");
}
