//! Many-row products (prefill, vision, projector) of Q8_0 / Q4_0 weights with int8
//! activations: the decode scheme (32-value blocks, one f32 scale each, integer dot
//! products per block) on a register-tiled kernel that reuses each weight load across
//! several input rows.
//!
//! Weights are laid out per panel of [`GemmTile::NC`] output columns and up to
//! [`GemmTile::KC`] blocks of depth (as many as fill the panel's bytes), once per panel
//! and reused by every row tile (the f32 packed kernel's scheme, so there is no
//! persistent copy of the weights): for block `b` and quad `q` (values `4q..4q+4`), the 4
//! bytes of every column side by side, as signed values (Q4_0 nibbles as `q − 8`, or as
//! `q` for the AVX2 Q4_0 tile, or flipped to `w + 128` for the VNNI tiles), and per
//! column and block the scale and `128 · Σ w` (where a tile uses it). A
//! kernel broadcasts 4 activation bytes of one row against a vector of columns:
//!
//! | kernel | one quad × a vector of columns |
//! |---|---|
//! | AVX-512 VNNI, AVX-VNNI | `vpdpbusd` on `w + 128` (unsigned, packed so) against `x`, minus `128 · Σ x` per block |
//! | AVX-512 BW, AVX2 | `vpmaddubsw(|w|, x · sign w)` + `vpmaddwd` (no saturation: `2 · 128 · 127`) |
//! | AVX-512 BW, Q4_0 weights | `vpmaddubsw(x + 128, w)` summed in 16 bits over a block, one `vpmaddwd` per block |
//! | AVX2, Q4_0 weights | `vpmaddubsw(q, x)` summed in 16 bits over a block, one `vpmaddwd`, minus `8 · Σ x` per block |
//! | NEON dot product | `sdot` by element (signed × signed) |
//!
//! The integers are the twin's ([`scalar_gemm`]); each block's sum is scaled by
//! `d_w · d_x` in f32 in block order. The activations are quantized per row as the decode
//! path's are ([`quantize_blocks`]: `round(x / d)`, `d = max|x| / 127`, ties to even).

use super::*;

/// Blocks of depth per panel of the widest kernels (256 values): the panel (`NC × 256`
/// bytes plus scales) stays in L1 while every row tile streams past it. Narrower kernels
/// take the same bytes deeper (`GemmTile::KC`).
pub const KC_BLOCKS: usize = 8;
/// Quads (4 values) per block.
const QUADS: usize = QK / 4;
/// The widest panel any kernel uses, columns.
pub(super) const MAX_NC: usize = 32;
/// The most rows a tile has.
pub(super) const MAX_MR: usize = 6;
/// The largest magnitude a 16-bit lane reaches in the Q4_0 tiles (`avx2.rs`,
/// `avx512.rs`), which add `vpmaddubsw`'s pair sums over a block: per quad one pair of
/// unsigned activations (≤ 255) times nibbles `q − 8` (|·| ≤ 8), `QUADS` quads a block.
const Q4_BLOCK_SUM_MAX: usize = 2 * 255 * 8 * QUADS;
const _: () = assert!(Q4_BLOCK_SUM_MAX <= i16::MAX as usize);

/// One panel of weights in the broadcast layout (module doc), cache-line aligned.
#[repr(C, align(64))]
pub(super) struct Panel {
    /// `[block][quad][column][4]`, `NC` columns per quad.
    pub qs: [i8; KC_BLOCKS * QUADS * MAX_NC * 4],
    /// `[block][column]` weight scales.
    pub dw: [f32; KC_BLOCKS * MAX_NC],
    /// `[block][column]` `128 · Σ w` over the block.
    pub sw: [i32; KC_BLOCKS * MAX_NC],
}

/// What a micro-kernel computes: for `rows` (≤ `MR`) activation rows and the panel's
/// `NC` columns, over `nblk` blocks, `out[r · NC + c] = Σ_b dw · dx · Σ w · x`.
pub(super) trait GemmTile {
    /// Columns of a panel.
    const NC: usize;
    /// Rows of a tile.
    const MR: usize;
    /// Blocks of depth per panel: as many as fill the panel's bytes, so that a narrow
    /// kernel passes over the output fewer times (each pass reads and writes every row
    /// of its columns once; for 8-column panels of 256 values that traffic, missing the
    /// caches, was 15 % of an AVX2 product).
    const KC: usize = KC_BLOCKS * MAX_NC / Self::NC;
    /// # Safety
    /// `x` points to `rows` rows of `nblk · 32` bytes with stride `kx`, `d` and `sums`
    /// to their `nblk` scales and block sums ([`quantize_blocks`]) with stride `nd`;
    /// `out` has `MR · NC` floats; the CPU has the kernel's features.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        panel: &Panel,
        nblk: usize,
        x: *const i8,
        kx: usize,
        d: *const f32,
        sums: *const f32,
        nd: usize,
        rows: usize,
        out: &mut [f32; MAX_MR * MAX_NC],
    );
    /// Lays out the panel of columns `j0 .. j0 + NC` and blocks `b0 .. b0 + nblk` of `w`
    /// ([`pack`], which a kernel may replace by a vector form of the same bytes).
    ///
    /// # Safety
    /// The CPU has the kernel's features; `w` is Q8_0 or Q4_0 with more than `b0 + nblk
    /// - 1` blocks per row and `nblk <= Self::KC`.
    #[inline(always)]
    unsafe fn pack(w: &Matrix<'_>, j0: usize, b0: usize, nblk: usize, panel: &mut Panel) {
        pack(w, j0, Self::NC, b0, nblk, panel)
    }
}

/// Which kernel runs [`gemm`] under `isa`: the decode kernel's family, except plain
/// NEON, which has no many-row kernel (the twin runs; [`gemm_pays`] is false there), and
/// NEON with i8mm, whose many-row tile is `smmla` ([`Int8Kernel::NeonI8mm`]).
pub fn gemm_kernel(isa: Isa) -> Int8Kernel {
    match Int8Kernel::for_isa(isa) {
        Int8Kernel::Neon => Int8Kernel::Scalar,
        Int8Kernel::NeonDot if isa.has(crate::Cap::I8mm) => Int8Kernel::NeonI8mm,
        k => k,
    }
}

/// Whether the int8 many-row product is expected to beat the f32 packed kernel under
/// `isa`: wherever it has a vector kernel. One VNNI/AVX-VNNI/`sdot` instruction does a
/// 4-value dot per lane (4× the multiply-adds of an f32 FMA); the `vpmaddubsw` forms need
/// four instructions for that, yet on an AVX-512 server core without VNNI they took the
/// full-size vision tower + prefill 1.3–1.4× faster than f32 FMAs (README, "int8
/// products per CPU profile"): a quarter of the bytes to move and no widening.
pub fn gemm_pays(isa: Isa) -> bool {
    gemm_kernel(isa) != Int8Kernel::Scalar
}

/// Activation buffers for [`gemm`]: `(qs bytes, scales)` for `m` rows of `k` values
/// (the scales buffer also holds each block's sum, [`quantize_blocks`]).
pub fn gemm_acts_len(m: usize, k: usize) -> (usize, usize) {
    (m * k, 2 * m * (k / QK))
}

/// Quantizes `m × k` activations per 32-value block into `qs` (row-major, natural order)
/// and `d`: one scale per row and block, as [`quantize`] does per value, then (from
/// `d[m · k / 32]` on) the sum of each block's quantized values, an exact integer in f32
/// (|Σ| ≤ 32 · 127). Kernels that take the weights as unsigned bytes (`w + c`) subtract
/// `c · Σ x` per block with it, so that the activations go in as they are.
pub fn quantize_blocks(
    isa: Isa,
    x: &[f32],
    m: usize,
    k: usize,
    qs: &mut [i8],
    d: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "int8::quantize_blocks";
    check(
        K,
        k.is_multiple_of(QK) && k > 0,
        "k must be a positive multiple of 32",
    )?;
    check_len(K, "x", x.len(), m * k)?;
    let (nq, nd) = gemm_acts_len(m, k);
    check_len(K, "qs", qs.len(), nq)?;
    check_len(K, "d", d.len(), nd)?;
    let (d, sums) = d.split_at_mut(nd / 2);
    // SAFETY (each arm): the instruction set is proven by `isa`; the lengths were checked.
    // The vector arms sum each block while its bytes are in registers (a separate pass
    // over the bytes was 30 % of the quantization).
    match Int8Kernel::for_isa(isa) {
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Avx512Vnni | Int8Kernel::Avx512Bw => unsafe {
            super::avx512::quantize_blocks(x, qs, d, sums)
        },
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::AvxVnni | Int8Kernel::Avx2 => unsafe {
            super::avx2::quantize_blocks(x, qs, d, sums)
        },
        #[cfg(target_arch = "aarch64")]
        Int8Kernel::NeonDot | Int8Kernel::Neon => unsafe {
            super::neon::quantize_blocks(x, qs, d, sums)
        },
        _ => {
            for (((xb, qb), db), sb) in x
                .chunks_exact(QK)
                .zip(qs.chunks_exact_mut(QK))
                .zip(d)
                .zip(sums)
            {
                *db = scalar::quantize_block(xb, qb);
                *sb = qb.iter().map(|&v| v as i32).sum::<i32>() as f32;
            }
        }
    }
    Ok(())
}

fn check_gemm(
    w: &Matrix<'_>,
    qs: &[i8],
    d: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &[f32],
) -> Result<(), KernelError> {
    const K: &str = "int8::gemm";
    check(
        K,
        ActLayout::for_weights(w).is_some(),
        "weights must be Q8_0 or Q4_0",
    )?;
    check(K, m > 0, "m must be positive")?;
    let (nq, nd) = gemm_acts_len(m, w.cols());
    check_len(K, "qs", qs.len(), nq)?;
    check_len(K, "d", d.len(), nd)?;
    check_len(K, "y", y.len(), m * w.rows())?;
    if let Some(b) = bias {
        check_len(K, "bias", b.len(), w.rows())?;
    }
    Ok(())
}

/// Column `j`'s signed values of block `b` into `out`, and the block's scale.
fn weight_block(w: &Matrix<'_>, j: usize, b: usize, out: &mut [i8; QK]) -> f32 {
    let nb = w.cols() / QK;
    match w.data() {
        WeightData::Q8_0(d) => d[j * nb + b].values(out),
        WeightData::Q4_0(d) => d[j * nb + b].values(out),
        _ => 0.0,
    }
}

/// The raw bytes of a Q8_0 or Q4_0 matrix for the vector packings: its first block, the
/// bytes per block, and whether it is Q4_0; `None` for other types.
#[cfg(target_arch = "x86_64")]
pub(super) fn raw_blocks(w: &Matrix<'_>) -> Option<(*const u8, usize, bool)> {
    match w.data() {
        WeightData::Q8_0(d) => Some((
            d.as_ptr() as *const u8,
            std::mem::size_of::<BlockQ8_0>(),
            false,
        )),
        WeightData::Q4_0(d) => Some((
            d.as_ptr() as *const u8,
            std::mem::size_of::<BlockQ4_0>(),
            true,
        )),
        _ => None,
    }
}

/// A weight block as the many-row kernels take it.
trait PanelBlock {
    /// The block's signed values into `out` (Q4_0: `q − 8`, low nibbles first); returns
    /// its scale.
    fn values(&self, out: &mut [i8; QK]) -> f32;
}

impl PanelBlock for BlockQ8_0 {
    #[inline(always)]
    fn values(&self, out: &mut [i8; QK]) -> f32 {
        *out = self.qs;
        f16_to_f32(self.d)
    }
}

impl PanelBlock for BlockQ4_0 {
    #[inline(always)]
    fn values(&self, out: &mut [i8; QK]) -> f32 {
        let (lo, hi) = out.split_at_mut(QK / 2);
        for ((l, h), &q) in lo.iter_mut().zip(hi.iter_mut()).zip(&self.qs) {
            *l = (q & 15) as i8 - 8;
            *h = (q >> 4) as i8 - 8;
        }
        f16_to_f32(self.d)
    }
}

/// Lays out columns `j0 .. j0 + nc` (missing ones zero) and blocks `b0 .. b0 + nblk` of
/// `w` as a panel of `nc` columns. Packing runs once per call for every panel, which for
/// a few rows costs more than the products: it dispatches on the weight type once per
/// panel and is inlined into each kernel's `#[target_feature]` entry so that its loops
/// vectorise with that kernel's instructions (profiled on AVX-512: the per-block match
/// and scalar byte loops took 85 % of a 5-row product).
#[inline(always)]
pub(super) fn pack(
    w: &Matrix<'_>,
    j0: usize,
    nc: usize,
    b0: usize,
    nblk: usize,
    panel: &mut Panel,
) {
    pack_as(w, j0, nc, b0, nblk, panel, |c, q| q * nc * 4 + c * 4)
}

/// [`pack`] with another place for each quad's 4 bytes in a block's `nc · 32`:
/// `quad_at(c, q)` is the offset of column `c`'s values `4q..4q+4` (scales and sums as
/// [`pack`] lays them out).
#[inline(always)]
pub(super) fn pack_as(
    w: &Matrix<'_>,
    j0: usize,
    nc: usize,
    b0: usize,
    nblk: usize,
    panel: &mut Panel,
    quad_at: impl Fn(usize, usize) -> usize,
) {
    match w.data() {
        WeightData::Q8_0(d) => pack_blocks(d, w, j0, nc, b0, nblk, panel, quad_at),
        WeightData::Q4_0(d) => pack_blocks(d, w, j0, nc, b0, nblk, panel, quad_at),
        _ => {}
    }
}

/// [`pack_as`] for one block type.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pack_blocks<B: PanelBlock>(
    blocks: &[B],
    w: &Matrix<'_>,
    j0: usize,
    nc: usize,
    b0: usize,
    nblk: usize,
    panel: &mut Panel,
    quad_at: impl Fn(usize, usize) -> usize,
) {
    let nb = w.cols() / QK;
    let stride = nc * 4;
    let live = w.rows().saturating_sub(j0).min(nc);
    for c in 0..nc {
        let col = if c < live {
            let j = j0 + c;
            &blocks[j * nb + b0..j * nb + b0 + nblk]
        } else {
            &[]
        };
        for b in 0..nblk {
            let mut vals = [0i8; QK];
            let d = col.get(b).map_or(0.0, |blk| blk.values(&mut vals));
            let sum: i32 = vals.iter().map(|&v| v as i32).sum();
            let quads = &mut panel.qs[b * QUADS * stride..(b + 1) * QUADS * stride];
            for (q, v) in vals.chunks_exact(4).enumerate() {
                let at = quad_at(c, q);
                quads[at..at + 4].copy_from_slice(v);
            }
            panel.dw[b * nc + c] = d;
            panel.sw[b * nc + c] = 128 * sum;
        }
    }
}

/// `y = x · wᵀ (+ bias)` for `m` rows quantized by [`quantize_blocks`], on the kernel
/// [`gemm_kernel`] names (the twin where there is none), panels of output columns split
/// between the threads of `par`.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    mut par: Par<'_>,
    isa: Isa,
    w: &Matrix<'_>,
    qs: &[i8],
    d: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check_gemm(w, qs, d, m, bias, y)?;
    let kernel = gemm_kernel(isa).for_weights(w.dtype());
    let nc = match kernel {
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Avx512Vnni | Int8Kernel::Avx512Bw => 32,
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::AvxVnni | Int8Kernel::Avx2 => 8,
        #[cfg(target_arch = "aarch64")]
        Int8Kernel::NeonDot | Int8Kernel::NeonI8mm => 8,
        _ => 1,
    };
    let n = w.rows();
    let t = par.threads();
    let out = crate::pool::SendPtr(y.as_mut_ptr());
    let part = |i: usize| {
        let cols = crate::pool::split_range(n, t, nc, i);
        if cols.is_empty() {
            return;
        }
        let job = GemmJob {
            w,
            cols,
            qs,
            d,
            m,
            bias,
            y: out.get(),
        };
        // SAFETY: each thread writes only columns `cols` of y (m × n, checked), disjoint
        // from the other threads'; the kernel's features are proven by `isa`.
        unsafe {
            match kernel {
                #[cfg(target_arch = "x86_64")]
                Int8Kernel::Avx512Vnni => super::avx512::gemm_vnni(&job),
                #[cfg(target_arch = "x86_64")]
                Int8Kernel::Avx512Bw => super::avx512::gemm_bw(&job),
                #[cfg(target_arch = "x86_64")]
                Int8Kernel::AvxVnni => super::avx2::gemm_vnni(&job),
                #[cfg(target_arch = "x86_64")]
                Int8Kernel::Avx2 => super::avx2::gemm_avx2(&job),
                #[cfg(target_arch = "aarch64")]
                Int8Kernel::NeonDot => super::neon::gemm_dot(&job),
                #[cfg(target_arch = "aarch64")]
                Int8Kernel::NeonI8mm => super::neon::gemm_mmla(&job),
                _ => scalar_columns(&job),
            }
        }
    };
    if t == 1 {
        part(0);
        return Ok(());
    }
    par.run("int8::gemm", &part)
}

/// One thread's share of a many-row product: output columns `cols` of `y` (`m ×
/// w.rows()`) for the `m` rows of `qs`/`d` ([`quantize_blocks`]).
pub(super) struct GemmJob<'a> {
    pub w: &'a Matrix<'a>,
    pub cols: std::ops::Range<usize>,
    pub qs: &'a [i8],
    pub d: &'a [f32],
    pub m: usize,
    pub bias: Option<&'a [f32]>,
    pub y: *mut f32,
}

/// The driver every kernel shares: panels of `T::NC` columns of `cols`, depth in
/// chunks of `T::KC` blocks, row tiles of `T::MR`.
///
/// # Safety
/// As [`gemm`]'s part: `job.y` is `m × w.rows()`, this thread owns columns `job.cols`, the
/// shapes were checked, and the CPU has `T`'s features.
#[inline(always)]
pub(super) unsafe fn drive<T: GemmTile>(job: &GemmJob<'_>) {
    let (w, qs, d, m, bias, y) = (job.w, job.qs, job.d, job.m, job.bias, job.y);
    let (n, k) = (w.rows(), w.cols());
    let nb = k / QK;
    let mut panel = Panel {
        qs: [0; KC_BLOCKS * QUADS * MAX_NC * 4],
        dw: [0.0; KC_BLOCKS * MAX_NC],
        sw: [0; KC_BLOCKS * MAX_NC],
    };
    let mut tile = [0.0f32; MAX_MR * MAX_NC];
    const { assert!(T::KC * T::NC <= KC_BLOCKS * MAX_NC && T::NC.is_multiple_of(8)) };
    let mut j0 = job.cols.start;
    while j0 < job.cols.end {
        let nv = (job.cols.end - j0).min(T::NC);
        let mut b0 = 0;
        while b0 < nb {
            let nblk = (nb - b0).min(T::KC);
            // SAFETY: the caller's promise (the kernel's features, checked shapes).
            unsafe { T::pack(w, j0, b0, nblk, &mut panel) };
            let mut i0 = 0;
            while i0 < m {
                let rows = (m - i0).min(T::MR);
                // SAFETY: rows i0 .. i0 + rows exist; blocks b0 .. b0 + nblk lie in them.
                unsafe {
                    T::tile(
                        &panel,
                        nblk,
                        qs.as_ptr().add(i0 * k + b0 * QK),
                        k,
                        d.as_ptr().add(i0 * nb + b0),
                        d.as_ptr().add((m + i0) * nb + b0),
                        nb,
                        rows,
                        &mut tile,
                    )
                };
                for r in 0..rows {
                    // SAFETY: row i0 + r, columns j0 .. j0 + nv are inside y and in this
                    // thread's columns.
                    let out =
                        unsafe { std::slice::from_raw_parts_mut(y.add((i0 + r) * n + j0), nv) };
                    let part = &tile[r * T::NC..r * T::NC + nv];
                    let bias = bias.filter(|_| b0 == 0).map(|b| &b[j0..j0 + nv]);
                    if nv == T::NC {
                        // Whole panels in 8-float pieces: plain vector loads and stores
                        // (a run of unknown length became masked moves, microcoded on AMD).
                        emit_whole(out, part, bias, b0 == 0);
                    } else {
                        emit(out, part, bias, b0 == 0);
                    }
                }
                i0 += rows;
            }
            b0 += nblk;
        }
        j0 += nv;
    }
}

/// One tile row into the output: `out = part (+ bias)` on the first depth chunk, else
/// `out += part`.
#[inline(always)]
fn emit(out: &mut [f32], part: &[f32], bias: Option<&[f32]>, first: bool) {
    match (first, bias) {
        (true, Some(b)) => {
            for ((o, &v), &bj) in out.iter_mut().zip(part).zip(b) {
                *o = v + bj;
            }
        }
        (true, None) => out.copy_from_slice(part),
        (false, _) => {
            for (o, &v) in out.iter_mut().zip(part) {
                *o += v;
            }
        }
    }
}

/// [`emit`] for a length that is a multiple of 8, in 8-float arrays: plain vector moves.
/// (Written on slices of 8, the loops stayed scalar in the AVX-512 entries — 74 `vaddss`
/// per kernel, 17 % of a VNNI product's samples on Zen 5 — while the AVX2 ones
/// vectorised.)
#[inline(always)]
fn emit_whole(out: &mut [f32], part: &[f32], bias: Option<&[f32]>, first: bool) {
    let (outs, _) = out.as_chunks_mut::<8>();
    let (parts, _) = part.as_chunks::<8>();
    match (first, bias) {
        (true, Some(b)) => {
            let (bs, _) = b.as_chunks::<8>();
            for ((o, p), b) in outs.iter_mut().zip(parts).zip(bs) {
                *o = std::array::from_fn(|l| p[l] + b[l]);
            }
        }
        (true, None) => {
            for (o, p) in outs.iter_mut().zip(parts) {
                *o = *p;
            }
        }
        (false, _) => {
            for (o, p) in outs.iter_mut().zip(parts) {
                *o = std::array::from_fn(|l| o[l] + p[l]);
            }
        }
    }
}

/// The twin on columns `job.cols`.
///
/// # Safety
/// As [`drive`].
unsafe fn scalar_columns(job: &GemmJob<'_>) {
    let (w, qs, d, m, bias, y) = (job.w, job.qs, job.d, job.m, job.bias, job.y);
    let (n, k) = (w.rows(), w.cols());
    let nb = k / QK;
    let mut vals = [0i8; QK];
    for j in job.cols.clone() {
        for r in 0..m {
            let mut acc = 0.0f32;
            for b in 0..nb {
                let dw = weight_block(w, j, b, &mut vals);
                let xq = &qs[r * k + b * QK..r * k + (b + 1) * QK];
                let isum: i32 = vals
                    .iter()
                    .zip(xq)
                    .map(|(&a, &b)| a as i32 * b as i32)
                    .sum();
                acc += dw * d[r * nb + b] * isum as f32;
            }
            // SAFETY: the caller's promise.
            unsafe { *y.add(r * n + j) = acc + bias.map_or(0.0, |b| b[j]) };
        }
    }
}

/// The plain twin of [`gemm`] on this thread.
pub fn scalar_gemm(
    w: &Matrix<'_>,
    qs: &[i8],
    d: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check_gemm(w, qs, d, m, bias, y)?;
    // SAFETY: y is m × n (checked) and this thread writes all of it.
    let job = GemmJob {
        w,
        cols: 0..w.rows(),
        qs,
        d,
        m,
        bias,
        y: y.as_mut_ptr(),
    };
    unsafe { scalar_columns(&job) };
    Ok(())
}

#[cfg(all(test, target_arch = "x86_64"))]
pub(super) mod test_panels {
    //! What the per-kernel packing tests share.
    use super::*;
    use crate::dtype::{quantize_row_q4_0, quantize_row_q8_0};

    /// A panel whose bytes, scales and sums are all values packing must overwrite.
    pub fn empty_panel() -> Box<Panel> {
        Box::new(Panel {
            qs: [0x55; KC_BLOCKS * QUADS * MAX_NC * 4],
            dw: [f32::NAN; KC_BLOCKS * MAX_NC],
            sw: [12345; KC_BLOCKS * MAX_NC],
        })
    }

    /// `n × k` pseudo-random weights in [−3, 3) (an LCG from `seed`) as Q8_0 and Q4_0
    /// blocks, rows of `k / 32` blocks.
    pub fn random_blocks(n: usize, k: usize, seed: u32) -> (Vec<BlockQ8_0>, Vec<BlockQ4_0>) {
        let mut st = seed;
        let vals: Vec<f32> = (0..n * k)
            .map(|_| {
                st = st.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (st >> 8) as f32 / (1u32 << 24) as f32 * 6.0 - 3.0
            })
            .collect();
        let mut q8 = vec![BlockQ8_0 { d: 0, qs: [0; QK] }; n * k / QK];
        let mut q4 = vec![
            BlockQ4_0 {
                d: 0,
                qs: [0; QK / 2]
            };
            n * k / QK
        ];
        for (r, row) in vals.chunks_exact(k).enumerate() {
            quantize_row_q8_0(row, &mut q8[r * k / QK..(r + 1) * k / QK]);
            quantize_row_q4_0(row, &mut q4[r * k / QK..(r + 1) * k / QK]);
        }
        (q8, q4)
    }
}
