//! A global allocator that counts the heap allocations of one thread (the real-time loop)
//! while counting is on. The figure is reported at exit and must be 0. Connecting to a peer
//! that (re)joined maps its shared memory and allocates: a loop does that in a housekeeping
//! step of its own, counted apart.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};

/// Forwards to the system allocator, counting the loop thread's allocations.
pub struct Counting;

static ON: AtomicBool = AtomicBool::new(false);
static TID: AtomicI64 = AtomicI64::new(-1);
static COUNT: AtomicU64 = AtomicU64::new(0);
static HOUSEKEEPING: AtomicBool = AtomicBool::new(false);
static HOUSEKEEPING_COUNT: AtomicU64 = AtomicU64::new(0);

fn gettid() -> i64 {
    // SAFETY: gettid takes no arguments and cannot fail.
    unsafe { libc::gettid() as i64 }
}

fn note() {
    if ON.load(Ordering::Relaxed) && TID.load(Ordering::Relaxed) == gettid() {
        if HOUSEKEEPING.load(Ordering::Relaxed) {
            HOUSEKEEPING_COUNT.fetch_add(1, Ordering::Relaxed);
        } else {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
    }
}

// SAFETY: every call is forwarded unchanged to the system allocator; counting touches only
// atomics and allocates nothing.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as our caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: same contract as our caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Counts the calling thread's allocations from now on.
pub fn start_counting_this_thread() {
    TID.store(gettid(), Ordering::Relaxed);
    ON.store(true, Ordering::SeqCst);
}

/// Stops counting.
pub fn stop_counting() {
    ON.store(false, Ordering::SeqCst);
}

/// Allocations counted so far (outside [`housekeeping`]).
pub fn allocations() -> u64 {
    COUNT.load(Ordering::Relaxed)
}

/// Runs `f` as the loop's housekeeping (connecting to a restarted peer): its allocations are
/// counted apart, in [`housekeeping_allocations`], not as the tick's.
pub fn housekeeping<R>(f: impl FnOnce() -> R) -> R {
    HOUSEKEEPING.store(true, Ordering::Relaxed);
    let r = f();
    HOUSEKEEPING.store(false, Ordering::Relaxed);
    r
}

/// Allocations counted inside [`housekeeping`].
pub fn housekeeping_allocations() -> u64 {
    HOUSEKEEPING_COUNT.load(Ordering::Relaxed)
}
