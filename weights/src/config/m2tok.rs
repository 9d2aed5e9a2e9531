//! The M²Tok action tokenizer's geometry (`m2tok.tokenizer.*`).

use super::{MAX_HEADS, MAX_LAYERS, MAX_WIDTH, bounded, invalid};
use crate::error::Result;
use crate::meta::{config_keys, kinds};

config_keys! {
    /// M²Tok action tokenizer geometry (SPEC §1; released values in [`M2TokConfig::released`]).
    #[derive(Clone, Debug, PartialEq)]
    pub struct M2TokConfig under "m2tok.tokenizer"
    derived { latent_steps = "latent_steps", tokens_per_arm = "tokens_per_arm" }
    {
        /// Dimensions per arm and step (6 joints + gripper).
        action_dim: kinds::Dim = "action_dim",
        /// Steps per chunk (k).
        chunk_len: kinds::Dim = "chunk_len",
        /// Encoder/decoder convolution channels.
        hidden: kinds::Dim = "hidden",
        /// Stride-2 down blocks in the encoder (and up blocks in the decoder).
        down_blocks: kinds::AtMost<8> = "down_blocks",
        /// Residual blocks per Resnet1D.
        resnet_blocks: kinds::AtMost<64> = "resnet_blocks",
        /// Hidden width inside a residual block.
        resnet_width: kinds::Dim = "resnet_width",
        /// ProcessLayer widths of `quant_proj`: `[in, out_0, out_1, ..]`.
        quant_dims: kinds::Dims = "quant_proj.dims",
        /// ProcessLayer widths of `post_quant_proj`.
        post_quant_dims: kinds::Dims = "post_quant_proj.dims",
        /// Attention heads of every ProcessLayer.
        attn_heads: kinds::Dim = "attn_heads",
        /// Quantizer heads (h).
        quant_heads: kinds::Dim = "quant_heads",
        /// Codes per head (N).
        codes: kinds::Dim = "codes",
        /// Dimensions per code (latent width / h).
        code_dim: kinds::Dim = "code_dim",
        /// RMSNorm epsilon.
        rms_eps: kinds::Float = "rms_eps",
    }
}

impl M2TokConfig {
    /// The released configuration (k = 8, 512 channels, 2048-wide latent, 8 × 256 codes).
    pub fn released() -> Self {
        M2TokConfig {
            action_dim: 7,
            chunk_len: 8,
            hidden: 512,
            down_blocks: 2,
            resnet_blocks: 3,
            resnet_width: 1536,
            quant_dims: vec![512, 2048, 2048],
            post_quant_dims: vec![2048, 2048, 512],
            attn_heads: 8,
            quant_heads: 8,
            codes: 256,
            code_dim: 256,
            rms_eps: 1e-6,
        }
    }
    /// Latent time steps per chunk (R).
    pub fn latent_steps(&self) -> usize {
        self.chunk_len >> self.down_blocks
    }
    /// Tokens per arm and chunk (R · h).
    pub fn tokens_per_arm(&self) -> usize {
        self.latent_steps() * self.quant_heads
    }
    /// Checks that the widths chain and divide as the architecture requires.
    pub fn validate(&self) -> Result<()> {
        let w = "m2tok config";
        let pos = [
            self.action_dim,
            self.chunk_len,
            self.hidden,
            self.resnet_width,
            self.attn_heads,
            self.quant_heads,
            self.codes,
            self.code_dim,
        ];
        if pos.contains(&0) || self.quant_dims.len() < 2 || self.post_quant_dims.len() < 2 {
            return Err(invalid(
                w,
                "sizes must be positive and each projection needs a layer",
            ));
        }
        if self.down_blocks > 8
            || !self.chunk_len.is_multiple_of(1 << self.down_blocks)
            || self.latent_steps() == 0
        {
            return Err(invalid(
                w,
                format!(
                    "chunk_len {} is not divisible by 2^{}",
                    self.chunk_len, self.down_blocks
                ),
            ));
        }
        bounded(
            w,
            MAX_LAYERS,
            &[
                ("resnet_blocks", self.resnet_blocks),
                ("chunk_len", self.chunk_len),
            ],
        )?;
        bounded(
            w,
            MAX_HEADS,
            &[
                ("attn_heads", self.attn_heads),
                ("quant_heads", self.quant_heads),
            ],
        )?;
        bounded(
            w,
            MAX_WIDTH,
            &[
                ("action_dim", self.action_dim),
                ("hidden", self.hidden),
                ("resnet_width", self.resnet_width),
                ("codes", self.codes),
                ("code_dim", self.code_dim),
            ],
        )?;
        for &d in self.quant_dims.iter().chain(&self.post_quant_dims) {
            bounded(w, MAX_WIDTH, &[("projection width", d)])?;
        }
        let latent = self.quant_heads * self.code_dim;
        if self.quant_dims[0] != self.hidden || *self.quant_dims.last().unwrap_or(&0) != latent {
            return Err(invalid(
                w,
                format!("quant_proj must map {} to {latent}", self.hidden),
            ));
        }
        if self.post_quant_dims[0] != latent
            || *self.post_quant_dims.last().unwrap_or(&0) != self.hidden
        {
            return Err(invalid(
                w,
                format!("post_quant_proj must map {latent} to {}", self.hidden),
            ));
        }
        for &d in self.quant_dims[1..]
            .iter()
            .chain(&self.post_quant_dims[1..])
        {
            if d % self.attn_heads != 0 {
                return Err(invalid(
                    w,
                    format!("width {d} is not divisible by {} heads", self.attn_heads),
                ));
            }
        }
        if !(self.rms_eps > 0.0 && self.rms_eps.is_finite()) {
            return Err(invalid(w, "rms_eps must be positive"));
        }
        Ok(())
    }
}
