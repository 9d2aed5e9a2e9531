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
    /// Whether a pair's two halves cover the same blocks in each lane (the Q4_0 nibble
    /// layout: both hold blocks `2p` and `2p + 1`, with the same scales), so that one
    /// scaling serves both: [`HalfDot::dot_pair`] is then used.
    const SHARED_SCALE: bool = false;
    /// Per lane, both halves' dot products plus `corr` (the halves' corrections summed).
    ///
    /// # Safety
    /// The CPU has the variant's features.
    #[inline(always)]
    unsafe fn dot_pair(w: [Self::W; 2], x: [__m256i; 2], corr: __m256i) -> __m256i {
        unsafe { Self::dot(w[1], x[1], Self::dot(w[0], x[0], corr)) }
    }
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
    const SHARED_SCALE: bool = true;
    /// The two halves' `vpmaddubsw` pair sums added in 16 bits before one `vpmaddwd`
    /// ([`Q4_DECODE_PAIR_MAX`]): on Zen 3 the multiplies share two ports with the FMAs,
    /// and this saves three of eight per block pair.
    #[inline(always)]
    unsafe fn dot_pair(w: [__m256i; 2], x: [__m256i; 2], corr: __m256i) -> __m256i {
        unsafe {
            let p = _mm256_add_epi16(
                _mm256_maddubs_epi16(w[0], x[0]),
                _mm256_maddubs_epi16(w[1], x[1]),
            );
            _mm256_add_epi32(corr, _mm256_madd_epi16(p, _mm256_set1_epi16(1)))
        }
    }
}

/// The largest magnitude a 16-bit lane of [`MaddQ4::dot_pair`] reaches: two halves, each a
/// pair of nibbles (≤ 15) times activations (|x| ≤ 127).
const Q4_DECODE_PAIR_MAX: usize = 2 * 2 * 15 * 127;
const _: () = assert!(Q4_DECODE_PAIR_MAX <= i16::MAX as usize);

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
                if D::SHARED_SCALE {
                    // SAFETY: as below; both halves' lanes share block scales.
                    unsafe {
                        let xv = [0, 1]
                            .map(|h| _mm256_loadu_si256(qs.add(o * 4 + 32 * h) as *const __m256i));
                        let c = _mm256_add_epi32(
                            _mm256_loadu_si256(corr.add(o) as *const __m256i),
                            _mm256_loadu_si256(corr.add(o + 8) as *const __m256i),
                        );
                        let dot = D::dot_pair([halves[0].0, halves[1].0], xv, c);
                        let s = _mm256_mul_ps(halves[0].1, _mm256_loadu_ps(scale.add(o)));
                        *a = _mm256_fmadd_ps(_mm256_cvtepi32_ps(dot), s, *a);
                    }
                    continue;
                }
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
    #[inline(always)]
    unsafe fn pack(w: &Matrix<'_>, j0: usize, b0: usize, nblk: usize, panel: &mut gemm::Panel) {
        unsafe { pack_panel::<VNNI, Q4>(w, j0, b0, nblk, panel) }
    }
}

/// The 8 quads of one Q8_0 block for 8 columns (`out[q]` lane `c` = column `c`'s values
/// `4q..4q+4`): each column's 32 values loaded whole and the 8 × 8 dword matrix
/// transposed in registers (the f32 transpose: dwords are moved, never computed on).
///
/// # Safety
/// `blk` points to column 0's block, column `c`'s at `c · stride` bytes (`c < 8`); the
/// CPU has AVX2.
#[inline(always)]
unsafe fn q8_quads(blk: *const u8, stride: usize) -> [__m256i; QK / 4] {
    unsafe {
        let qs = blk.add(std::mem::offset_of!(BlockQ8_0, qs));
        let c: [__m256; 8] = std::array::from_fn(|i| {
            _mm256_castsi256_ps(_mm256_loadu_si256(qs.add(i * stride) as *const __m256i))
        });
        crate::simd::avx2::transpose8x8(c).map(|v| _mm256_castps_si256(v))
    }
}

/// The 4 dwords of nibble bytes of one Q4_0 block for 8 columns (`out[g]` lane `c` =
/// column `c`'s bytes `4g..4g+4`): columns `i` and `i + 4` to a vector, transposed 4 × 4
/// within each 128-bit lane.
///
/// # Safety
/// As [`q8_quads`], for Q4_0 blocks.
#[inline(always)]
unsafe fn q4_dwords(blk: *const u8, stride: usize) -> [__m256i; 4] {
    unsafe {
        let qs = blk.add(std::mem::offset_of!(BlockQ4_0, qs));
        let ld = |c: usize| _mm_loadu_si128(qs.add(c * stride) as *const __m128i);
        let z: [__m256i; 4] = std::array::from_fn(|i| {
            _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(ld(i)), ld(4 + i))
        });
        let (t0, t1) = (
            _mm256_unpacklo_epi32(z[0], z[1]),
            _mm256_unpackhi_epi32(z[0], z[1]),
        );
        let (t2, t3) = (
            _mm256_unpacklo_epi32(z[2], z[3]),
            _mm256_unpackhi_epi32(z[2], z[3]),
        );
        [
            _mm256_unpacklo_epi64(t0, t2),
            _mm256_unpackhi_epi64(t0, t2),
            _mm256_unpacklo_epi64(t1, t3),
            _mm256_unpackhi_epi64(t1, t3),
        ]
    }
}

/// [`gemm::pack`] for 8-column panels: per block the values by one load per column and a
/// register transpose ([`q8_quads`], [`q4_dwords`]), the scales by eight loads and
/// `vcvtph2ps`; for the VNNI form the bytes flipped to `w + 128`, the operand its
/// `vpdpbusd` takes unsigned. The same bytes as the generic packing (a
/// test compares them), whose byte loops ran at ~1.5 GB/s: 3 ms of every Qwen up product
/// whatever its rows, on a Zen 3 core; for the plain Q4_0 tile (`UNSIGNED_Q4`) the
/// nibbles `q` instead of `q − 8`, the operand it multiplies (adding 8 back per quad in
/// the tile held a register per quad and cost 22 % of its time). A ragged last panel
/// takes the generic packing.
///
/// # Safety
/// As [`gemm::GemmTile::pack`]; the CPU has AVX2.
#[inline(always)]
unsafe fn pack_panel<const VNNI: bool, const UNSIGNED_Q4: bool>(
    w: &Matrix<'_>,
    j0: usize,
    b0: usize,
    nblk: usize,
    panel: &mut gemm::Panel,
) {
    const NC: usize = 8;
    let nb = w.cols() / QK;
    let Some((base, block_bytes, q4)) = gemm::raw_blocks(w) else {
        return;
    };
    if w.rows().saturating_sub(j0) < NC {
        gemm::pack(w, j0, NC, b0, nblk, panel);
        if VNNI {
            for v in &mut panel.qs[..nblk * (QK / 4) * NC * 4] {
                *v ^= i8::MIN;
            }
        }
        if UNSIGNED_Q4 && q4 {
            // Missing columns were zero (`q − 8 = 0`): `q = 8`, as the tile wants.
            for v in &mut panel.qs[..nblk * (QK / 4) * NC * 4] {
                *v += 8;
            }
        }
        return;
    }
    unsafe {
        let low = _mm256_set1_epi8(0x0f);
        let eight = _mm256_set1_epi8(8);
        let flip = _mm256_set1_epi8(-128);
        let stride = nb * block_bytes;
        let first = base.add((j0 * nb + b0) * block_bytes);
        for b in 0..nblk {
            let blk = first.add(b * block_bytes);
            let quads = if q4 {
                let d = q4_dwords(blk, stride);
                let mut out = [_mm256_setzero_si256(); QK / 4];
                // The plain Q4_0 tile takes the nibbles as they are, the others `q − 8`.
                let centre = |n: __m256i| {
                    if UNSIGNED_Q4 {
                        n
                    } else {
                        _mm256_sub_epi8(n, eight)
                    }
                };
                for (g, &v) in d.iter().enumerate() {
                    out[g] = centre(_mm256_and_si256(v, low));
                    out[g + 4] = centre(_mm256_and_si256(_mm256_srli_epi16::<4>(v), low));
                }
                out
            } else {
                q8_quads(blk, stride)
            };
            let out = panel.qs.as_mut_ptr().add(b * (QK / 4) * NC * 4);
            for (q, &v) in quads.iter().enumerate() {
                // VNNI: `w + 128` as unsigned bytes (the tile's operand order).
                let v = if VNNI { _mm256_xor_si256(v, flip) } else { v };
                _mm256_store_si256(out.add(q * NC * 4) as *mut __m256i, v);
            }
            // The f16 scale leads each block.
            let h: [i16; NC] =
                std::array::from_fn(|c| (blk.add(c * stride) as *const i16).read_unaligned());
            let d16 = _mm_setr_epi16(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]);
            _mm256_storeu_ps(panel.dw.as_mut_ptr().add(b * NC), _mm256_cvtph_ps(d16));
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
    unsafe {
        let ones = _mm256_set1_epi16(1);
        let mut facc = [_mm256_setzero_ps(); R];
        // VNNI takes the weights unsigned (`w + 128`, flipped at packing) against the
        // activations as they are, and `128 · Σ x` comes back out per block in f32: no
        // per-tile flip of every row's activations into a buffer (the AVX-512 tile's
        // measured change).
        for b in 0..nblk {
            let mut iacc = [_mm256_setzero_si256(); R];
            let qb = panel.qs.as_ptr().add(b * (QK / 4) * NC * 4);
            for q in 0..QK / 4 {
                let w = _mm256_load_si256(qb.add(q * NC * 4) as *const __m256i);
                // Q4: the panel holds the nibbles `q` themselves (`pack_panel`).
                let a = if Q4 { w } else { _mm256_abs_epi8(w) };
                for (r, acc) in iacc.iter_mut().enumerate() {
                    let quad = (x.add(r * kx + b * QK + 4 * q) as *const i32).read_unaligned();
                    let xv = _mm256_set1_epi32(quad);
                    *acc = if VNNI {
                        _mm256_dpbusd_avx_epi32(*acc, w, xv)
                    } else if Q4 {
                        _mm256_add_epi16(*acc, _mm256_maddubs_epi16(a, xv))
                    } else {
                        _mm256_add_epi32(*acc, maddubs4(a, _mm256_sign_epi8(xv, w)))
                    };
                }
            }
            let dw = _mm256_load_ps(panel.dw.as_ptr().add(b * NC));
            for (r, (f, &i)) in facc.iter_mut().zip(&iacc).enumerate() {
                let dx = _mm256_set1_ps(*d.add(r * nd + b));
                let v = if VNNI {
                    // Both terms are integers below 2²⁴: the difference is exact.
                    let sx = _mm256_set1_ps(128.0 * *sums.add(r * nd + b));
                    _mm256_sub_ps(_mm256_cvtepi32_ps(i), sx)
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

/// The sum of 32 signed bytes: `vpsadbw` on the bytes flipped to unsigned, less 32 · 128.
///
/// # Safety
/// The CPU has AVX2.
#[inline(always)]
pub(super) unsafe fn sum32(v: __m256i) -> i32 {
    unsafe {
        let s = _mm256_sad_epu8(
            _mm256_xor_si256(v, _mm256_set1_epi8(-128)),
            _mm256_setzero_si256(),
        );
        let t = _mm_add_epi64(_mm256_castsi256_si128(s), _mm256_extracti128_si256::<1>(s));
        _mm_cvtsi128_si32(t) + _mm_extract_epi32::<2>(t) - 32 * 128
    }
}

/// [`gemm::quantize_blocks`] on AVX2: `x.len() / 32` blocks into `qs`, `d` and `sums`.
///
/// # Safety
/// The CPU has AVX2; `qs` holds `x.len()` bytes, `d` and `sums` `x.len() / 32` floats.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn quantize_blocks(x: &[f32], qs: &mut [i8], d: &mut [f32], sums: &mut [f32]) {
    for (b, (db, sb)) in d.iter_mut().zip(sums).enumerate().take(x.len() / QK) {
        // SAFETY: block b lies inside x and qs (the caller's lengths).
        unsafe {
            let (v, s) = block(x.as_ptr().add(b * QK));
            _mm256_storeu_si256(qs.as_mut_ptr().add(b * QK) as *mut __m256i, v);
            *db = s;
            *sb = sum32(v) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gemm::GemmTile;
    use gemm::test_panels::empty_panel;

    /// AVX-VNNI multiplies Q4_0 in AVX2's forms and Q8_0 with `vpdpbusd`, as measured on
    /// Zen 5 (`Int8Kernel::q4_uses_dot`); the AVX-512 VNNI kernel keeps `vpdpbusd` for
    /// both (it won there: Q4_0 prefill 257 against 290 ms for the BW forms).
    #[test]
    fn avx_vnni_takes_the_16_bit_form_for_q4_0_only() {
        assert!(!Int8Kernel::AvxVnni.q4_uses_dot());
        assert!(Int8Kernel::Avx512Vnni.q4_uses_dot());
        assert_eq!(
            Int8Kernel::AvxVnni.for_weights(crate::DType::Q4_0),
            Int8Kernel::Avx2
        );
        assert_eq!(
            Int8Kernel::AvxVnni.for_weights(crate::DType::Q8_0),
            Int8Kernel::AvxVnni
        );
    }

    /// The vector packing writes the generic packing's bytes and scales (for the VNNI
    /// form, flipped to `w + 128`), for both weight types, whole and ragged panels (columns past
    /// the matrix), full and short depths.
    #[test]
    fn vector_packing_equals_the_generic_packing() {
        let isa = Isa::detect();
        if !crate::cpu::require(
            "avx2",
            isa.kind() != IsaKind::Scalar && cfg!(target_arch = "x86_64"),
        ) {
            return;
        }
        let (n, k) = (21, 37 * QK);
        let (q8, q4) = gemm::test_panels::random_blocks(n, k, 11);
        let mats = [
            Matrix::new(WeightData::Q8_0(&q8), n, k).unwrap(),
            Matrix::new(WeightData::Q4_0(&q4), n, k).unwrap(),
        ];
        let kc = <Tile<false, false> as GemmTile>::KC;
        for w in &mats {
            for (j0, b0, nblk) in [(0, 0, kc), (8, 0, kc), (0, kc, 5), (8, 3, 1), (16, 0, kc)] {
                let mut want = empty_panel();
                gemm::pack(w, j0, 8, b0, nblk, &mut want);
                let bits = |p: &gemm::Panel| {
                    p.dw[..nblk * 8]
                        .iter()
                        .map(|v| v.to_bits())
                        .collect::<Vec<_>>()
                };
                let used = nblk * (QK / 4) * 8 * 4;
                let what = format!("{:?} j0 {j0} b0 {b0} nblk {nblk}", w.dtype());
                let mut got = empty_panel();
                // SAFETY: AVX2 checked above; the VNNI form's packing needs AVX2 only.
                unsafe { Tile::<false, false>::pack(w, j0, b0, nblk, &mut got) };
                assert_eq!(want.qs[..used], got.qs[..used], "{what}: bytes");
                assert_eq!(bits(&want), bits(&got), "{what}: scales");
                if w.dtype() == crate::DType::Q4_0 {
                    let mut got = empty_panel();
                    // SAFETY: as above.
                    unsafe { Tile::<false, true>::pack(w, j0, b0, nblk, &mut got) };
                    let nibbles: Vec<i8> = want.qs[..used].iter().map(|&v| v + 8).collect();
                    assert_eq!(nibbles[..], got.qs[..used], "{what}: unsigned nibbles");
                    assert_eq!(bits(&want), bits(&got), "{what}: Q4 scales");
                }
                let mut got = empty_panel();
                // SAFETY: as above.
                unsafe { Tile::<true, false>::pack(w, j0, b0, nblk, &mut got) };
                let flipped: Vec<i8> = want.qs[..used].iter().map(|&v| v ^ i8::MIN).collect();
                assert_eq!(flipped[..], got.qs[..used], "{what}: VNNI bytes, w + 128");
            }
        }
    }
}
