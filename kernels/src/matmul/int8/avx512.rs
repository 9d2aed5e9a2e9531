//! AVX-512 kernels: `vpdpbusd` where AVX-512 VNNI exists, `vpmaddubsw` + `vpmaddwd`
//! (AVX-512 BW) where it does not. Both compute the same integers as the scalar twin.
//!
//! `vpmaddubsw` adds two unsigned × signed byte products into a saturating 16-bit lane,
//! so the operands must keep `|a₀b₀ + a₁b₁| ≤ 32767`. Q4_0 nibbles (≤ 15) times
//! activations (≤ 127) always do. Q8_0 weights go in as `|w|` (≤ 128) with the sign moved
//! onto the activation (`|x| ≤ 127` stays in range): `2 · 128 · 127 = 32512`. The
//! `w + 128` form that `vpdpbusd` takes would overflow (`2 · 255 · 127`).
//!
//! Each variant is one thin `#[target_feature]` entry; the loop is shared and inlined
//! into it, so the BW entry is compiled without VNNI (LLVM would otherwise fuse
//! `vpmaddwd` + `vpaddd` into VNNI's `vpdpwssd`).

use super::*;
use std::arch::x86_64::*;

/// One weight type under one instruction mix: how a block pair is loaded and dotted
/// with a row of activations.
trait PairDot {
    /// The weight block type.
    type Block;
    /// A block pair prepared for [`PairDot::dot`].
    type W: Copy;
    /// Pair `p` of a row (`nb` blocks) and the 16 lanes' weight scales.
    ///
    /// # Safety
    /// `row` points to `nb` blocks and `2p < nb`; the CPU has the variant's features.
    unsafe fn load(row: *const Self::Block, p: usize, nb: usize) -> (Self::W, __m512);
    /// Per lane, the 4-value integer dot product with activations `x` plus `corr`.
    ///
    /// # Safety
    /// The CPU has the variant's features.
    unsafe fn dot(w: Self::W, x: __m512i, corr: __m512i) -> __m512i;
}

/// Two Q8_0 blocks as 64 signed bytes and their scales (a zero block past the row's end).
#[inline(always)]
unsafe fn q8_pair(row: *const BlockQ8_0, p: usize, nb: usize) -> (__m512i, __m512) {
    unsafe {
        let b0 = row.add(2 * p);
        let lo = _mm256_loadu_si256((*b0).qs.as_ptr() as *const __m256i);
        let d0 = _mm_set1_epi16((*b0).d as i16);
        let (hi, d1) = if 2 * p + 1 < nb {
            let b1 = row.add(2 * p + 1);
            (
                _mm256_loadu_si256((*b1).qs.as_ptr() as *const __m256i),
                _mm_set1_epi16((*b1).d as i16),
            )
        } else {
            (_mm256_setzero_si256(), _mm_setzero_si128())
        };
        let v = _mm512_inserti64x4(_mm512_castsi256_si512(lo), hi, 1);
        (v, _mm512_cvtph_ps(_mm256_set_m128i(d1, d0)))
    }
}

/// Two Q4_0 blocks as 64 unsigned nibbles in the activation layout, and their scales.
#[inline(always)]
unsafe fn q4_pair(row: *const BlockQ4_0, p: usize, nb: usize) -> (__m512i, __m512) {
    unsafe {
        let b0 = row.add(2 * p);
        let lo = _mm_loadu_si128((*b0).qs.as_ptr() as *const __m128i);
        let d0 = _mm_set1_epi16((*b0).d as i16);
        let (hi, d1) = if 2 * p + 1 < nb {
            let b1 = row.add(2 * p + 1);
            (
                _mm_loadu_si128((*b1).qs.as_ptr() as *const __m128i),
                _mm_set1_epi16((*b1).d as i16),
            )
        } else {
            (_mm_setzero_si128(), _mm_setzero_si128())
        };
        let v = _mm256_set_m128i(hi, lo);
        let mask = _mm256_set1_epi8(15);
        let low = _mm256_and_si256(v, mask);
        let high = _mm256_and_si256(_mm256_srli_epi16(v, 4), mask);
        let u = _mm512_inserti64x4(_mm512_castsi256_si512(low), high, 1);
        // Lanes: 0..4 block 2p, 4..8 block 2p+1, 8..12 block 2p, 12..16 block 2p+1.
        let d = _mm512_cvtph_ps(_mm256_set_m128i(
            _mm_unpacklo_epi64(d0, d1),
            _mm_unpacklo_epi64(d0, d1),
        ));
        (u, d)
    }
}

/// Sums of 4 adjacent unsigned × signed byte products per 32-bit lane, without VNNI.
#[inline(always)]
unsafe fn maddubs4(u: __m512i, s: __m512i) -> __m512i {
    unsafe { _mm512_madd_epi16(_mm512_maddubs_epi16(u, s), _mm512_set1_epi16(1)) }
}

struct VnniQ8;
impl PairDot for VnniQ8 {
    type Block = BlockQ8_0;
    type W = __m512i;
    #[inline(always)]
    unsafe fn load(row: *const BlockQ8_0, p: usize, nb: usize) -> (__m512i, __m512) {
        // `w + 128` as unsigned; the activations' `−128 · Σ x` correction takes it back out.
        let (v, d) = unsafe { q8_pair(row, p, nb) };
        (unsafe { _mm512_xor_si512(v, _mm512_set1_epi8(-128)) }, d)
    }
    #[inline(always)]
    unsafe fn dot(w: __m512i, x: __m512i, corr: __m512i) -> __m512i {
        unsafe { _mm512_dpbusd_epi32(corr, w, x) }
    }
}

struct VnniQ4;
impl PairDot for VnniQ4 {
    type Block = BlockQ4_0;
    type W = __m512i;
    #[inline(always)]
    unsafe fn load(row: *const BlockQ4_0, p: usize, nb: usize) -> (__m512i, __m512) {
        unsafe { q4_pair(row, p, nb) }
    }
    #[inline(always)]
    unsafe fn dot(w: __m512i, x: __m512i, corr: __m512i) -> __m512i {
        unsafe { _mm512_dpbusd_epi32(corr, w, x) }
    }
}

struct BwQ8;
impl PairDot for BwQ8 {
    type Block = BlockQ8_0;
    /// `|w|` and the mask of negative weights.
    type W = (__m512i, __mmask64);
    #[inline(always)]
    unsafe fn load(row: *const BlockQ8_0, p: usize, nb: usize) -> (Self::W, __m512) {
        let (v, d) = unsafe { q8_pair(row, p, nb) };
        unsafe { ((_mm512_abs_epi8(v), _mm512_movepi8_mask(v)), d) }
    }
    #[inline(always)]
    unsafe fn dot((abs, neg): Self::W, x: __m512i, _corr: __m512i) -> __m512i {
        unsafe {
            let sx = _mm512_mask_sub_epi8(x, neg, _mm512_setzero_si512(), x);
            maddubs4(abs, sx)
        }
    }
}

struct BwQ4;
impl PairDot for BwQ4 {
    type Block = BlockQ4_0;
    type W = __m512i;
    #[inline(always)]
    unsafe fn load(row: *const BlockQ4_0, p: usize, nb: usize) -> (__m512i, __m512) {
        unsafe { q4_pair(row, p, nb) }
    }
    #[inline(always)]
    unsafe fn dot(w: __m512i, x: __m512i, corr: __m512i) -> __m512i {
        unsafe { _mm512_add_epi32(corr, maddubs4(w, x)) }
    }
}

/// One block's 32 values quantized: two 16-byte halves and the scale.
#[inline(always)]
unsafe fn block(x: *const f32) -> (__m128i, __m128i, f32) {
    unsafe {
        let a = _mm512_loadu_ps(x);
        let b = _mm512_loadu_ps(x.add(16));
        let amax = _mm512_reduce_max_ps(_mm512_max_ps(_mm512_abs_ps(a), _mm512_abs_ps(b)));
        let d = amax / 127.0;
        let id = _mm512_set1_ps(if d > 0.0 { 1.0 / d } else { 0.0 });
        let (lo, hi) = (_mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
        let q = |v: __m512| {
            let c = _mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(v, id), lo), hi);
            _mm512_cvtsepi32_epi8(_mm512_cvtps_epi32(c))
        };
        (q(a), q(b), d)
    }
}

/// [`super::quantize`] on AVX-512 BW (VNNI not needed).
///
/// # Safety
/// The CPU has AVX-512 F/BW/VL; shapes were checked.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
pub(super) unsafe fn quantize(
    layout: ActLayout,
    x: &[f32],
    m: usize,
    k: usize,
    out: &mut QuantizedActs<'_>,
) {
    let (nb, np) = (k / QK, pairs(k));
    let ones = _mm512_set1_epi8(1);
    let off = _mm512_set1_epi32(-layout.offset());
    for r in 0..m {
        for p in 0..np {
            let o = (r * np + p) * LANES;
            // SAFETY: x has m × k values and the buffers m × np pairs (checked).
            unsafe {
                let qs = out.qs.as_mut_ptr().add(o * 4);
                let sc = out.scale.as_mut_ptr().add(o);
                let (q0, q1, d0) = block(x.as_ptr().add(r * k + 2 * p * QK));
                let (q2, q3, d1) = if 2 * p + 1 < nb {
                    block(x.as_ptr().add(r * k + (2 * p + 1) * QK))
                } else {
                    (_mm_setzero_si128(), _mm_setzero_si128(), 0.0)
                };
                // Halves in the layout's order, and the lanes' scales.
                let (parts, s) = match layout {
                    ActLayout::Q8_0 => ([q0, q1, q2, q3], [d0, d0, d1, d1]),
                    ActLayout::Q4_0 => ([q0, q2, q1, q3], [d0, d1, d0, d1]),
                };
                for (i, (part, d)) in parts.iter().zip(s).enumerate() {
                    _mm_storeu_si128(qs.add(16 * i) as *mut __m128i, *part);
                    _mm_storeu_ps(sc.add(4 * i), _mm_set1_ps(d));
                }
                let v = _mm512_loadu_si512(qs as *const __m512i);
                _mm512_storeu_si512(
                    out.corr.as_mut_ptr().add(o) as *mut __m512i,
                    _mm512_mullo_epi32(maddubs4(ones, v), off),
                );
            }
        }
    }
}

/// Output columns `js` with VNNI.
///
/// # Safety
/// As [`super::rows`], and the CPU has AVX-512 VNNI.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
pub(super) unsafe fn rows_vnni(job: &RowsJob<'_>) {
    match job.w.data() {
        WeightData::Q8_0(d) => unsafe { for_rows!(job.m, rows_m::<_, VnniQ8>(d, job)) },
        WeightData::Q4_0(d) => unsafe { for_rows!(job.m, rows_m::<_, VnniQ4>(d, job)) },
        _ => {}
    }
}

/// Output columns `js` with AVX-512 BW only.
///
/// # Safety
/// As [`super::rows`], and the CPU has AVX-512 F/BW/VL.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
pub(super) unsafe fn rows_bw(job: &RowsJob<'_>) {
    match job.w.data() {
        WeightData::Q8_0(d) => unsafe { for_rows!(job.m, rows_m::<_, BwQ8>(d, job)) },
        WeightData::Q4_0(d) => unsafe { for_rows!(job.m, rows_m::<_, BwQ4>(d, job)) },
        _ => {}
    }
}

#[inline(always)]
unsafe fn rows_m<const M: usize, D: PairDot>(w: &[D::Block], job: &RowsJob<'_>) {
    let (k, n, bias, y) = (job.w.cols(), job.n, job.bias, job.y);
    let (nb, np) = (k / QK, pairs(k));
    let qs = job.qs.as_ptr();
    let corr = job.corr.as_ptr();
    let scale = job.scale.as_ptr();
    for j in job.js.clone() {
        let row = w.as_ptr().wrapping_add(j * nb);
        let mut acc = [unsafe { _mm512_setzero_ps() }; M];
        for p in 0..np {
            // The weights stream from DRAM once: ask for lines well ahead of use (the
            // hardware prefetcher alone left this loop waiting on loads).
            let ahead = row.wrapping_add(2 * p) as *const i8;
            unsafe { _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(PREFETCH_BYTES)) };
            // SAFETY: row j has nb blocks (checked shapes) and 2p < nb.
            let (u, dw) = unsafe { D::load(row, p, nb) };
            for (r, a) in acc.iter_mut().enumerate() {
                let o = (r * np + p) * LANES;
                // SAFETY: the activation buffers hold m rows of np pairs (checked).
                unsafe {
                    let xv = _mm512_loadu_si512(qs.add(o * 4) as *const __m512i);
                    let c = _mm512_loadu_si512(corr.add(o) as *const __m512i);
                    let dot = D::dot(u, xv, c);
                    let s = _mm512_mul_ps(dw, _mm512_loadu_ps(scale.add(o)));
                    *a = _mm512_fmadd_ps(_mm512_cvtepi32_ps(dot), s, *a);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            // SAFETY: the caller's promise (r < m, j < n).
            unsafe { *y.add(r * n + j) = _mm512_reduce_add_ps(*a) + bias.map_or(0.0, |b| b[j]) };
        }
    }
}

/// The many-row kernel's tile (`gemm.rs`): 4 rows × 32 columns (two vectors), per quad
/// one broadcast of each row's 4 bytes against both column vectors. Three forms, as in
/// `avx2.rs`:
/// - `VNNI`: `vpdpbusd` on unsigned weights (`w + 128`, flipped at packing) against the
///   signed activations, `128 · Σ x` out per block in f32 (exact). The other way round
///   (unsigned activations, `128 · Σ w` out) flipped every row's activations into a
///   buffer per tile: prefill 200–209 → 193–194 ms on Zen 5 without it;
/// - BW (`Q4` false): `vpmaddubsw(|w|, x · sign w)` + `vpmaddwd` per quad;
/// - BW for Q4_0 weights (`Q4`): unsigned activations against the signed nibbles, the
///   16-bit pair sums added in 16 bits over the block before one `vpmaddwd` (the bound,
///   `2 · 255 · 8 · 8 ≤ 32 767`, is asserted in `gemm.rs`).
struct Tile<const VNNI: bool, const Q4: bool>;

impl<const VNNI: bool, const Q4: bool> gemm::GemmTile for Tile<VNNI, Q4> {
    const NC: usize = 32;
    const MR: usize = 4;
    #[inline(always)]
    unsafe fn tile(
        panel: &gemm::Panel,
        nblk: usize,
        x: *const i8,
        kx: usize,
        d: *const f32,
        sums: *const f32,
        nd: usize,
        rows: usize,
        out: &mut [f32; gemm::MAX_MR * gemm::MAX_NC],
    ) {
        unsafe {
            for_rows!(
                rows,
                tile_r::<_, VNNI, Q4>(panel, nblk, x, kx, d, sums, nd, out)
            )
        }
    }
    #[inline(always)]
    unsafe fn pack(w: &Matrix<'_>, j0: usize, b0: usize, nblk: usize, panel: &mut gemm::Panel) {
        unsafe { pack_panel::<VNNI>(w, j0, b0, nblk, panel) }
    }
}

/// The 8 quads of one Q8_0 block for 16 columns (`out[q]` lane `c` = column `c`'s values
/// `4q..4q+4`): each column's 32 values loaded whole and the 16 × 8 dword matrix
/// transposed in registers.
///
/// # Safety
/// `blk` points to column 0's block, column `c`'s at `c · stride` bytes (`c < 16`); the
/// CPU has AVX-512 F.
#[inline(always)]
unsafe fn q8_quads(blk: *const u8, stride: usize) -> [__m512i; QK / 4] {
    unsafe {
        let qs = blk.add(std::mem::offset_of!(BlockQ8_0, qs));
        let ld = |c: usize| _mm256_loadu_si256(qs.add(c * stride) as *const __m256i);
        // z[i] holds columns i and i + 4 (i < 4), z[4 + i] columns 8 + i and 12 + i, so
        // that the last step's chunk order is the column order.
        let mut z = [_mm512_setzero_si512(); 8];
        for i in 0..4 {
            z[i] = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(ld(i)), ld(i + 4));
            z[4 + i] = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(ld(8 + i)), ld(12 + i));
        }
        let mut u = [_mm512_setzero_si512(); 8];
        for g in 0..2 {
            let (r0, r1, r2, r3) = (z[4 * g], z[4 * g + 1], z[4 * g + 2], z[4 * g + 3]);
            let (t0, t1) = (_mm512_unpacklo_epi32(r0, r1), _mm512_unpackhi_epi32(r0, r1));
            let (t2, t3) = (_mm512_unpacklo_epi32(r2, r3), _mm512_unpackhi_epi32(r2, r3));
            u[4 * g] = _mm512_unpacklo_epi64(t0, t2);
            u[4 * g + 1] = _mm512_unpackhi_epi64(t0, t2);
            u[4 * g + 2] = _mm512_unpacklo_epi64(t1, t3);
            u[4 * g + 3] = _mm512_unpackhi_epi64(t1, t3);
        }
        // u[e] chunks: quads e and e + 4 of columns 0..4, then of 4..8; u[4 + e] the same
        // for columns 8..12 and 12..16.
        let mut out = [_mm512_setzero_si512(); QK / 4];
        for e in 0..4 {
            out[e] = _mm512_shuffle_i32x4::<0b10_00_10_00>(u[e], u[4 + e]);
            out[e + 4] = _mm512_shuffle_i32x4::<0b11_01_11_01>(u[e], u[4 + e]);
        }
        out
    }
}

/// The 4 dwords of nibble bytes of one Q4_0 block for 16 columns (`out[g]` lane `c` =
/// column `c`'s bytes `4g..4g+4`): each column's 16 bytes loaded whole, four columns to a
/// vector, and transposed 4 × 4 within each 128-bit chunk.
///
/// # Safety
/// `blk` points to column 0's block, column `c`'s at `c · stride` bytes (`c < 16`); the
/// CPU has AVX-512 F.
#[inline(always)]
unsafe fn q4_dwords(blk: *const u8, stride: usize) -> [__m512i; 4] {
    unsafe {
        let qs = blk.add(std::mem::offset_of!(BlockQ4_0, qs));
        let ld = |c: usize| _mm_loadu_si128(qs.add(c * stride) as *const __m128i);
        // z[i] chunk `ch` holds column 4·ch + i, so that the transposed chunks come out
        // in column order.
        let mut z = [_mm512_setzero_si512(); 4];
        for (i, v) in z.iter_mut().enumerate() {
            let lo = _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(ld(i)), ld(4 + i));
            let hi = _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(ld(8 + i)), ld(12 + i));
            *v = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo), hi);
        }
        let (t0, t1) = (
            _mm512_unpacklo_epi32(z[0], z[1]),
            _mm512_unpackhi_epi32(z[0], z[1]),
        );
        let (t2, t3) = (
            _mm512_unpacklo_epi32(z[2], z[3]),
            _mm512_unpackhi_epi32(z[2], z[3]),
        );
        [
            _mm512_unpacklo_epi64(t0, t2),
            _mm512_unpackhi_epi64(t0, t2),
            _mm512_unpacklo_epi64(t1, t3),
            _mm512_unpackhi_epi64(t1, t3),
        ]
    }
}

/// [`gemm::pack`] for 32-column panels: per block and 16 columns, the values by one load
/// per column and a register transpose ([`q8_quads`]; [`q4_dwords`], both quads of a
/// Q4_0 dword from it; a ragged last panel gathers them), the column sums by `vpdpbusd`
/// (or `vpmaddubsw` + `vpmaddwd`) against ones, the scales by one gather and `vcvtph2ps`. The same bytes as the generic packing (a test compares them): the scalar
/// packing was 58 % of the many-row kernel's time over the crossover rows, and a gather
/// per Q8_0 quad half of what remained at 5 rows.
///
/// # Safety
/// As [`gemm::GemmTile::pack`], with `VNNI` only where the CPU has AVX-512 VNNI.
#[inline(always)]
unsafe fn pack_panel<const VNNI: bool>(
    w: &Matrix<'_>,
    j0: usize,
    b0: usize,
    nblk: usize,
    panel: &mut gemm::Panel,
) {
    const NC: usize = 32;
    let nb = w.cols() / QK;
    let live = w.rows().saturating_sub(j0).min(NC);
    let Some((base, block_bytes, q4)) = gemm::raw_blocks(w) else {
        return;
    };
    unsafe {
        let ones8 = _mm512_set1_epi8(1);
        let ones16 = _mm512_set1_epi16(1);
        let flip = _mm512_set1_epi8(-128);
        let low = _mm512_set1_epi8(0x0f);
        let eight = _mm512_set1_epi8(8);
        let col_bytes = (nb * block_bytes) as i32;
        let lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        for half in 0..NC / 16 {
            let c0 = half * 16;
            let n_live = live.saturating_sub(c0).min(16);
            let mask: __mmask16 = ((1u32 << n_live) - 1) as __mmask16;
            let offs = _mm512_mullo_epi32(lane, _mm512_set1_epi32(col_bytes));
            // Column j0 + c0's first block; masked lanes are never read.
            let first = base.wrapping_add(((j0 + c0) * nb + b0) * block_bytes);
            for b in 0..nblk {
                let blk = first.wrapping_add(b * block_bytes) as *const i32;
                let gather = |byte: i32| -> __m512i {
                    _mm512_mask_i32gather_epi32::<1>(
                        _mm512_setzero_si512(),
                        mask,
                        _mm512_add_epi32(offs, _mm512_set1_epi32(byte)),
                        blk,
                    )
                };
                let mut quads = [_mm512_setzero_si512(); QK / 4];
                if q4 {
                    let whole =
                        (n_live == 16).then(|| q4_dwords(blk as *const u8, col_bytes as usize));
                    for pair in 0..4 {
                        let v = match whole {
                            Some(d) => d[pair],
                            None => gather(2 + 4 * pair as i32),
                        };
                        let lo = _mm512_sub_epi8(_mm512_and_si512(v, low), eight);
                        let hi = _mm512_sub_epi8(
                            _mm512_and_si512(_mm512_srli_epi16::<4>(v), low),
                            eight,
                        );
                        // Masked-out columns stay zero, not −8.
                        quads[pair] = _mm512_maskz_mov_epi32(mask, lo);
                        quads[pair + 4] = _mm512_maskz_mov_epi32(mask, hi);
                    }
                } else if n_live == 16 {
                    quads = q8_quads(blk as *const u8, col_bytes as usize);
                } else {
                    for (q, v) in quads.iter_mut().enumerate() {
                        *v = gather(2 + 4 * q as i32);
                    }
                }
                let mut sum = _mm512_setzero_si512();
                let out = panel.qs.as_mut_ptr().add(b * (QK / 4) * NC * 4 + c0 * 4);
                for (q, &v) in quads.iter().enumerate() {
                    if VNNI {
                        // w + 128 as unsigned bytes (the tile's operand order).
                        let u = _mm512_xor_si512(v, flip);
                        _mm512_storeu_si512(out.add(q * NC * 4) as *mut __m512i, u);
                    } else {
                        _mm512_storeu_si512(out.add(q * NC * 4) as *mut __m512i, v);
                        sum = _mm512_add_epi32(
                            sum,
                            _mm512_madd_epi16(_mm512_maddubs_epi16(ones8, v), ones16),
                        );
                    }
                }
                let d16 = _mm512_cvtepi32_epi16(gather(0));
                let dw = _mm512_maskz_mov_ps(mask, _mm512_cvtph_ps(d16));
                _mm512_storeu_ps(panel.dw.as_mut_ptr().add(b * NC + c0), dw);
                if !VNNI {
                    _mm512_storeu_si512(
                        panel.sw.as_mut_ptr().add(b * NC + c0) as *mut __m512i,
                        _mm512_slli_epi32::<7>(sum),
                    );
                }
            }
        }
        // The next panel's bytes (the same columns deeper, or the next columns from the
        // start): 32 rows of the matrix read a few hundred bytes each, a pattern the
        // hardware prefetcher does not follow, so each panel's loads would wait on DRAM. They
        // arrive while the row tiles run on this panel.
        let (nj0, nb0) = if b0 + nblk < nb {
            (j0, b0 + nblk)
        } else {
            (j0 + NC, 0)
        };
        let nblk_next = (nb - nb0).min(gemm::KC_BLOCKS);
        let bytes = nblk_next * block_bytes;
        for c in 0..NC.min(w.rows().saturating_sub(nj0)) {
            let start = base.wrapping_add(((nj0 + c) * nb + nb0) * block_bytes);
            for off in (0..bytes + 63).step_by(64) {
                _mm_prefetch::<_MM_HINT_T0>(start.wrapping_add(off.min(bytes - 1)) as *const i8);
            }
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_r<const R: usize, const VNNI: bool, const Q4: bool>(
    panel: &gemm::Panel,
    nblk: usize,
    x: *const i8,
    kx: usize,
    d: *const f32,
    sums: *const f32,
    nd: usize,
    out: &mut [f32; gemm::MAX_MR * gemm::MAX_NC],
) {
    const NC: usize = 32;
    unsafe {
        let flip = _mm512_set1_epi8(-128);
        let ones = _mm512_set1_epi16(1);
        let zero = _mm512_setzero_si512();
        let mut facc = [[_mm512_setzero_ps(); 2]; R];
        // The BW Q4_0 form takes unsigned activations: they are flipped once per tile, 64
        // bytes at a time, so the quad loop broadcasts straight from memory (a load-port
        // broadcast, no shuffle) with no flip per quad and row. (VNNI takes the weights
        // unsigned instead, flipped at packing, so its activations go in as they are.)
        // Left uninitialised (a memset per tile showed in profiles): only the first
        // `nblk · 32` bytes of each row are written, and only those are read.
        let mut xf = crate::matmul::Aligned(
            [[std::mem::MaybeUninit::<i8>::uninit(); gemm::KC_BLOCKS * QK]; R],
        );
        if Q4 && !VNNI {
            for (r, row) in xf.0.iter_mut().enumerate() {
                for c in (0..nblk * QK).step_by(64) {
                    let v = if c + 64 <= nblk * QK {
                        _mm512_loadu_si512(x.add(r * kx + c) as *const __m512i)
                    } else {
                        _mm512_inserti64x4(
                            _mm512_setzero_si512(),
                            _mm256_loadu_si256(x.add(r * kx + c) as *const __m256i),
                            0,
                        )
                    };
                    _mm512_store_si512(
                        row.as_mut_ptr().add(c) as *mut __m512i,
                        _mm512_xor_si512(v, flip),
                    );
                }
            }
        }
        for b in 0..nblk {
            let mut iacc = [[zero; 2]; R];
            let qb = panel.qs.as_ptr().add(b * (QK / 4) * NC * 4);
            for q in 0..QK / 4 {
                let w0 = _mm512_load_si512(qb.add(q * NC * 4) as *const __m512i);
                let w1 = _mm512_load_si512(qb.add(q * NC * 4 + 64) as *const __m512i);
                let (a0, a1) = (_mm512_abs_epi8(w0), _mm512_abs_epi8(w1));
                let (n0, n1) = (_mm512_movepi8_mask(w0), _mm512_movepi8_mask(w1));
                for (r, acc) in iacc.iter_mut().enumerate() {
                    if VNNI {
                        // Unsigned weights (w + 128) against the signed activations,
                        // one broadcast per row and quad for both column vectors.
                        let quad = (x.add(r * kx + b * QK + 4 * q) as *const i32).read_unaligned();
                        let xs = _mm512_set1_epi32(quad);
                        acc[0] = _mm512_dpbusd_epi32(acc[0], w0, xs);
                        acc[1] = _mm512_dpbusd_epi32(acc[1], w1, xs);
                    } else if Q4 {
                        let xu = _mm512_broadcastd_epi32(_mm_loadu_si32(
                            // Written above: b · 32 + 4q + 4 <= nblk · 32.
                            xf.0[r].as_ptr().add(b * QK + 4 * q) as *const u8,
                        ));
                        acc[0] = _mm512_add_epi16(acc[0], _mm512_maddubs_epi16(xu, w0));
                        acc[1] = _mm512_add_epi16(acc[1], _mm512_maddubs_epi16(xu, w1));
                    } else {
                        let quad = (x.add(r * kx + b * QK + 4 * q) as *const i32).read_unaligned();
                        let xv = _mm512_set1_epi32(quad);
                        let s0 = _mm512_mask_sub_epi8(xv, n0, zero, xv);
                        let s1 = _mm512_mask_sub_epi8(xv, n1, zero, xv);
                        acc[0] = _mm512_add_epi32(acc[0], maddubs4(a0, s0));
                        acc[1] = _mm512_add_epi32(acc[1], maddubs4(a1, s1));
                    }
                }
            }
            let dw = [0, 16].map(|c| _mm512_load_ps(panel.dw.as_ptr().add(b * NC + c)));
            let sw = [0, 16]
                .map(|c| _mm512_load_si512(panel.sw.as_ptr().add(b * NC + c) as *const __m512i));
            for (r, (f, i)) in facc.iter_mut().zip(&iacc).enumerate() {
                let dx = _mm512_set1_ps(*d.add(r * nd + b));
                // 128 · Σ x of the block: both terms exact integers below 2²⁴, so the
                // difference in f32 is the twin's integer exactly.
                let sx = _mm512_set1_ps(128.0 * *sums.add(r * nd + b));
                for c in 0..2 {
                    if VNNI {
                        let v = _mm512_sub_ps(_mm512_cvtepi32_ps(i[c]), sx);
                        f[c] = _mm512_fmadd_ps(v, _mm512_mul_ps(dw[c], dx), f[c]);
                        continue;
                    }
                    let v = if Q4 {
                        _mm512_sub_epi32(_mm512_madd_epi16(i[c], ones), sw[c])
                    } else {
                        i[c]
                    };
                    f[c] = _mm512_fmadd_ps(_mm512_cvtepi32_ps(v), _mm512_mul_ps(dw[c], dx), f[c]);
                }
            }
        }
        for (r, f) in facc.iter().enumerate() {
            _mm512_storeu_ps(out.as_mut_ptr().add(r * NC), f[0]);
            _mm512_storeu_ps(out.as_mut_ptr().add(r * NC + 16), f[1]);
        }
    }
}

/// Columns `cols` of [`gemm::gemm`] with VNNI.
///
/// # Safety
/// As `gemm::drive`, and the CPU has AVX-512 VNNI.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
pub(super) unsafe fn gemm_vnni(job: &gemm::GemmJob<'_>) {
    unsafe { gemm::drive::<Tile<true, false>>(job) }
}

/// Columns `cols` of [`gemm::gemm`] with AVX-512 BW (the 16-bit form for Q4_0 weights).
///
/// # Safety
/// As `gemm::drive`, and the CPU has AVX-512 F/BW/VL.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
pub(super) unsafe fn gemm_bw(job: &gemm::GemmJob<'_>) {
    unsafe {
        match job.w.data() {
            WeightData::Q4_0(_) => gemm::drive::<Tile<false, true>>(job),
            _ => gemm::drive::<Tile<false, false>>(job),
        }
    }
}

/// [`gemm::quantize_blocks`] on AVX-512: `x.len() / 32` blocks into `qs` and `d`.
///
/// # Safety
/// The CPU has AVX-512 F/BW/VL; `qs` holds `x.len()` bytes, `d` and `sums` `x.len() / 32`
/// floats.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
pub(super) unsafe fn quantize_blocks(x: &[f32], qs: &mut [i8], d: &mut [f32], sums: &mut [f32]) {
    for (b, (db, sb)) in d.iter_mut().zip(sums).enumerate().take(x.len() / QK) {
        // SAFETY: block b lies inside x and qs (the caller's lengths).
        unsafe {
            let (lo, hi, s) = block(x.as_ptr().add(b * QK));
            _mm_storeu_si128(qs.as_mut_ptr().add(b * QK) as *mut __m128i, lo);
            _mm_storeu_si128(qs.as_mut_ptr().add(b * QK + 16) as *mut __m128i, hi);
            *db = s;
            *sb = super::avx2::sum32(_mm256_set_m128i(hi, lo)) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gemm::GemmTile;
    use gemm::test_panels::empty_panel;

    /// The gather packing writes the generic packing's bytes, scales and sums, for both
    /// weight types, whole and ragged panels (columns past the matrix) and short depths.
    #[test]
    fn gather_packing_equals_the_generic_packing() {
        let isa = Isa::detect();
        if !crate::cpu::require("avx512", isa.kind() == IsaKind::Avx512) {
            return;
        }
        let vnni = isa.has(Cap::Vnni512);
        let (n, k) = (45, 11 * QK);
        let (q8, q4) = gemm::test_panels::random_blocks(n, k, 7);
        let mats = [
            Matrix::new(WeightData::Q8_0(&q8), n, k).unwrap(),
            Matrix::new(WeightData::Q4_0(&q4), n, k).unwrap(),
        ];
        for w in &mats {
            for (j0, b0, nblk) in [(0, 0, 8), (32, 0, 8), (0, 8, 3), (32, 8, 3), (40, 5, 1)] {
                let mut want = empty_panel();
                gemm::pack(w, j0, 32, b0, nblk, &mut want);
                let bits = |p: &gemm::Panel| {
                    p.dw[..nblk * 32]
                        .iter()
                        .map(|v| v.to_bits())
                        .collect::<Vec<_>>()
                };
                // The BW form everywhere, the VNNI form where the CPU has it.
                for form_vnni in [false, true].into_iter().filter(|&f| !f || vnni) {
                    let mut got = empty_panel();
                    // SAFETY: AVX-512 checked above, VNNI only where present.
                    unsafe {
                        if form_vnni {
                            Tile::<true, false>::pack(w, j0, b0, nblk, &mut got);
                        } else {
                            Tile::<false, false>::pack(w, j0, b0, nblk, &mut got);
                        }
                    }
                    let used = nblk * (QK / 4) * 32 * 4;
                    let what = format!("{:?} j0 {j0} b0 {b0} vnni {form_vnni}", w.dtype());
                    if form_vnni {
                        // Unsigned: w + 128, the sign bit flipped; no sums (the tile
                        // corrects with the activations' sums).
                        let flipped: Vec<i8> =
                            want.qs[..used].iter().map(|&v| v ^ i8::MIN).collect();
                        assert_eq!(flipped[..], got.qs[..used], "{what}: bytes");
                    } else {
                        assert_eq!(want.qs[..used], got.qs[..used], "{what}: bytes");
                        assert_eq!(want.sw[..nblk * 32], got.sw[..nblk * 32], "{what}: sums");
                    }
                    assert_eq!(bits(&want), bits(&got), "{what}: scales");
                }
            }
        }
    }
}
