//! Numerically stable softmax over a row, in place.

use crate::dispatch::simd_dispatch;
use crate::simd::{self, Simd};

/// Scalar twin.
pub mod scalar {
    /// Softmax with a running maximum: one pass keeps `(max, Σ e^(x-max))`, rescaling the
    /// sum whenever the maximum grows; a second pass writes the probabilities.
    pub fn softmax(x: &mut [f32]) {
        let mut m = f32::NEG_INFINITY;
        let mut sum = 0.0f64;
        for &v in x.iter() {
            if v > m {
                sum *= ((m - v) as f64).exp();
                m = v;
            }
            sum += ((v - m) as f64).exp();
        }
        let inv = 1.0 / sum;
        for v in x.iter_mut() {
            *v = (((*v - m) as f64).exp() * inv) as f32;
        }
    }
}

#[inline(always)]
fn softmax_simd<S: Simd>(s: S, x: &mut [f32]) {
    if x.is_empty() {
        return;
    }
    let l = S::LANES;
    let mut mv = s.splat(f32::NEG_INFINITY);
    let mut chunks = x.chunks_exact(l);
    for c in &mut chunks {
        // SAFETY: c has LANES elements.
        mv = s.max(mv, unsafe { s.load(c.as_ptr()) });
    }
    let m = chunks
        .remainder()
        .iter()
        .fold(s.reduce_max(mv), |a, &b| a.max(b));
    let mvec = s.splat(m);
    simd::map_inplace!(s, x, |v| simd::exp(s, s.sub(v, mvec)));
    let inv = 1.0 / simd::sum(s, x);
    let iv = s.splat(inv);
    simd::map_inplace!(s, x, |v| s.mul(v, iv));
}

simd_dispatch! {
    /// Softmax of `x` in place (max-subtracted; an empty row is left as is).
    pub fn softmax(x: &mut [f32]) = softmax_simd, scalar scalar::softmax;
}
