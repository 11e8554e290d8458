//! How a stage process asks the OS to run it in a realtime flight.
//!
//! Five stages and the bridges share two cores. The harness applies a
//! process's class before the process starts any thread, so its threads
//! inherit it: the MAVLink bridge at SCHED_FIFO (`[mavlink]
//! realtime_priority`: its estimate goes out the moment it is published),
//! the Foxglove bridge at nice +[`HELPER_NICE`] (its work can wait), and each
//! stage at the SCHED_FIFO priority `[scheduling]` gives it: by default the
//! short stages of the tick's deadline (ransac 50, pkf 60, control 60) above
//! the long ones (source and features, on the normal scheduler), so that a
//! frame chain that keeps both cores busy cannot hold back the estimate the
//! PKF publishes at 0.8 of the tick (crate::config::StagePriorities).
//! Lockstep runs keep the normal scheduler: nothing there is late.
//!
//! Without the privilege (CAP_SYS_NICE or an `RLIMIT_RTPRIO` of at least the
//! priority) the request is refused; the process says so on stderr and runs
//! on the normal scheduler, and the report says which it got.

/// How much nicer than the stages the helpers run (the Foxglove bridge, the
/// replay's prefetch thread): their work can wait for the stages'.
pub const HELPER_NICE: i32 = 10;

/// A scheduling class to ask for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scheduling {
    /// The normal scheduler (SCHED_OTHER) at the inherited nice value.
    Normal,
    /// SCHED_FIFO at this priority (1..=99); 0 means [`Scheduling::Normal`].
    Fifo(u8),
    /// The normal scheduler, this much nicer (lower priority) than now.
    Nicer(i32),
}

/// Asks for `wanted` for the calling thread, and so for the threads it
/// starts later; returns what it got, for the report: `fifo N`, or `other`
/// with the reason. `process` names the process in the stderr note.
pub fn apply(process: &str, wanted: Scheduling) -> String {
    match wanted {
        Scheduling::Normal | Scheduling::Fifo(0) => "other".into(),
        Scheduling::Fifo(priority) => {
            let param = libc::sched_param {
                sched_priority: priority.into(),
            };
            // SAFETY: sched_setscheduler on the calling thread (0) with a valid sched_param.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
                format!("fifo {priority}")
            } else {
                let why = std::io::Error::last_os_error();
                eprintln!(
                    "{process}: SCHED_FIFO {priority} refused ({why}); running on the normal scheduler (CAP_SYS_NICE or `ulimit -r {priority}` allows it)"
                );
                format!("other (SCHED_FIFO {priority} refused: {why})")
            }
        }
        Scheduling::Nicer(n) => {
            // SAFETY: nice(2) on the calling thread; it fails harmlessly.
            unsafe { libc::nice(n) };
            format!("other (nice +{n})")
        }
    }
}

/// The class the calling thread runs under now, as the report writes it.
pub fn current() -> String {
    // SAFETY: sched_getscheduler and sched_getparam on the calling thread.
    unsafe {
        let policy = libc::sched_getscheduler(0);
        let mut param = libc::sched_param { sched_priority: 0 };
        libc::sched_getparam(0, &mut param);
        match policy {
            libc::SCHED_FIFO => format!("fifo {}", param.sched_priority),
            libc::SCHED_RR => format!("rr {}", param.sched_priority),
            _ => "other".into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// In a thread of its own, so that the test runner's threads keep theirs.
    #[test]
    fn a_refused_or_granted_fifo_request_says_which_and_threads_inherit_it() {
        std::thread::spawn(|| {
            let got = apply("test", Scheduling::Fifo(3));
            assert_eq!(got.starts_with("fifo 3"), current() == "fifo 3", "{got}");
            assert!(
                got == "fifo 3" || got.starts_with("other (SCHED_FIFO 3 refused"),
                "{got}"
            );
            // A thread it starts inherits the class.
            let inherited = std::thread::spawn(current).join().unwrap();
            assert_eq!(inherited, current());
        })
        .join()
        .unwrap();
        assert_eq!(apply("test", Scheduling::Fifo(0)), "other");
    }
}
