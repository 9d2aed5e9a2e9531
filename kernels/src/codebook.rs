//! Nearest-codebook search of the M²Tok multi-head quantizer: for each of `heads` slices
//! of a latent vector, the index of the code with the largest cosine similarity.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check, check_len};
use crate::simd::{self, Simd};

/// Longest code vector the search accepts (the normalised slice lives on the stack).
pub const MAX_CODE_DIM: usize = 1024;

/// Sizes of one search: `batch` vectors of `heads · dim` values; each head has `codes`
/// codes of `dim` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CodebookShape {
    /// Latent vectors searched.
    pub batch: usize,
    /// Heads (slices per vector, one codebook each).
    pub heads: usize,
    /// Codes per codebook.
    pub codes: usize,
    /// Values per slice and per code.
    pub dim: usize,
}

/// `F.normalize` semantics: `x / max(‖x‖, 1e-12)`.
const NORM_EPS: f32 = 1e-12;

/// Scalar twins.
pub mod scalar {
    use super::{CodebookShape, NORM_EPS};

    /// L2-normalises each `dim`-long row of `x` in place.
    pub fn l2_normalize_rows(x: &mut [f32], dim: usize) {
        for r in x.chunks_exact_mut(dim) {
            let n = r.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt() as f32;
            let inv = 1.0 / n.max(NORM_EPS);
            for v in r {
                *v *= inv;
            }
        }
    }

    /// Reference search; `codebooks` already normalised, shapes checked by the caller.
    /// Ties resolve to the lowest index, as `torch.argmax` does.
    pub fn nearest_codes(shape: &CodebookShape, x: &[f32], codebooks: &[f32], out: &mut [u32]) {
        let CodebookShape {
            batch,
            heads,
            codes,
            dim,
        } = *shape;
        for b in 0..batch {
            for h in 0..heads {
                let sl = &x[(b * heads + h) * dim..][..dim];
                let n = sl.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt() as f32;
                let inv = 1.0 / n.max(NORM_EPS);
                let mut best = (f64::NEG_INFINITY, 0u32);
                for c in 0..codes {
                    let code = &codebooks[(h * codes + c) * dim..][..dim];
                    let sim: f64 = sl
                        .iter()
                        .zip(code)
                        .map(|(&a, &z)| (a * inv) as f64 * z as f64)
                        .sum();
                    if sim > best.0 {
                        best = (sim, c as u32);
                    }
                }
                out[b * heads + h] = best.1;
            }
        }
    }
}

#[inline(always)]
fn l2_normalize_simd<S: Simd>(s: S, x: &mut [f32], dim: usize) {
    for r in x.chunks_exact_mut(dim) {
        let inv = 1.0 / simd::sum_sq(s, r).sqrt().max(NORM_EPS);
        let iv = s.splat(inv);
        simd::map_inplace!(s, r, |v| s.mul(v, iv));
    }
}

#[inline(always)]
fn nearest_simd<S: Simd>(
    s: S,
    shape: &CodebookShape,
    x: &[f32],
    codebooks: &[f32],
    out: &mut [u32],
) {
    let CodebookShape {
        batch,
        heads,
        codes,
        dim,
    } = *shape;
    let mut unit = [0.0f32; MAX_CODE_DIM];
    // Head-outer so one codebook stays in cache for the whole batch.
    for h in 0..heads {
        let book = &codebooks[h * codes * dim..(h + 1) * codes * dim];
        for b in 0..batch {
            let u = &mut unit[..dim];
            u.copy_from_slice(&x[(b * heads + h) * dim..][..dim]);
            l2_normalize_simd(s, u, dim);
            let mut best = (f32::NEG_INFINITY, 0u32);
            for (c, code) in book.chunks_exact(dim).enumerate() {
                let sim = simd::dot(s, u, code);
                if sim > best.0 {
                    best = (sim, c as u32);
                }
            }
            out[b * heads + h] = best.1;
        }
    }
}

simd_dispatch! {
    fn l2_d(x: &mut [f32], dim: usize) = l2_normalize_simd, scalar scalar::l2_normalize_rows;
}
simd_dispatch! {
    fn nearest_d(shape: &CodebookShape, x: &[f32], codebooks: &[f32], out: &mut [u32])
        = nearest_simd, scalar scalar::nearest_codes;
}

/// The argument checks both search forms share.
fn check_search(
    kernel: &'static str,
    shape: &CodebookShape,
    x: &[f32],
    codebooks: &[f32],
    out: &[u32],
) -> Result<(), KernelError> {
    let CodebookShape {
        batch,
        heads,
        codes,
        dim,
    } = *shape;
    check(
        kernel,
        batch > 0 && heads > 0 && codes > 0 && dim > 0,
        "sizes must be positive",
    )?;
    check(kernel, codes <= u32::MAX as usize, "too many codes")?;
    check_len(kernel, "x", x.len(), batch * heads * dim)?;
    check_len(kernel, "codebooks", codebooks.len(), heads * codes * dim)?;
    check_len(kernel, "out", out.len(), batch * heads)
}

/// L2-normalises each `dim`-long row of `x` in place (`x / max(‖x‖, 1e-12)`); used on
/// codebooks at load and on selected codes.
pub fn l2_normalize_rows(isa: Isa, x: &mut [f32], dim: usize) -> Result<(), KernelError> {
    check(
        "l2_normalize_rows",
        dim > 0 && x.len().is_multiple_of(dim),
        "x is not whole rows",
    )?;
    l2_d(isa, x, dim);
    Ok(())
}

/// For each vector `b` and head `h`, writes to `out[b · heads + h]` the index of the code
/// of `codebooks[h]` (rows already L2-normalised, `[heads, codes, dim]`) with the largest
/// cosine similarity to slice `h` of `x[b]` (`x` is `[batch, heads · dim]`).
/// Ties go to the lowest index; a zero slice selects code 0.
pub fn nearest_codes(
    isa: Isa,
    shape: &CodebookShape,
    x: &[f32],
    codebooks: &[f32],
    out: &mut [u32],
) -> Result<(), KernelError> {
    check_search("nearest_codes", shape, x, codebooks, out)?;
    check(
        "nearest_codes",
        shape.dim <= MAX_CODE_DIM,
        "dim exceeds MAX_CODE_DIM",
    )?;
    nearest_d(isa, shape, x, codebooks, out);
    Ok(())
}

/// Scratch (f32 elements) that [`nearest_codes_gemm`] needs.
pub fn gemm_scratch_len(shape: &CodebookShape) -> usize {
    shape.batch * shape.dim + shape.batch * shape.codes
}

/// [`nearest_codes`] for large batches (dataset encoding): per head, the similarities of
/// all normalised slices to all codes are one matrix product, then a row argmax (lowest
/// index on ties). `scratch` must hold [`gemm_scratch_len`] values.
pub fn nearest_codes_gemm(
    isa: Isa,
    shape: &CodebookShape,
    x: &[f32],
    codebooks: &[f32],
    out: &mut [u32],
    scratch: &mut [f32],
) -> Result<(), KernelError> {
    check_search("nearest_codes_gemm", shape, x, codebooks, out)?;
    crate::error::check_scratch("nearest_codes_gemm", scratch.len(), gemm_scratch_len(shape))?;
    let CodebookShape {
        batch,
        heads,
        codes,
        dim,
    } = *shape;
    let (units, rest) = scratch.split_at_mut(batch * dim);
    let sims = &mut rest[..batch * codes];
    for h in 0..heads {
        for b in 0..batch {
            units[b * dim..(b + 1) * dim].copy_from_slice(&x[(b * heads + h) * dim..][..dim]);
        }
        l2_d(isa, units, dim);
        let book = crate::matmul::Matrix::f32(
            &codebooks[h * codes * dim..(h + 1) * codes * dim],
            codes,
            dim,
        )?;
        crate::matmul::matmul(crate::par::Par::Seq, isa, &book, units, batch, None, sims)?;
        for b in 0..batch {
            let row = &sims[b * codes..(b + 1) * codes];
            let mut best = (f32::NEG_INFINITY, 0u32);
            for (c, &v) in row.iter().enumerate() {
                if v > best.0 {
                    best = (v, c as u32);
                }
            }
            out[b * heads + h] = best.1;
        }
    }
    Ok(())
}
