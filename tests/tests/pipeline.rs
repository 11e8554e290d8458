//! The multi-process pipeline, started for real: `lodestar run` with its five
//! stage processes over iceoryx2, in lockstep so that every run of a seed is
//! the same flight. Swaps and crashes must not change that flight at all.

use std::process::Stdio;

use lodestar_messages::{
    Command as CommandMsg, CorrespondenceMsg, EstimateMsg, Fix, FixStatus, FrameHeader, Matches,
    Stamp, Tick, MAX_CORRESPONDENCES,
};
use lodestar_stage::{Bus, Topic};
use lodestar_tests::flight::{
    default_scenario, estimates, fly_together, num, report, run_command, run_name, scratch,
    succeed, wait_for_tick, Flight, STAGES,
};
use lodestar_tests::{binary, lodestar};
use serde_json::Value;

#[test]
fn lockstep_flight_is_accurate_and_unchanged_by_swaps_and_crashes() {
    let dir = scratch("lockstep");
    let scenario = default_scenario(&dir);
    let seconds = 32.0; // 321 ticks
    let (plain, swapped, crashed) = (dir.join("plain"), dir.join("swapped"), dir.join("crashed"));
    let swaps: Vec<String> = STAGES
        .iter()
        .enumerate()
        .flat_map(|(i, s)| ["--swap-at".to_string(), format!("{s}@{}", 40 + 40 * i)])
        .collect();
    let kills: Vec<String> = STAGES
        .iter()
        .enumerate()
        .flat_map(|(i, s)| ["--kill-at".to_string(), format!("{s}@{}", 60 + 40 * i)])
        .collect();
    let swaps: Vec<&str> = swaps.iter().map(String::as_str).collect();
    let kills: Vec<&str> = kills.iter().map(String::as_str).collect();
    // The three flights at once: lockstep makes each the same whatever the load.
    // The plain one has no warm spares, the others do (the default): a spare
    // in standby, and its promotion, must not change the flight either.
    fly_together(
        &scenario,
        seconds,
        &[
            Flight {
                out: &plain,
                run: run_name("plain"),
                extra: &["--spares", "off"],
                what: "plain run",
            },
            Flight {
                out: &swapped,
                run: run_name("swapped"),
                extra: &swaps,
                what: "run with swaps",
            },
            Flight {
                out: &crashed,
                run: run_name("crashed"),
                extra: &kills,
                what: "run with kills",
            },
        ],
    );

    // The plain flight: every frame served by every stage, none lost, and the
    // accuracy with images in the loop. Measured on this flight (2026-12-17,
    // the 16x12 grid and `match_distinct_px = 3`): position RMSE 5.95 m,
    // tracking RMSE 6.10 m, largest error 14.7 m, ANEES 0.84 (one pass
    // without the grid: 9.04, 9.28, 21.8 m, 0.82; the whole route at two
    // seeds is tests/tests/accuracy.rs). The bounds leave 1.5-2x; taking
    // each fix's bearings one at a time (RMSE 15.1 m, tracking 19.8 m, ANEES
    // 4.9 before the grid) fails them. ANEES within [0.3, 2]: honest,
    // allowing for the few independent samples a 32 s flight's errors hold.
    let r = report(&plain);
    assert_eq!(r["mode"], "lockstep");
    // 32 s at 10 Hz: ticks 0..=320, and lockstep serves each one.
    assert_eq!(r["frames"], 321, "{r}");
    assert_eq!(r["lost_frames"], 0, "{r}");
    for s in STAGES {
        let st = &r["stages"][s];
        assert_eq!(st["count"], 321, "{s}: {st}");
        assert_eq!(st["rejected_inputs"], 0, "{s}: {st}");
        assert_eq!(st["dropped_inputs"], 0, "{s}: {st}");
        for key in [
            "p50_us",
            "p90_us",
            "p99_us",
            "p999_us",
            "max_us",
            "deadline_us",
            "deadline_misses",
        ] {
            assert!(st[key].is_number(), "{s}.{key} missing: {st}");
        }
    }
    let a = &r["accuracy"];
    assert!(num(&a["position_rmse_m"]) <= 12.0, "{a}");
    assert!(num(&a["tracking_rmse_m"]) <= 12.0, "{a}");
    assert!(num(&a["max_position_error_m"]) <= 40.0, "{a}");
    assert!((0.3..=2.0).contains(&num(&a["anees"])), "{a}");
    // Most frames over the map give a fix (measured: 307 of 321, 96%; 284
    // without the grid; 0.7 leaves about 1.35x).
    assert!(num(&a["fixes"]) >= 0.7 * 321.0, "{a}");
    // Control times every command from its frame's capture: one per tick.
    assert!(num(&r["end_to_end"]["count"]) >= 321.0, "{r}");
    fixes_are_near_their_bound(&a["fix_bound"], num(&a["fixes"]));
    funnel_narrows(&plain.join("trace.csv"));
    hops_in_order(&plain.join("trace.csv"));

    // Swapped: five hand-overs, nothing lost, and the very same flight.
    let s = report(&swapped);
    let events = s["swaps"].as_array().expect("swaps");
    // One --swap-at per stage.
    assert_eq!(events.len(), 5, "{s}");
    for e in events {
        assert_eq!(e["lost_frames"], 0, "{e}");
        assert_eq!(e["missed_deadlines"], 0, "{e}");
    }
    let done: Vec<&str> = events
        .iter()
        .map(|e| e["stage"].as_str().unwrap())
        .collect();
    assert_eq!(done, STAGES);
    assert_eq!(s["lost_frames"], 0);
    assert_eq!(
        estimates(&swapped),
        estimates(&plain),
        "a swap changed the estimate"
    );

    // Crashed: each stage SIGKILLed once, restarted from the state the
    // launcher saw last, the run completes, and again the same flight.
    let c = report(&crashed);
    let restarts = c["restarts"].as_array().expect("restarts");
    // One --kill-at per stage.
    assert_eq!(restarts.len(), 5, "{c}");
    for e in restarts {
        assert_eq!(e["cause"], "signal 9", "{e}");
        assert!(e["lost_frames"].is_u64(), "{e}");
    }
    assert_eq!(c["frames"], 321);
    assert_eq!(c["lost_frames"], 0, "lockstep loses nothing to a crash");
    assert_eq!(
        estimates(&crashed),
        estimates(&plain),
        "a crash changed the estimate"
    );
}

/// Every accepted fix has its Cramér-Rao bound (from its own inliers at the
/// true pose), and the fixes' errors are near it. Measured on this flight:
/// median |error| / sqrt(tr CRB) 1.15, 95th percentile 2.38 (1.28 and 2.86
/// on 60 s of seed 8675309). A centre error exactly at its bound would give
/// a median of 0.89 (the median of a chi-square of 3 over 3, square-rooted),
/// so a median under 0.6 means a bound too loose (the wrong noise or
/// Jacobian); over 1.8, fixes far off what their inliers allow.
fn fixes_are_near_their_bound(bound: &Value, fixes: f64) {
    assert_eq!(
        num(&bound["fixes"]),
        fixes,
        "a fix without its bound: {bound}"
    );
    let median = num(&bound["ratio_median"]);
    assert!((0.6..=1.8).contains(&median), "{bound}");
    assert!(num(&bound["ratio_p95"]) <= 4.0, "{bound}");
    assert!(num(&bound["crb_median_m"]) > 0.0, "{bound}");
}

/// `trace.csv`'s rows split into fields, with a lookup of a column's index
/// by name (which panics naming a missing one).
fn read_trace(trace: &std::path::Path) -> (impl Fn(&str) -> usize, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(trace).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    let column = move |name: &str| header.iter().position(|h| h == name).expect(name);
    (column, rows)
}

/// The cells of `columns` in `row` parsed as `T`; `None` if any is empty
/// or unreadable (the tick has no such figures).
fn cells<T: std::str::FromStr>(row: &[String], columns: &[usize]) -> Option<Vec<T>> {
    columns.iter().map(|&i| row[i].parse::<T>().ok()).collect()
}

/// The match funnel in `trace.csv` narrows at every step: features, those
/// with a candidate in the search radius, those passing the ratio test, the
/// matches, the inliers, the correct inliers.
fn funnel_narrows(trace: &std::path::Path) {
    let (column, rows) = read_trace(trace);
    let steps = [
        "features",
        "with_candidates",
        "ratio_passed",
        "matches",
        "inliers",
        "correct_inliers",
    ]
    .map(&column);
    let mut checked = 0;
    for row in &rows {
        let Some(counts) = cells::<u32>(row, &steps) else {
            continue; // no accepted fix on this tick
        };
        if row[column("fix_status")] != "0" {
            continue;
        }
        assert!(
            counts.windows(2).all(|w| w[0] >= w[1]),
            "the funnel widens at tick {}: {counts:?}",
            row[0]
        );
        checked += 1;
    }
    assert!(checked > 200, "only {checked} fixes with a funnel");
}

/// The hop times in `trace.csv` follow the chain: in lockstep the pkf waits
/// for its tick's fix, so each tick's matches, fix, estimate and command go
/// out in that order after the frame's capture.
fn hops_in_order(trace: &std::path::Path) {
    let (column, rows) = read_trace(trace);
    let hops = ["matches_ms", "fix_ms", "estimate_ms", "command_ms"].map(&column);
    let mut checked = 0;
    for row in &rows {
        let Some(times) = cells::<f64>(row, &hops) else {
            continue; // a tick without a frame
        };
        assert!(
            times[0] > 0.0 && times.windows(2).all(|w| w[0] <= w[1]),
            "hops out of order at tick {}: {times:?} ms",
            row[0]
        );
        checked += 1;
    }
    assert!(checked > 200, "only {checked} ticks with every hop");
}

/// Opens publishers on the run's services and sends one malformed message to
/// each input service of each stage. The ports are returned: a sample whose
/// publisher is gone may be withdrawn before a busy stage reads it.
fn inject_malformed(run: &str) -> Box<dyn std::any::Any> {
    let bus = Bus::new(run, "injector", 9999).expect("bus");
    let bad = |tick| Stamp {
        version: 999,
        ..Stamp::new(0, tick, 0)
    };
    let ok = |tick| Stamp::new(0, tick, 0);
    // Frames: a header that does not describe its payload.
    let frames = bus.frame_output(640 * 480).unwrap();
    let mut f = frames.loan(640 * 480).unwrap();
    *f.user_header_mut() = FrameHeader {
        stamp: ok(1),
        width: 10,
        height: 10,
        intrinsics: [554.0, 554.0, 320.0, 240.0],
    };
    frames.send(f).unwrap();
    // Ticks: NaN acceleration.
    let ticks = bus.output::<Tick>(Topic::Ticks).unwrap();
    ticks
        .send_raw(Tick {
            stamp: ok(1),
            applied_accel: [f64::NAN, 0.0, 0.0],
            ..Default::default()
        })
        .unwrap();
    // Matches: more correspondences than the message holds.
    let matches = bus.output::<Matches>(Topic::Matches).unwrap();
    matches
        .send_raw(Matches {
            stamp: ok(1),
            count: MAX_CORRESPONDENCES as u32 + 7,
            correspondences: [CorrespondenceMsg::default(); MAX_CORRESPONDENCES],
            ..Default::default()
        })
        .unwrap();
    // Fixes: an unknown version.
    let fixes = bus.output::<Fix>(Topic::Fixes).unwrap();
    fixes
        .send_raw(Fix {
            stamp: bad(1),
            status: FixStatus::Ok as u32,
            ..Default::default()
        })
        .unwrap();
    // Estimates: a negative variance (the features, ransac and control stages read them).
    let estimates = bus.output::<EstimateMsg>(Topic::Estimates).unwrap();
    let mut e = EstimateMsg {
        stamp: ok(1),
        ..Default::default()
    };
    e.p[0][0] = -4.0;
    estimates.send_raw(e).unwrap();
    // Commands: infinite acceleration.
    let commands = bus.output::<CommandMsg>(Topic::Commands).unwrap();
    commands
        .send_raw(CommandMsg {
            stamp: ok(1),
            accel: [0.0, f64::INFINITY, 0.0],
        })
        .unwrap();
    Box::new((bus, frames, ticks, matches, fixes, estimates, commands))
}

#[test]
fn malformed_messages_are_rejected_and_counted_while_stats_and_swap_work() {
    let dir = scratch("malformed");
    let scenario = default_scenario(&dir);
    let out = dir.join("out");
    let run = run_name("malformed");
    let mut child = run_command(&scenario, &out, &run, 25.0, &[])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_tick(&run, 30, &mut child);
    let _injector = inject_malformed(&run);

    // The live table lists the five stages.
    let stats = lodestar(&["stats", "--run", &run, "--once"]);
    let table = succeed(stats.clone(), "lodestar stats");
    let table = format!("{}{table}", String::from_utf8_lossy(&stats.stdout));
    for s in STAGES {
        assert!(table.contains(s), "{s} missing from:\n{table}");
    }
    // A swap through the command, to a binary named on the command line, while the flight goes on.
    let successor = binary("lodestar-ransac");
    let swap = lodestar(&[
        "swap",
        "ransac",
        "--run",
        &run,
        "--binary",
        successor.to_str().unwrap(),
    ]);
    succeed(swap.clone(), "lodestar swap");
    let answer: Value = serde_json::from_slice(&swap.stdout).expect("swap prints JSON");
    // Asked after truth reached tick 30, so the hand-over cannot be earlier.
    assert!(
        answer["took_over_at_tick"].as_u64().unwrap() >= 30,
        "{answer}"
    );

    succeed(
        child.wait_with_output().unwrap(),
        "run with injected messages",
    );
    let r = report(&out);
    // Each stage rejected what was meant for it and went on serving every frame:
    // at least one rejection per malformed message inject_malformed sent to its
    // inputs (named in each message).
    let rejected = |s: &str| r["stages"][s]["rejected_inputs"].as_u64().unwrap();
    assert!(rejected("source") >= 1, "commands: {r}");
    assert!(rejected("features") >= 2, "frames and estimates: {r}");
    assert!(rejected("ransac") >= 2, "matches and estimates: {r}");
    assert!(rejected("pkf") >= 2, "ticks and fixes: {r}");
    assert!(rejected("control") >= 1, "estimates: {r}");
    let reasons = r["stages"]["features"]["rejections"].to_string();
    assert!(reasons.contains("frame.width*height"), "{reasons}");
    // 25 s at 10 Hz: ticks 0..=250, none lost to the bad messages.
    assert_eq!(r["frames"], 251);
    assert_eq!(r["lost_frames"], 0, "{r}");
    assert_eq!(r["stages"]["pkf"]["count"], 251, "{r}");
    let swaps = r["swaps"].as_array().unwrap();
    assert_eq!(swaps.len(), 1);
    assert_eq!(swaps[0]["stage"], "ransac");
    assert_eq!(swaps[0]["binary"], successor.to_str().unwrap());
    assert_eq!(swaps[0]["cause"], "lodestar swap");
    assert_eq!(swaps[0]["lost_frames"], 0);
}

#[test]
fn bad_scenarios_and_flags_give_clear_errors() {
    let dir = scratch("errors");
    let typo = dir.join("typo.toml");
    std::fs::write(&typo, "name = \"x\"\nwaypionts = [[0, 0, 1000]]\n").unwrap();
    let out = lodestar(&[
        "run",
        "--scenario",
        typo.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("typo.toml") && err.contains("waypionts"),
        "{err}"
    );

    let nothing = dir.join("nothing.toml");
    std::fs::write(&nothing, "name = \"x\"\nworld = \"/no/such/world\"\n").unwrap();
    let out = lodestar(&[
        "run",
        "--scenario",
        nothing.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("/no/such/world") && err.contains("missing"),
        "{err}"
    );

    let out = lodestar(&["run", "--cores", "4096", "--out", dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("CPU 4096"), "{err}");

    let out = lodestar(&["swap", "pkf", "--run", "nobody-runs-this", "--timeout", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("nobody-runs-this"),
        "{err}"
    );
}

#[test]
fn sigint_stops_every_stage_cleanly_with_a_partial_report() {
    let dir = scratch("sigint");
    let scenario = default_scenario(&dir);
    let run = run_name("sigint");
    let out = dir.join("out");
    let mut child = run_command(&scenario, &out, &run, 60.0, &[])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_tick(&run, 20, &mut child);
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let stderr = succeed(child.wait_with_output().unwrap(), "the interrupted run");
    assert!(stderr.contains("interrupted"), "{stderr}");
    let r = report(&out);
    let frames = r["frames"].as_u64().unwrap();
    // Interrupted after truth reached tick 20 and before the full 60 s
    // flight's 601 frames: a partial report, neither empty nor complete.
    assert!((20..601).contains(&frames), "{r}");
    // Every stage was asked to stop, wrote its histograms and left; each had
    // served the 20 ticks seen before the signal.
    for s in STAGES {
        assert!(r["stages"][s]["count"].as_u64().unwrap() >= 20, "{s}: {r}");
    }
    assert!(Bus::dead_nodes_of_run(&run).unwrap().is_empty());
}
