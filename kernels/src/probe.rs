//! Measurements of the machine itself that benchmarks compare kernels against.

use crate::dispatch::simd_dispatch;
use crate::simd::Simd;

/// Independent FMA chains per iteration: enough to cover FMA latency × throughput.
pub const FMA_CHAINS: usize = 12;

/// Scalar form of [`fma_peak`] (one lane).
pub fn fma_peak_scalar(iters: usize) -> f32 {
    let mut acc = [0.5f32; FMA_CHAINS];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

#[inline(always)]
fn fma_peak_simd<S: Simd>(s: S, iters: usize) -> f32 {
    let mut acc = [s.splat(0.5); FMA_CHAINS];
    let (m, c) = (s.splat(0.999_999), s.splat(1e-7));
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = s.fma(*a, m, c);
        }
    }
    let mut t = s.zero();
    for a in acc {
        t = s.add(t, a);
    }
    s.reduce_add(t)
}

simd_dispatch! {
    /// Runs `iters × FMA_CHAINS` register-only vector FMAs (`2 · LANES` flops each) and
    /// returns a value that depends on all of them: the FLOP/s ceiling of one core.
    pub fn fma_peak(iters: usize) -> f32 = fma_peak_simd, scalar fma_peak_scalar;
}

/// f32 lanes per vector of `isa`.
pub fn lanes(isa: crate::Isa) -> usize {
    match isa.kind() {
        crate::IsaKind::Avx512 => 16,
        crate::IsaKind::Avx2 => 8,
        crate::IsaKind::Neon => 4,
        crate::IsaKind::Scalar => 1,
    }
}
