//! lodestar's iceoryx2 service type: `ipc::Service` without the allocation
//! per loan (issue 15).
//!
//! iceoryx2 0.10 wraps the state of every sample a publisher loans in the
//! service's `ArcThreadSafetyPolicy`; for [`iceoryx2::service::ipc::Service`]
//! that is `SingleThreaded`, an `Rc`, so every loan is one `malloc` and every
//! send one `free`, in every stage's steady-state loop. The policy is an
//! associated type of the service, and iceoryx2 lets a crate define its own
//! service, so [`Ipc`] is a copy of `ipc::Service` (iceoryx2-0.10.0,
//! `src/service/ipc.rs`) with one change: its policy is [`Recycled`], a
//! single-threaded reference-counted pointer whose heap blocks go back to a
//! free list of the thread instead of to the system. After the first loan of
//! a thread, a loan takes the block the previous sample gave back.
//!
//! Everything that reaches shared memory or the file system (static and
//! dynamic storage, shared memory, connections, events, monitoring, hashes of
//! service names) is the same concept as in `ipc::Service`, so the services,
//! ports and nodes [`Ipc`] creates are the ones `ipc::Service` would create.
//! Still, every lodestar process names the service through one alias
//! ([`crate::bus::Svc`]), so there is one service type on the bus.
//!
//! # The free list
//!
//! Each thread keeps a free list per [`Layout`] of block: an intrusive
//! singly linked list threaded through the free blocks themselves (a free
//! block's first word points to the next one), so giving a block back never
//! allocates, however many blocks a thread holds. The table of layouts is a
//! fixed array reserved with the thread ([`LAYOUTS`] entries, a few are
//! used: one per type iceoryx2 wraps); a block of a layout beyond it goes
//! straight back to the system. Blocks are not returned to the system while
//! the thread lives (the list keeps what was once in use at a time, a handful
//! of blocks); when the thread ends, the list's destructor frees them, and a
//! pointer dropped after that (by another thread-local destructor) frees its
//! block itself ([`std::thread::LocalKey::try_with`]).
//!
//! [`Recycled`] is neither [`Send`] nor [`Sync`], like `Rc`: a pointer, and
//! so its block, never leaves the thread that made it, and its count needs no
//! atomics.

use core::alloc::Layout;
use core::cell::{Cell, RefCell};
use core::fmt::{self, Debug};
use core::marker::PhantomData;
use core::ops::Deref;
use core::ptr::{self, NonNull};
use std::alloc::{alloc, dealloc, handle_alloc_error};

use iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::arc_sync_policy::{ArcSyncPolicy, ArcSyncPolicyCreationError, LockGuard};
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::{
    bag, dynamic_storage, event, hash, monitoring, reactor, resizable_shared_memory, serialize,
    shared_memory, static_storage, zero_copy_connection,
};

/// Inter-process, shared-memory service: `ipc::Service` with
/// [`Recycled`] as its thread-safety policy.
#[derive(Debug, Clone)]
pub struct Ipc {}

impl iceoryx2::service::Service for Ipc {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::recommended::Ipc;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    // The one difference from `ipc::Service` (`SingleThreaded<T>` there).
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = Recycled<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<Ipc> for Ipc {}

/// Layouts of block a thread's free list tells apart.
pub const LAYOUTS: usize = 16;

/// The heap block of a [`Recycled`]: the count, then the value.
///
/// `repr(C)` puts the count first, so every block is at least a word long
/// and word-aligned: room for the [`FreeBlock`] link it holds while free.
#[repr(C)]
struct RcBox<T> {
    count: Cell<usize>,
    value: T,
}

/// What a block holds while it is on a free list: the next free block of
/// its layout.
struct FreeBlock {
    next: Option<NonNull<FreeBlock>>,
}

/// The free blocks of one layout.
struct Class {
    layout: Layout,
    head: Option<NonNull<FreeBlock>>,
}

/// A thread's free blocks, by layout. Classes are added in order and never
/// removed, so the first empty entry ends the table.
struct FreeLists {
    classes: [Option<Class>; LAYOUTS],
}

impl FreeLists {
    const fn new() -> Self {
        Self {
            classes: [const { None }; LAYOUTS],
        }
    }

    /// Takes a free block of `layout`, if there is one.
    fn pop(&mut self, layout: Layout) -> Option<NonNull<u8>> {
        let class = self
            .classes
            .iter_mut()
            .map_while(Option::as_mut)
            .find(|c| c.layout == layout)?;
        let block = class.head?;
        // SAFETY: every block on the list was written a `FreeBlock` by `push`
        // and has not been handed out since; it is live, aligned for
        // `FreeBlock` (see `push`) and only this list refers to it.
        class.head = unsafe { block.as_ptr().read().next };
        Some(block.cast())
    }

    /// Keeps `block`, of `layout`, for a later [`FreeLists::pop`]; gives it
    /// back when the table of layouts is full.
    ///
    /// # Safety
    ///
    /// `block` was allocated by the global allocator with `layout`, which is
    /// at least the size and alignment of a [`FreeBlock`]; nothing refers to
    /// it any more and nothing lives in it.
    unsafe fn push(&mut self, layout: Layout, block: NonNull<u8>) -> Result<(), NonNull<u8>> {
        let Some(slot) = self
            .classes
            .iter_mut()
            .find(|c| c.as_ref().is_none_or(|c| c.layout == layout))
        else {
            return Err(block);
        };
        let class = slot.get_or_insert(Class { layout, head: None });
        let block = block.cast::<FreeBlock>();
        // SAFETY: by the contract the block is ours, unused, big enough and
        // aligned for a `FreeBlock`.
        unsafe {
            block.as_ptr().write(FreeBlock { next: class.head });
        }
        class.head = Some(block);
        Ok(())
    }

    /// Free blocks of `layout` (for the tests).
    #[cfg(test)]
    fn len(&self, layout: Layout) -> usize {
        let Some(class) = self.classes.iter().flatten().find(|c| c.layout == layout) else {
            return 0;
        };
        let mut n = 0;
        let mut next = class.head;
        while let Some(block) = next {
            n += 1;
            // SAFETY: a block of the list, as in `pop`.
            next = unsafe { block.as_ref().next };
        }
        n
    }
}

impl Drop for FreeLists {
    fn drop(&mut self) {
        for class in self.classes.iter_mut().flatten() {
            while let Some(block) = class.head {
                // SAFETY: a block of the list, as in `pop`; it was allocated
                // with the class's layout (`push`'s contract) and is freed once,
                // after its link is read.
                unsafe {
                    class.head = block.as_ptr().read().next;
                    dealloc(block.as_ptr().cast(), class.layout);
                }
            }
        }
    }
}

thread_local! {
    static FREE: RefCell<FreeLists> = const { RefCell::new(FreeLists::new()) };
}

/// A block of `layout` from this thread's free list, or none (an empty
/// list, or the list is gone: thread-local teardown).
fn take_block(layout: Layout) -> Option<NonNull<u8>> {
    FREE.try_with(|f| f.try_borrow_mut().ok()?.pop(layout))
        .ok()
        .flatten()
}

/// Gives back `block`, of `layout`: to this thread's free list, or to the
/// system when the list is gone or full.
///
/// # Safety
///
/// As [`FreeLists::push`].
unsafe fn give_block(layout: Layout, block: NonNull<u8>) {
    let kept = FREE
        .try_with(|f| match f.try_borrow_mut() {
            // SAFETY: the caller's contract, passed on.
            Ok(mut f) => unsafe { f.push(layout, block) },
            Err(_) => Err(block),
        })
        .unwrap_or(Err(block));
    if let Err(block) = kept {
        // SAFETY: allocated by the global allocator with `layout` and no
        // longer used (the caller's contract).
        unsafe { dealloc(block.as_ptr(), layout) };
    }
}

/// A single-threaded reference-counted pointer, like `Rc<T>` without weak
/// references, whose block is recycled through the thread's free list (see
/// the [module docs](self)).
///
/// It is neither [`Send`] nor [`Sync`]:
///
/// ```compile_fail
/// fn send<T: Send>(_: T) {}
/// send(lodestar_stage::service::Recycled::new(1u32));
/// ```
pub struct Recycled<T> {
    /// A live `RcBox<T>` of the global allocator, with the layout
    /// `Layout::new::<RcBox<T>>()`, shared by `count` pointers.
    block: NonNull<RcBox<T>>,
    /// Owns an `RcBox<T>` (drop check). The raw pointer above already makes
    /// the type neither `Send` nor `Sync`.
    _owns: PhantomData<RcBox<T>>,
}

impl<T> Recycled<T> {
    const LAYOUT: Layout = Layout::new::<RcBox<T>>();

    /// Moves `value` into a block: a free one of this thread if there is,
    /// else a new one. Gives `value` back when no memory is left.
    pub fn try_new(value: T) -> Result<Self, T> {
        const {
            assert!(size_of::<RcBox<T>>() >= size_of::<FreeBlock>());
            assert!(align_of::<RcBox<T>>() >= align_of::<FreeBlock>());
        }
        let block = match take_block(Self::LAYOUT) {
            Some(block) => block,
            // SAFETY: the layout is not zero-sized (it holds the count).
            None => match NonNull::new(unsafe { alloc(Self::LAYOUT) }) {
                Some(block) => block,
                None => return Err(value),
            },
        };
        let block = block.cast::<RcBox<T>>();
        // SAFETY: the block is ours alone (fresh, or just taken off the free
        // list), of the layout of `RcBox<T>` and so big enough and aligned;
        // nothing lives in it, so writing does not overwrite a value.
        unsafe {
            block.as_ptr().write(RcBox {
                count: Cell::new(1),
                value,
            });
        }
        Ok(Self {
            block,
            _owns: PhantomData,
        })
    }

    /// [`Recycled::try_new`], aborting as `Rc::new` does when no memory is left.
    pub fn new(value: T) -> Self {
        Self::try_new(value).unwrap_or_else(|_| handle_alloc_error(Self::LAYOUT))
    }

    /// Pointers sharing `this`'s value.
    pub fn count(this: &Self) -> usize {
        this.inner().count.get()
    }

    /// The address of the value (tells blocks apart).
    pub fn as_ptr(this: &Self) -> *const T {
        // SAFETY: the block is live; no reference is made.
        unsafe { &raw const (*this.block.as_ptr()).value }
    }

    fn inner(&self) -> &RcBox<T> {
        // SAFETY: the block is live while this pointer is (the count includes it).
        unsafe { self.block.as_ref() }
    }
}

impl<T> Deref for Recycled<T> {
    type Target = T;

    fn deref(&self) -> &T {
        &self.inner().value
    }
}

impl<T> Clone for Recycled<T> {
    fn clone(&self) -> Self {
        let count = &self.inner().count;
        // As `Rc`: a count at its limit means leaked pointers; going on would
        // let it wrap and free a value still in use.
        let Some(more) = count.get().checked_add(1) else {
            std::process::abort();
        };
        count.set(more);
        Self {
            block: self.block,
            _owns: PhantomData,
        }
    }
}

impl<T> Drop for Recycled<T> {
    fn drop(&mut self) {
        let count = &self.inner().count;
        let left = count.get() - 1;
        count.set(left);
        if left > 0 {
            return;
        }
        // SAFETY: this was the last pointer: nothing else can reach the
        // value, which is dropped once, here. Should its drop panic, the
        // block leaks (as with `Rc`), it is not reused.
        unsafe { ptr::drop_in_place(&raw mut (*self.block.as_ptr()).value) };
        // SAFETY: the block came from the global allocator with `LAYOUT`, at
        // least a word big and aligned (asserted in `try_new`); its value is
        // dropped and no pointer is left.
        unsafe { give_block(Self::LAYOUT, self.block.cast()) };
    }
}

impl<T: Debug> Debug for Recycled<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Recycled").field("data", &**self).finish()
    }
}

/// As `SingleThreaded`'s: the sole owner abandons the value in place; a
/// shared pointer is released as a drop would (the value stays with the
/// other owners).
impl<T: Abandonable> Abandonable for Recycled<T> {
    unsafe fn abandon_in_place(this: NonNull<Self>) {
        // SAFETY: the caller's contract: `this` is a live pointer, not
        // dropped and not used after (it is forgotten).
        let this = unsafe { this.as_ptr().read() };
        if Recycled::count(&this) > 1 {
            // Releases this pointer's share, as `SingleThreaded` drops its `Rc`.
            drop(this);
            return;
        }
        let block = this.block;
        core::mem::forget(this);
        // SAFETY: the sole owner: nothing else reaches the value, which is
        // live, aligned and abandoned once, and never used or dropped after.
        unsafe { T::abandon_in_place(NonNull::new_unchecked(&raw mut (*block.as_ptr()).value)) };
        // `SingleThreaded` leaks its `Rc`'s block here (an `Rc` cannot free
        // its memory without dropping the value); this block goes back.
        // SAFETY: as in `drop`: the value is abandoned, never to be used or
        // dropped, and no pointer to the block is left.
        unsafe { give_block(Self::LAYOUT, block.cast()) };
    }
}

/// Access to a [`Recycled`]'s value, for as long as the pointer is borrowed.
pub struct Guard<'parent, T> {
    value: &'parent T,
}

impl<T> Deref for Guard<'_, T> {
    type Target = T;

    fn deref(&self) -> &T {
        self.value
    }
}

impl<'parent, T: Send + Debug + Abandonable> LockGuard<'parent, T> for Guard<'parent, T> {}

impl<T: Send + Debug + Abandonable> ArcSyncPolicy<T> for Recycled<T> {
    type LockGuard<'parent>
        = Guard<'parent, T>
    where
        Self: 'parent,
        T: 'parent;

    fn new(value: T) -> Result<Self, ArcSyncPolicyCreationError> {
        Self::try_new(value).map_err(|_| ArcSyncPolicyCreationError::InsufficientResources)
    }

    /// Single-threaded, as `SingleThreaded::lock`: nothing to lock.
    fn lock(&self) -> Guard<'_, T> {
        Guard {
            value: &self.inner().value,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    use crate::allocations;

    // Counts this test binary's allocations (forwards to the system).
    crate::count_allocations!();

    /// Counts its drops and abandons.
    #[derive(Debug, Default)]
    struct Tally {
        drops: AtomicUsize,
        abandons: AtomicUsize,
    }

    #[derive(Debug)]
    struct Probe {
        tally: Arc<Tally>,
        payload: u64,
    }

    impl Probe {
        fn new(tally: &Arc<Tally>) -> Self {
            Self {
                tally: Arc::clone(tally),
                payload: 7,
            }
        }
    }

    impl Drop for Probe {
        fn drop(&mut self) {
            self.tally.drops.fetch_add(1, Ordering::Relaxed);
        }
    }

    impl Abandonable for Probe {
        unsafe fn abandon_in_place(this: NonNull<Self>) {
            // The "system resource" (here, the count) is left, the rest of
            // the value is cleaned up: its `Arc`.
            // SAFETY: the caller's contract: `this` is live and not used after.
            let tally = unsafe { ptr::read(&raw const (*this.as_ptr()).tally) };
            tally.abandons.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn free_blocks<T>() -> usize {
        FREE.with(|f| f.borrow().len(Recycled::<T>::LAYOUT))
    }

    fn drops(t: &Tally) -> usize {
        t.drops.load(Ordering::Relaxed)
    }

    fn abandons(t: &Tally) -> usize {
        t.abandons.load(Ordering::Relaxed)
    }

    #[test]
    fn clones_share_the_value_and_count_their_owners() {
        let tally = Arc::new(Tally::default());
        let a = Recycled::new(Probe::new(&tally));
        assert_eq!(Recycled::count(&a), 1);
        let b = a.clone();
        let c = b.clone();
        assert_eq!(Recycled::count(&a), 3);
        assert_eq!(Recycled::as_ptr(&a), Recycled::as_ptr(&c));
        assert_eq!(c.payload, 7);
        assert_eq!(ArcSyncPolicy::lock(&b).payload, 7);
        drop(a);
        assert_eq!(Recycled::count(&b), 2);
        drop(c);
        assert_eq!(Recycled::count(&b), 1);
        assert_eq!(drops(&tally), 0, "dropped while owned");
        drop(b);
        assert_eq!(drops(&tally), 1);
        assert_eq!(abandons(&tally), 0);
    }

    #[test]
    fn the_value_is_dropped_once_by_its_last_owner() {
        let tally = Arc::new(Tally::default());
        let owners: Vec<_> = {
            let first = Recycled::new(Probe::new(&tally));
            (0..10).map(|_| first.clone()).collect()
        };
        assert_eq!(Recycled::count(&owners[0]), 10);
        for (i, owner) in owners.into_iter().enumerate() {
            assert_eq!(drops(&tally), 0, "dropped with {i} owners gone");
            drop(owner);
        }
        assert_eq!(drops(&tally), 1);
        // Its `Arc` was dropped with it: only the test's is left.
        assert_eq!(Arc::strong_count(&tally), 1);
    }

    #[test]
    fn a_freed_block_is_reused_by_the_next_value_of_its_layout() {
        let first = Recycled::new([1u64; 5]);
        let address = Recycled::as_ptr(&first).cast::<u8>();
        let before = free_blocks::<[u64; 5]>();
        drop(first);
        assert_eq!(free_blocks::<[u64; 5]>(), before + 1);
        // Another type of the same layout takes the same block.
        let second = Recycled::new([2i64; 5]);
        assert_eq!(Recycled::as_ptr(&second).cast::<u8>(), address);
        assert_eq!(*second, [2; 5]);
        assert_eq!(free_blocks::<[u64; 5]>(), before);
        // Another layout does not.
        let other = Recycled::new([3u64; 6]);
        assert_ne!(Recycled::as_ptr(&other).cast::<u8>(), address);
    }

    #[test]
    fn steady_state_allocates_nothing() {
        let tally = Arc::new(Tally::default());
        // Warm-up: the first block of the layout.
        drop(Recycled::new(Probe::new(&tally)));
        let before = allocations::this_thread();
        for _ in 0..1000 {
            let p = Recycled::new(Probe::new(&tally));
            let q = p.clone();
            drop(p);
            assert_eq!(ArcSyncPolicy::lock(&q).payload, 7);
        }
        assert_eq!(allocations::this_thread() - before, 0);
        assert_eq!(drops(&tally), 1001);
    }

    #[test]
    fn the_sole_owner_abandons_the_value_and_gives_back_the_block() {
        let tally = Arc::new(Tally::default());
        let p = Recycled::new(Probe::new(&tally));
        let address = Recycled::as_ptr(&p).cast::<u8>();
        let before = free_blocks::<Probe>();
        p.abandon();
        assert_eq!(abandons(&tally), 1);
        assert_eq!(drops(&tally), 0, "an abandoned value is not dropped");
        assert_eq!(Arc::strong_count(&tally), 1, "abandon cleans up the rest");
        assert_eq!(free_blocks::<Probe>(), before + 1);
        let next = Recycled::new(Probe::new(&tally));
        assert_eq!(Recycled::as_ptr(&next).cast::<u8>(), address);
    }

    #[test]
    fn a_shared_owner_abandoning_only_lets_go() {
        let tally = Arc::new(Tally::default());
        let p = Recycled::new(Probe::new(&tally));
        let q = p.clone();
        p.abandon();
        assert_eq!(Recycled::count(&q), 1);
        assert_eq!(abandons(&tally), 0);
        assert_eq!(drops(&tally), 0);
        assert_eq!(q.payload, 7);
        drop(q);
        assert_eq!(drops(&tally), 1);
        assert_eq!(abandons(&tally), 0);
    }

    #[test]
    fn blocks_go_back_to_the_system_with_the_thread() {
        thread_local! {
            static LATE: RefCell<Option<Recycled<Probe>>> = const { RefCell::new(None) };
        }
        let tally = Arc::new(Tally::default());
        let t = Arc::clone(&tally);
        std::thread::spawn(move || {
            // Registers `LATE`'s destructor before the free list's: as
            // thread-local destructors run in reverse order of registration
            // (glibc), `LATE` drops its pointer once the list is gone, and
            // the block goes straight back to the system.
            LATE.with(|_| ());
            let kept = Recycled::new(Probe::new(&t));
            // The other block waits on the list, freed with it.
            drop(Recycled::new(Probe::new(&t)));
            assert_eq!(free_blocks::<Probe>(), 1);
            LATE.with(|l| *l.borrow_mut() = Some(kept));
        })
        .join()
        .expect("thread");
        assert_eq!(drops(&tally), 2);
        assert_eq!(Arc::strong_count(&tally), 1);
    }

    #[test]
    fn is_neither_send_nor_sync() {
        // Compiles only when the first impl alone applies (the second would
        // make the call ambiguous).
        trait AmbiguousIfSend<A> {
            fn check() {}
        }
        impl<T: ?Sized> AmbiguousIfSend<()> for T {}
        impl<T: ?Sized + Send> AmbiguousIfSend<u8> for T {}
        trait AmbiguousIfSync<A> {
            fn check() {}
        }
        impl<T: ?Sized> AmbiguousIfSync<()> for T {}
        impl<T: ?Sized + Sync> AmbiguousIfSync<u8> for T {}
        <Recycled<u64> as AmbiguousIfSend<_>>::check();
        <Recycled<u64> as AmbiguousIfSync<_>>::check();
    }

    #[test]
    fn loans_of_the_service_allocate_nothing_after_the_first() {
        use iceoryx2::prelude::*;

        set_log_level(LogLevel::Error);
        let node = NodeBuilder::new().create::<Ipc>().expect("node");
        let name = format!("lodestar/test-service-{}/loans", std::process::id());
        let service = node
            .service_builder(&name.as_str().try_into().expect("name"))
            .publish_subscribe::<u64>()
            .open_or_create()
            .expect("service");
        let publisher = service.publisher_builder().create().expect("publisher");
        let subscriber = service.subscriber_builder().create().expect("subscriber");
        let step = |i: u64| {
            let sample = publisher.loan_uninit().expect("loan");
            sample.write_payload(i).send().expect("send");
            let got = subscriber.receive().expect("receive").expect("a sample");
            assert_eq!(*got.payload(), i);
        };
        step(0);
        let before = allocations::this_thread();
        for i in 1..100 {
            step(i);
        }
        assert_eq!(allocations::this_thread() - before, 0);
    }
}
