//! Pointwise passes split over the pool when they are long enough to pay for the wake-up.

use super::Compute;
use crate::error::Result;
use m2tok_kernels::pool::{SendPtr, split_range};
use m2tok_kernels::{Isa, KernelError};
use std::sync::atomic::{AtomicBool, Ordering};

/// A binary pointwise kernel in place (`x = f(x, y)`), as [`Compute::zip`] runs it.
pub type ZipKernel = fn(Isa, &mut [f32], &[f32]) -> std::result::Result<(), KernelError>;

/// Values from which a pointwise pass is split between the pool's threads (below, the
/// wake-up costs more than it saves).
pub const PAR_MIN_LEN: usize = 1 << 15;

impl Compute {
    /// `f(x[part], y[part])` on contiguous parts of `x` and `y` (equal lengths), one per
    /// pool thread; parts start at multiples of 64 values. A length mismatch is the
    /// kernel's own error.
    pub fn zip(&mut self, x: &mut [f32], y: &[f32], f: ZipKernel) -> Result<()> {
        let t = self.pool.threads();
        if t == 1 || x.len() < PAR_MIN_LEN || y.len() != x.len() {
            return Ok(f(self.isa, x, y)?);
        }
        let (isa, n, xp) = (self.isa, x.len(), SendPtr(x.as_mut_ptr()));
        let failed = AtomicBool::new(false);
        let job = |i: usize| {
            let r = split_range(n, t, 64, i);
            if r.is_empty() {
                return;
            }
            // SAFETY: the parts of different threads are disjoint and inside x.
            let xs = unsafe { std::slice::from_raw_parts_mut(xp.get().add(r.start), r.len()) };
            if f(isa, xs, &y[r]).is_err() {
                failed.store(true, Ordering::Relaxed);
            }
        };
        self.par().run("pointwise zip", &job)?;
        if failed.into_inner() {
            return Ok(f(self.isa, x, y)?); // reports the kernel's own error
        }
        Ok(())
    }

    /// `f(x[part])` in place on contiguous parts of `x`, one per pool thread.
    pub fn map(&mut self, x: &mut [f32], f: fn(Isa, &mut [f32])) -> Result<()> {
        let t = self.pool.threads();
        if t == 1 || x.len() < PAR_MIN_LEN {
            f(self.isa, x);
            return Ok(());
        }
        let (isa, n, xp) = (self.isa, x.len(), SendPtr(x.as_mut_ptr()));
        let job = |i: usize| {
            let r = split_range(n, t, 64, i);
            if r.is_empty() {
                return;
            }
            // SAFETY: the parts of different threads are disjoint and inside x.
            let xs = unsafe { std::slice::from_raw_parts_mut(xp.get().add(r.start), r.len()) };
            f(isa, xs);
        };
        Ok(self.par().run("pointwise map", &job)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use m2tok_kernels::activation;

    /// Above and below the split threshold, with a ragged tail: equal to one thread.
    #[test]
    fn pointwise_passes_on_the_pool_equal_one_thread() {
        let isa = Isa::detect();
        let mut c = Compute::new(isa, 2).unwrap();
        for n in [PAR_MIN_LEN * 3 + 77, 1000] {
            let (g, u) = (
                crate::compute::tests::values(n, 4),
                crate::compute::tests::values(n, 5),
            );
            let mut want = g.clone();
            activation::swiglu_inplace(isa, &mut want, &u).unwrap();
            let mut got = g.clone();
            c.zip(&mut got, &u, activation::swiglu_inplace).unwrap();
            assert_eq!(got, want);
            let mut want = g.clone();
            activation::gelu_tanh(isa, &mut want);
            let mut got = g.clone();
            c.map(&mut got, activation::gelu_tanh).unwrap();
            assert_eq!(got, want);
        }
        // A length mismatch is the kernel's error, not a panic.
        let mut short = vec![0.0; PAR_MIN_LEN * 2];
        let long = vec![0.0; PAR_MIN_LEN * 2 + 1];
        assert!(
            c.zip(&mut short, &long, activation::swiglu_inplace)
                .is_err()
        );
    }
}
