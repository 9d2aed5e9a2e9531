//! The floating-point environment kernels run under, and the denormal flush a policy
//! step uses.
//!
//! Masked attention weights underflow to ~1e-38 and then below the smallest normal f32
//! when normalised; every such denormal result costs a microcode assist (about 100
//! cycles), which doubled the prefill attention here. Inference runtimes flush them to
//! zero (FTZ/DAZ); [`FlushDenormals`] does so for a scope, and [`crate::pool::ThreadPool`]
//! hands the caller's environment to its workers with each job, so a product gives the
//! same bits however it is split between threads.

/// The SIMD floating-point control state of the calling thread (MXCSR on x86-64; a
/// placeholder elsewhere, where nothing is changed).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FpEnv(u32);

/// MXCSR flush-to-zero (bit 15) and denormals-are-zero (bit 6).
#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

impl FpEnv {
    /// This thread's environment now.
    pub fn current() -> FpEnv {
        #[cfg(target_arch = "x86_64")]
        {
            let mut v = 0u32;
            // SAFETY: stmxcsr stores the 32-bit MXCSR into `v`; SSE is baseline on x86-64.
            unsafe {
                std::arch::asm!("stmxcsr [{}]", in(reg) &mut v, options(nostack, preserves_flags))
            };
            FpEnv(v)
        }
        #[cfg(not(target_arch = "x86_64"))]
        FpEnv(0)
    }

    /// Makes this the calling thread's environment.
    pub fn apply(self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the value came from stmxcsr (possibly with FTZ/DAZ added), so every
        // reserved bit is as the CPU reported it.
        unsafe {
            std::arch::asm!("ldmxcsr [{}]", in(reg) &self.0, options(nostack, preserves_flags))
        };
    }

    /// The raw control word (MXCSR on x86-64), for handing between threads.
    pub fn bits(self) -> u32 {
        self.0
    }

    /// The environment with these raw bits ([`FpEnv::bits`] of some thread's state).
    pub fn from_bits(bits: u32) -> FpEnv {
        FpEnv(bits)
    }

    /// Whether denormal results and inputs are flushed to zero.
    pub fn flushes_denormals(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return self.0 & FTZ_DAZ == FTZ_DAZ;
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    /// This environment with denormals flushed to zero.
    fn with_flush(self) -> FpEnv {
        #[cfg(target_arch = "x86_64")]
        return FpEnv(self.0 | FTZ_DAZ);
        #[cfg(not(target_arch = "x86_64"))]
        self
    }
}

/// Denormal results and inputs are zero on this thread until the guard is dropped, when
/// the previous environment comes back.
pub struct FlushDenormals {
    previous: FpEnv,
}

impl FlushDenormals {
    /// Turns the flush on for the calling thread.
    pub fn enable() -> FlushDenormals {
        let previous = FpEnv::current();
        previous.with_flush().apply();
        FlushDenormals { previous }
    }
}

impl Drop for FlushDenormals {
    fn drop(&mut self) {
        self.previous.apply();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flush_is_scoped_and_takes_effect() {
        let before = FpEnv::current();
        // Each product re-reads its operands through black_box: LLVM assumes the default
        // environment and would otherwise compute one product for both scopes.
        let product = || std::hint::black_box(1.0e-38f32) * std::hint::black_box(1.0e-3f32);
        {
            let _g = FlushDenormals::enable();
            if cfg!(target_arch = "x86_64") {
                assert!(FpEnv::current().flushes_denormals());
                assert_eq!(product(), 0.0, "denormal result not flushed");
            }
        }
        assert_eq!(FpEnv::current(), before);
        assert!(product() > 0.0, "gradual underflow back after the guard");
    }

    #[test]
    fn pool_workers_run_under_the_callers_environment() {
        let mut pool = crate::pool::ThreadPool::new(2).unwrap();
        let results: [std::sync::atomic::AtomicU32; 2] = Default::default();
        let job = |i: usize| {
            let v = std::hint::black_box(1.0e-38f32) * std::hint::black_box(1.0e-3f32);
            results[i].store(v.to_bits(), std::sync::atomic::Ordering::Relaxed);
        };
        for flush in [true, false, true] {
            let g = flush.then(FlushDenormals::enable);
            pool.run(&job).unwrap();
            drop(g);
            for r in &results {
                let v = f32::from_bits(r.load(std::sync::atomic::Ordering::Relaxed));
                if flush && cfg!(target_arch = "x86_64") {
                    assert_eq!(v, 0.0, "a worker did not flush");
                } else {
                    assert!(v > 0.0, "a worker kept flushing after the caller stopped");
                }
            }
        }
    }
}
