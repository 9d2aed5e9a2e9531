//! The vision tower's geometry (`m2tok.vision.*`, from Hugging Face `SiglipVisionConfig`)
//! and the projectors' widths (`m2tok.projector.*`).

use super::{MAX_HEADS, MAX_LAYERS, MAX_WIDTH, bounded, invalid};
use crate::error::Result;
use crate::meta::{config_keys, kinds};

config_keys! {
    /// SigLIP vision tower geometry (Hugging Face `SiglipVisionConfig`), with only the
    /// layers the VLA uses stored.
    #[derive(Clone, Debug, PartialEq)]
    pub struct SiglipConfig under "m2tok.vision" {
        /// Model width.
        hidden: kinds::Dim = "hidden",
        /// Encoder layers stored in the file (those up to the feature layer).
        layers: kinds::Dim = "layers",
        /// Encoder layers of the source checkpoint.
        source_layers: kinds::Dim = "source_layers",
        /// Attention heads.
        heads: kinds::Dim = "heads",
        /// MLP width.
        intermediate: kinds::Dim = "intermediate",
        /// LayerNorm epsilon.
        ln_eps: kinds::Float = "ln_eps",
        /// Patch side in pixels.
        patch: kinds::Dim = "patch",
        /// Input image side in pixels.
        image_size: kinds::Dim = "image_size",
        /// Input channels.
        channels: kinds::Dim = "channels",
        /// Per-channel normalisation mean.
        image_mean: kinds::Floats = "image_mean",
        /// Per-channel normalisation standard deviation.
        image_std: kinds::Floats = "image_std",
    }
}

impl SiglipConfig {
    /// Tokens the tower produces, `(image_size / patch)²`.
    pub fn tokens(&self) -> usize {
        (self.image_size / self.patch).pow(2)
    }
    /// Checks sizes.
    pub fn validate(&self) -> Result<()> {
        let w = "vision config";
        let pos = [
            self.hidden,
            self.layers,
            self.heads,
            self.intermediate,
            self.patch,
            self.image_size,
            self.channels,
        ];
        if pos.contains(&0)
            || !self.hidden.is_multiple_of(self.heads)
            || !self.image_size.is_multiple_of(self.patch)
        {
            return Err(invalid(
                w,
                "sizes must be positive, hidden divisible by heads, image by patch",
            ));
        }
        bounded(
            w,
            MAX_LAYERS,
            &[
                ("layers", self.layers),
                ("source_layers", self.source_layers),
            ],
        )?;
        bounded(
            w,
            MAX_HEADS,
            &[("heads", self.heads), ("channels", self.channels)],
        )?;
        bounded(
            w,
            MAX_WIDTH,
            &[
                ("hidden", self.hidden),
                ("intermediate", self.intermediate),
                ("patch", self.patch),
                ("image_size", self.image_size),
            ],
        )?;
        if self.layers > self.source_layers {
            return Err(invalid(w, "more layers stored than the source has"));
        }
        if self.image_mean.len() != self.channels
            || self.image_std.len() != self.channels
            || self.image_std.iter().any(|&s| s <= 0.0)
        {
            return Err(invalid(
                w,
                "image_mean/image_std need one positive entry per channel",
            ));
        }
        if self.ln_eps.is_nan() || self.ln_eps <= 0.0 {
            return Err(invalid(w, "ln_eps must be positive"));
        }
        Ok(())
    }
}

config_keys! {
    /// Widths of the two MLP projectors (`[in, hidden.., out]`).
    #[derive(Clone, Debug, PartialEq)]
    pub struct ProjectorConfig under "m2tok.projector" {
        /// Image projector: vision width → LM width (released: 1152, 1024, 1024, 896).
        image_dims: kinds::Dims = "image.dims",
        /// Action-token conversion module: code dim → LM width (released: 256, 512, 1024, 896).
        action_dims: kinds::Dims = "action.dims",
    }
}

impl ProjectorConfig {
    /// Each projector has at least one layer.
    pub fn validate(&self) -> Result<()> {
        if self.image_dims.len() < 2 || self.action_dims.len() < 2 {
            return Err(invalid(
                "projector config",
                "a projector needs at least one layer",
            ));
        }
        Ok(())
    }
}
