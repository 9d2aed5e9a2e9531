//! Qwen2 decoder layers (Hugging Face `Qwen2ForCausalLM`) over a preallocated KV cache.
//!
//! Per layer: `h = x + o(attn(rope(q), rope(k), v))` with q/k/v biases, grouped-query
//! attention, causal plus a key mask (pads); `x = h + down(silu(gate(n(h))) · up(n(h)))`.
//! Positions are absolute slots of the cache; a call processes `n` new positions starting
//! at `start` and sees every earlier cached position.

use crate::blocks::{AttentionNames, AttentionProjections, GatedMlp, Linear, Linears, vector};
use crate::compute::Compute;
use crate::error::{Result, RuntimeError};
use m2tok_kernels::attention::{AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::{Matrix, elementwise, norm, rope};
use m2tok_weights::{ModelFile, Qwen2Config};

struct Layer<'a> {
    ln1: &'a [f32],
    attn: AttentionProjections<'a>,
    ln2: &'a [f32],
    mlp: GatedMlp<'a>,
}

/// The language model's weights, borrowed from the model file.
pub struct Qwen2<'a> {
    /// The config read from the file.
    pub cfg: Qwen2Config,
    /// `[vocab, hidden]` token embeddings.
    pub embed: Matrix<'a>,
    /// `[vocab, hidden]` output matrix (the embeddings when tied).
    pub lm_head: Matrix<'a>,
    layers: Vec<Layer<'a>>,
    final_norm: &'a [f32],
}

crate::arena_buffers! {
    /// The buffers one LM call uses, borrowed from the policy's arena: `n` rows of each
    /// activation for a call over `n` positions, and the KV cache.
    pub struct LmBuffers / LmHandles {
        /// `[n, hidden]` residual stream (input embeddings in, hidden states out).
        x: f32,
        /// `[n, hidden]` normalised residual, then each sublayer's output.
        xn: f32,
        /// `[n, heads · head_dim]` queries (RoPE applied).
        q: f32,
        /// `[n, heads · head_dim]` attention output.
        a: f32,
        /// `[n, intermediate]` MLP gate, then `silu(gate) · up`.
        g: f32,
        /// `[n, intermediate]` MLP up product.
        u: f32,
        /// Attention scratch for the longest call ([`Qwen2::attn_scratch_len`]).
        attn: f32,
        /// `[layers, positions, kv_heads · head_dim]` keys (RoPE applied).
        k_cache: f32,
        /// `[layers, positions, kv_heads · head_dim]` values.
        v_cache: f32,
        /// `[positions, head_dim / 2]` RoPE cosines.
        rope_cos: f32,
        /// `[positions, head_dim / 2]` RoPE sines.
        rope_sin: f32,
        /// `[hidden]` the final-norm hidden state of the call's last position.
        hidden: f32,
    }
}

impl<'a> Qwen2<'a> {
    /// Loads every tensor of the LM (Hugging Face names), checking shapes.
    pub fn load(f: &'a ModelFile, cfg: Qwen2Config) -> Result<Self> {
        let (h, q, kv, i) = (
            cfg.hidden,
            cfg.heads * cfg.head_dim,
            cfg.kv_heads * cfg.head_dim,
            cfg.intermediate,
        );
        let embed_t = f.tensor("model.embed_tokens.weight")?;
        embed_t.expect_shape(&[cfg.vocab, h])?;
        let embed = embed_t.matrix()?;
        let lm_head = if cfg.tied_embeddings {
            embed
        } else {
            let t = f.tensor("lm_head.weight")?;
            t.expect_shape(&[cfg.vocab, h])?;
            t.matrix()?
        };
        let mut layers = Vec::with_capacity(cfg.layers);
        for l in 0..cfg.layers {
            let p = format!("model.layers.{l}");
            layers.push(Layer {
                ln1: vector(f, &format!("{p}.input_layernorm.weight"), h)?,
                attn: AttentionProjections::load(
                    f,
                    &format!("{p}.self_attn"),
                    AttentionNames::QWEN2,
                    h,
                    q,
                    kv,
                    h,
                )?,
                ln2: vector(f, &format!("{p}.post_attention_layernorm.weight"), h)?,
                mlp: GatedMlp::load(f, &format!("{p}.mlp"), h, i, h)?,
            });
        }
        Ok(Qwen2 {
            final_norm: vector(f, "model.norm.weight", h)?,
            cfg,
            embed,
            lm_head,
            layers,
        })
    }

    /// Attention scratch for `n` queries over up to `positions` keys on `threads` threads.
    pub fn attn_scratch_len(&self, n: usize, positions: usize, threads: usize) -> usize {
        Compute::attention_scratch_len(&self.attn_shape(n, positions), threads)
    }

    /// AMX scratch each thread's attention products need (`n` queries, `positions` keys).
    pub fn attn_amx_len(&self, n: usize, positions: usize) -> usize {
        Compute::attention_amx_len(&self.attn_shape(n, positions))
    }

    fn attn_shape(&self, n_q: usize, n_kv: usize) -> AttnShape {
        AttnShape {
            n_q,
            n_kv,
            heads: self.cfg.heads,
            kv_heads: self.cfg.kv_heads,
            head_dim: self.cfg.head_dim,
        }
    }

    /// Bytes of weights one decode step reads (every layer, plus `logit_rows` rows of the
    /// output matrix).
    pub fn decode_bytes(&self, logit_rows: usize) -> usize {
        let per_row = self.lm_head.bytes() / self.lm_head.rows().max(1);
        self.weight_bytes() + logit_rows * per_row
    }

    /// Writes the embedding of token `id` into `out` (`hidden` values).
    pub fn embed_token(&self, id: u32, out: &mut [f32]) -> Result<()> {
        if id as usize >= self.embed.rows() {
            return Err(RuntimeError::WrongModel(format!(
                "token id {id} outside the {} embeddings",
                self.embed.rows()
            )));
        }
        self.embed
            .row_to_f32(id as usize, &mut out[..self.cfg.hidden]);
        Ok(())
    }

    /// Runs every layer on `n` new positions `start .. start + n` whose input embeddings
    /// are in `b.x`, then the final norm of the last one into `b.hidden`; leaves the last
    /// layer's output (before the final norm) in `b.x` and the new keys/values in the
    /// cache. `visible` (`[positions]`, the cache's capacity) is `false` for pads, which
    /// no query attends to. `causal`: each new position sees the ones before it; false:
    /// the `n` new positions attend to each other both ways (a block: each sees every
    /// visible earlier position and every block position), as parallel decoding runs the
    /// answer.
    pub fn forward(
        &self,
        c: &mut Compute,
        b: &mut LmBuffers<'_>,
        visible: &[bool],
        start: usize,
        n: usize,
        causal: bool,
    ) -> Result<()> {
        let cfg = &self.cfg;
        let end = start + n;
        let positions = visible.len();
        let kv_len = cfg.layers * positions * cfg.kv_heads * cfg.head_dim;
        if n == 0 || end > positions {
            return Err(RuntimeError::WrongSize {
                what: "LM positions",
                got: end,
                expected: positions,
            });
        }
        if b.k_cache.len() < kv_len || b.v_cache.len() < kv_len {
            return Err(RuntimeError::WrongSize {
                what: "KV cache values",
                got: b.k_cache.len().min(b.v_cache.len()),
                expected: kv_len,
            });
        }
        let (h, hd) = (cfg.hidden, cfg.head_dim);
        let (qw, kvw) = (cfg.heads * hd, cfg.kv_heads * hd);
        let half = hd / 2;
        let stride = positions * kvw;
        let scale = 1.0 / (hd as f32).sqrt();
        for (l, layer) in self.layers.iter().enumerate() {
            let x = &mut b.x[..n * h];
            let xn = &mut b.xn[..n * h];
            norm::rmsnorm(c.isa(), x, layer.ln1, cfg.rms_eps, xn)?;
            let kc = &mut b.k_cache[l * stride..(l + 1) * stride];
            let vc = &mut b.v_cache[l * stride..(l + 1) * stride];
            let (k_new, v_new) = (
                &mut kc[start * kvw..end * kvw],
                &mut vc[start * kvw..end * kvw],
            );
            layer.attn.project(c, xn, n, [b.q, k_new, v_new])?;
            for i in 0..n {
                let p = start + i;
                let (cs, sn) = (
                    &b.rope_cos[p * half..(p + 1) * half],
                    &b.rope_sin[p * half..(p + 1) * half],
                );
                rope::rope(c.isa(), &mut b.q[i * qw..(i + 1) * qw], hd, cs, sn)?;
                rope::rope(c.isa(), &mut kc[p * kvw..(p + 1) * kvw], hd, cs, sn)?;
            }
            let shape = self.attn_shape(n, end);
            let inp = AttnInputs {
                q: &b.q[..n * qw],
                k: &kc[..end * kvw],
                v: &vc[..end * kvw],
                kv: KvLayout::packed(&shape),
                vis: Visibility::Masked {
                    mask: &visible[..end],
                    causal_offset: causal.then_some(start),
                },
                scale,
            };
            let need = Compute::attention_scratch_len(&shape, c.threads());
            c.attention(&shape, &inp, &mut b.a[..n * qw], &mut b.attn[..need])?;
            layer.attn.o.forward(c, b.a, n, xn)?;
            elementwise::add_inplace(c.isa(), x, xn)?;
            norm::rmsnorm(c.isa(), x, layer.ln2, cfg.rms_eps, xn)?;
            layer.mlp.forward_in_place(c, xn, n, b.g, b.u)?;
            elementwise::add_inplace(c.isa(), x, xn)?;
        }
        let last = &b.x[(n - 1) * cfg.hidden..n * cfg.hidden];
        norm::rmsnorm(c.isa(), last, self.final_norm, cfg.rms_eps, b.hidden)?;
        Ok(())
    }

    /// The final norm of row `i` of the last [`Qwen2::forward`]'s positions (still in
    /// `b.x`) into `b.hidden`: the same arithmetic `forward` applies to its last row.
    pub fn final_norm_row(&self, c: &Compute, b: &mut LmBuffers<'_>, i: usize) -> Result<()> {
        let h = self.cfg.hidden;
        let row = b.x.get(i * h..(i + 1) * h).ok_or(RuntimeError::WrongSize {
            what: "LM rows",
            got: i + 1,
            expected: b.x.len() / h.max(1),
        })?;
        norm::rmsnorm(c.isa(), row, self.final_norm, self.cfg.rms_eps, b.hidden)?;
        Ok(())
    }

    /// Logits of the output rows `first .. first + out.len()` for one normalised hidden
    /// state (only the rows a position may produce are computed).
    pub fn logits(
        &self,
        c: &mut Compute,
        hidden: &[f32],
        first: usize,
        out: &mut [f32],
    ) -> Result<()> {
        let rows = self.lm_head.row_range(first, out.len())?;
        c.matmul(&rows, hidden, 1, None, out)
    }
}

impl<'a> Linears<'a> for Qwen2<'a> {
    fn each_linear(&self, f: &mut dyn FnMut(&Linear<'a>)) {
        for l in &self.layers {
            l.attn.layers().into_iter().for_each(&mut *f);
            l.mlp.layers().into_iter().for_each(&mut *f);
        }
    }
    fn each_linear_mut(&mut self, f: &mut dyn FnMut(&mut Linear<'a>) -> Result<()>) -> Result<()> {
        for l in &mut self.layers {
            l.attn.layers_mut().into_iter().try_for_each(&mut *f)?;
            l.mlp.layers_mut().into_iter().try_for_each(&mut *f)?;
        }
        Ok(())
    }
}
