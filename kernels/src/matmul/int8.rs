//! Decode-sized products of Q8_0 / Q4_0 weights with activations quantized to int8 per
//! 32-value block (the scheme of llama.cpp's `q8_0` dot products), on AVX-512 VNNI.
//!
//! The f32-activation kernels widen every weight byte to f32 on the FMA ports, which makes
//! quantized decode compute-bound on this class of CPU. Here each block's dot product is
//! integer (`vpdpbusd`: 64 byte products per instruction) and only its scale is f32. The
//! activations are rounded to 8 bits, so results differ from the f32 path by about the
//! activation quantization error: callers opt in and report token agreement.
//!
//! `vpdpbusd` multiplies unsigned by signed bytes. Q8_0 weights are made unsigned with
//! `w + 128` (a sign-bit flip) and Q4_0 nibbles are unsigned already (`q`, value `q − 8`);
//! the offsets come back out through per-lane corrections (`−128 · Σ x` or `−8 · Σ x` over
//! each lane's 4 values) computed once per activation row by [`quantize`], which is also
//! where the activation scales are laid out per lane. [`scalar::matmul`] is the plain twin.
//!
//! Activation layout ([`QuantizedActs`]), per row of `k` values, in pairs of blocks (an odd
//! block count is padded with a zero block): `qs` 64 bytes per pair, `corr` and `scale`
//! 16 lanes per pair (lane `l` covers `qs[4l..4l+4]`). For Q8_0 the pair is block `2p` then
//! `2p + 1`; for Q4_0 it is block `2p` values 0..16, block `2p + 1` values 0..16, block
//! `2p` values 16..32, block `2p + 1` values 16..32 — the order in which two Q4_0 blocks'
//! nibbles unpack.

use crate::cpu::Isa;
use crate::dtype::{BlockQ4_0, BlockQ8_0, QK, f16_to_f32};
use crate::error::{KernelError, check, check_len};
use crate::matmul::{Matrix, WeightData};
use crate::par::Par;

/// Values per block pair.
const PAIR: usize = 2 * QK;
/// Lanes (groups of 4 values) per block pair.
const LANES: usize = PAIR / 4;
/// How far ahead of the current block pair the weight stream is prefetched, bytes.
#[cfg(target_arch = "x86_64")]
const PREFETCH_BYTES: usize = 2048;

/// The largest number of activation rows one call takes (decode: 1, or 2 with a forced
/// special token run in the same pass).
pub const MAX_ROWS: usize = 4;

/// Which weight type the activations are laid out for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActLayout {
    /// Pairs of Q8_0 blocks.
    Q8_0,
    /// Pairs of Q4_0 blocks (nibble order).
    Q4_0,
}

impl ActLayout {
    /// The layout for a weight matrix, or `None` if its type has no int8 path.
    pub fn for_weights(w: &Matrix<'_>) -> Option<ActLayout> {
        match w.data() {
            WeightData::Q8_0(_) => Some(ActLayout::Q8_0),
            WeightData::Q4_0(_) => Some(ActLayout::Q4_0),
            _ => None,
        }
    }
    fn offset(self) -> i32 {
        match self {
            ActLayout::Q8_0 => 128,
            ActLayout::Q4_0 => 8,
        }
    }
}

/// Block pairs of a row of `k` values.
pub fn pairs(k: usize) -> usize {
    k.div_ceil(PAIR)
}

/// Buffers for `rows` quantized activation rows of `k` values: `(qs bytes, lanes)`, where
/// `corr` and `scale` each need `lanes` elements.
pub fn acts_len(rows: usize, k: usize) -> (usize, usize) {
    (rows * pairs(k) * PAIR, rows * pairs(k) * LANES)
}

/// Activations quantized by [`quantize`] (caller-owned buffers, see [`acts_len`]).
pub struct QuantizedActs<'a> {
    /// Quantized values, [`PAIR`] bytes per pair.
    pub qs: &'a mut [i8],
    /// Per-lane offset correction, `−offset · Σ` of the lane's 4 values.
    pub corr: &'a mut [i32],
    /// Per-lane activation scale (the block's).
    pub scale: &'a mut [f32],
}

/// Whether `isa` runs the vector path of [`quantize`] and [`matmul`] (AVX-512 with VNNI);
/// other tokens run the scalar twin.
pub fn fast_path(isa: Isa) -> bool {
    isa.kind() == crate::cpu::IsaKind::Avx512 && isa.has(crate::cpu::Cap::Vnni512)
}

/// Position in the pair layout of value `i` (0..64) of a pair.
fn pair_pos(layout: ActLayout, i: usize) -> usize {
    match layout {
        ActLayout::Q8_0 => i,
        // block b (i < 32) value v → [b lo | b1 lo | b hi | b1 hi]
        ActLayout::Q4_0 => {
            let (b, v) = (i / QK, i % QK);
            (v / 16) * QK + b * 16 + v % 16
        }
    }
}

/// Quantizes `m` rows of `x` (`m × k`, row-major) for weights of `layout`: per 32-value
/// block, scale `d = max|x| / 127` and values `round(x / d)` (ties to even), laid out as
/// the module doc says. The SIMD path's output is bit-equal to [`scalar::quantize`]'s.
pub fn quantize(
    isa: Isa,
    layout: ActLayout,
    x: &[f32],
    m: usize,
    k: usize,
    out: &mut QuantizedActs<'_>,
) -> Result<(), KernelError> {
    check_quantize(x, m, k, out)?;
    #[cfg(target_arch = "x86_64")]
    if fast_path(isa) {
        // SAFETY: `isa` proves AVX-512 with VNNI; shapes were checked.
        unsafe { avx512::quantize(layout, x, m, k, out) };
        return Ok(());
    }
    let _ = isa;
    scalar::quantize_rows(layout, x, m, k, out);
    Ok(())
}

fn check_quantize(
    x: &[f32],
    m: usize,
    k: usize,
    out: &QuantizedActs<'_>,
) -> Result<(), KernelError> {
    check(
        "int8::quantize",
        k.is_multiple_of(QK) && k > 0,
        "k must be a positive multiple of 32",
    )?;
    check("int8::quantize", m <= MAX_ROWS && m > 0, "1 to 4 rows")?;
    check_len("int8::quantize", "x", x.len(), m * k)?;
    let (nq, nl) = acts_len(m, k);
    check_len("int8::quantize", "qs", out.qs.len(), nq)?;
    check_len("int8::quantize", "corr", out.corr.len(), nl)?;
    check_len("int8::quantize", "scale", out.scale.len(), nl)?;
    Ok(())
}

fn check_acts(
    w: &Matrix<'_>,
    acts: &QuantizedActs<'_>,
    m: usize,
    bias: Option<&[f32]>,
    y: &[f32],
) -> Result<(), KernelError> {
    check(
        "int8::matmul",
        ActLayout::for_weights(w).is_some(),
        "weights must be Q8_0 or Q4_0",
    )?;
    check("int8::matmul", m <= MAX_ROWS && m > 0, "1 to 4 rows")?;
    let (nq, nl) = acts_len(m, w.cols());
    check_len("int8::matmul", "qs", acts.qs.len(), nq)?;
    check_len("int8::matmul", "corr", acts.corr.len(), nl)?;
    check_len("int8::matmul", "scale", acts.scale.len(), nl)?;
    check_len("int8::matmul", "y", y.len(), m * w.rows())?;
    if let Some(b) = bias {
        check_len("int8::matmul", "bias", b.len(), w.rows())?;
    }
    Ok(())
}

/// Output columns `js` of the product into `y` (`m × n` with row stride `n`).
///
/// # Safety
/// `y` points to `m × n` writable floats of which no other thread touches columns `js`;
/// the shapes were checked by [`check_acts`].
#[allow(clippy::too_many_arguments)]
unsafe fn rows(
    isa: Isa,
    w: &Matrix<'_>,
    js: std::ops::Range<usize>,
    acts: &QuantizedActs<'_>,
    m: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    n: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if fast_path(isa) {
        // SAFETY: `isa` proves AVX-512 with VNNI; the rest is the caller's promise.
        unsafe { avx512::rows(w, js, acts, m, bias, y, n) };
        return;
    }
    let _ = isa;
    // SAFETY: the caller's promise.
    unsafe { scalar::rows(w, js, acts, m, bias, y, n) };
}

/// `y[r, j] = Σ_k x[r, k] · w[j, k] (+ bias[j])` for the `m` rows [`quantize`] prepared
/// (`k = w.cols()`), output rows split between the threads of `par`.
pub fn matmul(
    mut par: Par<'_>,
    isa: Isa,
    w: &Matrix<'_>,
    acts: &QuantizedActs<'_>,
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check_acts(w, acts, m, bias, y)?;
    let t = par.threads();
    let n = w.rows();
    if t == 1 {
        // SAFETY: y is m × n (checked) and this thread writes all of it.
        unsafe { rows(isa, w, 0..n, acts, m, bias, y.as_mut_ptr(), n) };
        return Ok(());
    }
    let out = crate::pool::SendPtr(y.as_mut_ptr());
    let job = |i: usize| {
        let r = crate::pool::split_range(n, t, 4, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: each thread writes only columns `r` of each output row; the ranges of
        // different threads are disjoint and inside y (m × n, checked above).
        unsafe { rows(isa, w, r, acts, m, bias, out.get(), n) };
    };
    par.run("int8::matmul", &job)
}

/// The plain twin: integer dot product per block, f32 scale per block.
pub mod scalar {
    use super::*;

    /// Q8_0 or Q4_0 weight value `i` of row `j`, as an integer.
    fn weight(w: &Matrix<'_>, j: usize, i: usize) -> (i32, f32) {
        let nb = w.cols() / QK;
        match w.data() {
            WeightData::Q8_0(d) => {
                let b: &BlockQ8_0 = &d[j * nb + i / QK];
                (b.qs[i % QK] as i32, f16_to_f32(b.d))
            }
            WeightData::Q4_0(d) => {
                let b: &BlockQ4_0 = &d[j * nb + i / QK];
                let v = i % QK;
                let q = if v < 16 {
                    b.qs[v] & 15
                } else {
                    b.qs[v - 16] >> 4
                };
                (q as i32 - 8, f16_to_f32(b.d))
            }
            _ => (0, 0.0),
        }
    }

    /// Output columns `js` (see the module doc for the activation layout).
    ///
    /// # Safety
    /// As [`super::rows`].
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn rows(
        w: &Matrix<'_>,
        js: std::ops::Range<usize>,
        acts: &QuantizedActs<'_>,
        m: usize,
        bias: Option<&[f32]>,
        y: *mut f32,
        n: usize,
    ) {
        let Some(layout) = ActLayout::for_weights(w) else {
            return;
        };
        let k = w.cols();
        let np = pairs(k);
        for r in 0..m {
            let qs = &acts.qs[r * np * PAIR..];
            let sc = &acts.scale[r * np * LANES..];
            for j in js.clone() {
                let mut acc = 0.0f32;
                for b in 0..k / QK {
                    let (p, half) = (b / 2, b % 2);
                    let mut isum = 0i32;
                    let mut dw = 0.0;
                    for v in 0..QK {
                        let pos = p * PAIR + pair_pos(layout, half * QK + v);
                        let (q, d) = weight(w, j, b * QK + v);
                        isum += q * qs[pos] as i32;
                        dw = d;
                    }
                    let dx = sc[(p * PAIR + pair_pos(layout, half * QK)) / 4];
                    acc += dw * dx * isum as f32;
                }
                // SAFETY: the caller's promise (r < m, j < n).
                unsafe { *y.add(r * n + j) = acc + bias.map_or(0.0, |b| b[j]) };
            }
        }
    }

    /// The plain twin of [`super::quantize`].
    pub fn quantize(
        layout: ActLayout,
        x: &[f32],
        m: usize,
        k: usize,
        out: &mut QuantizedActs<'_>,
    ) -> Result<(), KernelError> {
        check_quantize(x, m, k, out)?;
        quantize_rows(layout, x, m, k, out);
        Ok(())
    }

    pub(super) fn quantize_rows(
        layout: ActLayout,
        x: &[f32],
        m: usize,
        k: usize,
        out: &mut QuantizedActs<'_>,
    ) {
        let np = pairs(k);
        let off = layout.offset();
        for r in 0..m {
            let xr = &x[r * k..(r + 1) * k];
            let qs = &mut out.qs[r * np * PAIR..(r + 1) * np * PAIR];
            let corr = &mut out.corr[r * np * LANES..(r + 1) * np * LANES];
            let scale = &mut out.scale[r * np * LANES..(r + 1) * np * LANES];
            qs.fill(0);
            scale.fill(0.0);
            for (b, blk) in xr.chunks_exact(QK).enumerate() {
                let amax = blk.iter().fold(0.0f32, |a, v| a.max(v.abs()));
                let d = amax / 127.0;
                let id = if d > 0.0 { 1.0 / d } else { 0.0 };
                let (p, half) = (b / 2, b % 2);
                for (v, &xv) in blk.iter().enumerate() {
                    let q = (xv * id).round_ties_even().clamp(-127.0, 127.0) as i8;
                    let pos = p * PAIR + pair_pos(layout, half * QK + v);
                    qs[pos] = q;
                    scale[pos / 4] = d;
                }
            }
            for (c, q4) in corr.iter_mut().zip(qs.chunks_exact(4)) {
                *c = -off * q4.iter().map(|&q| q as i32).sum::<i32>();
            }
        }
    }

    /// The whole product on this thread.
    pub fn matmul(
        w: &Matrix<'_>,
        acts: &QuantizedActs<'_>,
        m: usize,
        bias: Option<&[f32]>,
        y: &mut [f32],
    ) -> Result<(), KernelError> {
        check_acts(w, acts, m, bias, y)?;
        // SAFETY: y is m × n (checked) and this thread writes all of it.
        unsafe { rows(w, 0..w.rows(), acts, m, bias, y.as_mut_ptr(), w.rows()) };
        Ok(())
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    /// A weight block type with an int8 path.
    trait PairLoad: Sized {
        /// Weight bytes of pair `p` of a row (`nb` blocks) as 64 unsigned values in the
        /// activation layout, and the 16 lanes' weight scales.
        ///
        /// # Safety
        /// `row` points to `nb` blocks and `2p < nb`.
        unsafe fn pair(row: *const Self, p: usize, nb: usize) -> (__m512i, __m512);
    }

    impl PairLoad for BlockQ8_0 {
        #[inline(always)]
        unsafe fn pair(row: *const BlockQ8_0, p: usize, nb: usize) -> (__m512i, __m512) {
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
                let u = _mm512_xor_si512(v, _mm512_set1_epi8(-128));
                let d = _mm512_cvtph_ps(_mm256_set_m128i(d1, d0));
                (u, d)
            }
        }
    }

    impl PairLoad for BlockQ4_0 {
        #[inline(always)]
        unsafe fn pair(row: *const BlockQ4_0, p: usize, nb: usize) -> (__m512i, __m512) {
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

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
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
                    let sum4 = _mm512_dpbusd_epi32(_mm512_setzero_si512(), ones, v);
                    _mm512_storeu_si512(
                        out.corr.as_mut_ptr().add(o) as *mut __m512i,
                        _mm512_mullo_epi32(sum4, off),
                    );
                }
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn rows(
        w: &Matrix<'_>,
        js: std::ops::Range<usize>,
        acts: &QuantizedActs<'_>,
        m: usize,
        bias: Option<&[f32]>,
        y: *mut f32,
        n: usize,
    ) {
        // One dispatch per call on the block type and the row count, none in the loops.
        match w.data() {
            WeightData::Q8_0(d) => unsafe { rows_t(d, w.cols(), js, acts, m, bias, y, n) },
            WeightData::Q4_0(d) => unsafe { rows_t(d, w.cols(), js, acts, m, bias, y, n) },
            _ => {}
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn rows_t<B: PairLoad>(
        w: &[B],
        k: usize,
        js: std::ops::Range<usize>,
        acts: &QuantizedActs<'_>,
        m: usize,
        bias: Option<&[f32]>,
        y: *mut f32,
        n: usize,
    ) {
        match m {
            1 => unsafe { rows_m::<1, B>(w, k, js, acts, bias, y, n) },
            2 => unsafe { rows_m::<2, B>(w, k, js, acts, bias, y, n) },
            3 => unsafe { rows_m::<3, B>(w, k, js, acts, bias, y, n) },
            _ => unsafe { rows_m::<4, B>(w, k, js, acts, bias, y, n) },
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn rows_m<const M: usize, B: PairLoad>(
        w: &[B],
        k: usize,
        js: std::ops::Range<usize>,
        acts: &QuantizedActs<'_>,
        bias: Option<&[f32]>,
        y: *mut f32,
        n: usize,
    ) {
        let (nb, np) = (k / QK, pairs(k));
        let qs = acts.qs.as_ptr();
        let corr = acts.corr.as_ptr();
        let scale = acts.scale.as_ptr();
        for j in js {
            let row = w.as_ptr().wrapping_add(j * nb);
            let mut acc = [_mm512_setzero_ps(); M];
            for p in 0..np {
                // The weights stream from DRAM once: ask for lines well ahead of use (the
                // hardware prefetcher alone left this loop waiting on loads).
                let ahead = row.wrapping_add(2 * p) as *const i8;
                _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(PREFETCH_BYTES));
                // SAFETY: row j has nb blocks (checked shapes) and 2p < nb.
                let (u, dw) = unsafe { B::pair(row, p, nb) };
                for (r, a) in acc.iter_mut().enumerate() {
                    let o = (r * np + p) * LANES;
                    // SAFETY: the activation buffers hold m rows of np pairs (checked).
                    unsafe {
                        let xv = _mm512_loadu_si512(qs.add(o * 4) as *const __m512i);
                        let c = _mm512_loadu_si512(corr.add(o) as *const __m512i);
                        let dot = _mm512_dpbusd_epi32(c, u, xv);
                        let s = _mm512_mul_ps(dw, _mm512_loadu_ps(scale.add(o)));
                        *a = _mm512_fmadd_ps(_mm512_cvtepi32_ps(dot), s, *a);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                // SAFETY: the caller's promise (r < m, j < n).
                unsafe {
                    *y.add(r * n + j) = _mm512_reduce_add_ps(*a) + bias.map_or(0.0, |b| b[j])
                };
            }
        }
    }
}
