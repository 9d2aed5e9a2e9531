//! The language model's geometry (`m2tok.lm.*`, from Hugging Face `Qwen2Config`).

use super::{MAX_HEADS, MAX_LAYERS, MAX_WIDTH, bounded, invalid};
use crate::error::Result;
use crate::meta::{config_keys, kinds};

config_keys! {
    /// Qwen2 decoder-only language model geometry (Hugging Face `Qwen2Config`).
    #[derive(Clone, Debug, PartialEq)]
    pub struct Qwen2Config under "m2tok.lm" {
        /// Model width.
        hidden: kinds::Dim = "hidden",
        /// Decoder layers.
        layers: kinds::Dim = "layers",
        /// Query heads.
        heads: kinds::Dim = "heads",
        /// Key/value heads.
        kv_heads: kinds::Dim = "kv_heads",
        /// Values per head.
        head_dim: kinds::Dim = "head_dim",
        /// SwiGLU width.
        intermediate: kinds::Dim = "intermediate",
        /// RMSNorm epsilon.
        rms_eps: kinds::Float = "rms_eps",
        /// RoPE base θ.
        rope_theta: kinds::Float = "rope_theta",
        /// Embedding rows (after resizing for the added tokens).
        vocab: kinds::Dim = "vocab",
        /// Whether `lm_head` reuses `embed_tokens`.
        tied_embeddings: kinds::Flag = "tied_embeddings",
        /// Longest sequence the model was configured for.
        max_positions: kinds::Dim = "max_positions",
    }
}

impl Qwen2Config {
    /// Checks divisibility of heads and positive sizes.
    pub fn validate(&self) -> Result<()> {
        let w = "lm config";
        let pos = [
            self.hidden,
            self.layers,
            self.heads,
            self.kv_heads,
            self.head_dim,
            self.intermediate,
            self.vocab,
            self.max_positions,
        ];
        if pos.contains(&0)
            || !self.heads.is_multiple_of(self.kv_heads)
            || !self.head_dim.is_multiple_of(2)
        {
            return Err(invalid(
                w,
                "sizes must be positive, heads a multiple of kv_heads, head_dim even",
            ));
        }
        bounded(w, MAX_LAYERS, &[("layers", self.layers)])?;
        bounded(
            w,
            MAX_HEADS,
            &[("heads", self.heads), ("kv_heads", self.kv_heads)],
        )?;
        bounded(
            w,
            MAX_WIDTH,
            &[
                ("hidden", self.hidden),
                ("head_dim", self.head_dim),
                ("intermediate", self.intermediate),
                ("vocab", self.vocab),
                ("max_positions", self.max_positions),
            ],
        )?;
        if !(self.rms_eps > 0.0 && self.rope_theta > 1.0 && self.rope_theta.is_finite()) {
            return Err(invalid(w, "rms_eps must be positive and rope_theta > 1"));
        }
        Ok(())
    }
}
