//! Qwen2 decoder layers (Hugging Face `Qwen2ForCausalLM`) over a preallocated KV cache.
//!
//! Per layer: `h = x + o(attn(rope(q), rope(k), v))` with q/k/v biases, grouped-query
//! attention, causal plus a key mask (pads); `x = h + down(silu(gate(n(h))) · up(n(h)))`.
//! Positions are absolute slots of the cache; a call processes `n` new positions starting
//! at `start` and sees every earlier cached position.

use super::linear::{Compute, Linear, vector};
use crate::error::{Result, RuntimeError};
use m2tok_kernels::attention::{self, AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::{Matrix, activation, elementwise, norm, rope};
use m2tok_weights::{ModelFile, Qwen2Config};

/// Queries from which attention runs as matrix products.
const GEMM_ATTN_MIN: usize = 8;

struct Layer<'a> {
    ln1: &'a [f32],
    q: Linear<'a>,
    k: Linear<'a>,
    v: Linear<'a>,
    o: Linear<'a>,
    ln2: &'a [f32],
    gate: Linear<'a>,
    up: Linear<'a>,
    down: Linear<'a>,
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

/// The buffers one LM call uses, borrowed from the policy's arena. `n` rows each.
pub struct LmBuffers<'b> {
    /// `[n, hidden]` residual stream (input embeddings in, hidden states out).
    pub x: &'b mut [f32],
    /// `[n, hidden]`.
    pub xn: &'b mut [f32],
    /// `[n, heads · head_dim]`.
    pub q: &'b mut [f32],
    /// `[n, heads · head_dim]` attention output.
    pub a: &'b mut [f32],
    /// `[n, intermediate]`.
    pub g: &'b mut [f32],
    /// `[n, intermediate]`.
    pub u: &'b mut [f32],
    /// Attention GEMM scratch for the longest call.
    pub attn: &'b mut [f32],
}

/// The KV cache and what each cached position may be seen by.
pub struct KvCache<'b> {
    /// `[layers, positions, kv_heads · head_dim]` keys (RoPE applied).
    pub k: &'b mut [f32],
    /// Same layout, values.
    pub v: &'b mut [f32],
    /// `[positions]`: `false` for pads, which no query attends to.
    pub visible: &'b [bool],
    /// `cos`/`sin` tables, `[positions, head_dim / 2]`.
    pub cos: &'b [f32],
    /// See `cos`.
    pub sin: &'b [f32],
    /// Cache capacity in positions.
    pub positions: usize,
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
            let lin = |n: &str, o: usize, inp: usize, b: bool| {
                Linear::load(f, &format!("{p}.{n}"), o, inp, b)
            };
            layers.push(Layer {
                ln1: vector(f, &format!("{p}.input_layernorm.weight"), h)?,
                q: lin("self_attn.q_proj", q, h, true)?,
                k: lin("self_attn.k_proj", kv, h, true)?,
                v: lin("self_attn.v_proj", kv, h, true)?,
                o: lin("self_attn.o_proj", h, q, false)?,
                ln2: vector(f, &format!("{p}.post_attention_layernorm.weight"), h)?,
                gate: lin("mlp.gate_proj", i, h, false)?,
                up: lin("mlp.up_proj", i, h, false)?,
                down: lin("mlp.down_proj", h, i, false)?,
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

    /// Lays every layer's product weights out as AMX tiles ([`Linear::pack_for_amx`]) for
    /// prefill; decode keeps reading the file's weights. Returns the bytes added.
    pub fn pack_for_amx(
        &mut self,
        pool: &mut m2tok_kernels::pool::ThreadPool,
        isa: m2tok_kernels::Isa,
    ) -> Result<usize> {
        let mut bytes = 0;
        for l in &mut self.layers {
            for lin in [
                &mut l.q,
                &mut l.k,
                &mut l.v,
                &mut l.o,
                &mut l.gate,
                &mut l.up,
                &mut l.down,
            ] {
                bytes += lin.pack_for_amx(pool, isa)?;
            }
        }
        Ok(bytes)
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
        self.layers
            .iter()
            .map(|l| {
                [&l.q, &l.k, &l.v, &l.o, &l.gate, &l.up, &l.down]
                    .iter()
                    .map(|x| x.w.bytes())
                    .sum::<usize>()
            })
            .sum::<usize>()
            + logit_rows * per_row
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
    /// are in `b.x`; leaves the last layer's output (before the final norm) in `b.x` and
    /// the new keys/values in the cache.
    pub fn forward(
        &self,
        c: &mut Compute,
        b: &mut LmBuffers<'_>,
        cache: &mut KvCache<'_>,
        start: usize,
        n: usize,
    ) -> Result<()> {
        let cfg = &self.cfg;
        let end = start + n;
        if n == 0 || end > cache.positions {
            return Err(RuntimeError::WrongSize {
                what: "LM positions",
                got: end,
                expected: cache.positions,
            });
        }
        let (h, hd) = (cfg.hidden, cfg.head_dim);
        let (qw, kvw, iw) = (cfg.heads * hd, cfg.kv_heads * hd, cfg.intermediate);
        let half = hd / 2;
        let stride = cache.positions * kvw;
        let scale = 1.0 / (hd as f32).sqrt();
        for (l, layer) in self.layers.iter().enumerate() {
            let x = &mut b.x[..n * h];
            let xn = &mut b.xn[..n * h];
            norm::rmsnorm(c.isa, x, layer.ln1, cfg.rms_eps, xn)?;
            layer.q.forward(c, xn, n, b.q)?;
            let kc = &mut cache.k[l * stride..(l + 1) * stride];
            let vc = &mut cache.v[l * stride..(l + 1) * stride];
            layer.k.forward(c, xn, n, &mut kc[start * kvw..end * kvw])?;
            layer.v.forward(c, xn, n, &mut vc[start * kvw..end * kvw])?;
            for i in 0..n {
                let p = start + i;
                let (cs, sn) = (
                    &cache.cos[p * half..(p + 1) * half],
                    &cache.sin[p * half..(p + 1) * half],
                );
                rope::rope(c.isa, &mut b.q[i * qw..(i + 1) * qw], hd, cs, sn)?;
                rope::rope(c.isa, &mut kc[p * kvw..(p + 1) * kvw], hd, cs, sn)?;
            }
            let shape = self.attn_shape(n, end);
            let inp = AttnInputs {
                q: &b.q[..n * qw],
                k: &kc[..end * kvw],
                v: &vc[..end * kvw],
                kv: KvLayout::packed(&shape),
                vis: Visibility::Masked {
                    mask: &cache.visible[..end],
                    causal_offset: Some(start),
                },
                scale,
            };
            let a = &mut b.a[..n * qw];
            if n >= GEMM_ATTN_MIN {
                let need = Compute::attention_scratch_len(&shape, c.pool.threads());
                c.attention(&shape, &inp, a, &mut b.attn[..need])?;
            } else {
                attention::attention_par(&mut c.pool, c.isa, &shape, &inp, a)?;
            }
            layer.o.forward(c, a, n, xn)?;
            elementwise::add_inplace(c.isa, x, xn)?;
            norm::rmsnorm(c.isa, x, layer.ln2, cfg.rms_eps, xn)?;
            let (g, u) = (&mut b.g[..n * iw], &mut b.u[..n * iw]);
            layer.gate.forward(c, xn, n, g)?;
            layer.up.forward(c, xn, n, u)?;
            c.par_zip(g, u, activation::swiglu_inplace)?;
            layer.down.forward(c, g, n, xn)?;
            elementwise::add_inplace(c.isa, x, xn)?;
        }
        Ok(())
    }

    /// The final RMSNorm of one hidden state `x` into `out`.
    pub fn final_norm(&self, c: &Compute, x: &[f32], out: &mut [f32]) -> Result<()> {
        norm::rmsnorm(c.isa, x, self.final_norm, self.cfg.rms_eps, out)?;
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
