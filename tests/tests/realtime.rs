//! Realtime, the main job's mode: what only the wall clock exercises. A
//! stalled ransac makes fixes late, so the PKF must publish the prediction
//! alone on time and apply the late fix at its capture tick when it comes; a
//! SIGKILLed source must come back and fly the ticks it missed without frames
//! (the UAV flew on meanwhile); and `report.json` must say both happened.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lodestar_messages::Truth;
use lodestar_stage::metrics::Metrics;
use lodestar_stage::{now_ns, Bus, Topic};
use lodestar_tests::binary;
use lodestar_tests::flight::{default_scenario_with, num, report, run_name, scratch, succeed};

/// The pid of the stage process `binary` of the run writing into `out`
/// (stages are started as `BINARY --config OUT/pipeline.json ...`).
fn stage_pid(binary_name: &str, out: &Path) -> Option<i32> {
    let config = out.join("pipeline.json");
    let config = config.to_str()?;
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.first().is_some_and(|a| a.ends_with(binary_name))
            && args.iter().any(|a| a == config)
        {
            return Some(pid);
        }
    }
    None
}

#[test]
fn late_fixes_are_predicted_through_and_a_killed_source_catches_up() {
    let dir = scratch("realtime");
    // The stages between a frame and its command at real-time priorities
    // (not the default), the source's render threads beneath them.
    let scenario = default_scenario_with(
        &dir,
        "[scheduling]\nsource = 5\nransac = 40\npkf = 45\ncontrol = 50\n",
    );
    let out = dir.join("out");
    let run = run_name("realtime");
    let seconds = 16.0; // 161 ticks of 0.1 s
    let child = Command::new(binary("lodestar"))
        .args(["run", "--mode", "realtime", "--seed", "1", "--duration"])
        .arg(seconds.to_string())
        .arg("--scenario")
        .arg(&scenario)
        .arg("--out")
        .arg(&out)
        .arg("--run")
        .arg(&run)
        // No warm spare: the source must come back the slow way (reloading
        // the world) and catch up the ticks it missed. tests/restart.rs
        // covers the spare's promotion.
        .args(["--kill-at", "source@30", "--spares", "off"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("lodestar run starts");

    // Watch the truth for the tick times, and after the source's restart
    // stop ransac for five ticks, then let it go on 90 ms into a tick: the
    // newest matches it then serves are of that tick, whose estimate the PKF
    // has already published on the prediction alone (at 80 ms), so that fix
    // arrives late by construction.
    let bus = Bus::new(&run, "watcher", 9997).expect("bus");
    let truth = bus.input::<Truth>(Topic::Truth, 512).unwrap();
    let mut metrics = Metrics::new("watcher", 0, 1);
    let started = Instant::now();
    let mut newest: Option<Truth> = None;
    let tick_at = |newest: &Option<Truth>| newest.map_or(0, |t| t.stamp.tick);
    let mut wait_for = |tick: u64, newest: &mut Option<Truth>| {
        while tick_at(newest) < tick {
            if let Some(t) = truth.drain(&mut metrics).into_iter().last() {
                *newest = Some(t);
            }
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "tick {tick} never came"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    wait_for(80, &mut newest);
    let ransac = stage_pid("lodestar-ransac", &out).expect("the ransac process");
    // SAFETY: kill(2) with SIGSTOP/SIGCONT on a process of this test's run.
    unsafe { libc::kill(ransac, libc::SIGSTOP) };
    let stopped_at = tick_at(&newest);
    wait_for(stopped_at + 5, &mut newest);
    let t = newest.unwrap();
    let resume_ns = t.stamp.capture_ns + 90_000_000;
    std::thread::sleep(Duration::from_nanos(resume_ns.saturating_sub(now_ns())));
    unsafe { libc::kill(ransac, libc::SIGCONT) };
    drop(truth);
    drop(bus);

    succeed(child.wait_with_output().unwrap(), "the realtime run");
    let r = report(&out);
    assert_eq!(r["mode"], "realtime");
    // The UAV flew every tick, the source's outage included.
    assert_eq!(r["ticks"], 161, "{r}");
    let restarts = r["restarts"].as_array().expect("restarts");
    assert_eq!(restarts.len(), 1, "{r}");
    assert_eq!(restarts[0]["stage"], "source");
    assert_eq!(restarts[0]["cause"], "signal 9");
    let timely = &r["timeliness"];
    // The restarted source reloads the world for about a second: it must
    // fly those ticks without frames (one tick of outage is the least a
    // restart can cost), and every other tick has its frame.
    let caught_up = num(&timely["caught_up_ticks"]);
    assert!(caught_up >= 1.0, "{timely}");
    assert_eq!(num(&r["frames"]) + caught_up, 161.0, "{r}");
    // Ransac slept for five ticks: the PKF published at least four of them
    // on the prediction alone when their fixes did not come in time (the
    // tick in which it stopped may have had its fix already), and applied
    // at least the one fix that came late by construction.
    assert!(num(&timely["fix_timeouts"]) >= 4.0, "{timely}");
    assert!(num(&timely["late_fixes"]) >= 1.0, "{timely}");
    assert!(
        num(&timely["published_without_fix"]) >= num(&timely["fix_timeouts"]),
        "{timely}"
    );
    // Every instance, the restarted source's too, ran under the class
    // `[scheduling]` gives its stage in realtime, or says why it could not.
    for (stage, priority) in [("source", 5), ("ransac", 40), ("pkf", 45), ("control", 50)] {
        let got = r["stages"][stage]["scheduling"]
            .as_array()
            .expect("scheduling");
        assert!(!got.is_empty(), "{stage}: {got:?}");
        for g in got {
            let g = g.as_str().unwrap();
            assert!(
                g == format!("fifo {priority}")
                    || g.starts_with(&format!("other (SCHED_FIFO {priority} refused")),
                "{stage}: {g}"
            );
        }
    }
    assert_eq!(
        r["stages"]["features"]["scheduling"],
        serde_json::json!(["other"])
    );
    // A stage on SCHED_FIFO locks its memory where it may, and then takes
    // no page fault in its steady-state steps but where it maps a restarted
    // publisher's shared memory (the lock populates the new mapping, a few
    // pages, counted as faults: at most one step per restart). In lockstep,
    // unlocked, the same stages fault in 10-40 steps of a minute, iceoryx2's
    // shared memory touched afresh. Where it may not lock, its record says
    // why.
    for stage in ["ransac", "pkf", "control"] {
        let path = out.join("stages").join(format!("{stage}-0.json"));
        let record: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let extra = &record["extra"];
        let memory = extra["memory"].as_str().expect("memory");
        let faults = &extra["page_faults"];
        if r["stages"][stage]["scheduling"][0]
            .as_str()
            .is_some_and(|g| g.starts_with("fifo"))
            && memory == "locked"
        {
            assert!(num(&faults["steps"]) > 0.0, "{stage}: {faults}");
            assert_eq!(num(&faults["major_total"]), 0.0, "{stage}: {faults}");
            assert!(
                num(&faults["steps_faulting"]) <= restarts.len() as f64,
                "{stage}: {faults}"
            );
        } else {
            assert!(memory.starts_with("not locked ("), "{stage}: {memory}");
        }
    }
    // And the flight stayed on course: the whole-route lockstep bound of
    // the pipeline test (12 m, 1.5x the 8.4 m measured there).
    assert!(
        num(&r["accuracy"]["position_rmse_m"]) <= 12.0,
        "{}",
        r["accuracy"]
    );
}
