//! Scaled dot-product attention with grouped KV heads: causal against a KV cache (decode
//! or prefill) or bidirectional (vision tower, M²Tok), with an optional key mask.
//!
//! Softmax is computed online (flash-attention style): keys are visited in blocks, the
//! running maximum and denominator are rescaled as the maximum grows, and the output row
//! itself is the accumulator, so no score buffer is needed.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check, check_len};
use crate::par::Par;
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

impl<'a> Visibility<'a> {
    /// The visibility of query `i` alone (as query 0 of a one-query call).
    fn of_query(&self, i: usize) -> Visibility<'a> {
        match *self {
            Visibility::All => Visibility::All,
            Visibility::Causal { offset } => Visibility::Causal { offset: offset + i },
            Visibility::Masked {
                mask,
                causal_offset,
            } => Visibility::Masked {
                mask,
                causal_offset: causal_offset.map(|o| o + i),
            },
        }
    }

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

/// Score rows (query position × head of a group) per block of [`attention_gemm_heads`].
const SCORE_ROWS: usize = 256;

/// Keys scored per online-softmax step.
const KEY_BLOCK: usize = 32;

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

/// Query heads of one KV group scored together: each key and value row is read once per
/// chunk of this many heads instead of once per head.
const HEAD_CHUNK: usize = 8;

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
    let mut scores = [[0.0f32; KEY_BLOCK]; HEAD_CHUNK];
    let mut idx = [0usize; KEY_BLOCK];
    let mut m = [f32::NEG_INFINITY; HEAD_CHUNK];
    let mut denom = [0.0f32; HEAD_CHUNK];
    for i in 0..shape.n_q {
        let (end, mask) = vis.keys(i, shape.n_kv);
        for g in 0..shape.kv_heads {
            let kv_off = g * kv.head_stride;
            let heads_end = (g + 1) * group;
            let mut h0 = g * group;
            while h0 < heads_end {
                let hc = HEAD_CHUNK.min(heads_end - h0);
                // Rows of this chunk's heads: query i, heads h0 .. h0 + hc, contiguous.
                let rows = (i * shape.heads + h0) * d..(i * shape.heads + h0 + hc) * d;
                let (qc, oc) = (&q[rows.clone()], &mut out[rows]);
                oc.fill(0.0);
                m[..hc].fill(f32::NEG_INFINITY);
                denom[..hc].fill(0.0);
                let mut j = 0;
                while j < end {
                    // Gather up to KEY_BLOCK visible keys.
                    let mut nb = 0;
                    while j < end && nb < KEY_BLOCK {
                        if mask.is_none_or(|mk| mk[j]) {
                            idx[nb] = j;
                            nb += 1;
                        }
                        j += 1;
                    }
                    if nb == 0 {
                        continue;
                    }
                    for (b, &jj) in idx[..nb].iter().enumerate() {
                        let kh = &k[jj * kv.pos_stride + kv_off..][..d];
                        for (hh, qh) in qc.chunks_exact(d).enumerate() {
                            scores[hh][b] = simd::dot(s, qh, kh) * scale;
                        }
                    }
                    for (hh, oh) in oc.chunks_exact_mut(d).enumerate() {
                        let sb = &mut scores[hh][..nb];
                        let bmax = block_max(s, sb);
                        let m_new = m[hh].max(bmax);
                        let corr = (m[hh] - m_new).exp();
                        if corr != 1.0 {
                            simd::map_inplace!(s, oh, |x| s.mul(x, s.splat(corr)));
                        }
                        denom[hh] *= corr;
                        m[hh] = m_new;
                        let mv = s.splat(m_new);
                        simd::map_inplace!(s, sb, |x| simd::exp(s, s.sub(x, mv)));
                        denom[hh] += simd::sum(s, sb);
                        weighted_rows(s, sb, &idx[..nb], v, kv.pos_stride, kv_off, oh);
                    }
                }
                for (hh, oh) in oc.chunks_exact_mut(d).enumerate() {
                    if denom[hh] > 0.0 {
                        let inv = s.splat(1.0 / denom[hh]);
                        simd::map_inplace!(s, oh, |x| s.mul(x, inv));
                    }
                }
                h0 += hc;
            }
        }
    }
}

/// Largest value of a score block (vector lanes, then the tail).
#[inline(always)]
fn block_max<S: Simd>(s: S, x: &[f32]) -> f32 {
    let l = S::LANES;
    let mut chunks = x.chunks_exact(l);
    let mut acc = s.splat(f32::NEG_INFINITY);
    for c in &mut chunks {
        // SAFETY: c holds LANES values.
        acc = s.max(acc, unsafe { s.load(c.as_ptr()) });
    }
    let mut m = s.reduce_max(acc);
    for &v in chunks.remainder() {
        m = m.max(v);
    }
    m
}

/// `out += Σ_b p[b] · v[idx[b] · stride + off ..][..out.len()]`, with four vectors of
/// `out` held in registers across all the rows (not stored back after each row, whose
/// store-to-load chain would bound the loop).
#[inline(always)]
fn weighted_rows<S: Simd>(
    s: S,
    p: &[f32],
    idx: &[usize],
    v: &[f32],
    stride: usize,
    off: usize,
    out: &mut [f32],
) {
    let d = out.len();
    let l = S::LANES;
    let mut c = 0;
    while c + 4 * l <= d {
        let o = out.as_mut_ptr();
        // SAFETY: [c, c + 4·LANES) lies inside `out`; each row `idx[b]·stride + off` has
        // `d` values inside `v` (checked by the caller's `check_inputs`), so columns
        // c .. c + 4·LANES of it are readable.
        unsafe {
            let (mut a0, mut a1, mut a2, mut a3) = (
                s.load(o.add(c)),
                s.load(o.add(c + l)),
                s.load(o.add(c + 2 * l)),
                s.load(o.add(c + 3 * l)),
            );
            for (&pb, &jj) in p.iter().zip(idx) {
                let row = v[jj * stride + off..][..d].as_ptr().add(c);
                let pv = s.splat(pb);
                a0 = s.fma(pv, s.load(row), a0);
                a1 = s.fma(pv, s.load(row.add(l)), a1);
                a2 = s.fma(pv, s.load(row.add(2 * l)), a2);
                a3 = s.fma(pv, s.load(row.add(3 * l)), a3);
            }
            s.store(o.add(c), a0);
            s.store(o.add(c + l), a1);
            s.store(o.add(c + 2 * l), a2);
            s.store(o.add(c + 3 * l), a3);
        }
        c += 4 * l;
    }
    if c < d {
        for (&pb, &jj) in p.iter().zip(idx) {
            let row = &v[jj * stride + off..][..d];
            axpy(s, s.splat(pb), &row[c..], &mut out[c..]);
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
/// values laid out as `kv` says, scores scaled by `scale` (usually `1/√head_dim`), query by
/// query. A query with no visible key gets a zero output row. On several threads the KV
/// heads (with their query heads) are split between them, each running the same per-query
/// code on its heads, so the result equals the one-thread result bit for bit. Best for
/// decode-sized calls, whose few queries make the matrix-product form
/// ([`attention_gemm`]) a poor fit.
pub fn attention(
    mut par: Par<'_>,
    isa: Isa,
    shape: &AttnShape,
    inp: &AttnInputs<'_>,
    out: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "attention";
    check_args(K, shape, inp, out)?;
    let t = par.threads().min(shape.kv_heads);
    if t <= 1 {
        attention_d(isa, shape, inp, out);
        return Ok(());
    }
    let group = shape.heads / shape.kv_heads;
    let d = shape.head_dim;
    let out_ptr = crate::pool::SendPtr(out.as_mut_ptr());
    let job = |ti: usize| {
        let gs = crate::pool::split_range(shape.kv_heads, t, 1, ti);
        if gs.is_empty() {
            return;
        }
        let sub = AttnShape {
            n_q: 1,
            n_kv: shape.n_kv,
            heads: gs.len() * group,
            kv_heads: gs.len(),
            head_dim: d,
        };
        let off = gs.start * inp.kv.head_stride;
        for i in 0..shape.n_q {
            let q0 = (i * shape.heads + gs.start * group) * d;
            let len = sub.heads * d;
            let one = AttnInputs {
                q: &inp.q[q0..q0 + len],
                k: &inp.k[off..],
                v: &inp.v[off..],
                kv: inp.kv,
                vis: inp.vis.of_query(i),
                scale: inp.scale,
            };
            // SAFETY: rows q0 .. q0 + len of `out` (checked to be [n_q, heads, d]) hold
            // query i's heads of KV heads `gs`, which only this thread writes.
            let o = unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(q0), len) };
            // The sub-call's keys lie inside the checked ones: its last row ends at
            // (n_kv - 1)·pos_stride + (gs.end - 1)·head_stride + d.
            attention_d(isa, &sub, &one, o);
        }
    };
    par.run(K, &job)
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
        crate::matmul::matmul(Par::Seq, isa, w, x, m, None, y)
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
        }
        // Vᵀ in blocks of 16 keys: each output row segment is one cache line, and the
        // 16 source rows stay in L1 (a key-at-a-time scatter touched d lines per key).
        for j0 in (0..n_kv).step_by(16) {
            let j1 = (j0 + 16).min(n_kv);
            for c in 0..d {
                let dst = &mut vt[c * n_kv + j0..c * n_kv + j1];
                for (o, j) in dst.iter_mut().zip(j0..j1) {
                    *o = v[j * kv.pos_stride + g * kv.head_stride + c];
                }
            }
        }
        let km = crate::matmul::Matrix::f32(kg, n_kv, d)?;
        let vm = crate::matmul::Matrix::f32(vt, d, n_kv)?;
        // Query positions in blocks whose scores stay in L2 through the product, the
        // softmax's passes and P·V (all of a prefill's scores are ~3 MB per KV head).
        let block = (SCORE_ROWS / group).max(1);
        for i0 in (0..n_q).step_by(block) {
            let (r0, r1) = (i0 * group, (i0 + block).min(n_q) * group);
            let sb = &mut sc[..(r1 - r0) * n_kv];
            product(&km, &qg[r0 * d..r1 * d], r1 - r0, sb)?;
            for (r, row) in (r0..r1).zip(sb.chunks_exact_mut(n_kv)) {
                let (end, mask) = vis.keys(r / group, n_kv);
                row[end..].fill(0.0);
                let live = &mut row[..end];
                if let Some(mk) = mask {
                    for (s, &keep) in live.iter_mut().zip(mk) {
                        if !keep {
                            *s = f32::NEG_INFINITY;
                        }
                    }
                }
                if live.is_empty() || mask.is_some_and(|mk| !mk[..end].contains(&true)) {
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
                    let sum = crate::elementwise::sum(isa, live);
                    if sum > 0.0 {
                        crate::elementwise::scale_inplace(isa, live, 1.0 / sum);
                    }
                }
            }
            product(&vm, sb, r1 - r0, &mut og[r0 * d..r1 * d])?;
        }
        for i in 0..n_q {
            for hh in 0..group {
                let h = (g - first) * group + hh;
                out[i * width + h * d..][..d].copy_from_slice(&og[(i * group + hh) * d..][..d]);
            }
        }
    }
    Ok(())
}
