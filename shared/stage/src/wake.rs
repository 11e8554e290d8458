//! Wake-ups between the processes of a run at the cost of the OS's own: a
//! futex word in shared memory per sleeping process.
//!
//! iceoryx2's event wakes a listener through a Unix datagram that an epoll
//! wait hears, and the listener then reads the datagram back: on the 2-core
//! VM that costs tens of microseconds over a futex wake-up between two
//! threads (README, "Wake-ups"). Here every process of a run that sleeps for
//! its inputs claims one slot of the run's wake board (a small file in
//! `/dev/shm`) and writes there the set of topics that wake it. A publisher
//! rings its topic twice: right before its send, so that the sleeper's core
//! is already waking while the sample is written, and right after it, the
//! ring that guarantees the sample is seen. A ring bumps the sequence number
//! of every slot listening to the topic and issues `FUTEX_WAKE` on it only
//! if its owner sleeps.
//!
//! No wake-up is lost: the sleeper raises its `sleeping` flag and then
//! re-reads the sequence before `FUTEX_WAIT` (which itself returns at once
//! when the word moved), while the publisher bumps the sequence and then
//! reads the flag, both sequentially consistent. A listener woken by the
//! first ring that looks before the sample is there finds nothing, sleeps
//! again, and is woken by the second.

use std::fs::OpenOptions;
use std::os::unix::io::AsRawFd;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering::SeqCst};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};

/// Processes a run's board has room for (each stage and bridge with its
/// spare, successors, tools and tests, with room for slots dead processes
/// left until they are reclaimed).
pub const SLOTS: usize = 64;
/// Marks an initialised board: "LDSTWAKE" in ASCII, the low bits changed by the layout version (2).
const MAGIC: u64 = 0x4c44_5354_5741_4b45 ^ 2;

/// One sleeping process: who owns the slot, what wakes it, and its futex word.
#[repr(C, align(64))]
struct Slot {
    /// The owner's process id; 0 when free.
    owner: AtomicU32,
    /// 1 while the owner is in (or entering) `FUTEX_WAIT`.
    sleeping: AtomicU32,
    /// The futex word: bumped by every ring of a topic in `topics`.
    sequence: AtomicU32,
    _reserved: u32,
    /// The topics that wake the owner (bits of [`crate::Topic::wake_bit`]).
    topics: AtomicU64,
}

/// The shared file's layout.
#[repr(C)]
struct Board {
    magic: AtomicU64,
    /// Bit `i` set while slot `i` has an owner: a ring reads only those
    /// slots (a few cache lines, not all 64).
    claimed: AtomicU64,
    _reserved: [u64; 6],
    slots: [Slot; SLOTS],
}

/// A run's wake board, mapped into this process.
pub struct WakeBoard {
    board: *const Board,
    path: PathBuf,
}

// The board is only touched through atomics, which are shared-memory safe.
unsafe impl Send for WakeBoard {}
unsafe impl Sync for WakeBoard {}

impl std::fmt::Debug for WakeBoard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "WakeBoard({})", self.path.display())
    }
}

/// Where run `run`'s board lives.
pub fn board_path(run: &str) -> PathBuf {
    PathBuf::from(format!("/dev/shm/lodestar-{run}.wake"))
}

impl WakeBoard {
    /// Maps run `run`'s board, creating it if no process of the run has yet.
    pub fn open(run: &str) -> Result<Arc<Self>> {
        let path = board_path(run);
        let map = map_shared_file(&path, std::mem::size_of::<Board>(), "the wake board")?;
        let board = map.cast::<Board>().cast_const();
        // SAFETY: mapped above, aligned to a page.
        let magic = unsafe { &(*board).magic };
        match magic.compare_exchange(0, MAGIC, SeqCst, SeqCst) {
            Ok(_) => {}
            Err(MAGIC) => {}
            Err(other) => bail!(
                "{} is not a lodestar wake board (marker {other:#x})",
                path.display()
            ),
        }
        Ok(Arc::new(Self { board, path }))
    }

    /// Removes run `run`'s board file (processes that map it keep their
    /// mapping): at the start of a run, so that it starts from a fresh one,
    /// and at its end.
    pub fn remove(run: &str) {
        let _ = std::fs::remove_file(board_path(run));
    }

    fn slots(&self) -> &[Slot; SLOTS] {
        // SAFETY: the mapping lives as long as `self`.
        unsafe { &(*self.board).slots }
    }

    fn claimed(&self) -> &AtomicU64 {
        // SAFETY: as in `slots`.
        unsafe { &(*self.board).claimed }
    }

    /// Wakes every process listening to any topic of `topics`.
    pub fn ring(&self, topics: u64) {
        let mut claimed = self.claimed().load(SeqCst);
        while claimed != 0 {
            let slot = &self.slots()[claimed.trailing_zeros() as usize];
            claimed &= claimed - 1;
            if slot.owner.load(SeqCst) != 0 && slot.topics.load(SeqCst) & topics != 0 {
                slot.sequence.fetch_add(1, SeqCst);
                if slot.sleeping.load(SeqCst) != 0 {
                    futex_wake(&slot.sequence);
                }
            }
        }
    }

    /// Claims a slot for this process: a free one, or else one whose owner
    /// has died.
    pub fn claim(self: &Arc<Self>) -> Result<WakeSlot> {
        let me = std::process::id();
        for pass in 0..2 {
            for (index, slot) in self.slots().iter().enumerate() {
                let owner = slot.owner.load(SeqCst);
                let free = owner == 0 || (pass == 1 && !alive(owner));
                if free
                    && slot
                        .owner
                        .compare_exchange(owner, me, SeqCst, SeqCst)
                        .is_ok()
                {
                    slot.topics.store(0, SeqCst);
                    slot.sleeping.store(0, SeqCst);
                    self.claimed().fetch_or(1 << index, SeqCst);
                    return Ok(WakeSlot {
                        board: Arc::clone(self),
                        index,
                    });
                }
            }
        }
        bail!(
            "the wake board {} is full: {SLOTS} live processes sleep on it",
            self.path.display()
        )
    }
}

impl Drop for WakeBoard {
    fn drop(&mut self) {
        // SAFETY: unmaps what `open` mapped, once.
        unsafe {
            libc::munmap(
                self.board as *mut libc::c_void,
                std::mem::size_of::<Board>(),
            )
        };
    }
}

/// Whether process `pid` exists.
fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for the process.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// This process's slot on a board: what wakes it, and the sleep.
pub struct WakeSlot {
    board: Arc<WakeBoard>,
    index: usize,
}

impl WakeSlot {
    fn slot(&self) -> &Slot {
        &self.board.slots()[self.index]
    }

    /// Adds `topics` to what wakes this process.
    pub fn listen(&self, topics: u64) {
        self.slot().topics.fetch_or(topics, SeqCst);
    }

    /// The sequence number now: take it before looking at the inputs, and
    /// pass it to [`WakeSlot::sleep`] after.
    pub fn sequence(&self) -> u32 {
        self.slot().sequence.load(SeqCst)
    }

    /// Sleeps until a topic this process listens to rings after `since` was
    /// read (at once if one has), `timeout` passes, or a signal that does
    /// not restart the wait arrives.
    pub fn sleep(&self, since: u32, timeout: Duration) {
        let slot = self.slot();
        slot.sleeping.store(1, SeqCst);
        if slot.sequence.load(SeqCst) == since {
            futex_wait(&slot.sequence, since, timeout);
        }
        slot.sleeping.store(0, SeqCst);
    }
}

impl Drop for WakeSlot {
    fn drop(&mut self) {
        let slot = self.slot();
        slot.topics.store(0, SeqCst);
        self.board.claimed().fetch_and(!(1 << self.index), SeqCst);
        slot.owner.store(0, SeqCst);
    }
}

/// Maps `path` shared and writable, `size` bytes, creating it (zero-filled)
/// if it does not exist; refuses a file of another size, naming `what` it
/// should be. The caller unmaps it with `munmap(ptr, size)`.
pub fn map_shared_file(path: &std::path::Path, size: usize, what: &str) -> Result<*mut u8> {
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .with_context(|| format!("cannot open {what} {}", path.display()))?;
    let len = file.metadata()?.len() as usize;
    if len == 0 {
        // Every opener may do this: growing a file fills it with zeros.
        file.set_len(size as u64)
            .with_context(|| format!("cannot size {what} {}", path.display()))?;
    } else if len != size {
        bail!(
            "{what} {} is {len} bytes, not {size}: left by another version of lodestar? Remove it",
            path.display()
        );
    }
    // SAFETY: a fresh shared mapping of a file of exactly `size` bytes.
    let map = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            size,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_SHARED,
            file.as_raw_fd(),
            0,
        )
    };
    if map == libc::MAP_FAILED {
        bail!(
            "cannot map {what} {}: {}",
            path.display(),
            std::io::Error::last_os_error()
        );
    }
    Ok(map.cast())
}

/// `FUTEX_WAIT` on a word in shared memory: returns on a wake, when the
/// word is not `expected`, on timeout or on a signal.
fn futex_wait(word: &AtomicU32, expected: u32, timeout: Duration) {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i64::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: `word` is a live, aligned u32; the timeout is relative.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT,
            expected,
            &ts as *const libc::timespec,
            std::ptr::null::<u32>(),
            0u32,
        );
    }
}

/// `FUTEX_WAKE` of every waiter on a word in shared memory.
fn futex_wake(word: &AtomicU32) {
    // SAFETY: `word` is a live, aligned u32.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAKE,
            i32::MAX,
            std::ptr::null::<libc::timespec>(),
            std::ptr::null::<u32>(),
            0u32,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn a_ring_wakes_a_sleeper_of_its_topic_only() {
        let run = format!("wake-test-{}", std::process::id());
        WakeBoard::remove(&run);
        let board = WakeBoard::open(&run).unwrap();
        let frames = board.claim().unwrap();
        frames.listen(1);
        let other = board.claim().unwrap();
        other.listen(2);
        let (a, b) = (frames.sequence(), other.sequence());
        let ringer = {
            let board = Arc::clone(&board);
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(20));
                board.ring(1);
            })
        };
        let start = Instant::now();
        frames.sleep(a, Duration::from_secs(10));
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "the ring was lost"
        );
        ringer.join().unwrap();
        assert_ne!(frames.sequence(), a);
        assert_eq!(
            other.sequence(),
            b,
            "a ring of topic 1 moved topic 2's sleeper"
        );
        // A ring before the sleep is not lost either.
        let a = frames.sequence();
        board.ring(1);
        let start = Instant::now();
        frames.sleep(a, Duration::from_secs(10));
        assert!(start.elapsed() < Duration::from_secs(1));
        // With nothing rung the sleep ends at its timeout.
        let b = other.sequence();
        let start = Instant::now();
        other.sleep(b, Duration::from_millis(30));
        assert!(start.elapsed() >= Duration::from_millis(25));
        WakeBoard::remove(&run);
    }

    #[test]
    fn slots_of_dropped_owners_are_reused_and_a_foreign_file_is_refused() {
        let run = format!("wake-reuse-{}", std::process::id());
        WakeBoard::remove(&run);
        let board = WakeBoard::open(&run).unwrap();
        for _ in 0..3 * SLOTS {
            let slot = board.claim().unwrap();
            slot.listen(4);
        }
        let held: Vec<_> = (0..SLOTS).map(|_| board.claim().unwrap()).collect();
        let full = match board.claim() {
            Ok(_) => panic!("a 65th slot on a board of {SLOTS}"),
            Err(e) => e.to_string(),
        };
        assert!(full.contains("is full"), "{full}");
        drop(held);
        WakeBoard::remove(&run);
        std::fs::write(board_path(&run), b"not a board").unwrap();
        let err = WakeBoard::open(&run).expect_err("refused").to_string();
        assert!(err.contains("bytes, not"), "{err}");
        WakeBoard::remove(&run);
    }
}
