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

/// Register-only chains of the widest int8 dot product `isa` has (`vpdpbusd` on 512-bit
/// vectors with [`crate::Cap::Vnni512`]): `iters × FMA_CHAINS` instructions of
/// [`DOT_OPS_PER_INSTR`] integer operations each. `None` where there is none.
pub fn vnni_peak(isa: crate::Isa, iters: usize) -> Option<i32> {
    #[cfg(target_arch = "x86_64")]
    if isa.kind() == crate::IsaKind::Avx512 && isa.has(crate::Cap::Vnni512) {
        // SAFETY: the token proves AVX-512 VNNI.
        return Some(unsafe { x86::vnni(iters) });
    }
    let _ = (isa, iters);
    None
}

/// The same for AVX-VNNI's VEX `vpdpbusd` on 256-bit vectors ([`crate::Cap::AvxVnni`],
/// under an AVX2 or AVX-512 token): `iters × FMA_CHAINS` instructions of half
/// [`DOT_OPS_PER_INSTR`]`[0]` integer operations each. `None` where there is none.
pub fn avx_vnni_peak(isa: crate::Isa, iters: usize) -> Option<i32> {
    #[cfg(target_arch = "x86_64")]
    if isa.has(crate::Cap::AvxVnni) {
        // SAFETY: the capability is only usable where the CPU has AVX2 and AVX-VNNI.
        return Some(unsafe { x86::avx_vnni(iters) });
    }
    let _ = (isa, iters);
    None
}

/// The same for `vdpbf16ps` ([`crate::Cap::Bf16`]): [`DOT_OPS_PER_INSTR`] flops per
/// instruction. `None` where there is none.
pub fn bf16_peak(isa: crate::Isa, iters: usize) -> Option<f32> {
    #[cfg(target_arch = "x86_64")]
    if isa.kind() == crate::IsaKind::Avx512 && isa.has(crate::Cap::Bf16) {
        // SAFETY: the token proves AVX-512 BF16.
        return Some(unsafe { x86::bf16(iters) });
    }
    let _ = (isa, iters);
    None
}

/// Register-only chains of the AVX2 many-row int8 kernels' inner steps
/// (`int8/avx2.rs`), where `isa` is an AVX2 token: `iters × FMA_CHAINS` steps of 32
/// multiply-adds each ([`MADDUBS_OPS_PER_STEP`] operations). `q4` false: the Q8_0 sign
/// form (`vpsignb`, `vpmaddubsw`, `vpmaddwd`, `vpaddd`); true: the Q4_0 form
/// (`vpmaddubsw`, `vpaddw`). The integer multiplies, `vpsignb` and the FMAs share
/// ports on some cores (Zen 3), so these are the ceilings of those kernels, below the
/// instruction counts' naive ones. `None` for other tokens.
pub fn maddubs_peak(isa: crate::Isa, iters: usize, q4: bool) -> Option<i32> {
    #[cfg(target_arch = "x86_64")]
    if isa.kind() == crate::IsaKind::Avx2 {
        // SAFETY: the token proves AVX2.
        return Some(unsafe { x86::maddubs(iters, q4) });
    }
    let _ = (isa, iters, q4);
    None
}

/// Integer operations one step of [`maddubs_peak`] does (32 multiply-adds).
pub const MADDUBS_OPS_PER_STEP: usize = 64;

/// Operations one 512-bit dot-product instruction does: `vpdpbusd` 64 multiply-adds,
/// `vdpbf16ps` 32 (each counted as two).
pub const DOT_OPS_PER_INSTR: [usize; 2] = [128, 64];

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::FMA_CHAINS;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn vnni(iters: usize) -> i32 {
        let mut acc = [_mm512_setzero_si512(); FMA_CHAINS];
        let (a, b) = (_mm512_set1_epi8(3), _mm512_set1_epi8(-2));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_dpbusd_epi32(*v, a, b);
            }
        }
        let mut t = _mm512_setzero_si512();
        for v in acc {
            t = _mm512_add_epi32(t, v);
        }
        _mm512_reduce_add_epi32(t)
    }

    #[target_feature(enable = "avx2,avxvnni")]
    pub(super) unsafe fn avx_vnni(iters: usize) -> i32 {
        let mut acc = [_mm256_setzero_si256(); FMA_CHAINS];
        let (a, b) = (_mm256_set1_epi8(3), _mm256_set1_epi8(-2));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_dpbusd_avx_epi32(*v, a, b);
            }
        }
        let mut t = _mm256_setzero_si256();
        for v in acc {
            t = _mm256_add_epi32(t, v);
        }
        _mm256_extract_epi32::<0>(t)
    }

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn maddubs(iters: usize, q4: bool) -> i32 {
        let mut acc = [_mm256_setzero_si256(); FMA_CHAINS];
        let w = _mm256_set1_epi8(-2);
        let (a, u) = (_mm256_abs_epi8(w), _mm256_set1_epi8(7));
        let ones = _mm256_set1_epi16(1);
        // Each chain's activation bytes are its own accumulator, so that no product is
        // shared between chains or hoisted out of the loop; 12 chains cover the
        // step's latency (8 cycles for the sign form) at the ports' throughput.
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = if q4 {
                    _mm256_add_epi16(*v, _mm256_maddubs_epi16(u, *v))
                } else {
                    let s = _mm256_sign_epi8(*v, w);
                    _mm256_add_epi32(*v, _mm256_madd_epi16(_mm256_maddubs_epi16(a, s), ones))
                };
            }
        }
        let mut t = _mm256_setzero_si256();
        for v in acc {
            t = _mm256_add_epi32(t, v);
        }
        _mm256_extract_epi32::<0>(t)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn bf16(iters: usize) -> f32 {
        let mut acc = [_mm512_setzero_ps(); FMA_CHAINS];
        // 1.0 in bfloat16: the chains stay finite.
        // SAFETY: both types are 512 bits of plain data.
        let one: __m512bh = unsafe { std::mem::transmute(_mm512_set1_epi16(0x3f80)) };
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_dpbf16_ps(*v, one, one);
            }
        }
        let mut t = _mm512_setzero_ps();
        for v in acc {
            t = _mm512_add_ps(t, v);
        }
        _mm512_reduce_add_ps(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Cap, Isa};

    /// The chains compute what they claim (so a peak counts real work): each lane of a
    /// chain gains 4 · (3 · −2) per instruction.
    #[test]
    fn dot_product_chains_compute_their_integers() {
        let iters = 5;
        let per_lane = (FMA_CHAINS * iters) as i32 * 4 * 3 * -2;
        let mut avx_vnni_seen = false;
        for isa in Isa::all_supported() {
            let got = avx_vnni_peak(isa, iters);
            assert_eq!(got.is_some(), isa.has(Cap::AvxVnni), "{isa:?}");
            if let Some(v) = got {
                assert_eq!(v, per_lane, "{isa:?}");
                avx_vnni_seen = true;
            }
            if let Some(v) = vnni_peak(isa, iters) {
                assert_eq!(v, 16 * per_lane, "{isa:?}");
            }
        }
        crate::cpu::require("avxvnni", avx_vnni_seen);
    }
}
