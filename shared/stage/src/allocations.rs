//! Heap allocations of a stage's loop, counted by a global allocator.
//!
//! Every stage binary installs [`CountingAllocator`] (the
//! [`count_allocations!`](crate::count_allocations) macro): it forwards to the
//! system allocator and counts, per thread, the allocations and
//! reallocations Rust code makes, and the whole process's. The harness
//! reads the counts around each `step` and records the allocations of the
//! steps after warm-up in the stage's record (`extra.allocations`): the
//! stage thread's own, and the process's (its helper threads, such as the
//! source's render bands, included). What C++ libraries allocate (OpenCV
//! inside the features stage) goes through `operator new`, not through here.
//!
//! To find what allocates, run a stage with `LODESTAR_ALLOCATION_TRAP=N`:
//! it prints the backtrace of each of the first N allocations made in
//! steady-state steps
//! to its log (`OUT/logs/STAGE-0.log`).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    /// Allocations made inside iceoryx2 calls ([`in_iceoryx2`]).
    static ICEORYX2_ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static IN_ICEORYX2: Cell<bool> = const { Cell::new(false) };
    /// Set while a steady-state step runs and backtraces are still wanted.
    static TRAP: Cell<bool> = const { Cell::new(false) };
}

/// The system allocator, counting this thread's allocations.
pub struct CountingAllocator;

/// Allocations by every thread of the process (the render helpers, say).
static PROCESS_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Set on threads that work beside the loop, not for it ([`off_the_loop`]).
    static OFF_THE_LOOP: Cell<bool> = const { Cell::new(false) };
}

fn count() {
    if !OFF_THE_LOOP.try_with(Cell::get).unwrap_or(true) {
        PROCESS_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
    // During thread teardown the counters may be gone: nothing to count then.
    if IN_ICEORYX2.try_with(Cell::get).unwrap_or(false) {
        let _ = ICEORYX2_ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        return;
    }
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
    if TRAP.try_with(|t| t.replace(false)).unwrap_or(false) {
        // The trap is off while the backtrace allocates.
        eprintln!(
            "allocation in a steady-state step:\n{}",
            std::backtrace::Backtrace::force_capture()
        );
        let left = TRAPS_LEFT.with(|n| {
            n.set(n.get().saturating_sub(1));
            n.get()
        });
        // Every allocation of the step is shown, until the traps run out.
        TRAP.with(|t| t.set(left > 0));
    }
}

thread_local! {
    static TRAPS_LEFT: Cell<u64> = Cell::new(
        std::env::var("LODESTAR_ALLOCATION_TRAP").ok().and_then(|v| v.parse().ok()).unwrap_or(0),
    );
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: the caller's contract, passed on.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: the caller's contract, passed on.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: the caller's contract, passed on.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: the caller's contract, passed on.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Installs [`CountingAllocator`] as the binary's global allocator.
#[macro_export]
macro_rules! count_allocations {
    () => {
        #[global_allocator]
        static LODESTAR_ALLOCATOR: $crate::allocations::CountingAllocator =
            $crate::allocations::CountingAllocator;
    };
}

/// Allocations this thread's own code has made so far, outside iceoryx2
/// calls (0 where the counting allocator is not installed).
pub fn this_thread() -> u64 {
    ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}

/// Leaves this thread's allocations out of [`whole_process`]: for a thread
/// that works beside the loop by design, such as the writer of the stage's
/// once-a-second records, whose JSON allocates whenever it runs.
pub fn off_the_loop() {
    OFF_THE_LOOP.with(|c| c.set(true));
}

/// Allocations every thread of the process has made so far (iceoryx2's
/// included), but those [`off_the_loop`].
pub fn whole_process() -> u64 {
    PROCESS_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations this thread has made inside iceoryx2 calls so far.
pub fn this_thread_in_iceoryx2() -> u64 {
    ICEORYX2_ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}

/// Runs `f`, an iceoryx2 call, counting what it allocates apart. iceoryx2
/// 0.10's own `ipc::Service` allocates the shared state of every sample it
/// loans (one allocation a publish); lodestar's service type
/// ([`crate::service::Ipc`]) recycles those blocks, so after a thread's
/// first loan this counts nothing: a count here is a regression (or a new
/// kind of iceoryx2 call) to look at.
pub fn in_iceoryx2<R>(f: impl FnOnce() -> R) -> R {
    let outer = IN_ICEORYX2.with(|c| c.replace(true));
    let r = f();
    IN_ICEORYX2.with(|c| c.set(outer));
    r
}

/// Steps served before the loop counts as warmed up.
pub const WARM_UP_STEPS: u64 = 100;

/// Allocations per step of a stage's loop after warm-up.
#[derive(Clone, Debug, Default, Serialize)]
pub struct StepAllocations {
    /// Steps counted (after the first [`WARM_UP_STEPS`]).
    pub steps: u64,
    /// Of them, steps that allocated at all.
    pub steps_allocating: u64,
    /// Allocations in all of them, by the stage's own code.
    pub total: u64,
    /// The most one step made.
    pub max_per_step: u64,
    /// Allocations inside iceoryx2's loans in those steps (none: see
    /// [`in_iceoryx2`]).
    pub iceoryx2_total: u64,
    /// The most iceoryx2 made in one step.
    pub iceoryx2_max_per_step: u64,
    /// Allocations by any thread of the process while those steps ran (the
    /// stage's helper threads too), but the record writer's.
    pub process_total: u64,
    /// The most of them during one step.
    pub process_max_per_step: u64,
    /// Whether the counting allocator is installed in this binary.
    pub counted: bool,
    #[serde(skip)]
    seen: u64,
}

impl StepAllocations {
    /// Call before a step: arms the backtrace trap for steady-state steps
    /// (`LODESTAR_ALLOCATION_TRAP`).
    pub fn arm(&self) {
        if self.seen >= WARM_UP_STEPS && TRAPS_LEFT.with(Cell::get) > 0 {
            TRAP.with(|t| t.set(true));
        }
    }

    /// Records one step whose own code made `allocations`, in whose
    /// iceoryx2 calls `iceoryx2` were made, and during which the whole
    /// process made `process`.
    pub fn record(&mut self, allocations: u64, iceoryx2: u64, process: u64) {
        TRAP.with(|t| t.set(false));
        self.seen += 1;
        if self.seen <= WARM_UP_STEPS {
            return;
        }
        self.iceoryx2_total += iceoryx2;
        self.process_total += process;
        self.process_max_per_step = self.process_max_per_step.max(process);
        self.iceoryx2_max_per_step = self.iceoryx2_max_per_step.max(iceoryx2);
        self.steps += 1;
        self.total += allocations;
        self.max_per_step = self.max_per_step.max(allocations);
        if allocations > 0 {
            self.steps_allocating += 1;
        }
    }

    /// Marks whether the binary counts (a probe allocation moved the counter).
    pub fn probe(&mut self) {
        let before = this_thread();
        let probe = std::hint::black_box(Box::new(0u8));
        drop(probe);
        self.counted = this_thread() > before;
    }
}
