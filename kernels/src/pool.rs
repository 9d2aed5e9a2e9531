//! A fixed set of worker threads that run one closure on every thread and wait for all,
//! without allocating per call: the way kernels are given threads explicitly.
//!
//! On this project's target machines the threads are often hyperthreads of one core:
//! they add no arithmetic, but two streams of loads hide DRAM latency better than one.

use crate::fpenv::FpEnv;
use std::cell::UnsafeCell;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::thread::{JoinHandle, Thread};

/// A job as workers see it: a closure called with the thread index.
type Job = *const (dyn Fn(usize) + Sync);

struct Shared {
    job: UnsafeCell<Option<Job>>,
    generation: AtomicU64,
    remaining: AtomicUsize,
    panicked: AtomicBool,
    stop: AtomicBool,
    /// The caller's floating-point environment ([`crate::fpenv::FpEnv`]) for this job.
    fp_env: AtomicU32,
}

// SAFETY: `job` is written only by the thread inside `run` while no worker reads it (all
// have finished the previous generation), and read by workers only after observing the
// new generation with Acquire ordering.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// Iterations a worker spins before parking; about 50 µs, so back-to-back kernels of one
/// step never pay a wake-up.
const SPIN: u32 = 20_000;

/// A job failed on some thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a pool thread panicked while running a job")]
pub struct PoolPanicked;

/// `threads - 1` workers plus the calling thread.
pub struct ThreadPool {
    shared: Arc<Shared>,
    workers: Vec<(JoinHandle<()>, Thread)>,
}

impl std::fmt::Debug for ThreadPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ThreadPool({} threads)", self.threads())
    }
}

fn worker(shared: Arc<Shared>, index: usize) {
    let mut seen = 0u64;
    let mut env = FpEnv::current();
    loop {
        let mut spins = 0;
        let gen_now = loop {
            let g = shared.generation.load(Ordering::Acquire);
            if g != seen || shared.stop.load(Ordering::Acquire) {
                break g;
            }
            spins += 1;
            if spins < SPIN {
                std::hint::spin_loop();
            } else {
                std::thread::park();
            }
        };
        if shared.stop.load(Ordering::Acquire) {
            return;
        }
        seen = gen_now;
        // Jobs run under the caller's environment (e.g. its denormal flush), so results
        // do not depend on which thread computed them.
        let want = FpEnv::from_bits(shared.fp_env.load(Ordering::Relaxed));
        if want != env {
            want.apply();
            env = want;
        }
        // SAFETY: the generation was bumped after the job was stored (Release/Acquire).
        if let Some(job) = unsafe { *shared.job.get() } {
            // SAFETY: `run` keeps the closure alive until `remaining` reaches zero.
            let f = unsafe { &*job };
            if catch_unwind(AssertUnwindSafe(|| f(index))).is_err() {
                shared.panicked.store(true, Ordering::Release);
            }
        }
        shared.remaining.fetch_sub(1, Ordering::AcqRel);
    }
}

impl ThreadPool {
    /// A pool of `threads` threads in all (at least 1; 1 means the caller alone).
    pub fn new(threads: usize) -> std::io::Result<ThreadPool> {
        let shared = Arc::new(Shared {
            job: UnsafeCell::new(None),
            generation: AtomicU64::new(0),
            remaining: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            fp_env: AtomicU32::new(FpEnv::current().bits()),
        });
        let mut workers = Vec::new();
        for i in 1..threads.max(1) {
            let s = Arc::clone(&shared);
            let h = std::thread::Builder::new()
                .name(format!("m2tok-kernel-{i}"))
                .spawn(move || worker(s, i))?;
            let t = h.thread().clone();
            workers.push((h, t));
        }
        Ok(ThreadPool { shared, workers })
    }

    /// Threads that run each job, the caller included.
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Runs `f(i)` for `i` in `0..threads()` (the caller runs `f(0)`) and returns when all
    /// have finished, every thread under the caller's floating-point environment.
    /// Allocates nothing.
    pub fn run(&mut self, f: &(dyn Fn(usize) + Sync)) -> Result<(), PoolPanicked> {
        if self.workers.is_empty() {
            return catch_unwind(AssertUnwindSafe(|| f(0))).map_err(|_| PoolPanicked);
        }
        // SAFETY: erasing the lifetime is sound because this function does not return
        // before every worker has finished with the closure (remaining == 0 below).
        let job: Job = unsafe {
            std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static (dyn Fn(usize) + Sync)>(f)
        };
        // SAFETY: no worker reads `job` now: all finished the previous generation.
        unsafe { *self.shared.job.get() = Some(job) };
        self.shared.panicked.store(false, Ordering::Relaxed);
        self.shared
            .fp_env
            .store(FpEnv::current().bits(), Ordering::Relaxed);
        self.shared
            .remaining
            .store(self.workers.len(), Ordering::Relaxed);
        self.shared.generation.fetch_add(1, Ordering::Release);
        for (_, t) in &self.workers {
            t.unpark();
        }
        let mine = catch_unwind(AssertUnwindSafe(|| f(0)));
        let mut spins = 0;
        while self.shared.remaining.load(Ordering::Acquire) != 0 {
            spins += 1;
            if spins < SPIN {
                std::hint::spin_loop();
            } else {
                // A worker descheduled by another process (both vCPUs busy) would
                // otherwise cost this thread's whole time slice per job.
                std::thread::yield_now();
            }
        }
        // SAFETY: every worker is done with the job.
        unsafe { *self.shared.job.get() = None };
        if mine.is_err() || self.shared.panicked.load(Ordering::Acquire) {
            return Err(PoolPanicked);
        }
        Ok(())
    }
}

impl Drop for ThreadPool {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        for (h, t) in self.workers.drain(..) {
            t.unpark();
            let _ = h.join();
        }
    }
}

/// Splits `0..n` into `parts` contiguous ranges whose starts are multiples of `align`
/// (except that the last range ends at `n`); range `i` of `parts`.
pub fn split_range(n: usize, parts: usize, align: usize, i: usize) -> std::ops::Range<usize> {
    let align = align.max(1);
    let units = n.div_ceil(align);
    let per = units.div_ceil(parts.max(1));
    let start = (i * per * align).min(n);
    let end = ((i + 1) * per * align).min(n);
    start..end
}

/// A pointer handed to pool threads, each of which uses a disjoint part of what it points
/// to (the user upholds that: dereferencing it is `unsafe` anyway).
pub struct SendPtr<T>(pub *mut T);
impl<T> Clone for SendPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SendPtr<T> {}
// SAFETY: it only carries the address; every dereference is an `unsafe` block whose
// author guarantees the threads touch disjoint parts.
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> SendPtr<T> {
    /// The pointer; a method so closures capture the whole (Sync) wrapper, not the field.
    pub fn get(self) -> *mut T {
        self.0
    }
}
