//! A run after a crashed run (launcher and stages SIGKILLed at once) starts
//! cleanly: what the dead processes left in shared memory is found and
//! removed, and the new flight loses nothing. Alone in its test binary, so no
//! other test's iceoryx2 node cleans up the crash's remains before the check.

use std::process::Stdio;

use lodestar_stage::Bus;
use lodestar_tests::flight::{
    default_scenario, report, run_command, run_name, scratch, succeed, wait_for_tick,
};

#[test]
fn a_run_after_a_crashed_run_starts_cleanly() {
    use std::os::unix::process::CommandExt;
    let dir = scratch("stale");
    let scenario = default_scenario(&dir);
    let run = run_name("stale");
    // The whole pipeline, launcher and stages, killed at once: its shared
    // memory and node records stay behind.
    let mut child = run_command(&scenario, &dir.join("first"), &run, 60.0, &[])
        .process_group(0)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_tick(&run, 10, &mut child);
    // SAFETY: kill(2) on the process group we created.
    unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
    let _ = child.wait();
    // What the crash left. No other test's iceoryx2 node can have cleaned it
    // up yet: this is the only test of its binary, and test binaries run one
    // at a time. (Any other iceoryx2 process on the machine cleans up every
    // dead node it finds, so only "something was left" is asserted: with
    // the suite alone, all six nodes are.)
    let left = Bus::dead_nodes_of_run(&run).unwrap();
    assert!(
        !left.is_empty(),
        "the crash left nothing behind to clean up: the test no longer tests a stale start"
    );
    eprintln!("left behind by the crash: {left:?}");
    let out = dir.join("second");
    succeed(
        run_command(&scenario, &out, &run, 3.0, &[])
            .output()
            .unwrap(),
        "the run after the crash",
    );
    assert_eq!(
        Bus::dead_nodes_of_run(&run).unwrap(),
        Vec::<String>::new(),
        "stale nodes remain"
    );
    let r = report(&out);
    assert_eq!(r["frames"], 31, "{r}");
    assert_eq!(r["lost_frames"], 0);
}
