//! The `vdpbf16ps` tile, compiled for AVX-512 BF16.

use super::{STEP, TILE};
use std::arch::x86_64::*;

/// Bytes of activation rows one row chunk keeps in cache while every weight tile of a
/// thread's columns passes over it (half of a 1 MiB L2).
const CHUNK_BYTES: usize = 512 * 1024;

/// Columns `cols` of `y = xb · wᵀ (+ bias)`: `xb` `m × k` bfloat16 activations, `w`
/// `n × k` bfloat16 weights, `y` `m × n` f32.
///
/// # Safety
/// The CPU has AVX-512 F/BW and AVX-512 BF16; `xb` holds `m · k` and `w` `n · k` values;
/// `y` points to `m · n` f32 of which this call alone writes columns `cols`;
/// `cols.end <= n`; `bias`, when given, holds `n` values.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn columns(
    xb: &[u16],
    m: usize,
    k: usize,
    w: &[u16],
    n: usize,
    cols: std::ops::Range<usize>,
    bias: Option<&[f32]>,
    y: *mut f32,
) {
    let chunk = (CHUNK_BYTES / (2 * k.max(1)) / TILE * TILE).max(TILE);
    let mut i0 = 0;
    while i0 < m {
        let i1 = (i0 + chunk).min(m);
        let mut j = cols.start;
        while j < cols.end {
            let nj = (cols.end - j).min(TILE);
            // Rows past the share repeat its last one; their sums are not stored.
            let wp: [*const u16; TILE] =
                std::array::from_fn(|r| w[(j + r.min(nj - 1)) * k..].as_ptr());
            // The next weight tile of the share (this one again at its end), fetched
            // while the first row tile runs on this one: with few rows the product is a
            // stream of weights, four rows at a time, that the hardware prefetcher
            // alone left waiting (a 1-token BF16 pass took 53 ms against 33 ms on the
            // f32 streaming kernel, which prefetches).
            let jn = if j + TILE < cols.end { j + TILE } else { j };
            let next: [*const u16; TILE] =
                std::array::from_fn(|r| w[(jn + r).min(cols.end - 1) * k..].as_ptr());
            let mut b4 = [0.0f32; TILE];
            if let Some(b) = bias {
                b4[..nj].copy_from_slice(&b[j..j + nj]);
            }
            // SAFETY: TILE floats.
            let bv = unsafe { _mm_loadu_ps(b4.as_ptr()) };
            let mut i = i0;
            while i < i1 {
                let ni = (i1 - i).min(TILE);
                let xp: [*const u16; TILE] =
                    std::array::from_fn(|r| xb[(i + r.min(ni - 1)) * k..].as_ptr());
                // SAFETY: every pointer starts a whole row of k values.
                let sums = unsafe {
                    if i == i0 {
                        tile::<true>(xp, wp, next, k)
                    } else {
                        tile::<false>(xp, wp, next, k)
                    }
                };
                let mut buf = [0.0f32; TILE * TILE];
                // SAFETY: 16 floats.
                unsafe { _mm512_storeu_ps(buf.as_mut_ptr(), sums) };
                for (r, row) in buf.chunks_exact(TILE).take(ni).enumerate() {
                    // SAFETY: row i + r < m and columns j .. j + nj lie inside this
                    // call's share of y.
                    unsafe {
                        let out = y.add((i + r) * n + j);
                        // SAFETY: TILE floats in `row`.
                        let v = _mm_add_ps(_mm_loadu_ps(row.as_ptr()), bv);
                        if nj == TILE {
                            _mm_storeu_ps(out, v);
                        } else {
                            let mut t = [0.0f32; TILE];
                            _mm_storeu_ps(t.as_mut_ptr(), v);
                            std::ptr::copy_nonoverlapping(t.as_ptr(), out, nj);
                        }
                    }
                }
                i += TILE;
            }
            j += TILE;
        }
        i0 = i1;
    }
}

/// The 16 dot products of 4 activation rows with 4 weight rows over `k` values, lane
/// `4i + j` holding row `i` · weight row `j`; with `PREFETCH`, the rows `next` are
/// fetched alongside, a cache line per row and step.
///
/// # Safety
/// Every pointer starts `k` readable values; the CPU has AVX-512 BW and BF16.
#[inline(always)]
unsafe fn tile<const PREFETCH: bool>(
    x: [*const u16; TILE],
    w: [*const u16; TILE],
    next: [*const u16; TILE],
    k: usize,
) -> __m512 {
    unsafe {
        let mut acc = [_mm512_setzero_ps(); TILE * TILE];
        let mut c = 0;
        while c + STEP <= k {
            if PREFETCH {
                for p in next {
                    _mm_prefetch::<_MM_HINT_T0>(p.add(c) as *const i8);
                }
            }
            let mut wv = [_mm512_setzero_si512(); TILE];
            for j in 0..TILE {
                wv[j] = _mm512_loadu_si512(w[j].add(c) as *const __m512i);
            }
            let wv: [__m512bh; TILE] = std::mem::transmute(wv);
            for i in 0..TILE {
                let xv: __m512bh =
                    std::mem::transmute(_mm512_loadu_si512(x[i].add(c) as *const __m512i));
                for j in 0..TILE {
                    acc[i * TILE + j] = _mm512_dpbf16_ps(acc[i * TILE + j], xv, wv[j]);
                }
            }
            c += STEP;
        }
        if c < k {
            let mask: __mmask32 = (1u32 << (k - c)) - 1;
            let load = |p: *const u16| -> __m512bh {
                std::mem::transmute(_mm512_maskz_loadu_epi16(mask, p.add(c) as *const i16))
            };
            let wv: [__m512bh; TILE] = std::array::from_fn(|j| load(w[j]));
            for i in 0..TILE {
                let xv = load(x[i]);
                for j in 0..TILE {
                    acc[i * TILE + j] = _mm512_dpbf16_ps(acc[i * TILE + j], xv, wv[j]);
                }
            }
        }
        reduce16(acc)
    }
}

/// The lane sums of 16 vectors, as one vector (lane `v` = Σ of vector `v`): pairs of
/// lanes within 128-bit chunks, then pairs of pairs, then the four chunks.
#[inline(always)]
unsafe fn reduce16(v: [__m512; 16]) -> __m512 {
    unsafe {
        let a: [__m512; 8] = std::array::from_fn(|p| {
            let (x, y) = (v[2 * p], v[2 * p + 1]);
            _mm512_add_ps(_mm512_unpacklo_ps(x, y), _mm512_unpackhi_ps(x, y))
        });
        let b: [__m512; 4] = std::array::from_fn(|q| {
            let (x, y) = (_mm512_castps_pd(a[2 * q]), _mm512_castps_pd(a[2 * q + 1]));
            // Moved as 64-bit pairs, added as f32.
            _mm512_add_ps(
                _mm512_castpd_ps(_mm512_unpacklo_pd(x, y)),
                _mm512_castpd_ps(_mm512_unpackhi_pd(x, y)),
            )
        });
        let halves = |x: __m512, y: __m512| {
            _mm512_add_ps(
                _mm512_shuffle_f32x4::<0b10_00_10_00>(x, y),
                _mm512_shuffle_f32x4::<0b11_01_11_01>(x, y),
            )
        };
        let (t01, t23) = (halves(b[0], b[1]), halves(b[2], b[3]));
        halves(t01, t23)
    }
}
