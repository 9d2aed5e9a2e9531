//! Attention on the path [`super::paths::attention_path`] picks, on the pool's threads.

use super::Compute;
use super::paths::{self, AMX_MIN_ROWS, AttentionPath};
use crate::error::Result;
use m2tok_kernels::attention::{self, AttnInputs, AttnShape};
use m2tok_kernels::matmul::{self, amx};
use m2tok_kernels::pool::{SendPtr, split_range};
use m2tok_kernels::{KernelError, Matrix, Par};
use std::sync::atomic::{AtomicBool, Ordering};

impl Compute {
    /// Attention scratch (f32) that [`Compute::attention`] needs for `shape` on `threads`
    /// threads: per thread, the per-head buffers and the output columns of its share of
    /// the KV heads (zero for the per-query path).
    pub fn attention_scratch_len(shape: &AttnShape, threads: usize) -> usize {
        match paths::attention_path(shape.n_q, false) {
            AttentionPath::Gemm => {
                let t = threads.max(1);
                t * part_len(shape, t)
            }
            AttentionPath::PerQuery => 0,
        }
    }

    /// `out = attention(inp)` (`[n_q, heads · head_dim]`) on the pool, on the path the
    /// table picks. Matrix-product attention splits the KV heads between the threads, and
    /// each head's two products go through AMX when it is on (scores and probabilities
    /// then round to bfloat16, like every AMX product); the per-query path equals the
    /// one-thread kernel bit for bit. `scratch` must hold
    /// [`Compute::attention_scratch_len`] for the pool's threads.
    pub fn attention(
        &mut self,
        shape: &AttnShape,
        inp: &AttnInputs<'_>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<()> {
        const K: &str = "attention (matrix products)";
        let isa = self.isa;
        if paths::attention_path(shape.n_q, self.rows_exact) == AttentionPath::PerQuery {
            return Ok(attention::attention(self.par(), isa, shape, inp, out)?);
        }
        let t = self.threads().min(shape.kv_heads).max(1);
        let part = part_len(shape, t);
        let need = t * part;
        let row = shape.heads * shape.head_dim;
        if scratch.len() < need || out.len() < shape.n_q * row {
            let (what, got, expected) = if scratch.len() < need {
                ("scratch", scratch.len(), need)
            } else {
                ("out", out.len(), shape.n_q * row)
            };
            return Err(KernelError::Len {
                kernel: K,
                what,
                got,
                expected,
            }
            .into());
        }
        let amx_each = Compute::attention_amx_len(shape);
        let amx = match self.amx.as_mut() {
            Some(a) if a.len() >= t * amx_each => Some(SendPtr(a.as_mut_ptr())),
            _ => None,
        };
        let scr = SendPtr(scratch.as_mut_ptr());
        let failed = AtomicBool::new(false);
        let group = shape.heads / shape.kv_heads;
        let job = |i: usize| {
            if i >= t {
                return;
            }
            let heads = split_range(shape.kv_heads, t, 1, i);
            if heads.is_empty() {
                return;
            }
            // SAFETY: thread i uses only part i of the scratch buffers, which hold t parts.
            let (mine, mut amx_mine) = unsafe {
                (
                    std::slice::from_raw_parts_mut(scr.get().add(i * part), part),
                    amx.map(|a| {
                        std::slice::from_raw_parts_mut(a.get().add(i * amx_each), amx_each)
                    }),
                )
            };
            let (work, compact) = mine.split_at_mut(attention::gemm_scratch_len(shape));
            let mut product = |w: &Matrix<'_>, x: &[f32], m: usize, y: &mut [f32]| match amx_mine
                .as_deref_mut()
            {
                Some(a) if m >= AMX_MIN_ROWS => {
                    amx::matmul(Par::Seq, isa, amx::AmxWeights::Expand(w), x, m, None, y, a)
                }
                _ => matmul::matmul(Par::Seq, isa, w, x, m, None, y),
            };
            let width = heads.len() * group * shape.head_dim;
            let r = attention::attention_gemm_heads(
                isa,
                shape,
                inp,
                heads,
                &mut compact[..shape.n_q * width],
                work,
                &mut product,
            );
            if r.is_err() {
                failed.store(true, Ordering::Relaxed);
            }
        };
        self.par().run(K, &job)?;
        if failed.into_inner() {
            return Err(KernelError::Shape {
                kernel: K,
                reason: "shapes or scratch do not fit the attention",
            }
            .into());
        }
        // Each thread's output columns are one contiguous run per query row.
        let out = &mut out[..shape.n_q * row];
        for i in 0..t {
            let heads = split_range(shape.kv_heads, t, 1, i);
            let width = heads.len() * group * shape.head_dim;
            let at = heads.start * group * shape.head_dim;
            let compact =
                &scratch[i * part + attention::gemm_scratch_len(shape)..][..shape.n_q * width];
            for (q, src) in compact
                .chunks_exact(width.max(1))
                .enumerate()
                .take(shape.n_q)
            {
                out[q * row + at..q * row + at + width].copy_from_slice(src);
            }
        }
        Ok(())
    }
}

/// One thread's scratch of the matrix-product path on `threads` threads.
fn part_len(shape: &AttnShape, threads: usize) -> usize {
    let group = shape.heads / shape.kv_heads.max(1);
    let heads_each = shape.kv_heads.div_ceil(threads);
    attention::gemm_scratch_len(shape) + shape.n_q * heads_each * group * shape.head_dim
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compute::ComputeNeeds;
    use crate::compute::tests::values;
    use m2tok_kernels::Isa;
    use m2tok_kernels::attention::{KvLayout, Visibility};

    /// The threaded attention (KV heads split over the pool, outputs merged) against the
    /// one-thread kernels: bit-equal without AMX, close with it; both paths.
    #[test]
    fn threaded_attention_matches_the_kernel() {
        let isa = Isa::detect();
        for (n_q, n_kv, heads, kv_heads, d, causal) in [
            (37, 37, 6, 3, 24, true),
            (40, 45, 14, 2, 64, true),
            (33, 33, 5, 5, 72, false),
            (3, 45, 14, 2, 64, true),
        ] {
            let shape = AttnShape {
                n_q,
                n_kv,
                heads,
                kv_heads,
                head_dim: d,
            };
            let q = values(n_q * heads * d, 1);
            let k = values(n_kv * kv_heads * d, 2);
            let v = values(n_kv * kv_heads * d, 3);
            let mask: Vec<bool> = (0..n_kv).map(|j| j % 7 != 3).collect();
            let vis = if causal {
                Visibility::Masked {
                    mask: &mask,
                    causal_offset: Some(n_kv - n_q),
                }
            } else {
                Visibility::All
            };
            let inp = AttnInputs {
                q: &q,
                k: &k,
                v: &v,
                kv: KvLayout::packed(&shape),
                vis,
                scale: 1.0 / (d as f32).sqrt(),
            };
            let mut want = vec![0.0; n_q * heads * d];
            if paths::attention_path(n_q, false) == AttentionPath::Gemm {
                let mut s1 = vec![0.0; attention::gemm_scratch_len(&shape)];
                attention::attention_gemm(isa, &shape, &inp, &mut want, &mut s1).unwrap();
            } else {
                attention::attention(Par::Seq, isa, &shape, &inp, &mut want).unwrap();
            }
            for amx_on in [false, true] {
                let mut c = Compute::new(isa, 2).unwrap();
                let needs = ComputeNeeds {
                    rows: 0,
                    depth: 0,
                    attention_amx: Compute::attention_amx_len(&shape),
                };
                if amx_on && !m2tok_kernels::cpu::require("amx", c.enable_amx(&needs)) {
                    continue;
                }
                let mut got = vec![f32::NAN; n_q * heads * d];
                let mut s2 = vec![0.0; Compute::attention_scratch_len(&shape, 2)];
                c.attention(&shape, &inp, &mut got, &mut s2).unwrap();
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                if amx_on && paths::attention_path(n_q, false) == AttentionPath::Gemm {
                    assert!(worst < 3e-2, "{shape:?} AMX: max abs error {worst}");
                } else {
                    assert_eq!(worst, 0.0, "{shape:?}: threaded result differs");
                    assert!(got.iter().all(|x| x.is_finite()));
                }
            }
            // Too little scratch is an error, not a panic or a silent fallback.
            if paths::attention_path(n_q, false) == AttentionPath::Gemm {
                let mut c = Compute::new(isa, 2).unwrap();
                let mut got = vec![0.0; n_q * heads * d];
                let mut short = vec![0.0; Compute::attention_scratch_len(&shape, 2) - 1];
                assert!(c.attention(&shape, &inp, &mut got, &mut short).is_err());
            }
        }
    }
}
