//! Scaled dot-product attention with grouped KV heads: causal against a KV cache (decode
//! or prefill) or bidirectional (vision tower, M²Tok), with an optional key mask.
//!
//! Softmax is computed online (flash-attention style): keys are visited in blocks, the
//! running maximum and denominator are rescaled as the maximum grows, and the output row
//! itself is the accumulator, so no score buffer is needed.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check, check_len};
use crate::simd::{self, Simd};

/// Sizes of one attention call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnShape {
    /// Query positions in this call.
    pub n_q: usize,
    /// Key/value positions available.
    pub n_kv: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads; `heads` must be a multiple (query head `h` reads KV head
    /// `h / (heads / kv_heads)`).
    pub kv_heads: usize,
    /// Values per head.
    pub head_dim: usize,
}

/// Where key/value vectors lie: element `(pos, kv_head, d)` is at
/// `pos * pos_stride + kv_head * head_stride + d`, in both `k` and `v`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KvLayout {
    /// Elements between consecutive positions.
    pub pos_stride: usize,
    /// Elements between consecutive KV heads.
    pub head_stride: usize,
}

impl KvLayout {
    /// Positions of `[kv_heads × head_dim]` rows, one after another (`[pos][head][d]`).
    pub fn packed(shape: &AttnShape) -> Self {
        KvLayout {
            pos_stride: shape.kv_heads * shape.head_dim,
            head_stride: shape.head_dim,
        }
    }
}

/// The inputs of one attention call: queries (`[n_q, heads, head_dim]`), keys and values
/// (laid out as `kv` says), which keys each query sees, and the score scale (usually
/// `1/√head_dim`).
#[derive(Clone, Copy, Debug)]
pub struct AttnInputs<'a> {
    /// Queries.
    pub q: &'a [f32],
    /// Keys.
    pub k: &'a [f32],
    /// Values.
    pub v: &'a [f32],
    /// Where keys and values lie.
    pub kv: KvLayout,
    /// Which keys each query sees.
    pub vis: Visibility<'a>,
    /// Factor applied to every score.
    pub scale: f32,
}

/// Which keys each query may see.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Visibility<'a> {
    /// Every key (bidirectional).
    All,
    /// Query `i` sits at absolute position `offset + i` and sees keys `0 ..= offset + i`.
    Causal {
        /// Absolute position of the first query.
        offset: usize,
    },
    /// Like `All` or `Causal`, but only keys with `mask[j] == true` count.
    Masked {
        /// One flag per key position (`n_kv` long).
        mask: &'a [bool],
        /// `Some(offset)` for causal, `None` for bidirectional.
        causal_offset: Option<usize>,
    },
}

impl Visibility<'_> {
    /// Exclusive end of the keys query `i` may see, and its key mask.
    fn keys(&self, i: usize, n_kv: usize) -> (usize, Option<&[bool]>) {
        match *self {
            Visibility::All => (n_kv, None),
            Visibility::Causal { offset } => ((offset + i + 1).min(n_kv), None),
            Visibility::Masked {
                mask,
                causal_offset,
            } => {
                let end = causal_offset.map_or(n_kv, |o| (o + i + 1).min(n_kv));
                (end, Some(mask))
            }
        }
    }
}

/// Keys scored per online-softmax step.
const KEY_BLOCK: usize = 16;

/// Scalar twin: max-subtracted softmax in two passes, f64 scores.
pub mod scalar {
    use super::{AttnInputs, AttnShape};

    /// Reference attention; arguments as in [`super::attention`], already checked.
    /// Two passes over the keys (maximum, then weighted sum), no buffers.
    pub fn attention(shape: &AttnShape, inp: &AttnInputs<'_>, out: &mut [f32]) {
        let AttnInputs {
            q,
            k,
            v,
            kv,
            vis,
            scale,
        } = *inp;
        let d = shape.head_dim;
        let group = shape.heads / shape.kv_heads;
        for i in 0..shape.n_q {
            let (end, mask) = vis.keys(i, shape.n_kv);
            for h in 0..shape.heads {
                let g = h / group;
                let qh = &q[(i * shape.heads + h) * d..][..d];
                let score = |j: usize| -> f64 {
                    let kh = &k[j * kv.pos_stride + g * kv.head_stride..][..d];
                    let s: f64 = qh.iter().zip(kh).map(|(&a, &b)| a as f64 * b as f64).sum();
                    s * scale as f64
                };
                let visible = |j: usize| mask.is_none_or(|mk| mk[j]);
                let m = (0..end)
                    .filter(|&j| visible(j))
                    .map(score)
                    .fold(f64::NEG_INFINITY, f64::max);
                let oh = &mut out[(i * shape.heads + h) * d..][..d];
                oh.fill(0.0);
                if m == f64::NEG_INFINITY {
                    continue;
                }
                let mut sum = 0.0f64;
                for j in (0..end).filter(|&j| visible(j)) {
                    let p = (score(j) - m).exp();
                    sum += p;
                    let vh = &v[j * kv.pos_stride + g * kv.head_stride..][..d];
                    for (o, &x) in oh.iter_mut().zip(vh) {
                        *o += (p * x as f64) as f32;
                    }
                }
                for o in oh.iter_mut() {
                    *o = (*o as f64 / sum) as f32;
                }
            }
        }
    }
}

#[inline(always)]
fn attention_simd<S: Simd>(s: S, shape: &AttnShape, inp: &AttnInputs<'_>, out: &mut [f32]) {
    let AttnInputs {
        q,
        k,
        v,
        kv,
        vis,
        scale,
    } = *inp;
    let d = shape.head_dim;
    let group = shape.heads / shape.kv_heads;
    let mut scores = [0.0f32; KEY_BLOCK];
    let mut idx = [0usize; KEY_BLOCK];
    for i in 0..shape.n_q {
        let (end, mask) = vis.keys(i, shape.n_kv);
        for h in 0..shape.heads {
            let g = h / group;
            let qh = &q[(i * shape.heads + h) * d..][..d];
            let oh = &mut out[(i * shape.heads + h) * d..][..d];
            oh.fill(0.0);
            let mut m = f32::NEG_INFINITY;
            let mut denom = 0.0f32;
            let mut j = 0;
            while j < end {
                // Gather up to KEY_BLOCK visible keys and their scores.
                let mut nb = 0;
                let mut bmax = f32::NEG_INFINITY;
                while j < end && nb < KEY_BLOCK {
                    if mask.is_none_or(|mk| mk[j]) {
                        let kh = &k[j * kv.pos_stride + g * kv.head_stride..][..d];
                        let sc = simd::dot(s, qh, kh) * scale;
                        scores[nb] = sc;
                        idx[nb] = j;
                        bmax = bmax.max(sc);
                        nb += 1;
                    }
                    j += 1;
                }
                if nb == 0 {
                    continue;
                }
                let m_new = m.max(bmax);
                let corr = (m - m_new).exp();
                if corr != 1.0 {
                    simd::map_inplace!(s, oh, |x| s.mul(x, s.splat(corr)));
                }
                denom *= corr;
                m = m_new;
                // Exponentiate the block's scores in one vector pass where it fits.
                let sb = &mut scores[..nb];
                let mv = s.splat(m);
                simd::map_inplace!(s, sb, |x| simd::exp(s, s.sub(x, mv)));
                for (&p, &jj) in sb.iter().zip(&idx[..nb]) {
                    denom += p;
                    let vh = &v[jj * kv.pos_stride + g * kv.head_stride..][..d];
                    let pv = s.splat(p);
                    axpy(s, pv, vh, oh);
                }
            }
            if denom > 0.0 {
                let inv = s.splat(1.0 / denom);
                simd::map_inplace!(s, oh, |x| s.mul(x, inv));
            }
        }
    }
}

/// `y += a · x`.
#[inline(always)]
fn axpy<S: Simd>(s: S, a: S::V, x: &[f32], y: &mut [f32]) {
    let n = y.len();
    let l = S::LANES;
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside x and y (both of length n).
        unsafe {
            let r = s.fma(a, s.load(x.as_ptr().add(i)), s.load(y.as_ptr().add(i)));
            s.store(y.as_mut_ptr().add(i), r);
        }
        i += l;
    }
    if i < n {
        let r = s.fma(a, s.load_partial(&x[i..n]), s.load_partial(&y[i..]));
        s.store_partial(&mut y[i..], r);
    }
}

/// The argument checks both attention forms share: positive sizes, whole head groups,
/// `q`/`out` of `[n_q, heads, head_dim]`, `k`/`v` long enough for their layout, and a
/// mask of `n_kv` entries.
fn check_args(
    kernel: &'static str,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    out: &[f32],
) -> Result<(), KernelError> {
    check_inputs(kernel, shape, inp, Some(out.len()))
}

/// [`check_args`] with the output's length checked only when given.
fn check_inputs(
    kernel: &'static str,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    out_len: Option<usize>,
) -> Result<(), KernelError> {
    let AttnInputs {
        q, k, v, kv, vis, ..
    } = *inp;
    let AttnShape {
        n_q,
        n_kv,
        heads,
        kv_heads,
        head_dim,
    } = *shape;
    check(
        kernel,
        n_q > 0 && n_kv > 0 && head_dim > 0,
        "sizes must be positive",
    )?;
    check(
        kernel,
        kv_heads > 0 && heads.is_multiple_of(kv_heads),
        "heads must be a multiple of kv_heads",
    )?;
    let q_len = n_q.checked_mul(heads).and_then(|v| v.checked_mul(head_dim));
    check(
        kernel,
        q_len == Some(q.len()),
        "q is not [n_q, heads, head_dim]",
    )?;
    check(
        kernel,
        out_len.is_none_or(|n| q_len == Some(n)),
        "out is not [n_q, heads, head_dim]",
    )?;
    let last = (n_kv - 1)
        .checked_mul(kv.pos_stride)
        .and_then(|a| {
            (kv_heads - 1)
                .checked_mul(kv.head_stride)
                .and_then(|b| a.checked_add(b))
        })
        .and_then(|a| a.checked_add(head_dim));
    check(
        kernel,
        last.is_some_and(|e| e <= k.len()),
        "k is too short for n_kv and its layout",
    )?;
    check(
        kernel,
        last.is_some_and(|e| e <= v.len()),
        "v is too short for n_kv and its layout",
    )?;
    if let Visibility::Masked { mask, .. } = vis {
        check(kernel, mask.len() == n_kv, "mask must have n_kv entries")?;
    }
    Ok(())
}

simd_dispatch! {
    fn attention_d(
        shape: &AttnShape,
        inp: &AttnInputs<'_>,
        out: &mut [f32],
    ) = attention_simd, scalar scalar::attention;
}

/// Attention of `n_q` queries (`q`, `out`: `[n_q, heads, head_dim]`) over `n_kv` keys and
/// values laid out as `kv` says, scores scaled by `scale` (usually `1/√head_dim`).
/// A query with no visible key gets a zero output row.
pub fn attention(
    isa: Isa,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    out: &mut [f32],
) -> Result<(), KernelError> {
    check_args("attention", shape, inp, out)?;
    attention_d(isa, shape, inp, out);
    Ok(())
}

/// Scratch (f32 elements) that [`attention_gemm`] needs for `shape`.
pub fn gemm_scratch_len(shape: &AttnShape) -> usize {
    let group = shape.heads / shape.kv_heads.max(1);
    let rows = shape.n_q * group;
    let d = shape.head_dim;
    rows * d + 2 * shape.n_kv * d + rows * shape.n_kv + rows * d
}

/// The same attention as [`attention`], computed with matrix products: for each KV head,
/// the scores of all its query heads and positions are one product `Q·Kᵀ`, each row gets a
/// max-subtracted softmax over its visible keys (masked keys get exactly zero weight), and
/// the output is one product `P·V`. Much faster when many queries share the keys
/// (prefill, vision tower); `scratch` must hold [`gemm_scratch_len`] values.
pub fn attention_gemm(
    isa: Isa,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    out: &mut [f32],
    scratch: &mut [f32],
) -> Result<(), KernelError> {
    let mut product = |w: &crate::matmul::Matrix<'_>, x: &[f32], m: usize, y: &mut [f32]| {
        crate::matmul::matmul(isa, w, x, m, None, y)
    };
    attention_gemm_with(isa, shape, inp, out, scratch, &mut product)
}

/// A matrix product `y = x · wᵀ` for `m` rows of `x`, as [`crate::matmul::matmul`] computes
/// it; [`attention_gemm_with`] takes one so callers can supply threads or AMX.
pub type Product<'p> = dyn FnMut(&crate::matmul::Matrix<'_>, &[f32], usize, &mut [f32]) -> Result<(), KernelError>
    + 'p;

/// [`attention_gemm`] with the two products per KV head done by `product` (for example a
/// threaded or AMX product); everything else is the same code.
pub fn attention_gemm_with(
    isa: Isa,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    out: &mut [f32],
    scratch: &mut [f32],
    product: &mut Product<'_>,
) -> Result<(), KernelError> {
    check_args("attention_gemm", shape, inp, out)?;
    attention_gemm_heads(isa, shape, inp, 0..shape.kv_heads, out, scratch, product)
}

/// [`attention_gemm_with`] for the KV heads `kv_heads` only (so threads can split the
/// heads): `out` is `[n_q, kv_heads.len() · group · head_dim]`, the columns of the query
/// heads of those KV heads, which for all KV heads is the whole `[n_q, heads, head_dim]`.
pub fn attention_gemm_heads(
    isa: Isa,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    kv_heads: std::ops::Range<usize>,
    out: &mut [f32],
    scratch: &mut [f32],
    product: &mut Product<'_>,
) -> Result<(), KernelError> {
    const K: &str = "attention_gemm";
    check_inputs(K, shape, inp, None)?;
    check(
        K,
        kv_heads.end <= shape.kv_heads,
        "KV heads outside the shape",
    )?;
    let group = shape.heads / shape.kv_heads;
    let width = kv_heads.len() * group * shape.head_dim;
    check_len(K, "out", out.len(), shape.n_q * width)?;
    let AttnInputs {
        q,
        k,
        v,
        kv,
        vis,
        scale,
    } = *inp;
    crate::error::check_scratch(K, scratch.len(), gemm_scratch_len(shape))?;
    let AttnShape {
        n_q,
        n_kv,
        heads,
        head_dim: d,
        ..
    } = *shape;
    let first = kv_heads.start;
    let rows = n_q * group;
    let (qg, rest) = scratch.split_at_mut(rows * d);
    let (kg, rest) = rest.split_at_mut(n_kv * d);
    let (vt, rest) = rest.split_at_mut(n_kv * d);
    let (sc, rest) = rest.split_at_mut(rows * n_kv);
    let og = &mut rest[..rows * d];
    for g in kv_heads {
        // Row r = i * group + hh holds query position i of query head g * group + hh.
        for i in 0..n_q {
            for hh in 0..group {
                let h = g * group + hh;
                let src = &q[(i * heads + h) * d..][..d];
                let dst = &mut qg[(i * group + hh) * d..][..d];
                for (o, &x) in dst.iter_mut().zip(src) {
                    *o = x * scale;
                }
            }
        }
        for j in 0..n_kv {
            let base = j * kv.pos_stride + g * kv.head_stride;
            kg[j * d..(j + 1) * d].copy_from_slice(&k[base..base + d]);
            for (c, &x) in v[base..base + d].iter().enumerate() {
                vt[c * n_kv + j] = x;
            }
        }
        let km = crate::matmul::Matrix::f32(kg, n_kv, d)?;
        product(&km, qg, rows, sc)?;
        for r in 0..rows {
            let (end, mask) = vis.keys(r / group, n_kv);
            let row = &mut sc[r * n_kv..(r + 1) * n_kv];
            row[end..].fill(0.0);
            let live = &mut row[..end];
            if let Some(mk) = mask {
                for (s, &keep) in live.iter_mut().zip(mk) {
                    if !keep {
                        *s = f32::NEG_INFINITY;
                    }
                }
            }
            let max = live.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            if max == f32::NEG_INFINITY {
                live.fill(0.0);
                continue;
            }
            crate::softmax::softmax(isa, live);
            if let Some(mk) = mask {
                for (s, &keep) in live.iter_mut().zip(mk) {
                    if !keep {
                        *s = 0.0;
                    }
                }
                // Renormalise: the masked keys' tiny exp(-87) weights were removed.
                let sum: f32 = live.iter().sum();
                if sum > 0.0 {
                    let inv = 1.0 / sum;
                    live.iter_mut().for_each(|s| *s *= inv);
                }
            }
        }
        let vm = crate::matmul::Matrix::f32(vt, d, n_kv)?;
        product(&vm, sc, rows, og)?;
        for i in 0..n_q {
            for hh in 0..group {
                let h = (g - first) * group + hh;
                out[i * width + h * d..][..d].copy_from_slice(&og[(i * group + hh) * d..][..d]);
            }
        }
    }
    Ok(())
}
