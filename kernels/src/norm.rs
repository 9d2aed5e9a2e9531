//! RMSNorm (Qwen2, M²Tok) and LayerNorm (SigLIP) over the rows of a `[rows, dim]` buffer.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check, check_len};
use crate::simd::{self, Simd};

/// Scalar twins (f64 statistics).
pub mod scalar {
    /// `out = x / sqrt(mean(x²) + eps) · w`, per row of `w.len()` values.
    pub fn rmsnorm(x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
        let d = w.len();
        for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let ms = xr.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / d as f64;
            let inv = 1.0 / (ms + eps as f64).sqrt();
            for ((o, &v), &g) in or.iter_mut().zip(xr).zip(w) {
                *o = (v as f64 * inv) as f32 * g;
            }
        }
    }
    /// `out = (x - mean) / sqrt(var + eps) · w + b`, per row, biased variance.
    pub fn layernorm(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
        let d = w.len();
        for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            let inv = 1.0 / (var + eps as f64).sqrt();
            for (((o, &v), &g), &bb) in or.iter_mut().zip(xr).zip(w).zip(b) {
                *o = ((v as f64 - mean) * inv) as f32 * g + bb;
            }
        }
    }
}

#[inline(always)]
fn rmsnorm_simd<S: Simd>(s: S, x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
    let d = w.len();
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let ms = simd::sum_sq(s, xr) / d as f32;
        let inv = s.splat(1.0 / (ms + eps).sqrt());
        simd::zip_map!(s, xr, w, or, |v, g| s.mul(s.mul(v, inv), g));
    }
}

#[inline(always)]
fn layernorm_simd<S: Simd>(s: S, x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let d = w.len();
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let mean = simd::sum(s, xr) / d as f32;
        // Two-pass variance: out holds the centred row, then is scaled in place.
        let mv = s.splat(mean);
        simd::zip_map!(s, xr, xr, or, |v, _same| s.sub(v, mv));
        let var = simd::sum_sq(s, or) / d as f32;
        let inv = s.splat(1.0 / (var + eps).sqrt());
        let l = S::LANES;
        let mut i = 0;
        while i + l <= d {
            // SAFETY: [i, i + LANES) lies inside or, w and b (all of length d).
            unsafe {
                let c = s.load(or.as_ptr().add(i));
                let y = s.fma(
                    s.mul(c, inv),
                    s.load(w.as_ptr().add(i)),
                    s.load(b.as_ptr().add(i)),
                );
                s.store(or.as_mut_ptr().add(i), y);
            }
            i += l;
        }
        if i < d {
            let c = s.load_partial(&or[i..]);
            let y = s.fma(
                s.mul(c, inv),
                s.load_partial(&w[i..]),
                s.load_partial(&b[i..]),
            );
            s.store_partial(&mut or[i..], y);
        }
    }
}

simd_dispatch! {
    fn rmsnorm_d(x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) = rmsnorm_simd, scalar scalar::rmsnorm;
}
simd_dispatch! {
    fn layernorm_d(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32])
        = layernorm_simd, scalar scalar::layernorm;
}

fn check_rows(kernel: &'static str, x: &[f32], dim: usize, out: &[f32]) -> Result<(), KernelError> {
    check(
        kernel,
        dim > 0 && x.len().is_multiple_of(dim),
        "x is not whole rows of the weight's length",
    )?;
    check_len(kernel, "out", out.len(), x.len())
}

/// RMSNorm of each `w.len()`-long row of `x` into `out` (weight only, no bias).
pub fn rmsnorm(
    isa: Isa,
    x: &[f32],
    w: &[f32],
    eps: f32,
    out: &mut [f32],
) -> Result<(), KernelError> {
    check_rows("rmsnorm", x, w.len(), out)?;
    rmsnorm_d(isa, x, w, eps, out);
    Ok(())
}

/// LayerNorm of each `w.len()`-long row of `x` into `out` (weight and bias).
pub fn layernorm(
    isa: Isa,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    eps: f32,
    out: &mut [f32],
) -> Result<(), KernelError> {
    check_rows("layernorm", x, w.len(), out)?;
    check_len("layernorm", "bias", b.len(), w.len())?;
    layernorm_d(isa, x, w, b, eps, out);
    Ok(())
}
