//! 256-bit kernels: AVX-VNNI's VEX `vpdpbusd` where it exists (Alder Lake and later),
//! `vpmaddubsw` + `vpmaddwd` on plain AVX2. A block pair is two vectors (32 bytes, 8
//! lanes each); the integers are the scalar twin's.
//!
//! The saturation argument is the AVX-512 BW kernel's (see `avx512.rs`): Q4_0 nibbles go in
//! unsigned, Q8_0 weights as `|w|` with their sign moved onto the activation
//! (`vpsignb`). As there, each variant is a thin `#[target_feature]` entry around one
//! inlined loop, so the AVX2 entry is compiled without AVX-VNNI.

use super::*;
use std::arch::x86_64::*;

/// One weight type under one instruction mix (the AVX-512 file's trait, on half pairs).
trait HalfDot {
    /// The weight block type.
    type Block;
    /// Half `h` of a block pair prepared for [`HalfDot::dot`].
    type W: Copy;
    /// Halves 0 and 1 of pair `p` of a row (`nb` blocks) and their 8 lanes' weight scales.
    ///
    /// # Safety
    /// `row` points to `nb` blocks and `2p < nb`; the CPU has the variant's features.
    unsafe fn load(row: *const Self::Block, p: usize, nb: usize) -> [(Self::W, __m256); 2];
    /// Per lane, the 4-value integer dot product with activations `x` plus `corr`.
    ///
    /// # Safety
    /// The CPU has the variant's features.
    unsafe fn dot(w: Self::W, x: __m256i, corr: __m256i) -> __m256i;
}

/// 8 lanes of one f16 scale.
#[inline(always)]
unsafe fn scale8(d: u16) -> __m256 {
    unsafe { _mm256_cvtph_ps(_mm_set1_epi16(d as i16)) }
}

/// Two Q8_0 blocks as two vectors of 32 signed bytes, with their scales.
#[inline(always)]
unsafe fn q8_pair(row: *const BlockQ8_0, p: usize, nb: usize) -> [(__m256i, __m256); 2] {
    unsafe {
        let b0 = row.add(2 * p);
        let h0 = (
            _mm256_loadu_si256((*b0).qs.as_ptr() as *const __m256i),
            scale8((*b0).d),
        );
        let h1 = if 2 * p + 1 < nb {
            let b1 = row.add(2 * p + 1);
            (
                _mm256_loadu_si256((*b1).qs.as_ptr() as *const __m256i),
                scale8((*b1).d),
            )
        } else {
            (_mm256_setzero_si256(), _mm256_setzero_ps())
        };
        [h0, h1]
    }
}

/// Two Q4_0 blocks as unsigned nibbles in the activation layout: half 0 holds both
/// blocks' low nibbles (values 0..16), half 1 their high nibbles (values 16..32).
#[inline(always)]
unsafe fn q4_pair(row: *const BlockQ4_0, p: usize, nb: usize) -> [(__m256i, __m256); 2] {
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
        // Lanes 0..4 are block 2p's, 4..8 block 2p+1's, in both halves.
        let d = _mm256_cvtph_ps(_mm_unpacklo_epi64(d0, d1));
        [(low, d), (high, d)]
    }
}

/// Sums of 4 adjacent unsigned × signed byte products per 32-bit lane, without VNNI.
#[inline(always)]
unsafe fn maddubs4(u: __m256i, s: __m256i) -> __m256i {
    unsafe { _mm256_madd_epi16(_mm256_maddubs_epi16(u, s), _mm256_set1_epi16(1)) }
}

struct VnniQ8;
impl HalfDot for VnniQ8 {
    type Block = BlockQ8_0;
    type W = __m256i;
    #[inline(always)]
    unsafe fn load(row: *const BlockQ8_0, p: usize, nb: usize) -> [(__m256i, __m256); 2] {
        // `w + 128` as unsigned; the activations' `−128 · Σ x` correction takes it back out.
        let flip = unsafe { _mm256_set1_epi8(-128) };
        unsafe { q8_pair(row, p, nb).map(|(v, d)| (_mm256_xor_si256(v, flip), d)) }
    }
    #[inline(always)]
    unsafe fn dot(w: __m256i, x: __m256i, corr: __m256i) -> __m256i {
        unsafe { _mm256_dpbusd_avx_epi32(corr, w, x) }
    }
}

struct VnniQ4;
impl HalfDot for VnniQ4 {
    type Block = BlockQ4_0;
    type W = __m256i;
    #[inline(always)]
    unsafe fn load(row: *const BlockQ4_0, p: usize, nb: usize) -> [(__m256i, __m256); 2] {
        unsafe { q4_pair(row, p, nb) }
    }
    #[inline(always)]
    unsafe fn dot(w: __m256i, x: __m256i, corr: __m256i) -> __m256i {
        unsafe { _mm256_dpbusd_avx_epi32(corr, w, x) }
    }
}

struct MaddQ8;
impl HalfDot for MaddQ8 {
    type Block = BlockQ8_0;
    /// The signed weights and `|w|`.
    type W = (__m256i, __m256i);
    #[inline(always)]
    unsafe fn load(row: *const BlockQ8_0, p: usize, nb: usize) -> [(Self::W, __m256); 2] {
        unsafe { q8_pair(row, p, nb).map(|(v, d)| ((v, _mm256_abs_epi8(v)), d)) }
    }
    #[inline(always)]
    unsafe fn dot((w, abs): Self::W, x: __m256i, _corr: __m256i) -> __m256i {
        unsafe { maddubs4(abs, _mm256_sign_epi8(x, w)) }
    }
}

struct MaddQ4;
impl HalfDot for MaddQ4 {
    type Block = BlockQ4_0;
    type W = __m256i;
    #[inline(always)]
    unsafe fn load(row: *const BlockQ4_0, p: usize, nb: usize) -> [(__m256i, __m256); 2] {
        unsafe { q4_pair(row, p, nb) }
    }
    #[inline(always)]
    unsafe fn dot(w: __m256i, x: __m256i, corr: __m256i) -> __m256i {
        unsafe { _mm256_add_epi32(corr, maddubs4(w, x)) }
    }
}

/// Horizontal sum of 8 lanes.
#[inline(always)]
unsafe fn hsum(v: __m256) -> f32 {
    unsafe {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)))
    }
}

/// One block's 32 values quantized to 32 bytes in order, and the scale.
#[inline(always)]
unsafe fn block(x: *const f32) -> (__m256i, f32) {
    unsafe {
        let v = [0, 8, 16, 24].map(|i| _mm256_loadu_ps(x.add(i)));
        let sign = _mm256_set1_ps(-0.0);
        let abs = v.map(|a| _mm256_andnot_ps(sign, a));
        let m = _mm256_max_ps(_mm256_max_ps(abs[0], abs[1]), _mm256_max_ps(abs[2], abs[3]));
        let m = _mm_max_ps(_mm256_castps256_ps128(m), _mm256_extractf128_ps(m, 1));
        let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
        let amax = _mm_cvtss_f32(_mm_max_ss(m, _mm_movehdup_ps(m)));
        let d = amax / 127.0;
        let id = _mm256_set1_ps(if d > 0.0 { 1.0 / d } else { 0.0 });
        let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
        let q = v.map(|a| {
            _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(a, id), lo), hi))
        });
        // packs interleave 128-bit halves: [0 1 4 5 | 2 3 6 7] in 4-value groups, put
        // back in order by one cross-lane permute.
        let w = _mm256_packs_epi32(q[0], q[1]);
        let z = _mm256_packs_epi32(q[2], q[3]);
        let b = _mm256_packs_epi16(w, z);
        let ordered = _mm256_permutevar8x32_epi32(b, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
        (ordered, d)
    }
}

/// [`super::quantize`] on AVX2.
///
/// # Safety
/// The CPU has AVX2; shapes were checked.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn quantize(
    layout: ActLayout,
    x: &[f32],
    m: usize,
    k: usize,
    out: &mut QuantizedActs<'_>,
) {
    let (nb, np) = (k / QK, pairs(k));
    let ones = _mm256_set1_epi8(1);
    let off = _mm256_set1_epi32(-layout.offset());
    for r in 0..m {
        for p in 0..np {
            let o = (r * np + p) * LANES;
            // SAFETY: x has m × k values and the buffers m × np pairs (checked).
            unsafe {
                let qs = out.qs.as_mut_ptr().add(o * 4);
                let sc = out.scale.as_mut_ptr().add(o);
                let (a, d0) = block(x.as_ptr().add(r * k + 2 * p * QK));
                let (b, d1) = if 2 * p + 1 < nb {
                    block(x.as_ptr().add(r * k + (2 * p + 1) * QK))
                } else {
                    (_mm256_setzero_si256(), 0.0)
                };
                let (h0, h1, s0, s1) = match layout {
                    ActLayout::Q8_0 => (a, b, [d0; 2], [d1; 2]),
                    // [a lo | b lo] then [a hi | b hi].
                    ActLayout::Q4_0 => (
                        _mm256_permute2x128_si256(a, b, 0x20),
                        _mm256_permute2x128_si256(a, b, 0x31),
                        [d0, d1],
                        [d0, d1],
                    ),
                };
                for (h, v, s) in [(0, h0, s0), (1, h1, s1)] {
                    _mm256_storeu_si256(qs.add(32 * h) as *mut __m256i, v);
                    let lanes = _mm256_setr_m128(_mm_set1_ps(s[0]), _mm_set1_ps(s[1]));
                    _mm256_storeu_ps(sc.add(8 * h), lanes);
                    _mm256_storeu_si256(
                        out.corr.as_mut_ptr().add(o + 8 * h) as *mut __m256i,
                        _mm256_mullo_epi32(maddubs4(ones, v), off),
                    );
                }
            }
        }
    }
}

/// Output columns `js` with AVX-VNNI.
///
/// # Safety
/// As [`super::rows`], and the CPU has AVX2 and AVX-VNNI.
#[target_feature(enable = "avx2,fma,f16c,avxvnni")]
pub(super) unsafe fn rows_vnni(job: &RowsJob<'_>) {
    match job.w.data() {
        WeightData::Q8_0(d) => unsafe { for_rows!(job.m, rows_m::<_, VnniQ8>(d, job)) },
        WeightData::Q4_0(d) => unsafe { for_rows!(job.m, rows_m::<_, VnniQ4>(d, job)) },
        _ => {}
    }
}

/// Output columns `js` with AVX2 only.
///
/// # Safety
/// As [`super::rows`], and the CPU has AVX2.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn rows_avx2(job: &RowsJob<'_>) {
    match job.w.data() {
        WeightData::Q8_0(d) => unsafe { for_rows!(job.m, rows_m::<_, MaddQ8>(d, job)) },
        WeightData::Q4_0(d) => unsafe { for_rows!(job.m, rows_m::<_, MaddQ4>(d, job)) },
        _ => {}
    }
}

#[inline(always)]
unsafe fn rows_m<const M: usize, D: HalfDot>(w: &[D::Block], job: &RowsJob<'_>) {
    let (k, n, bias, y) = (job.w.cols(), job.n, job.bias, job.y);
    let (nb, np) = (k / QK, pairs(k));
    let qs = job.qs.as_ptr();
    let corr = job.corr.as_ptr();
    let scale = job.scale.as_ptr();
    for j in job.js.clone() {
        let row = w.as_ptr().wrapping_add(j * nb);
        let mut acc = [unsafe { _mm256_setzero_ps() }; M];
        for p in 0..np {
            let ahead = row.wrapping_add(2 * p) as *const i8;
            unsafe { _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(PREFETCH_BYTES)) };
            // SAFETY: row j has nb blocks (checked shapes) and 2p < nb.
            let halves = unsafe { D::load(row, p, nb) };
            for (r, a) in acc.iter_mut().enumerate() {
                let o = (r * np + p) * LANES;
                for (h, &(u, dw)) in halves.iter().enumerate() {
                    // SAFETY: the activation buffers hold m rows of np pairs (checked).
                    unsafe {
                        let xv = _mm256_loadu_si256(qs.add(o * 4 + 32 * h) as *const __m256i);
                        let c = _mm256_loadu_si256(corr.add(o + 8 * h) as *const __m256i);
                        let dot = D::dot(u, xv, c);
                        let s = _mm256_mul_ps(dw, _mm256_loadu_ps(scale.add(o + 8 * h)));
                        *a = _mm256_fmadd_ps(_mm256_cvtepi32_ps(dot), s, *a);
                    }
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            // SAFETY: the caller's promise (r < m, j < n).
            unsafe { *y.add(r * n + j) = hsum(*a) + bias.map_or(0.0, |b| b[j]) };
        }
    }
}

/// The many-row kernel's tile (`gemm.rs`): 4 rows × 8 columns, per quad one broadcast of
/// each row's 4 bytes against the column vector. Three forms:
/// - `VNNI`: `vpdpbusd` on unsigned activations (`x + 128`), `128 · Σ w` out per block;
/// - plain AVX2 (`Q4` false): `vpmaddubsw(|w|, x · sign w)` + `vpmaddwd` per quad;
/// - plain AVX2 for Q4_0 weights (`Q4`): the nibbles `q` themselves (0..15) as the
///   unsigned operand against the activations as they are, no sign instruction, and
///   `vpmaddubsw`'s 16-bit pair sums added in 16 bits over the block's 8 quads before one
///   `vpmaddwd` widens them — one multiply per row and quad instead of two; the block's
///   `8 · Σ x` ([`gemm::quantize_blocks`]' sums) comes off after, exactly, in f32. No lane
///   overflows ([`Q4_BLOCK_SUM_MAX`]). Q8_0 weights reach ±127, so they keep the sign form.
///
/// Every form computes the twin's integers.
struct Tile<const VNNI: bool, const Q4: bool>;

/// The largest magnitude a 16-bit lane of the Q4_0 tile reaches: per quad one pair of
/// nibbles (≤ 15) times activations (|x| ≤ 127), 8 quads a block.
const Q4_BLOCK_SUM_MAX: usize = 2 * 15 * 127 * (QK / 4);
const _: () = assert!(Q4_BLOCK_SUM_MAX <= i16::MAX as usize);

impl<const VNNI: bool, const Q4: bool> gemm::GemmTile for Tile<VNNI, Q4> {
    const NC: usize = 8;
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
    const NC: usize = 8;
    const KC: usize = <Tile<false, false> as gemm::GemmTile>::KC;
    unsafe {
        let flip = _mm256_set1_epi8(-128);
        let ones = _mm256_set1_epi16(1);
        let mut facc = [_mm256_setzero_ps(); R];
        // VNNI takes unsigned activations: they are flipped once per tile, so that the
        // quad loop broadcasts straight from memory (a flip and a register broadcast
        // per row and quad doubled the Q4_0 form's instructions when it flipped too).
        // Only the first `nblk · 32` bytes of a row are written, and only those are read.
        let mut xf = crate::matmul::Aligned([[std::mem::MaybeUninit::<i8>::uninit(); KC * QK]; R]);
        if VNNI {
            for (r, row) in xf.0.iter_mut().enumerate() {
                for c in (0..nblk * QK).step_by(32) {
                    let v = _mm256_loadu_si256(x.add(r * kx + c) as *const __m256i);
                    _mm256_store_si256(
                        row.as_mut_ptr().add(c) as *mut __m256i,
                        _mm256_xor_si256(v, flip),
                    );
                }
            }
        }
        for b in 0..nblk {
            let mut iacc = [_mm256_setzero_si256(); R];
            let qb = panel.qs.as_ptr().add(b * (QK / 4) * NC * 4);
            for q in 0..QK / 4 {
                let w = _mm256_load_si256(qb.add(q * NC * 4) as *const __m256i);
                // Q4: the panel holds `q − 8`; the nibbles come back as unsigned bytes.
                let a = if Q4 {
                    _mm256_add_epi8(w, _mm256_set1_epi8(8))
                } else {
                    _mm256_abs_epi8(w)
                };
                for (r, acc) in iacc.iter_mut().enumerate() {
                    *acc = if VNNI {
                        // Written above: b · 32 + 4q + 4 <= nblk · 32.
                        let quad = (xf.0[r].as_ptr().add(b * QK + 4 * q) as *const i32).read();
                        _mm256_dpbusd_avx_epi32(*acc, _mm256_set1_epi32(quad), w)
                    } else {
                        let quad = (x.add(r * kx + b * QK + 4 * q) as *const i32).read_unaligned();
                        let xv = _mm256_set1_epi32(quad);
                        if Q4 {
                            _mm256_add_epi16(*acc, _mm256_maddubs_epi16(a, xv))
                        } else {
                            _mm256_add_epi32(*acc, maddubs4(a, _mm256_sign_epi8(xv, w)))
                        }
                    };
                }
            }
            let dw = _mm256_load_ps(panel.dw.as_ptr().add(b * NC));
            let sw = _mm256_load_si256(panel.sw.as_ptr().add(b * NC) as *const __m256i);
            for (r, (f, &i)) in facc.iter_mut().zip(&iacc).enumerate() {
                let dx = _mm256_set1_ps(*d.add(r * nd + b));
                let v = if VNNI {
                    _mm256_cvtepi32_ps(_mm256_sub_epi32(i, sw))
                } else if Q4 {
                    // Both terms are integers below 2²⁴: the difference is exact.
                    let s8 = _mm256_set1_ps(8.0 * *sums.add(r * nd + b));
                    _mm256_sub_ps(_mm256_cvtepi32_ps(_mm256_madd_epi16(i, ones)), s8)
                } else {
                    _mm256_cvtepi32_ps(i)
                };
                *f = _mm256_fmadd_ps(v, _mm256_mul_ps(dw, dx), *f);
            }
        }
        for (r, f) in facc.iter().enumerate() {
            _mm256_storeu_ps(out.as_mut_ptr().add(r * NC), *f);
        }
    }
}

/// Columns `cols` of [`gemm::gemm`] with AVX-VNNI.
///
/// # Safety
/// As `gemm::drive`, and the CPU has AVX2 and AVX-VNNI.
#[target_feature(enable = "avx2,fma,f16c,avxvnni")]
pub(super) unsafe fn gemm_vnni(job: &gemm::GemmJob<'_>) {
    unsafe { gemm::drive::<Tile<true, false>>(job) }
}

/// Columns `cols` of [`gemm::gemm`] with AVX2 only (the 16-bit form for Q4_0 weights).
///
/// # Safety
/// As `gemm::drive`, and the CPU has AVX2.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn gemm_avx2(job: &gemm::GemmJob<'_>) {
    unsafe {
        match job.w.data() {
            WeightData::Q4_0(_) => gemm::drive::<Tile<false, true>>(job),
            _ => gemm::drive::<Tile<false, false>>(job),
        }
    }
}

/// [`gemm::quantize_blocks`] on AVX2: `x.len() / 32` blocks into `qs` and `d`.
///
/// # Safety
/// The CPU has AVX2; `qs` holds `x.len()` bytes and `d` `x.len() / 32` floats.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn quantize_blocks(x: &[f32], qs: &mut [i8], d: &mut [f32]) {
    for (b, db) in d.iter_mut().enumerate().take(x.len() / QK) {
        // SAFETY: block b lies inside x and qs (the caller's lengths).
        unsafe {
            let (v, s) = block(x.as_ptr().add(b * QK));
            _mm256_storeu_si256(qs.as_mut_ptr().add(b * QK) as *mut __m256i, v);
            *db = s;
        }
    }
}
