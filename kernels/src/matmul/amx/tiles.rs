//! The AMX BF16 tile code (x86-64 only): the tile configuration, the AVX-512 transpose of
//! weight tiles, and the panel product in inline assembly. Packing and the panel loops
//! are in `pack.rs`, the public API and its checks in `mod.rs`.

use super::{KB, MB, NB, round_up};
use std::arch::asm;

/// All eight tiles as 16 rows × 64 bytes.
#[repr(C, align(64))]
pub(super) struct TileConfig(pub(super) [u8; 64]);

impl TileConfig {
    pub(super) fn full() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1; // palette 1
        for t in 0..8 {
            c[16 + 2 * t] = 64; // bytes per row (low byte of u16)
            c[48 + t] = 16; // rows
        }
        TileConfig(c)
    }
}

/// The VNNI repack of one B tile as a 16 × 16 transpose of 32-bit pairs.
///
/// # Safety
/// AVX-512F must be available; `src` must be readable for 16 rows of `stride` u16
/// with 32 values from each row start, `dst` writable for 512 u16.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn vnni_tile_avx512(src: *const u16, stride: usize, dst: *mut u16) {
    use std::arch::x86_64::*;
    // SAFETY: bounds as the caller promises; unaligned loads and stores.
    unsafe {
        let mut a = [_mm512_setzero_si512(); 16];
        for (i, v) in a.iter_mut().enumerate() {
            *v = _mm512_loadu_si512(src.add(i * stride) as *const __m512i);
        }
        // Rows pairwise interleaved by 32 bits, then by 64 bits: register 4i + q then
        // holds, in each 128-bit lane L, column 4L + q of rows 4i .. 4i + 3.
        let mut b = [_mm512_setzero_si512(); 16];
        for i in 0..8 {
            b[2 * i] = _mm512_unpacklo_epi32(a[2 * i], a[2 * i + 1]);
            b[2 * i + 1] = _mm512_unpackhi_epi32(a[2 * i], a[2 * i + 1]);
        }
        let mut c = [_mm512_setzero_si512(); 16];
        for i in 0..4 {
            c[4 * i] = _mm512_unpacklo_epi64(b[4 * i], b[4 * i + 2]);
            c[4 * i + 1] = _mm512_unpackhi_epi64(b[4 * i], b[4 * i + 2]);
            c[4 * i + 2] = _mm512_unpacklo_epi64(b[4 * i + 1], b[4 * i + 3]);
            c[4 * i + 3] = _mm512_unpackhi_epi64(b[4 * i + 1], b[4 * i + 3]);
        }
        // A 4 × 4 transpose of 128-bit lanes finishes each output row 4L + q.
        let d = dst as *mut __m512i;
        for q in 0..4 {
            let d0 = _mm512_shuffle_i32x4::<0x44>(c[q], c[4 + q]);
            let d1 = _mm512_shuffle_i32x4::<0xEE>(c[q], c[4 + q]);
            let d2 = _mm512_shuffle_i32x4::<0x44>(c[8 + q], c[12 + q]);
            let d3 = _mm512_shuffle_i32x4::<0xEE>(c[8 + q], c[12 + q]);
            _mm512_storeu_si512(d.add(q), _mm512_shuffle_i32x4::<0x88>(d0, d2));
            _mm512_storeu_si512(d.add(4 + q), _mm512_shuffle_i32x4::<0xDD>(d0, d2));
            _mm512_storeu_si512(d.add(8 + q), _mm512_shuffle_i32x4::<0x88>(d1, d3));
            _mm512_storeu_si512(d.add(12 + q), _mm512_shuffle_i32x4::<0xDD>(d1, d3));
        }
    }
}

/// The tile configuration of this thread, released when dropped.
pub(super) struct Tiles;

impl Tiles {
    /// Loads the configuration of eight 16 × 64-byte tiles. Callers have checked that
    /// AMX is available.
    pub(super) fn configure() -> Self {
        let cfg = TileConfig::full();
        // SAFETY: AMX availability was checked by the caller; the config is valid.
        unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack)) };
        Tiles
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: releases the tile state configured in `configure`.
        unsafe { asm!("tilerelease", options(nostack)) };
    }
}

/// Activation tile rows fetched ahead of the one loaded: two k-steps (2 KiB per
/// stream), which keeps the A tiles, streamed from L2, in L1 when the tile loads come.
const PREFETCH_STEPS: usize = 2;

/// One packed weight panel `p` against every 32-row block of `a`: columns
/// `32p .. 32p + 32` (those below `n`) of `y` (`m × n`), plus bias.
///
/// # Safety
/// Tiles configured on this thread; `panel` holds `2 · kp / 32` VNNI tiles for depth
/// `k`; `a` holds the packed activations of `m` rows; `y` is valid for `m · n` f32 and
/// these columns are this thread's.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn panel_product(
    a: &[u16],
    m: usize,
    n: usize,
    k: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    p: usize,
    panel: &[u16],
) {
    use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
    let steps = round_up(k, KB) / KB;
    let j0 = p * NB;
    let nv = (n - j0).min(NB);

    #[repr(C, align(64))]
    struct CBuf([f32; MB * NB]);
    let mut cbuf = CBuf([0.0; MB * NB]);
    // 16 rows of the panel's bias, the starting value of a directly stored block.
    let mut bbuf = CBuf([0.0; MB * NB]);
    if let Some(b) = bias
        && nv == NB
    {
        for r in 0..16 {
            bbuf.0[r * NB..(r + 1) * NB].copy_from_slice(&b[j0..j0 + NB]);
        }
    }
    let mut i0 = 0;
    while i0 < m {
        let mv = (m - i0).min(MB);
        // SAFETY: every tile read lies inside `a` (mp × kp) or `panel` (kp × NB), and
        // every store inside `cbuf` (MB × NB f32, row stride NB * 4 bytes) or inside
        // this panel's columns of y. Prefetches may point past `a`: they never fault.
        // A whole 32 × 32 block is stored straight into y; its accumulators start
        // from the bias rows instead of zero, so no copy-out pass is needed.
        let direct = mv == MB && nv == NB;
        unsafe {
            if direct && bias.is_some() {
                let bb = bbuf.0.as_ptr();
                asm!(
                    "tileloadd tmm0, [{b0} + {s}*1]",
                    "tileloadd tmm1, [{b1} + {s}*1]",
                    "tileloadd tmm2, [{b0} + {s}*1]",
                    "tileloadd tmm3, [{b1} + {s}*1]",
                    b0 = in(reg) bb,
                    b1 = in(reg) bb.add(16),
                    s = in(reg) NB * 4,
                    options(nostack),
                );
            } else {
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack)
                );
            }
            let a0s = a.as_ptr().add((i0 / 16) * steps * 512);
            let a1s = a0s.add(steps * 512);
            for t in 0..steps {
                let a0 = a0s.add(t * 512);
                let a1 = a1s.add(t * 512);
                let ahead = PREFETCH_STEPS * 512;
                for line in 0..16 {
                    let o = ahead + line * 32;
                    _mm_prefetch::<_MM_HINT_T0>(a0.wrapping_add(o) as *const i8);
                    _mm_prefetch::<_MM_HINT_T0>(a1.wrapping_add(o) as *const i8);
                }
                let b0 = panel.as_ptr().add(t * 2 * 512);
                let b1 = b0.add(512);
                asm!(
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm7, [{b1} + {s}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tileloadd tmm5, [{a1} + {s}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a0,
                    a1 = in(reg) a1,
                    b0 = in(reg) b0,
                    b1 = in(reg) b1,
                    s = in(reg) 64usize,
                    options(nostack),
                );
            }
            // Into y (rows i0.., columns j0.., row stride n) or the block buffer.
            let (c, stride) = if direct {
                (y.add(i0 * n + j0), n)
            } else {
                (cbuf.0.as_mut_ptr(), NB)
            };
            asm!(
                "tilestored [{c0} + {sc}*1], tmm0",
                "tilestored [{c1} + {sc}*1], tmm1",
                "tilestored [{c2} + {sc}*1], tmm2",
                "tilestored [{c3} + {sc}*1], tmm3",
                c0 = in(reg) c,
                c1 = in(reg) c.add(16),
                c2 = in(reg) c.add(16 * stride),
                c3 = in(reg) c.add(16 * stride + 16),
                sc = in(reg) stride * 4,
                options(nostack),
            );
        }
        if direct {
            i0 += mv;
            continue;
        }
        for i in 0..mv {
            // SAFETY: row i0 + i < m, columns j0 .. j0 + nv < n: inside `y`, and
            // these columns belong to this call's panels only.
            let out = unsafe { std::slice::from_raw_parts_mut(y.add((i0 + i) * n + j0), nv) };
            let c = &cbuf.0[i * NB..i * NB + nv];
            match bias {
                Some(b) => {
                    for ((o, &cv), &bv) in out.iter_mut().zip(c).zip(&b[j0..j0 + nv]) {
                        *o = cv + bv;
                    }
                }
                None => out.copy_from_slice(c),
            }
        }
        i0 += mv;
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::super::pack::vnni_tile_scalar;
    use super::vnni_tile_avx512;

    #[test]
    fn vnni_repack_matches_its_scalar_twin() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        for stride in [32usize, 40, 96, 928] {
            let src: Vec<u16> = (0..16 * stride + 32)
                .map(|i| (i * 7919 % 65521) as u16)
                .collect();
            let (mut want, mut got) = (vec![0u16; 512], vec![0u16; 512]);
            vnni_tile_scalar(&src, stride, &mut want);
            // SAFETY: AVX-512F checked; src holds 16 rows of `stride` plus 32 values.
            unsafe { vnni_tile_avx512(src.as_ptr(), stride, got.as_mut_ptr()) };
            assert_eq!(want, got, "stride {stride}");
        }
    }
}
