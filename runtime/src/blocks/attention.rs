//! The four projections of a multi-head attention block (`q_proj`, `k_proj`, `v_proj` and
//! the output projection), loaded by the checkpoint's names. What happens between the
//! projections (positions, cache, masks) is the model's.

use super::linear::Linear;
use crate::compute::Compute;
use crate::error::Result;
use m2tok_weights::ModelFile;

/// `q`, `k`, `v` and output projections of one attention block.
pub struct AttentionProjections<'a> {
    /// `[heads · head_dim, in]`.
    pub q: Linear<'a>,
    /// `[kv_heads · head_dim, in]`.
    pub k: Linear<'a>,
    /// Same shape as `k`.
    pub v: Linear<'a>,
    /// `[out, heads · head_dim]`.
    pub o: Linear<'a>,
}

/// How one checkpoint names its attention block and which projections carry biases.
#[derive(Clone, Copy, Debug)]
pub struct AttentionNames<'n> {
    /// Name of the output projection (`o_proj`, SigLIP's `out_proj`).
    pub out: &'n str,
    /// Whether q/k/v carry biases.
    pub qkv_bias: bool,
    /// Whether the output projection carries one.
    pub out_bias: bool,
}

impl AttentionNames<'static> {
    /// Hugging Face `Qwen2Attention`: biases on q/k/v only.
    pub const QWEN2: Self = AttentionNames {
        out: "o_proj",
        qkv_bias: true,
        out_bias: false,
    };
    /// Hugging Face `SiglipAttention`: every projection biased, `out_proj`.
    pub const SIGLIP: Self = AttentionNames {
        out: "out_proj",
        qkv_bias: true,
        out_bias: true,
    };
}

impl<'a> AttentionProjections<'a> {
    /// Loads `prefix.{q,k,v}_proj` and `prefix.<out>` for input width `inp`, `q` width
    /// `qw`, key/value width `kvw` and output width `out`.
    #[allow(clippy::too_many_arguments)] // the checkpoint's names and four widths
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        names: AttentionNames<'_>,
        inp: usize,
        qw: usize,
        kvw: usize,
        out: usize,
    ) -> Result<Self> {
        let lin = |n: &str, o: usize, i: usize, b: bool| {
            Linear::load(f, &format!("{prefix}.{n}"), o, i, b)
        };
        Ok(AttentionProjections {
            q: lin("q_proj", qw, inp, names.qkv_bias)?,
            k: lin("k_proj", kvw, inp, names.qkv_bias)?,
            v: lin("v_proj", kvw, inp, names.qkv_bias)?,
            o: lin(names.out, out, qw, names.out_bias)?,
        })
    }

    /// `q`, `k`, `v` of `m` rows of `x`, into the three buffers of `qkv` in that order.
    pub fn project(
        &self,
        c: &mut Compute,
        x: &[f32],
        m: usize,
        qkv: [&mut [f32]; 3],
    ) -> Result<()> {
        let [q, k, v] = qkv;
        self.q.forward(c, x, m, q)?;
        self.k.forward(c, x, m, k)?;
        self.v.forward(c, x, m, v)
    }

    /// The four layers, in the order packing and byte counts walk them.
    pub fn layers_mut(&mut self) -> [&mut Linear<'a>; 4] {
        [&mut self.q, &mut self.k, &mut self.v, &mut self.o]
    }

    /// See [`AttentionProjections::layers_mut`].
    pub fn layers(&self) -> [&Linear<'a>; 4] {
        [&self.q, &self.k, &self.v, &self.o]
    }
}
