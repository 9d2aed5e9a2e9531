//! The AMX BF16 tile code (x86-64 inline assembly): activation and weight packing into
//! VNNI tiles, and the panel products. The public API and its checks are in `mod.rs`.

use super::{KB, MB, Matrix, NB, round_up};
use crate::cpu::Isa;
use crate::matmul::rows_to_bf16;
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

/// Scalar twin of [`vnni_tile_avx512`]: tile row `r` holds, for each of the 16 source
/// rows `j`, the pair of values `(src[j][2r], src[j][2r + 1])` (bf16 bits).
pub(super) fn vnni_tile_scalar(src: &[u16], stride: usize, tile: &mut [u16]) {
    for r in 0..16 {
        for j in 0..16 {
            tile[r * 32 + 2 * j] = src[j * stride + 2 * r];
            tile[r * 32 + 2 * j + 1] = src[j * stride + 2 * r + 1];
        }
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

/// Packs 16-row blocks `blocks` of `x` (`m` valid rows of depth `k`, relative to the
/// first block) as bf16 tiles: tile (block b, k-step t) is 16 rows × 32 values,
/// contiguous (1 KiB) at `(b · steps + t) · 512`, rows past `m` and depth past `k` zero,
/// so every tile load reads one contiguous block.
pub(super) fn pack_a(
    isa: Isa,
    x: &[f32],
    m: usize,
    k: usize,
    a: &mut [u16],
    blocks: std::ops::Range<usize>,
) {
    let steps = round_up(k, KB) / KB;
    for b in blocks {
        for r in 0..16 {
            let i = b * 16 + r;
            for t in 0..steps {
                let at = (b * steps + t) * 512 + r * KB;
                let dst = &mut a[at..at + KB];
                if i < m {
                    let (lo, hi) = (t * KB, ((t + 1) * KB).min(k));
                    crate::elementwise::f32_to_bf16_slice(
                        isa,
                        &x[i * k + lo..i * k + hi],
                        &mut dst[..hi - lo],
                    );
                    dst[hi - lo..].fill(0);
                } else {
                    dst.fill(0);
                }
            }
        }
    }
}

/// Packs weight panel `p` (rows `32p .. 32p + 32` of `w`) as `2 · steps` VNNI tiles
/// into `panel` (`NB · kp` values): for k-step t and column tile h, tile row r holds
/// the pairs `(w[j, 32t + 2r], w[j, 32t + 2r + 1])` of its 16 columns j; rows past
/// `w.rows()` and depth past `w.cols()` are zero. `rows` is `NB · kp` of workspace.
pub(super) fn pack_panel(isa: Isa, w: &Matrix<'_>, p: usize, rows: &mut [u16], panel: &mut [u16]) {
    let (n, k) = (w.rows(), w.cols());
    let kp = round_up(k, KB);
    let j0 = p * NB;
    let nv = (n - j0).min(NB);
    for jj in 0..NB {
        let dst = &mut rows[jj * kp..(jj + 1) * kp];
        if jj < nv {
            rows_to_bf16(isa, w, j0 + jj, &mut dst[..k]);
            dst[k..].fill(0);
        } else {
            dst.fill(0);
        }
    }
    for t in 0..kp / KB {
        for h in 0..2 {
            let tile = &mut panel[(t * 2 + h) * 512..(t * 2 + h + 1) * 512];
            let src = &rows[h * 16 * kp + t * KB..];
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: AVX-512F is present; `src` holds 16 rows of stride kp from
                // offset t·KB with 32 values each, `tile` holds 512 values.
                unsafe { vnni_tile_avx512(src.as_ptr(), kp, tile.as_mut_ptr()) };
            } else {
                vnni_tile_scalar(src, kp, tile);
            }
        }
    }
}

/// Runs the weight panels `panels` (32 weight rows each) against the packed
/// activations `a` and writes their columns of `y` (`m × w.rows()`, plus bias),
/// packing each panel into `scratch` first.
///
/// # Safety
/// AMX must be available (checked by the caller); `y` must be valid for `m · w.rows()`
/// f32 and no other thread may touch the columns of these panels meanwhile.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn panels(
    isa: Isa,
    w: &Matrix<'_>,
    a: &[u16],
    m: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    panels: std::ops::Range<usize>,
    scratch: &mut [u16],
) {
    let kp = round_up(w.cols(), KB);
    let (rows, panel) = scratch.split_at_mut(NB * kp);
    let panel = &mut panel[..NB * kp];
    let _tiles = Tiles::configure();
    for p in panels {
        pack_panel(isa, w, p, rows, panel);
        // SAFETY: as this function's contract; `panel` holds the packed panel p.
        unsafe { panel_product(a, m, w.rows(), w.cols(), bias, y, p, panel) };
    }
}

/// [`panels`] on weights packed once ([`super::PackedWeights`]).
///
/// # Safety
/// As [`panels`].
pub(super) unsafe fn packed_panels(
    w: &super::PackedWeights,
    a: &[u16],
    m: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    panels: std::ops::Range<usize>,
) {
    let _tiles = Tiles::configure();
    for p in panels {
        // SAFETY: as this function's contract; `w.panel(p)` is packed panel p.
        unsafe { panel_product(a, m, w.rows(), w.cols(), bias, y, p, w.panel(p)) };
    }
}

/// The tile configuration of this thread, released when dropped.
struct Tiles;

impl Tiles {
    /// Loads the configuration of eight 16 × 64-byte tiles. Callers have checked that
    /// AMX is available.
    fn configure() -> Self {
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
unsafe fn panel_product(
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
    use super::{vnni_tile_avx512, vnni_tile_scalar};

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
