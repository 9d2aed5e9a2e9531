//! Decode-sized products of Q8_0 / Q4_0 weights with activations quantized to int8 per
//! 32-value block (the scheme of llama.cpp's `q8_0` dot products), on every vector
//! instruction set the kernels know.
//!
//! The f32-activation kernels widen every weight byte to f32 on the FMA ports, which makes
//! quantized decode compute-bound on this class of CPU. Here each block's dot product is
//! integer and only its scale is f32. The activations are rounded to 8 bits, so results
//! differ from the f32 path by about the activation quantization error: callers opt in
//! and report token agreement.
//!
//! | [`Int8Kernel`] | needs | 4-value dot per 32-bit lane |
//! |---|---|---|
//! | `Avx512Vnni` | AVX-512 + VNNI | `vpdpbusd` (64 bytes) |
//! | `Avx512Bw` | AVX-512 BW | `vpmaddubsw` + `vpmaddwd` (64 bytes) |
//! | `AvxVnni` | AVX2 + AVX-VNNI | VEX `vpdpbusd` (32 bytes) |
//! | `Avx2` | AVX2 | `vpmaddubsw` + `vpmaddwd` (32 bytes) |
//! | `NeonDot` | NEON + dot product | `sdot` (16 bytes) |
//! | `NeonI8mm` | NEON + dot product + i8mm | many rows only: `smmla`, 2 rows × 2 columns × 8 values |
//! | `Neon` | NEON | `smull` + pairwise adds (16 bytes) |
//! | `Scalar` | — | the plain twin, [`scalar`] |
//!
//! `vpdpbusd` multiplies unsigned by signed bytes. Q8_0 weights are made unsigned with
//! `w + 128` (a sign-bit flip) and Q4_0 nibbles are unsigned already (`q`, value `q − 8`);
//! the offsets come back out through per-lane corrections (`−128 · Σ x` or `−8 · Σ x` over
//! each lane's 4 values) computed once per activation row by [`quantize`], which is also
//! where the activation scales are laid out per lane. The kernels without VNNI avoid
//! `vpmaddubsw`'s 16-bit saturation as `avx512.rs` explains; NEON multiplies signed by
//! signed and ignores the corrections. Every kernel computes the twin's integers.
//!
//! Activation layout ([`QuantizedActs`]), per row of `k` values, in pairs of blocks (an odd
//! block count is padded with a zero block): `qs` 64 bytes per pair, `corr` and `scale`
//! 16 lanes per pair (lane `l` covers `qs[4l..4l+4]`). For Q8_0 the pair is block `2p` then
//! `2p + 1`; for Q4_0 it is block `2p` values 0..16, block `2p + 1` values 0..16, block
//! `2p` values 16..32, block `2p + 1` values 16..32 — the order in which two Q4_0 blocks'
//! nibbles unpack.

/// `f::<R, …>(args)` for a row count of 1 to 4 (4 for anything larger): one match per
/// call on the row count, none in the loops. Defined before the kernel modules so that
/// each can use it.
macro_rules! for_rows {
    ($m:expr, $f:ident :: <_ $(, $g:tt)*> ($($a:expr),* $(,)?)) => {
        match $m {
            1 => $f::<1 $(, $g)*>($($a),*),
            2 => $f::<2 $(, $g)*>($($a),*),
            3 => $f::<3 $(, $g)*>($($a),*),
            _ => $f::<4 $(, $g)*>($($a),*),
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod gemm;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod scalar;

pub use gemm::{
    KC_BLOCKS, gemm, gemm_acts_len, gemm_kernel, gemm_pays, quantize_blocks, scalar_gemm,
};

use crate::cpu::{Cap, Isa, IsaKind};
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

/// The kernel that runs [`quantize`] and [`matmul`], by instruction mix (module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Int8Kernel {
    /// AVX-512 with VNNI.
    Avx512Vnni,
    /// AVX-512 BW without VNNI.
    Avx512Bw,
    /// AVX2 with AVX-VNNI.
    AvxVnni,
    /// AVX2.
    Avx2,
    /// NEON with the dot-product extension.
    NeonDot,
    /// NEON with the int8 matrix-multiply extension: the many-row kernel's `smmla` tile
    /// ([`gemm_kernel`]); decode-sized products run [`Int8Kernel::NeonDot`]'s `sdot`.
    NeonI8mm,
    /// NEON.
    Neon,
    /// The plain twin.
    Scalar,
}

impl Int8Kernel {
    /// The kernel `isa` runs: the best its family and capabilities allow.
    pub fn for_isa(isa: Isa) -> Int8Kernel {
        match isa.kind() {
            IsaKind::Avx512 if isa.has(Cap::Vnni512) => Int8Kernel::Avx512Vnni,
            IsaKind::Avx512 => Int8Kernel::Avx512Bw,
            IsaKind::Avx2 if isa.has(Cap::AvxVnni) => Int8Kernel::AvxVnni,
            IsaKind::Avx2 => Int8Kernel::Avx2,
            IsaKind::Neon if isa.has(Cap::DotProd) => Int8Kernel::NeonDot,
            IsaKind::Neon => Int8Kernel::Neon,
            IsaKind::Scalar => Int8Kernel::Scalar,
        }
    }

    /// Whether this kernel multiplies Q4_0 weights with its dot-product instruction
    /// (`vpdpbusd`, `sdot`); `false` where another form of the family measured faster.
    /// AVX-VNNI takes AVX2's Q4_0 forms (the 16-bit pair sums of `vpmaddubsw`; the
    /// decode pass's block pairs added in 16 bits before one widening): on a Zen 5 core
    /// (2026-12-23, full-size Q4_0 step) they ran a decode pass in 5.6 ms against 6.5 ms
    /// and the prefill in 430 against 455 ms with VEX `vpdpbusd`, which still wins for
    /// Q8_0 (prefill 478 against 629 ms). Unmeasured on Intel's AVX-VNNI cores.
    pub fn q4_uses_dot(self) -> bool {
        !matches!(self, Int8Kernel::AvxVnni)
    }

    /// The kernel that multiplies weights of `dtype` for this one: itself, or for Q4_0
    /// where [`Int8Kernel::q4_uses_dot`] says no, its family's form without the dot
    /// product (AVX-VNNI → AVX2, whose entries are compiled without AVX-VNNI: with it on,
    /// LLVM fuses `vpmaddwd` + `vpaddd` into `vpdpwssd` chains). Both dispatchers (decode
    /// and many rows) go through it, and the activations' layout is the same for both.
    pub fn for_weights(self, dtype: crate::DType) -> Int8Kernel {
        match self {
            Int8Kernel::AvxVnni if dtype == crate::DType::Q4_0 && !self.q4_uses_dot() => {
                Int8Kernel::Avx2
            }
            k => k,
        }
    }

    /// Lower-case name, as benches print it.
    pub fn name(self) -> &'static str {
        match self {
            Int8Kernel::Avx512Vnni => "avx512-vnni",
            Int8Kernel::Avx512Bw => "avx512-bw",
            Int8Kernel::AvxVnni => "avx-vnni",
            Int8Kernel::Avx2 => "avx2",
            Int8Kernel::NeonDot => "neon-dotprod",
            Int8Kernel::NeonI8mm => "neon-i8mm",
            Int8Kernel::Neon => "neon",
            Int8Kernel::Scalar => "scalar",
        }
    }
}

/// Whether `isa` runs a vector kernel (every family but scalar does).
pub fn has_vector_kernel(isa: Isa) -> bool {
    Int8Kernel::for_isa(isa) != Int8Kernel::Scalar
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
    // SAFETY (each arm): the kernel's instruction set is proven by `isa`, and the shapes
    // were checked.
    match Int8Kernel::for_isa(isa) {
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Avx512Vnni | Int8Kernel::Avx512Bw => unsafe {
            avx512::quantize(layout, x, m, k, out)
        },
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::AvxVnni | Int8Kernel::Avx2 => unsafe { avx2::quantize(layout, x, m, k, out) },
        #[cfg(target_arch = "aarch64")]
        Int8Kernel::NeonDot | Int8Kernel::Neon => unsafe { neon::quantize(layout, x, m, k, out) },
        _ => scalar::quantize_rows(layout, x, m, k, out),
    }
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

/// One thread's share of a decode product: output columns `js` of `y` (`m × n`, row
/// stride `n`) for the `m` activation rows of `qs`/`corr`/`scale` ([`QuantizedActs`]).
pub(super) struct RowsJob<'a> {
    pub w: &'a Matrix<'a>,
    pub js: std::ops::Range<usize>,
    pub qs: &'a [i8],
    /// Read by the x86 kernels only (NEON multiplies signed by signed).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub corr: &'a [i32],
    pub scale: &'a [f32],
    pub m: usize,
    pub bias: Option<&'a [f32]>,
    pub y: *mut f32,
    pub n: usize,
}

/// Output columns `job.js` of the product into `job.y`.
///
/// # Safety
/// `job.y` points to `m × n` writable floats of which no other thread touches columns
/// `job.js`; the shapes were checked by [`check_acts`].
unsafe fn rows(isa: Isa, job: &RowsJob<'_>) {
    // SAFETY (each arm): the kernel's instruction set is proven by `isa`; the rest is
    // the caller's promise.
    unsafe {
        match Int8Kernel::for_isa(isa).for_weights(job.w.dtype()) {
            #[cfg(target_arch = "x86_64")]
            Int8Kernel::Avx512Vnni => avx512::rows_vnni(job),
            #[cfg(target_arch = "x86_64")]
            Int8Kernel::Avx512Bw => avx512::rows_bw(job),
            #[cfg(target_arch = "x86_64")]
            Int8Kernel::AvxVnni => avx2::rows_vnni(job),
            #[cfg(target_arch = "x86_64")]
            Int8Kernel::Avx2 => avx2::rows_avx2(job),
            #[cfg(target_arch = "aarch64")]
            Int8Kernel::NeonDot => neon::rows_dot(job),
            #[cfg(target_arch = "aarch64")]
            Int8Kernel::Neon => neon::rows_neon(job),
            _ => scalar::rows(job),
        }
    }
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
    let out = crate::pool::SendPtr(y.as_mut_ptr());
    let job = |js: std::ops::Range<usize>| RowsJob {
        w,
        js,
        qs: acts.qs,
        corr: acts.corr,
        scale: acts.scale,
        m,
        bias,
        y: out.get(),
        n,
    };
    if t == 1 {
        // SAFETY: y is m × n (checked) and this thread writes all of it.
        unsafe { rows(isa, &job(0..n)) };
        return Ok(());
    }
    let part = |i: usize| {
        let r = crate::pool::split_range(n, t, 4, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: each thread writes only columns `r` of each output row; the ranges of
        // different threads are disjoint and inside y (m × n, checked above).
        unsafe { rows(isa, &job(r)) };
    };
    par.run("int8::matmul", &part)
}
