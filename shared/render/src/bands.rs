//! The render threads: a frame's rows are split into bands, the caller
//! renders the first and each helper thread one of the others.
//!
//! The helpers are started once, with the renderer, and wait on a condition
//! variable between frames. Handing them a frame takes a lock, a broadcast
//! and, at the end, one wake-up of the caller: no job is queued and nothing
//! is allocated, so the source stage's loop stays free of the heap (a
//! work-stealing pool boxes each spawned job and grows its queue in blocks).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crate::{RenderStats, MAX_RENDER_THREADS};

/// A band's work: renders band `k` and says what it did.
type BandFn = dyn Fn(usize) -> RenderStats + Sync;

/// The frame handed to the helpers: the band function of the caller's
/// [`BandPool::run`], its lifetime erased. It is only called while `run`
/// waits, so the borrow it came from outlives every call.
#[derive(Clone, Copy)]
struct Job(*const BandFn);

// SAFETY: the pointee is `Sync`, and `run` keeps it alive while any helper
// can reach it (see `Job`).
unsafe impl Send for Job {}

struct State {
    /// Bumped for every frame: a helper works once per change.
    generation: u64,
    job: Option<Job>,
    /// Helpers still rendering the current frame.
    pending: usize,
    /// Each band's stats (band 0 is the caller's).
    results: [RenderStats; MAX_RENDER_THREADS],
    /// A helper's band panicked this frame.
    panicked: bool,
    quit: bool,
}

struct Shared {
    state: Mutex<State>,
    /// Signals a new frame (or quitting) to the helpers.
    work: Condvar,
    /// Signals the caller that the last helper is done.
    done: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic is caught before it could poison the lock; recover anyway.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Helper threads that render bands alongside the caller.
pub(crate) struct BandPool {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
}

impl BandPool {
    /// A pool for `bands` bands (the caller plus `bands - 1` helpers);
    /// `None` if the OS refuses a thread.
    pub(crate) fn new(bands: usize) -> Option<Self> {
        let bands = bands.clamp(1, MAX_RENDER_THREADS);
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                generation: 0,
                job: None,
                pending: 0,
                results: [RenderStats::default(); MAX_RENDER_THREADS],
                panicked: false,
                quit: false,
            }),
            work: Condvar::new(),
            done: Condvar::new(),
        });
        let mut pool = Self {
            shared,
            helpers: Vec::with_capacity(bands - 1),
        };
        for k in 1..bands {
            let shared = Arc::clone(&pool.shared);
            let helper = std::thread::Builder::new()
                .name(format!("render-{k}"))
                .spawn(move || helper(&shared, k))
                .ok()?;
            pool.helpers.push(helper);
        }
        Some(pool)
    }

    /// Bands: the helpers and the caller.
    pub(crate) fn bands(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Calls `band(k)` for every band `k`, band 0 on this thread and the
    /// others on the helpers at the same time; returns when all are done,
    /// with their stats in band order. A band's panic is raised here once
    /// every band has finished.
    pub(crate) fn run<'a>(
        &self,
        band: &'a (dyn Fn(usize) -> RenderStats + Sync + 'a),
    ) -> [RenderStats; MAX_RENDER_THREADS] {
        let borrowed: *const (dyn Fn(usize) -> RenderStats + Sync + 'a) = band;
        // SAFETY (lifetime erasure): `Finish` below waits, even while this
        // thread unwinds, until no helper is inside `band` or can still take it.
        let job = Job(unsafe {
            std::mem::transmute::<*const (dyn Fn(usize) -> RenderStats + Sync + 'a), *const BandFn>(
                borrowed,
            )
        });
        {
            let mut s = self.shared.lock();
            s.generation = s.generation.wrapping_add(1);
            s.job = Some(job);
            s.pending = self.helpers.len();
            s.panicked = false;
            s.results = [RenderStats::default(); MAX_RENDER_THREADS];
        }
        self.shared.work.notify_all();
        struct Finish<'a>(&'a Shared);
        impl Drop for Finish<'_> {
            fn drop(&mut self) {
                let mut s = self.0.lock();
                while s.pending > 0 {
                    s = self.0.done.wait(s).unwrap_or_else(|e| e.into_inner());
                }
                s.job = None;
            }
        }
        let finish = Finish(&self.shared);
        let own = band(0);
        drop(finish);
        let mut s = self.shared.lock();
        if s.panicked {
            drop(s);
            panic!("a render thread panicked");
        }
        s.results[0] = own;
        s.results
    }
}

impl Drop for BandPool {
    fn drop(&mut self) {
        self.shared.lock().quit = true;
        self.shared.work.notify_all();
        for h in self.helpers.drain(..) {
            let _ = h.join();
        }
    }
}

/// A helper's life: band `k` of every frame until told to quit.
fn helper(shared: &Shared, k: usize) {
    let mut seen = 0u64;
    loop {
        let job = {
            let mut s = shared.lock();
            while s.generation == seen && !s.quit {
                s = shared.work.wait(s).unwrap_or_else(|e| e.into_inner());
            }
            if s.quit {
                return;
            }
            seen = s.generation;
            s.job
        };
        let Some(Job(band)) = job else { continue };
        // SAFETY: `run` keeps the band function alive until `pending` is 0,
        // which this helper has not yet counted down.
        let outcome = catch_unwind(AssertUnwindSafe(|| unsafe { (*band)(k) }));
        let mut s = shared.lock();
        match outcome {
            Ok(stats) => s.results[k] = stats,
            Err(_) => s.panicked = true,
        }
        s.pending -= 1;
        if s.pending == 0 {
            shared.done.notify_one();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_band_runs_once_per_frame_and_reports_in_band_order() {
        let pool = BandPool::new(3).expect("threads");
        assert_eq!(pool.bands(), 3);
        let calls = AtomicUsize::new(0);
        for frame in 0..200 {
            let results = pool.run(&|k| {
                calls.fetch_add(1, Ordering::Relaxed);
                RenderStats {
                    hits: k * 1000 + frame,
                    ..Default::default()
                }
            });
            for (k, r) in results.iter().enumerate().take(3) {
                assert_eq!(r.hits, k * 1000 + frame);
            }
            assert_eq!(results[3], RenderStats::default());
        }
        assert_eq!(calls.load(Ordering::Relaxed), 600);
    }

    #[test]
    fn a_helper_panic_is_raised_in_the_caller_and_the_pool_goes_on() {
        let pool = BandPool::new(2).expect("threads");
        let raised = catch_unwind(AssertUnwindSafe(|| {
            pool.run(&|k| {
                assert_ne!(k, 1, "band 1 fails");
                RenderStats::default()
            })
        }));
        assert!(raised.is_err());
        let results = pool.run(&|k| RenderStats {
            misses: k + 1,
            ..Default::default()
        });
        assert_eq!((results[0].misses, results[1].misses), (1, 2));
    }
}
