//! Frames decoded ahead of the flight: a thread of its own reads, decodes
//! and undistorts the next frames the flight will send while the source
//! waits for the current tick's command, so that a tick costs the source a
//! copy of a ready frame, not a PNG decode. The thread blocks on its
//! request channel and the source on the answer (no polling); a frame the
//! source skipped (a realtime catch-up, a hand-over) is passed over.
//!
//! The thread runs at a lower priority (nice +[`PREFETCH_NICE`]): it has a
//! whole tick of slack, and at its own priority the decode it starts when the
//! source takes a frame (and asks for the next) took the CPU from the source
//! itself for 2-7 ms in 3 of 101 takes, on two cores.

use std::collections::VecDeque;
use std::sync::mpsc::{channel, Receiver, Sender};
use std::thread::JoinHandle;

use crate::{DatasetError, FrameReader};

/// Makes OpenCV run its operations on the thread that calls them, for the
/// whole process (`cv::setNumThreads(1)`). Call it in a process whose
/// frames a [`Prefetcher`] decodes: OpenCV's own worker threads (which the
/// undistortion's `remap` would wake) run at the priority of whichever thread
/// first used them, and when they were at the caller's they took the CPU from
/// the source for up to 4-7 ms in 3 of 101 takes through a k1 = -0.2 lens.
/// On the prefetch thread alone the undistorted decode takes 11 ms of the
/// tick's 100 ms.
pub fn decode_on_the_calling_thread() -> Result<(), DatasetError> {
    opencv::core::set_num_threads(1).map_err(|e| DatasetError::OpenCv(e.message))
}

/// How much the prefetch thread lowers its priority (nice).
pub const PREFETCH_NICE: i32 = 10;

/// Puts the calling thread on the normal scheduler (it inherits the source
/// stage's SCHED_FIFO in realtime runs) and lowers its priority by `nice`
/// (Linux nice values are per thread); a failure leaves it as it was.
fn lower_this_thread(nice: i32) {
    let normal = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler, gettid and setpriority on the calling
    // thread only; the one pointer passed is to a valid sched_param.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &normal);
        let tid = libc::gettid();
        let now = libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t);
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, (now + nice).min(19));
    }
}

type Answer = (usize, Vec<u8>, Result<(), DatasetError>);

/// Reads frames `order[..]` ahead, `depth` at a time.
pub struct Prefetcher {
    requests: Option<Sender<(usize, Vec<u8>)>>,
    answers: Receiver<Answer>,
    thread: Option<JoinHandle<()>>,
    order: Vec<usize>,
    next: usize,
    pending: VecDeque<usize>,
    spare: Vec<Vec<u8>>,
    pixels: usize,
    depth: usize,
}

impl Prefetcher {
    /// Starts the reading thread over `reader`; `order` is the frames'
    /// indices in the order the flight sends them, `pixels` a frame's size.
    pub fn new(mut reader: FrameReader, order: Vec<usize>, pixels: usize, depth: usize) -> Self {
        let (requests, work) = channel::<(usize, Vec<u8>)>();
        let (done, answers) = channel::<Answer>();
        let thread = std::thread::Builder::new()
            .name("frame-prefetch".into())
            .spawn(move || {
                lower_this_thread(PREFETCH_NICE);
                while let Ok((index, mut buf)) = work.recv() {
                    let result = reader.read(index, &mut buf);
                    if done.send((index, buf, result)).is_err() {
                        break;
                    }
                }
            })
            .expect("the prefetch thread starts");
        Self {
            requests: Some(requests),
            answers,
            thread: Some(thread),
            order,
            next: 0,
            pending: VecDeque::new(),
            spare: Vec::new(),
            pixels,
            depth: depth.max(1),
        }
    }

    fn request(&mut self, index: usize) {
        let buf = self.spare.pop().unwrap_or_else(|| vec![0; self.pixels]);
        if let Some(r) = &self.requests {
            // The thread only stops when this side is dropped.
            let _ = r.send((index, buf));
        }
        self.pending.push_back(index);
    }

    fn top_up(&mut self) {
        while self.pending.len() < self.depth && self.next < self.order.len() {
            let index = self.order[self.next];
            self.next += 1;
            self.request(index);
        }
    }

    /// Starts reading the first frames now (before the flight needs them).
    pub fn start(&mut self) {
        self.top_up();
    }

    /// Frame `index` into `out` (`pixels` bytes), waiting for it if it is
    /// not decoded yet; the frames before it still queued are passed over.
    pub fn take(&mut self, index: usize, out: &mut [u8]) -> Result<(), DatasetError> {
        if !self.pending.contains(&index) {
            match self.order[self.next..].iter().position(|&i| i == index) {
                // Ahead of what is queued: skip to it, ask for it now.
                Some(p) => {
                    self.next += p + 1;
                    self.request(index);
                }
                // Not in the flight's order (or passed already): ask for it alone.
                None => self.request(index),
            }
        }
        loop {
            let Ok((got, buf, result)) = self.answers.recv() else {
                return Err(DatasetError::OpenCv(
                    "the frame prefetch thread stopped".into(),
                ));
            };
            self.pending.retain(|&i| i != got);
            if got == index {
                let copied =
                    result.map(|()| out[..self.pixels].copy_from_slice(&buf[..self.pixels]));
                self.spare.push(buf);
                self.top_up();
                return copied;
            }
            self.spare.push(buf);
        }
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        self.requests = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
