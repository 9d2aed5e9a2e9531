//! Rotary position embedding, "rotate half" form (Qwen2 / Hugging Face): the pair
//! `(x[i], x[i + d/2])` of each head is rotated by `pos · θ^(-2i/d)`.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check, check_len};
use crate::simd::{self, Simd};

/// Fills `cos`/`sin` (`[positions, head_dim / 2]`) for positions `0..positions`,
/// computing the frequencies in f32 as Hugging Face's `Qwen2RotaryEmbedding` does.
pub fn rope_tables(
    theta: f32,
    head_dim: usize,
    cos: &mut [f32],
    sin: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "rope_tables";
    check(
        K,
        head_dim >= 2 && head_dim.is_multiple_of(2),
        "head_dim must be even",
    )?;
    let half = head_dim / 2;
    check(
        K,
        cos.len().is_multiple_of(half),
        "cos is not whole positions",
    )?;
    check_len(K, "sin", sin.len(), cos.len())?;
    for (p, (cr, sr)) in cos
        .chunks_exact_mut(half)
        .zip(sin.chunks_exact_mut(half))
        .enumerate()
    {
        for i in 0..half {
            let inv_freq = 1.0 / theta.powf((2 * i) as f32 / head_dim as f32);
            let ang = p as f32 * inv_freq;
            cr[i] = (ang as f64).cos() as f32;
            sr[i] = (ang as f64).sin() as f32;
        }
    }
    Ok(())
}

/// Scalar twin.
pub mod scalar {
    /// Rotates every head of one position in place.
    pub fn rope(x: &mut [f32], head_dim: usize, cos: &[f32], sin: &[f32]) {
        let half = head_dim / 2;
        for h in x.chunks_exact_mut(head_dim) {
            let (a, b) = h.split_at_mut(half);
            for i in 0..half {
                let (x1, x2) = (a[i], b[i]);
                a[i] = x1 * cos[i] - x2 * sin[i];
                b[i] = x2 * cos[i] + x1 * sin[i];
            }
        }
    }
}

#[inline(always)]
fn rope_simd<S: Simd>(s: S, x: &mut [f32], head_dim: usize, cos: &[f32], sin: &[f32]) {
    let half = head_dim / 2;
    let l = S::LANES;
    for h in x.chunks_exact_mut(head_dim) {
        let (a, b) = h.split_at_mut(half);
        let mut i = 0;
        while i < half {
            let n = (half - i).min(l);
            let (x1, x2, c, sn) = if n == l {
                // SAFETY: [i, i + LANES) lies inside a, b, cos and sin (all of length half).
                unsafe {
                    (
                        s.load(a.as_ptr().add(i)),
                        s.load(b.as_ptr().add(i)),
                        s.load(cos.as_ptr().add(i)),
                        s.load(sin.as_ptr().add(i)),
                    )
                }
            } else {
                (
                    s.load_partial(&a[i..]),
                    s.load_partial(&b[i..]),
                    s.load_partial(&cos[i..half]),
                    s.load_partial(&sin[i..half]),
                )
            };
            let ya = s.sub(s.mul(x1, c), s.mul(x2, sn));
            let yb = s.fma(x1, sn, s.mul(x2, c));
            simd::store_slice(s, &mut a[i..i + n], ya);
            simd::store_slice(s, &mut b[i..i + n], yb);
            i += n;
        }
    }
}

simd_dispatch! {
    fn rope_d(x: &mut [f32], head_dim: usize, cos: &[f32], sin: &[f32]) = rope_simd, scalar scalar::rope;
}

/// Applies RoPE in place to `x` = `[heads, head_dim]` of one position, with that
/// position's `cos`/`sin` rows (`head_dim / 2` each, from [`rope_tables`]).
pub fn rope(
    isa: Isa,
    x: &mut [f32],
    head_dim: usize,
    cos: &[f32],
    sin: &[f32],
) -> Result<(), KernelError> {
    const K: &str = "rope";
    check(
        K,
        head_dim >= 2 && head_dim.is_multiple_of(2),
        "head_dim must be even",
    )?;
    check(K, x.len().is_multiple_of(head_dim), "x is not whole heads")?;
    check_len(K, "cos", cos.len(), head_dim / 2)?;
    check_len(K, "sin", sin.len(), head_dim / 2)?;
    rope_d(isa, x, head_dim, cos, sin);
    Ok(())
}
