//! Scalar twin of the matrix products: one element at a time, f64 accumulation.

use super::Matrix;

/// Reference `y = x · wᵀ (+ bias)`; shapes already checked by the caller.
pub fn matmul(w: &Matrix<'_>, x: &[f32], m: usize, bias: Option<&[f32]>, y: &mut [f32]) {
    let (n, k) = (w.rows(), w.cols());
    for i in 0..m {
        let xr = &x[i * k..(i + 1) * k];
        for j in 0..n {
            let mut acc = bias.map_or(0.0, |b| b[j] as f64);
            for (c, &xv) in xr.iter().enumerate() {
                acc += w.get(j, c) as f64 * xv as f64;
            }
            y[i * n + j] = acc as f32;
        }
    }
}

/// Reference: row `r` of `w` rounded to bfloat16.
pub fn row_to_bf16(w: &Matrix<'_>, r: usize, out: &mut [u16]) {
    for (c, o) in out.iter_mut().enumerate() {
        *o = crate::dtype::f32_to_bf16(w.get(r, c));
    }
}
