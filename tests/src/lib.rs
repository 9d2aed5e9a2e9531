//! Cross-crate tests live in `tests/tests/`; this library holds what they share.

/// A fresh temporary directory for one test.
pub fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("m2tok-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create a temporary directory");
    d
}

pub mod can;
pub mod vla;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

std::thread_local! {
    /// Whether this thread is the process's main thread: 0 not known yet, 1 yes, 2 no.
    static ON_MAIN: std::cell::Cell<u8> = const { std::cell::Cell::new(0) };
}

/// Counts one allocation unless it is made on the main thread. libtest runs every test
/// on a thread of its own and keeps the main thread for itself, and that thread formats
/// its "has been running for over 60 seconds" notice while a slow test runs: on a loaded
/// machine that notice landed inside a counted window as 2 allocations the code under
/// test never made. The test's thread and every thread it starts are counted.
fn count() {
    let main = ON_MAIN
        .try_with(|m| {
            if m.get() == 0 {
                // SAFETY: both calls only read the caller's ids.
                let main = unsafe { libc::gettid() == libc::getpid() };
                m.set(if main { 1 } else { 2 });
            }
            m.get() == 1
        })
        .unwrap_or(false);
    if !main {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

/// A global allocator that counts allocations (and reallocations) off the main thread
/// and forwards them to the system allocator. A test binary installs it with
/// `#[global_allocator] static A: m2tok_tests::Counting = m2tok_tests::Counting;`.
pub struct Counting;

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(p, l, n) }
    }
}

/// Allocations counted so far in this process (off its main thread).
pub fn allocations() -> usize {
    ALLOCS.load(Ordering::SeqCst)
}

/// Proves the counter counts: one deliberate allocation must be seen. A counting test
/// calls this first, so it cannot pass vacuously when its `#[global_allocator]` line is
/// missing.
pub fn assert_counting() {
    let before = allocations();
    let b = std::hint::black_box(Box::new([0u8; 64]));
    drop(b);
    assert!(
        allocations() > before,
        "the allocation counter does not count: is `#[global_allocator] static A: m2tok_tests::Counting` installed?"
    );
}
