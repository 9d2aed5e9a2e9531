//! Matrix products `Y = X · Wᵀ (+ b)` with f32 activations, f32 accumulation and weights
//! in any [`DType`](crate::dtype::DType).
//!
//! Shapes: `x` is `[m, k]` row-major, `w` is `[n, k]` (PyTorch `[out, in]`), `y` is `[m, n]`.
//! Up to 4 rows of `x` go through a streaming kernel that reads the weights once (decode);
//! more rows go through a packed, register-blocked kernel (prefill). [`amx`] adds an AMX
//! BF16 path for prefill-sized products.

pub mod amx;
pub mod bf16dot;
mod huge_buffer;
pub mod int8;
mod matrix;
pub mod scalar;
mod simd_impl;

pub use matrix::{Matrix, WeightData};

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check_len};
use crate::par::Par;
use crate::pool::SendPtr;

/// A buffer aligned to a cache line (one 512-bit vector), for the kernels' stack panels.
#[repr(C, align(64))]
pub(crate) struct Aligned<T>(pub(crate) T);

/// Rows of `x` at or below which the weight-streaming kernel is used.
pub const STREAM_MAX_ROWS: usize = 4;

pub(crate) fn check_shapes(
    kernel: &'static str,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &[f32],
) -> Result<(), KernelError> {
    crate::error::check(kernel, m > 0, "m must be positive")?;
    check_len(kernel, "x", x.len(), m.saturating_mul(w.cols()))?;
    check_len(kernel, "y", y.len(), m.saturating_mul(w.rows()))?;
    if let Some(b) = bias {
        check_len(kernel, "bias", b.len(), w.rows())?;
    }
    Ok(())
}

simd_dispatch! {
    fn matmul_dispatch(w: &Matrix<'_>, x: &[f32], m: usize, bias: Option<&[f32]>, y: &mut [f32], packed: bool)
        = simd_impl::matmul, scalar scalar_any_kernel;
}

/// The scalar twin, which has one kernel whatever the row count.
fn scalar_any_kernel(
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    _packed: bool,
) {
    scalar::matmul(w, x, m, bias, y)
}

simd_dispatch! {
    pub(crate) fn rows_to_bf16(w: &Matrix<'_>, r: usize, out: &mut [u16])
        = simd_impl::row_to_bf16, scalar scalar::row_to_bf16;
}

/// Row `r` of `w` expanded and rounded to bfloat16 bits into `out` (`w.cols()` long).
pub fn row_to_bf16(isa: Isa, w: &Matrix<'_>, r: usize, out: &mut [u16]) -> Result<(), KernelError> {
    crate::error::check("row_to_bf16", r < w.rows(), "row outside the matrix")?;
    check_len("row_to_bf16", "out", out.len(), w.cols())?;
    rows_to_bf16(isa, w, r, out);
    Ok(())
}

/// `y[i, j] = Σ_k x[i, k] · w[j, k] (+ bias[j])` for `i < m`, `j < w.rows()`, on the
/// threads of `par`: one input row splits the output rows (the weights are read once in
/// all), several input rows split the input rows, each share on the kernel the whole
/// product would take. The result does not depend on `par` (`tests/threads.rs`).
pub fn matmul(
    mut par: Par<'_>,
    isa: Isa,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check_shapes("matmul", w, x, m, bias, y)?;
    let t = par.threads();
    if t == 1 {
        matmul_dispatch(isa, w, x, m, bias, y, false);
        return Ok(());
    }
    let (n, k) = (w.rows(), w.cols());
    let out = SendPtr(y.as_mut_ptr());
    let job = |i: usize| {
        if m == 1 {
            let r = crate::pool::split_range(n, t, 4, i);
            if r.is_empty() {
                return;
            }
            let Ok(sub) = w.row_range(r.start, r.len()) else {
                return;
            };
            // SAFETY: ranges of different threads are disjoint and inside y (len n).
            let ys = unsafe { std::slice::from_raw_parts_mut(out.get().add(r.start), r.len()) };
            matmul_dispatch(isa, &sub, x, 1, bias.map(|b| &b[r.clone()]), ys, false);
        } else {
            let r = crate::pool::split_range(m, t, 1, i);
            if r.is_empty() {
                return;
            }
            // SAFETY: row ranges of different threads are disjoint and inside y (m × n).
            let ys =
                unsafe { std::slice::from_raw_parts_mut(out.get().add(r.start * n), r.len() * n) };
            let xs = &x[r.start * k..r.end * k];
            matmul_dispatch(isa, w, xs, r.len(), bias, ys, m > STREAM_MAX_ROWS);
        }
    };
    par.run("matmul", &job)
}

/// `y = W x (+ b)` for one input vector ([`matmul`] with `m = 1`).
pub fn matvec(
    par: Par<'_>,
    isa: Isa,
    w: &Matrix<'_>,
    x: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    matmul(par, isa, w, x, 1, bias, y)
}
