//! How many threads a kernel may use, as an explicit argument (faer's `Par`): one kernel
//! function serves both the caller alone and a whole [`ThreadPool`], instead of a
//! `_par` twin beside every kernel.

use crate::error::KernelError;
use crate::pool::ThreadPool;
use std::panic::{AssertUnwindSafe, catch_unwind};

/// The threads a kernel call may use.
#[derive(Debug)]
pub enum Par<'p> {
    /// The calling thread alone.
    Seq,
    /// Every thread of the pool, the caller included.
    Pool(&'p mut ThreadPool),
}

impl<'p> From<&'p mut ThreadPool> for Par<'p> {
    fn from(pool: &'p mut ThreadPool) -> Self {
        Par::Pool(pool)
    }
}

impl Par<'_> {
    /// Threads a job runs on (1 for [`Par::Seq`]).
    pub fn threads(&self) -> usize {
        match self {
            Par::Seq => 1,
            Par::Pool(p) => p.threads(),
        }
    }

    /// A shorter-lived copy, so one `Par` can be handed to several calls in turn.
    pub fn reborrow(&mut self) -> Par<'_> {
        match self {
            Par::Seq => Par::Seq,
            Par::Pool(p) => Par::Pool(p),
        }
    }

    /// Runs `job(i)` for every `i` in `0..threads()` and waits for all; a panic on any
    /// thread is [`KernelError::ThreadPanicked`] naming `kernel`. Allocates nothing.
    pub fn run(
        &mut self,
        kernel: &'static str,
        job: &(dyn Fn(usize) + Sync),
    ) -> Result<(), KernelError> {
        let panicked = match self {
            Par::Seq => catch_unwind(AssertUnwindSafe(|| job(0))).is_err(),
            Par::Pool(p) => p.run(job).is_err(),
        };
        if panicked {
            Err(KernelError::ThreadPanicked { kernel })
        } else {
            Ok(())
        }
    }
}
