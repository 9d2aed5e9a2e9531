//! Generic SIMD bodies of the matrix products, one per weight element type through
//! [`RowKind`].

use super::{Aligned, Matrix, STREAM_MAX_ROWS, WeightData};
use crate::dtype::{BlockQ4_0, BlockQ8_0, QK, bf16_to_f32, f16_to_f32};
use crate::simd::Simd;

/// How to turn one stored weight row into f32 vectors.
trait RowKind: Copy {
    type Elem: Copy;
    /// Stored units per row of `cols` values.
    fn units(cols: usize) -> usize;
    /// `LANES` values of the row starting at column `k` (`k + LANES <= cols`, `k` a
    /// multiple of `LANES`).
    ///
    /// # Safety
    /// `row` must point to a whole row.
    unsafe fn load<S: Simd>(s: S, row: *const Self::Elem, k: usize) -> S::V;
    /// Columns `k .. cols` (fewer than `LANES`), zero-filled. Only float rows have tails.
    fn load_tail<S: Simd>(s: S, row: &[Self::Elem], k: usize) -> S::V;
    /// Whether rows are 32-value blocks with one scale each.
    const BLOCKED: bool = false;
    /// Unscaled values of block `b` at offset `j` (`j + LANES <= 32`); blocked kinds only.
    ///
    /// # Safety
    /// `row` must point to a whole row with more than `b` blocks.
    #[inline(always)]
    unsafe fn load_unscaled<S: Simd>(s: S, row: *const Self::Elem, b: usize, j: usize) -> S::V {
        unsafe { Self::load(s, row, b * QK + j) }
    }
    /// binary16 bits of the scale of block `b`; blocked kinds only.
    ///
    /// # Safety
    /// `row` must point to a whole row with more than `b` blocks.
    #[inline(always)]
    unsafe fn scale_bits(_row: *const Self::Elem, _b: usize) -> u16 {
        0x3c00 // 1.0
    }
}

#[derive(Clone, Copy)]
struct F32Row;
#[derive(Clone, Copy)]
struct Bf16Row;
#[derive(Clone, Copy)]
struct F16Row;
#[derive(Clone, Copy)]
struct Q8Row;
#[derive(Clone, Copy)]
struct Q4Row;

fn tail_with<S: Simd, E: Copy>(s: S, row: &[E], k: usize, f: impl Fn(E) -> f32) -> S::V {
    let mut buf = [0.0f32; 16];
    let rest = &row[k..];
    for (b, &e) in buf.iter_mut().zip(rest) {
        *b = f(e);
    }
    s.load_partial(&buf[..rest.len().min(16)])
}

impl RowKind for F32Row {
    type Elem = f32;
    fn units(cols: usize) -> usize {
        cols
    }
    #[inline(always)]
    unsafe fn load<S: Simd>(s: S, row: *const f32, k: usize) -> S::V {
        unsafe { s.load(row.add(k)) }
    }
    #[inline(always)]
    fn load_tail<S: Simd>(s: S, row: &[f32], k: usize) -> S::V {
        s.load_partial(&row[k..])
    }
}

impl RowKind for Bf16Row {
    type Elem = u16;
    fn units(cols: usize) -> usize {
        cols
    }
    #[inline(always)]
    unsafe fn load<S: Simd>(s: S, row: *const u16, k: usize) -> S::V {
        unsafe { s.load_bf16(row.add(k)) }
    }
    #[inline(always)]
    fn load_tail<S: Simd>(s: S, row: &[u16], k: usize) -> S::V {
        tail_with(s, row, k, bf16_to_f32)
    }
}

impl RowKind for F16Row {
    type Elem = u16;
    fn units(cols: usize) -> usize {
        cols
    }
    #[inline(always)]
    unsafe fn load<S: Simd>(s: S, row: *const u16, k: usize) -> S::V {
        unsafe { s.load_f16(row.add(k)) }
    }
    #[inline(always)]
    fn load_tail<S: Simd>(s: S, row: &[u16], k: usize) -> S::V {
        tail_with(s, row, k, f16_to_f32)
    }
}

impl RowKind for Q8Row {
    type Elem = BlockQ8_0;
    fn units(cols: usize) -> usize {
        cols / QK
    }
    #[inline(always)]
    unsafe fn load<S: Simd>(s: S, row: *const BlockQ8_0, k: usize) -> S::V {
        unsafe {
            let blk = row.add(k / QK);
            let d = s.f16_scalar((*blk).d);
            let q = s.load_i8((&raw const (*blk).qs as *const i8).add(k % QK));
            s.mul(q, s.splat(d))
        }
    }
    fn load_tail<S: Simd>(s: S, _row: &[BlockQ8_0], _k: usize) -> S::V {
        s.zero() // quantized rows are whole blocks; LANES divides 32
    }
    const BLOCKED: bool = true;
    #[inline(always)]
    unsafe fn load_unscaled<S: Simd>(s: S, row: *const BlockQ8_0, b: usize, j: usize) -> S::V {
        unsafe { s.load_i8((&raw const (*row.add(b)).qs as *const i8).add(j)) }
    }
    #[inline(always)]
    unsafe fn scale_bits(row: *const BlockQ8_0, b: usize) -> u16 {
        unsafe { (*row.add(b)).d }
    }
}

impl RowKind for Q4Row {
    type Elem = BlockQ4_0;
    fn units(cols: usize) -> usize {
        cols / QK
    }
    #[inline(always)]
    unsafe fn load<S: Simd>(s: S, row: *const BlockQ4_0, k: usize) -> S::V {
        unsafe {
            let blk = row.add(k / QK);
            let d = s.f16_scalar((*blk).d);
            let j = k % QK;
            let qs = &raw const (*blk).qs as *const u8;
            let q = if j < QK / 2 {
                s.load_u4_lo(qs.add(j))
            } else {
                s.load_u4_hi(qs.add(j - QK / 2))
            };
            s.mul(q, s.splat(d))
        }
    }
    fn load_tail<S: Simd>(s: S, _row: &[BlockQ4_0], _k: usize) -> S::V {
        s.zero()
    }
    const BLOCKED: bool = true;
    #[inline(always)]
    unsafe fn load_unscaled<S: Simd>(s: S, row: *const BlockQ4_0, b: usize, j: usize) -> S::V {
        unsafe {
            let qs = &raw const (*row.add(b)).qs as *const u8;
            if j < QK / 2 {
                s.load_u4_lo(qs.add(j))
            } else {
                s.load_u4_hi(qs.add(j - QK / 2))
            }
        }
    }
    #[inline(always)]
    unsafe fn scale_bits(row: *const BlockQ4_0, b: usize) -> u16 {
        unsafe { (*row.add(b)).d }
    }
}

/// Entry point: picks the element type and the kernel shape.
#[inline(always)]
/// `y = x · wᵀ (+ bias)`: the streaming kernel for up to [`STREAM_MAX_ROWS`] rows unless
/// `packed` (a thread's share of a larger product must take the kernel the whole product
/// would, so that the result does not depend on the thread count), the packed one above.
pub(crate) fn matmul<S: Simd>(
    s: S,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    packed: bool,
) {
    let (n, k) = (w.rows(), w.cols());
    match w.data() {
        WeightData::F32(d) => run::<S, F32Row>(s, d, n, k, x, m, bias, y, packed),
        WeightData::Bf16(d) => run::<S, Bf16Row>(s, d, n, k, x, m, bias, y, packed),
        WeightData::F16(d) => run::<S, F16Row>(s, d, n, k, x, m, bias, y, packed),
        WeightData::Q8_0(d) => run::<S, Q8Row>(s, d, n, k, x, m, bias, y, packed),
        WeightData::Q4_0(d) => run::<S, Q4Row>(s, d, n, k, x, m, bias, y, packed),
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn run<S: Simd, R: RowKind>(
    s: S,
    w: &[R::Elem],
    n: usize,
    k: usize,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    packed_kernel: bool,
) {
    if m <= STREAM_MAX_ROWS && !packed_kernel {
        match m {
            1 => stream::<S, R, 1>(s, w, n, k, x, bias, y),
            2 => stream::<S, R, 2>(s, w, n, k, x, bias, y),
            3 => stream::<S, R, 3>(s, w, n, k, x, bias, y),
            _ => stream::<S, R, 4>(s, w, n, k, x, bias, y),
        }
    } else {
        packed::<S, R>(s, w, n, k, x, m, bias, y);
    }
}

/// Blocks whose scales are widened together (a multiple of every LANES).
const SCALE_CHUNK: usize = 64;

/// Weight-streaming kernel for `M <= 4` input rows: each weight row is read once and
/// meets all `M` inputs; 4 weight rows at a time give `4·M` independent accumulators.
#[inline(always)]
fn stream<S: Simd, R: RowKind, const M: usize>(
    s: S,
    w: &[R::Elem],
    n: usize,
    k: usize,
    x: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
) {
    let units = R::units(k);
    let mut j = 0;
    while j + 4 <= n {
        stream_tile::<S, R, M, 4>(s, &w[j * units..(j + 4) * units], j, n, k, x, bias, y);
        j += 4;
    }
    while j < n {
        stream_tile::<S, R, M, 1>(s, &w[j * units..(j + 1) * units], j, n, k, x, bias, y);
        j += 1;
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn stream_tile<S: Simd, R: RowKind, const M: usize, const NR: usize>(
    s: S,
    w: &[R::Elem],
    j0: usize,
    n: usize,
    k: usize,
    x: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
) {
    let l = S::LANES;
    let units = R::units(k);
    let mut acc = [[s.zero(); NR]; M];
    if R::BLOCKED {
        // Per block: unscaled products summed first, then one scale FMA per row. Scales
        // are widened to f32 a chunk at a time so the FMA can take them from memory (a
        // broadcast there costs no shuffle-port slot; the int8 widening already needs it).
        let per = QK / l;
        let blocks = k / QK;
        // Rows of the tile two tiles ahead, fetched while this one computes.
        let ahead = (2 * NR * units).min(w.len().saturating_sub(NR * units));
        let mut half = [[0u16; SCALE_CHUNK]; NR];
        let mut scales = [[0.0f32; SCALE_CHUNK]; NR];
        let mut b0 = 0;
        while b0 < blocks {
            let nb = (blocks - b0).min(SCALE_CHUNK);
            for r in 0..NR {
                for (bb, h) in half[r].iter_mut().enumerate().take(nb) {
                    // SAFETY: row r has `blocks` blocks and b0 + bb < blocks.
                    *h = unsafe { R::scale_bits(w.as_ptr().add(r * units), b0 + bb) };
                }
                let mut c = 0;
                while c < nb {
                    // SAFETY: both arrays hold SCALE_CHUNK (a multiple of LANES) values.
                    unsafe {
                        s.store(
                            scales[r].as_mut_ptr().add(c),
                            s.load_f16(half[r].as_ptr().add(c)),
                        )
                    };
                    c += l;
                }
            }
            for (bb, b) in (b0..b0 + nb).enumerate() {
                for r in 0..NR {
                    s.prefetch(w.as_ptr().wrapping_add(ahead + r * units + b));
                    let d = s.splat(scales[r][bb]);
                    let mut qv = [s.zero(); 16];
                    for (j, q) in qv.iter_mut().enumerate().take(per) {
                        // SAFETY: row r of the tile has `blocks` blocks, b < blocks, and
                        // j * LANES + LANES <= 32.
                        *q = unsafe { R::load_unscaled(s, w.as_ptr().add(r * units), b, j * l) };
                    }
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        let mut t = s.zero();
                        for (j, &q) in qv.iter().enumerate().take(per) {
                            // SAFETY: x row i has k values and b * 32 + (j + 1) * LANES <= k.
                            let xv = unsafe { s.load(x.as_ptr().add(i * k + b * QK + j * l)) };
                            t = s.fma(q, xv, t);
                        }
                        acc_i[r] = s.fma(t, d, acc_i[r]);
                    }
                }
            }
            b0 += nb;
        }
        for (i, acc_i) in acc.iter().enumerate() {
            for (r, &a) in acc_i.iter().enumerate() {
                let b = bias.map_or(0.0, |b| b[j0 + r]);
                y[i * n + j0 + r] = s.reduce_add(a) + b;
            }
        }
        return;
    }
    let mut c = 0;
    while c + l <= k {
        let mut wv = [s.zero(); NR];
        for (r, v) in wv.iter_mut().enumerate() {
            // SAFETY: row r of the tile is whole and c + LANES <= k.
            *v = unsafe { R::load(s, w.as_ptr().add(r * units), c) };
        }
        for (i, acc_i) in acc.iter_mut().enumerate() {
            // SAFETY: x has M rows of k values and c + LANES <= k.
            let xv = unsafe { s.load(x.as_ptr().add(i * k + c)) };
            for (a, &wr) in acc_i.iter_mut().zip(&wv) {
                *a = s.fma(xv, wr, *a);
            }
        }
        c += l;
    }
    if c < k {
        for r in 0..NR {
            let wv = R::load_tail(s, &w[r * units..(r + 1) * units], c);
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let xv = s.load_partial(&x[i * k + c..(i + 1) * k]);
                acc_i[r] = s.fma(xv, wv, acc_i[r]);
            }
        }
    }
    for (i, acc_i) in acc.iter().enumerate() {
        for (r, &a) in acc_i.iter().enumerate() {
            let b = bias.map_or(0.0, |b| b[j0 + r]);
            y[i * n + j0 + r] = s.reduce_add(a) + b;
        }
    }
}

/// Depth of one packed weight panel.
const KC: usize = 256;
/// Input rows per register tile of the packed kernel.
const MR: usize = 6;
/// Widest panel (two vectors of the widest ISA).
const MAX_NR: usize = 32;

/// Packed kernel for many input rows: a panel of `2·LANES` weight rows × `KC` columns is
/// expanded to f32 once, laid out column-major, and reused by every `MR`-row tile of `x`
/// (broadcast-FMA, no horizontal reductions).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn packed<S: Simd, R: RowKind>(
    s: S,
    w: &[R::Elem],
    n: usize,
    k: usize,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) {
    let l = S::LANES;
    let nr = 2 * l;
    let units = R::units(k);
    // Cache-line aligned, so that no vector load of the panel splits two lines.
    let mut panel_store = Aligned([0.0f32; KC * MAX_NR]);
    let panel = &mut panel_store.0;
    let mut row_store = Aligned([0.0f32; KC]);
    let row_buf = &mut row_store.0;
    let mut j0 = 0;
    while j0 < n {
        let nv = (n - j0).min(nr);
        let mut k0 = 0;
        while k0 < k {
            let kc = (k - k0).min(KC);
            // Expand and transpose the panel: panel[kk * nr + jj] = w[j0 + jj, k0 + kk].
            // A whole panel on a set with a register transpose goes 8 × 8 at a time (the
            // float-at-a-time scatter was 6 % of a BF16 product on a Zen 3 core); the
            // rest (a depth tail, a ragged panel, other sets) as before.
            let mut vec_done = 0;
            if S::HAS_TRANSPOSE8 && nv == nr {
                vec_done = kc / 8 * 8;
                for g in (0..nr).step_by(8) {
                    let rows: [*const R::Elem; 8] =
                        std::array::from_fn(|r| w[(j0 + g + r) * units..].as_ptr());
                    let mut kk = 0;
                    while kk < vec_done {
                        // SAFETY: k0 + kk + 8 <= k (LANES = 8 here, nr = 16); the panel
                        // holds kc rows of nr values, g + 8 <= nr.
                        unsafe {
                            let v = std::array::from_fn(|r| R::load(s, rows[r], k0 + kk));
                            if let Some(t) = s.transpose8(v) {
                                for (c, &tc) in t.iter().enumerate() {
                                    s.store(panel.as_mut_ptr().add((kk + c) * nr + g), tc);
                                }
                            }
                        }
                        kk += 8;
                    }
                }
            }
            for jj in 0..nr {
                if jj >= nv {
                    for kk in 0..kc {
                        panel[kk * nr + jj] = 0.0;
                    }
                    continue;
                }
                let row = &w[(j0 + jj) * units..(j0 + jj + 1) * units];
                let mut kk = vec_done;
                while kk + l <= kc {
                    // SAFETY: k0 + kk + LANES <= k; row_buf has KC >= kk + LANES slots.
                    unsafe {
                        let v = R::load(s, row.as_ptr(), k0 + kk);
                        s.store(row_buf.as_mut_ptr().add(kk), v);
                    }
                    kk += l;
                }
                if kk < kc {
                    let v = R::load_tail(s, row, k0 + kk);
                    s.store_partial(&mut row_buf[kk..kc], v);
                }
                for kk in vec_done..kc {
                    panel[kk * nr + jj] = row_buf[kk];
                }
            }
            prefetch_next_panel::<S, R>(s, w, n, k, units, j0, k0, kc, nr);
            let first = k0 == 0;
            let mut i0 = 0;
            while i0 < m {
                let mr = (m - i0).min(MR);
                let t = TileArgs {
                    x,
                    k,
                    n,
                    i0,
                    j0,
                    k0,
                    kc,
                    nv,
                    first,
                    bias,
                };
                match mr {
                    6 => packed_tile::<S, 6>(s, panel, &t, y),
                    5 => packed_tile::<S, 5>(s, panel, &t, y),
                    4 => packed_tile::<S, 4>(s, panel, &t, y),
                    3 => packed_tile::<S, 3>(s, panel, &t, y),
                    2 => packed_tile::<S, 2>(s, panel, &t, y),
                    _ => packed_tile::<S, 1>(s, panel, &t, y),
                }
                i0 += mr;
            }
            k0 += kc;
        }
        j0 += nv;
    }
}

/// Asks for the next panel's weights (the same rows deeper, or the next rows from the
/// start) while the row tiles run on this one: `nr` rows of the matrix read a few hundred
/// bytes each, a pattern the hardware prefetcher does not follow, so the packing of each
/// panel waited on DRAM (on a Zen 3 core, BF16 vision weights: the widening's first use
/// of each load was 4 % of the product, the packing 12 %).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn prefetch_next_panel<S: Simd, R: RowKind>(
    s: S,
    w: &[R::Elem],
    n: usize,
    k: usize,
    units: usize,
    j0: usize,
    k0: usize,
    kc: usize,
    nr: usize,
) {
    let (nj0, nk0) = if k0 + kc < k {
        (j0, k0 + kc)
    } else {
        (j0 + nr, 0)
    };
    let nkc = k.saturating_sub(nk0).min(KC);
    let row_bytes = units * std::mem::size_of::<R::Elem>();
    // The value range's bytes within a row (blocks hold their values in order).
    let (b0, b1) = (nk0 * row_bytes / k, ((nk0 + nkc) * row_bytes).div_ceil(k));
    let base = w.as_ptr() as *const u8;
    for j in nj0..(nj0 + nr).min(n) {
        let row = base.wrapping_add(j * row_bytes);
        for off in (b0..b1).step_by(64) {
            s.prefetch(row.wrapping_add(off));
        }
    }
}

struct TileArgs<'a> {
    x: &'a [f32],
    k: usize,
    n: usize,
    i0: usize,
    j0: usize,
    k0: usize,
    kc: usize,
    nv: usize,
    first: bool,
    bias: Option<&'a [f32]>,
}

#[inline(always)]
fn packed_tile<S: Simd, const R: usize>(s: S, panel: &[f32], t: &TileArgs<'_>, y: &mut [f32]) {
    let l = S::LANES;
    let nr = 2 * l;
    let mut acc = [[s.zero(); 2]; R];
    // Row pointers of the R inputs at this panel's first column; the caller guarantees
    // rows i0 .. i0 + R exist and columns k0 .. k0 + kc lie inside them.
    let xp: [*const f32; R] = std::array::from_fn(|i| t.x[(t.i0 + i) * t.k + t.k0..].as_ptr());
    let mut p = panel.as_ptr();
    for kk in 0..t.kc {
        // SAFETY: the panel holds kc rows of nr values; xp[i] + kk stays inside row i.
        unsafe {
            let (w0, w1) = (s.load(p), s.load(p.add(l)));
            for (i, a) in acc.iter_mut().enumerate() {
                let xv = s.splat(*xp[i].add(kk));
                a[0] = s.fma(xv, w0, a[0]);
                a[1] = s.fma(xv, w1, a[1]);
            }
            p = p.add(nr);
        }
    }
    if t.nv == nr {
        // A whole panel: the two vectors straight to the output row (a loop over an
        // unknown length did this a float at a time).
        for (i, a) in acc.iter().enumerate() {
            let o = &mut y[(t.i0 + i) * t.n + t.j0..(t.i0 + i) * t.n + t.j0 + nr];
            for (h, &v) in a.iter().enumerate() {
                let p = o[h * l..].as_mut_ptr();
                // SAFETY: o holds nr = 2 · LANES floats; h < 2.
                unsafe {
                    let v = if t.first {
                        match t.bias {
                            Some(b) => {
                                s.add(v, s.load(b[t.j0 + h * l..t.j0 + (h + 1) * l].as_ptr()))
                            }
                            None => v,
                        }
                    } else {
                        s.add(s.load(p), v)
                    };
                    s.store(p, v);
                }
            }
        }
        return;
    }
    let mut buf = [0.0f32; MAX_NR];
    for (i, a) in acc.iter().enumerate() {
        let out = &mut y[(t.i0 + i) * t.n + t.j0..(t.i0 + i) * t.n + t.j0 + t.nv];
        // SAFETY: buf has MAX_NR >= 2 * LANES slots.
        unsafe {
            s.store(buf.as_mut_ptr(), a[0]);
            s.store(buf.as_mut_ptr().add(l), a[1]);
        }
        for (jj, o) in out.iter_mut().enumerate() {
            *o = if t.first {
                buf[jj] + t.bias.map_or(0.0, |b| b[t.j0 + jj])
            } else {
                *o + buf[jj]
            };
        }
    }
}

/// Row `r` of `w` rounded to bfloat16 into `out` (`out.len() == w.cols()`).
#[inline(always)]
pub(crate) fn row_to_bf16<S: Simd>(s: S, w: &Matrix<'_>, r: usize, out: &mut [u16]) {
    let k = w.cols();
    match w.data() {
        WeightData::Bf16(d) => out.copy_from_slice(&d[r * k..(r + 1) * k]),
        WeightData::F32(d) => expand_bf16::<S, F32Row>(s, &d[r * k..(r + 1) * k], k, out),
        WeightData::F16(d) => expand_bf16::<S, F16Row>(s, &d[r * k..(r + 1) * k], k, out),
        WeightData::Q8_0(d) => expand_bf16::<S, Q8Row>(s, &d[r * k / QK..(r + 1) * k / QK], k, out),
        WeightData::Q4_0(d) => expand_bf16::<S, Q4Row>(s, &d[r * k / QK..(r + 1) * k / QK], k, out),
    }
}

#[inline(always)]
fn expand_bf16<S: Simd, R: RowKind>(s: S, row: &[R::Elem], k: usize, out: &mut [u16]) {
    let l = S::LANES;
    let mut c = 0;
    while c + l <= k {
        // SAFETY: the row is whole, c + LANES <= k = out.len().
        unsafe { s.store_bf16(out.as_mut_ptr().add(c), R::load(s, row.as_ptr(), c)) };
        c += l;
    }
    if c < k {
        let mut buf = [0.0f32; 16];
        s.store_partial(&mut buf[..k - c], R::load_tail(s, row, c));
        for (o, &v) in out[c..].iter_mut().zip(&buf) {
            *o = crate::dtype::f32_to_bf16(v);
        }
    }
}
