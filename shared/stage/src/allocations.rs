//! Heap allocations of a stage's loop, counted by a global allocator.
//!
//! Every stage binary installs [`CountingAllocator`] (the
//! [`count_allocations!`](crate::count_allocations) macro): it forwards to the
//! system allocator and counts, per thread, the allocations and
//! reallocations Rust code makes. The harness reads the count around each
//! `step` and records the allocations of the steps after warm-up in the
//! stage's record (`extra.allocations`). What C++ libraries allocate (OpenCV
//! inside the features stage) goes through `operator new`, not through here.
//!
//! To find what allocates, run a stage with `LODESTAR_ALLOCATION_TRAP=N`:
//! it prints the backtrace of the first N allocations of steady-state steps
//! to its log (`OUT/logs/STAGE-0.log`).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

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

fn count() {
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
        TRAPS_LEFT.with(|n| n.set(n.get().saturating_sub(1)));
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

/// Allocations this thread has made inside iceoryx2 calls so far.
pub fn this_thread_in_iceoryx2() -> u64 {
    ICEORYX2_ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}

/// Runs `f`, an iceoryx2 call, counting what it allocates apart: iceoryx2
/// 0.10 allocates the shared state of every sample it loans (one
/// allocation a publish), which the stage's own code cannot avoid.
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
    /// Allocations inside iceoryx2's loans in those steps (one a publish).
    pub iceoryx2_total: u64,
    /// The most iceoryx2 made in one step.
    pub iceoryx2_max_per_step: u64,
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

    /// Records one step whose own code made `allocations` and in whose
    /// iceoryx2 calls `iceoryx2` were made.
    pub fn record(&mut self, allocations: u64, iceoryx2: u64) {
        TRAP.with(|t| t.set(false));
        self.seen += 1;
        if self.seen <= WARM_UP_STEPS {
            return;
        }
        self.iceoryx2_total += iceoryx2;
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
