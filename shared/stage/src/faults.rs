//! Page faults in a stage's steady-state loop, and the memory lock that
//! keeps a real-time stage from taking them.
//!
//! A page fault stops the faulting thread until the kernel has found the
//! page: a minor one (the page is in memory, only not yet mapped here) costs
//! microseconds, a major one (read back from disk, e.g. a binary's text
//! evicted while the stage slept) milliseconds, and under memory pressure
//! far more. The harness counts the stage thread's faults around each step
//! ([`StepFaults`], from `getrusage(RUSAGE_THREAD)`) and writes them beside
//! the allocation counts; a stage on SCHED_FIFO also locks its memory
//! ([`lock_memory`]) so that nothing it has mapped, or maps later, can be
//! paged out.

use serde::Serialize;

use crate::allocations::WARM_UP_STEPS;

/// The calling thread's minor and major page faults so far.
pub fn this_thread() -> (u64, u64) {
    // SAFETY: getrusage fills the struct it is given; RUSAGE_THREAD is the calling thread.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut usage) } != 0 {
        return (0, 0);
    }
    (usage.ru_minflt as u64, usage.ru_majflt as u64)
}

/// The stage thread's page faults in its steps after the first
/// [`WARM_UP_STEPS`], for the stage's record (`extra.page_faults`).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StepFaults {
    /// Steps counted.
    pub steps: u64,
    /// Of them, steps that faulted at all.
    pub steps_faulting: u64,
    /// Minor faults in all of them.
    pub minor_total: u64,
    /// Major faults (a page read back from disk) in all of them.
    pub major_total: u64,
    /// The most faults, minor and major, of one step.
    pub max_per_step: u64,
    #[serde(skip)]
    seen: u64,
}

impl StepFaults {
    /// Records one step that took `minor` and `major` faults.
    pub fn record(&mut self, minor: u64, major: u64) {
        self.seen += 1;
        if self.seen <= WARM_UP_STEPS {
            return;
        }
        self.steps += 1;
        self.minor_total += minor;
        self.major_total += major;
        if minor + major > 0 {
            self.steps_faulting += 1;
        }
        self.max_per_step = self.max_per_step.max(minor + major);
    }
}

/// Locks every page the process has mapped and will map into memory
/// (`mlockall(MCL_CURRENT | MCL_FUTURE)`), and says what it got for the
/// record: `locked`, or `not locked` with the reason. Only where the lock
/// has no limit (CAP_IPC_LOCK, or an unlimited `RLIMIT_MEMLOCK`): under a
/// finite limit a locked process's later mappings fail once the limit is
/// reached, which would turn a slow page into a crash.
pub fn lock_memory(process: &str) -> String {
    // SAFETY: getrlimit fills the struct it is given.
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    let unlimited = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut limit) } == 0
        && limit.rlim_cur == libc::RLIM_INFINITY;
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    if !(unlimited || root) {
        return format!(
            "not locked (RLIMIT_MEMLOCK {} bytes; `ulimit -l unlimited` or CAP_IPC_LOCK allows it)",
            limit.rlim_cur
        );
    }
    // SAFETY: mlockall takes flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        "locked".into()
    } else {
        let why = std::io::Error::last_os_error();
        eprintln!("{process}: mlockall refused ({why}); its pages may be paged out");
        format!("not locked (mlockall: {why})")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fresh_page_touched_is_a_fault_of_this_thread() {
        let before = this_thread();
        // 64 pages the allocator has not handed out before: each first
        // write maps one.
        let mut v = vec![0u8; 64 * 4096];
        for i in (0..v.len()).step_by(4096) {
            v[i] = 1;
        }
        std::hint::black_box(&v);
        let after = this_thread();
        assert!(
            after.0 + after.1 >= before.0 + before.1 + 32,
            "{before:?} -> {after:?}"
        );
    }

    #[test]
    fn warm_up_steps_are_not_counted() {
        let mut f = StepFaults::default();
        for _ in 0..WARM_UP_STEPS {
            f.record(5, 1);
        }
        f.record(0, 0);
        f.record(3, 0);
        assert_eq!(
            (f.steps, f.steps_faulting, f.minor_total, f.major_total),
            (2, 1, 3, 0)
        );
        assert_eq!(f.max_per_step, 3);
    }
}
