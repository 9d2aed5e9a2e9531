//! The SigLIP vision tower (Hugging Face `SiglipVisionModel`) up to the stored layers:
//! patch embedding (a Conv2d with stride = kernel, run as one product over patch rows),
//! learned position embeddings, then pre-norm encoder layers
//! `x += out(attn(LN1(x)))`, `x += fc2(gelu_tanh(fc1(LN2(x))))`. The output is the last
//! stored layer's, without the post-layernorm (`hidden_states[-2]` of the full tower when
//! the converter kept all but the last layer).

use crate::blocks::{
    Activation, AttentionNames, AttentionProjections, Linear, Linears, Mlp, vector,
};
use crate::compute::Compute;
use crate::error::Result;
use m2tok_kernels::attention::{AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::{Matrix, elementwise, norm};
use m2tok_weights::{ModelFile, SiglipConfig};

struct Layer<'a> {
    ln1_w: &'a [f32],
    ln1_b: &'a [f32],
    attn: AttentionProjections<'a>,
    ln2_w: &'a [f32],
    ln2_b: &'a [f32],
    mlp: Mlp<'a>,
}

/// The tower's weights, borrowed from the model file.
pub struct Siglip<'a> {
    /// The config read from the file.
    pub cfg: SiglipConfig,
    patch: Linear<'a>,
    pos: &'a [f32],
    layers: Vec<Layer<'a>>,
}

crate::arena_buffers! {
    /// Buffers of one tower pass (`tokens` rows each), borrowed from the policy's arena.
    pub struct VisionBuffers / VisionHandles {
        /// `[tokens, 3 · patch²]` normalised patch rows (input).
        patches: f32,
        /// `[tokens, hidden]` residual stream (output).
        x: f32,
        /// `[tokens, hidden]` normalised residual, then the attention's projection.
        xn: f32,
        /// `[tokens, hidden]` queries.
        q: f32,
        /// `[tokens, hidden]` keys.
        k: f32,
        /// `[tokens, hidden]` values.
        v: f32,
        /// `[tokens, hidden]` attention output, then the MLP's.
        a: f32,
        /// `[tokens, intermediate]` MLP hidden activations.
        h: f32,
        /// Attention scratch ([`Siglip::attn_scratch_len`]).
        attn: f32,
    }
}

impl<'a> Siglip<'a> {
    /// Loads the tower (Hugging Face names), checking shapes.
    pub fn load(f: &'a ModelFile, cfg: SiglipConfig) -> Result<Self> {
        let (h, i) = (cfg.hidden, cfg.intermediate);
        let e = "vision_model.embeddings";
        let pt = f.tensor(&format!("{e}.patch_embedding.weight"))?;
        pt.expect_shape(&[h, cfg.channels, cfg.patch, cfg.patch])?;
        let patch = Linear {
            w: pt.matrix()?,
            b: Some(vector(f, &format!("{e}.patch_embedding.bias"), h)?),
            packed: None,
        };
        let pos_t = f.tensor(&format!("{e}.position_embedding.weight"))?;
        pos_t.expect_shape(&[cfg.tokens(), h])?;
        let pos = pos_t.as_f32()?;
        let mut layers = Vec::with_capacity(cfg.layers);
        for l in 0..cfg.layers {
            let p = format!("vision_model.encoder.layers.{l}");
            let v = |n: &str| vector(f, &format!("{p}.{n}"), h);
            layers.push(Layer {
                ln1_w: v("layer_norm1.weight")?,
                ln1_b: v("layer_norm1.bias")?,
                attn: AttentionProjections::load(
                    f,
                    &format!("{p}.self_attn"),
                    AttentionNames::SIGLIP,
                    h,
                    h,
                    h,
                    h,
                )?,
                ln2_w: v("layer_norm2.weight")?,
                ln2_b: v("layer_norm2.bias")?,
                mlp: Mlp::load(
                    f,
                    &format!("{p}.mlp"),
                    &["fc1", "fc2"],
                    &[h, i, h],
                    Activation::GeluTanh,
                )?,
            });
        }
        Ok(Siglip {
            cfg,
            patch,
            pos,
            layers,
        })
    }

    fn attn_shape(&self) -> AttnShape {
        let t = self.cfg.tokens();
        AttnShape {
            n_q: t,
            n_kv: t,
            heads: self.cfg.heads,
            kv_heads: self.cfg.heads,
            head_dim: self.cfg.hidden / self.cfg.heads,
        }
    }

    /// Attention scratch one pass needs on `threads` threads.
    pub fn attn_scratch_len(&self, threads: usize) -> usize {
        Compute::attention_scratch_len(&self.attn_shape(), threads)
    }

    /// AMX scratch each thread's attention products need.
    pub fn attn_amx_len(&self) -> usize {
        Compute::attention_amx_len(&self.attn_shape())
    }

    /// The patch-embedding matrix (`[hidden, 3 · patch²]`).
    pub fn patch_matrix(&self) -> &Matrix<'a> {
        &self.patch.w
    }

    /// Runs the tower on `b.patches`; the features end in `b.x`.
    pub fn forward(&self, c: &mut Compute, b: &mut VisionBuffers<'_>) -> Result<()> {
        let cfg = &self.cfg;
        let (t, h, i) = (cfg.tokens(), cfg.hidden, cfg.intermediate);
        let x = &mut b.x[..t * h];
        self.patch.forward(c, b.patches, t, x)?;
        elementwise::add_inplace(c.isa(), x, self.pos)?;
        let shape = self.attn_shape();
        let scale = 1.0 / (shape.head_dim as f32).sqrt();
        let need = Compute::attention_scratch_len(&shape, c.threads());
        for layer in &self.layers {
            let xn = &mut b.xn[..t * h];
            norm::layernorm(c.isa(), x, layer.ln1_w, layer.ln1_b, cfg.ln_eps, xn)?;
            layer
                .attn
                .project(c, xn, t, [&mut *b.q, &mut *b.k, &mut *b.v])?;
            let inp = AttnInputs {
                q: &b.q[..t * h],
                k: &b.k[..t * h],
                v: &b.v[..t * h],
                kv: KvLayout::packed(&shape),
                vis: Visibility::All,
                scale,
            };
            c.attention(&shape, &inp, &mut b.a[..t * h], &mut b.attn[..need])?;
            layer.attn.o.forward(c, b.a, t, xn)?;
            elementwise::add_inplace(c.isa(), x, xn)?;
            norm::layernorm(c.isa(), x, layer.ln2_w, layer.ln2_b, cfg.ln_eps, xn)?;
            layer
                .mlp
                .forward(c, xn, t, [&mut b.h[..t * i], &mut []], b.a)?;
            elementwise::add_inplace(c.isa(), x, &b.a[..t * h])?;
        }
        Ok(())
    }
}

impl<'a> Linears<'a> for Siglip<'a> {
    fn each_linear(&self, f: &mut dyn FnMut(&Linear<'a>)) {
        f(&self.patch);
        for l in &self.layers {
            l.attn.layers().into_iter().for_each(&mut *f);
            l.mlp.layers.iter().for_each(&mut *f);
        }
    }
    fn each_linear_mut(&mut self, f: &mut dyn FnMut(&mut Linear<'a>) -> Result<()>) -> Result<()> {
        f(&mut self.patch)?;
        for l in &mut self.layers {
            l.attn.layers_mut().into_iter().try_for_each(&mut *f)?;
            l.mlp.layers.iter_mut().try_for_each(&mut *f)?;
        }
        Ok(())
    }
}
