//! Model configurations as stored in the file's metadata, so the runtime needs no other
//! file: the action tokenizer (M²Tok), the language model (Qwen2), the vision tower
//! (SigLIP), the projectors and the VLA's token layout, state binning and action anchor.

use crate::error::{Result, WeightsError};
use crate::gguf::{Gguf, GgufWriter, Value};
use crate::meta::{MetaRead, dims_value, floats_value};

/// `general.architecture` of a file holding only the action tokenizer.
pub const ARCH_TOKENIZER: &str = "m2tok";
/// `general.architecture` of a file holding the whole VLA.
pub const ARCH_VLA: &str = "m2tok-vla";
/// Key holding the Hugging Face `tokenizer.json` text (GGUF's standard key).
pub const KEY_HF_TOKENIZER: &str = "tokenizer.huggingface.json";

fn invalid(what: &str, reason: impl Into<String>) -> WeightsError {
    WeightsError::input(what, reason)
}

/// Largest layer or block count accepted from a file (real models have tens).
pub const MAX_LAYERS: usize = 1024;
/// Largest head or codebook count accepted from a file.
pub const MAX_HEADS: usize = 1024;
/// Largest width (channels, vocabulary rows, codes) accepted from a file.
pub const MAX_WIDTH: usize = 1 << 22;

/// Fails unless every `(name, value)` is at most `limit`: the manifest and the runtime's
/// arena are sized from these, so hostile values must not reach them.
fn bounded(what: &str, limit: usize, values: &[(&str, usize)]) -> Result<()> {
    for &(name, v) in values {
        if v > limit {
            return Err(invalid(what, format!("{name} = {v} exceeds {limit}")));
        }
    }
    Ok(())
}

/// What a model file contains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    /// The M²Tok action tokenizer alone (encode/decode action chunks).
    ActionTokenizer,
    /// The whole VLA: vision tower, projectors, language model, M²Tok.
    Vla,
}

impl ModelKind {
    /// The `general.architecture` string.
    pub fn arch(self) -> &'static str {
        match self {
            ModelKind::ActionTokenizer => ARCH_TOKENIZER,
            ModelKind::Vla => ARCH_VLA,
        }
    }
    /// Reads `general.architecture`.
    pub fn from_header(h: &Gguf) -> Result<ModelKind> {
        match h.string("general.architecture")? {
            ARCH_TOKENIZER => Ok(ModelKind::ActionTokenizer),
            ARCH_VLA => Ok(ModelKind::Vla),
            other => Err(WeightsError::WrongKey {
                key: "general.architecture".into(),
                expected: format!("{ARCH_TOKENIZER:?} or {ARCH_VLA:?}"),
                found: format!("{other:?}"),
            }),
        }
    }
}

/// M²Tok action tokenizer geometry (SPEC §1; released values in [`M2TokConfig::released`]).
#[derive(Clone, Debug, PartialEq)]
pub struct M2TokConfig {
    /// Dimensions per arm and step (6 joints + gripper).
    pub action_dim: usize,
    /// Steps per chunk (k).
    pub chunk_len: usize,
    /// Encoder/decoder convolution channels.
    pub hidden: usize,
    /// Stride-2 down blocks in the encoder (and up blocks in the decoder).
    pub down_blocks: usize,
    /// Residual blocks per Resnet1D.
    pub resnet_blocks: usize,
    /// Hidden width inside a residual block.
    pub resnet_width: usize,
    /// ProcessLayer widths of `quant_proj`: `[in, out_0, out_1, ..]`.
    pub quant_dims: Vec<usize>,
    /// ProcessLayer widths of `post_quant_proj`.
    pub post_quant_dims: Vec<usize>,
    /// Attention heads of every ProcessLayer.
    pub attn_heads: usize,
    /// Quantizer heads (h).
    pub quant_heads: usize,
    /// Codes per head (N).
    pub codes: usize,
    /// Dimensions per code (latent width / h).
    pub code_dim: usize,
    /// RMSNorm epsilon.
    pub rms_eps: f32,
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
    /// Writes the `m2tok.tokenizer.*` keys.
    pub fn write(&self, w: &mut GgufWriter) {
        let p = |k: &str| format!("m2tok.tokenizer.{k}");
        for (k, v) in [
            ("action_dim", self.action_dim),
            ("chunk_len", self.chunk_len),
            ("hidden", self.hidden),
            ("down_blocks", self.down_blocks),
            ("resnet_blocks", self.resnet_blocks),
            ("resnet_width", self.resnet_width),
            ("attn_heads", self.attn_heads),
            ("quant_heads", self.quant_heads),
            ("codes", self.codes),
            ("code_dim", self.code_dim),
        ] {
            w.set(&p(k), Value::U32(v as u32));
        }
        // Derived values, recorded so that readers need not know the derivation.
        w.set(&p("latent_steps"), Value::U32(self.latent_steps() as u32));
        w.set(
            &p("tokens_per_arm"),
            Value::U32(self.tokens_per_arm() as u32),
        );
        w.set(&p("quant_proj.dims"), dims_value(&self.quant_dims));
        w.set(
            &p("post_quant_proj.dims"),
            dims_value(&self.post_quant_dims),
        );
        w.set(&p("rms_eps"), Value::F32(self.rms_eps));
    }
    /// Reads and validates the `m2tok.tokenizer.*` keys.
    pub fn read(h: &Gguf) -> Result<Self> {
        let p = |k: &str| format!("m2tok.tokenizer.{k}");
        let c = M2TokConfig {
            action_dim: h.dim(&p("action_dim"))?,
            chunk_len: h.dim(&p("chunk_len"))?,
            hidden: h.dim(&p("hidden"))?,
            down_blocks: h.usize_at_most(&p("down_blocks"), 8)?,
            resnet_blocks: h.usize_at_most(&p("resnet_blocks"), 64)?,
            resnet_width: h.dim(&p("resnet_width"))?,
            quant_dims: h.dims(&p("quant_proj.dims"))?,
            post_quant_dims: h.dims(&p("post_quant_proj.dims"))?,
            attn_heads: h.dim(&p("attn_heads"))?,
            quant_heads: h.dim(&p("quant_heads"))?,
            codes: h.dim(&p("codes"))?,
            code_dim: h.dim(&p("code_dim"))?,
            rms_eps: h.float(&p("rms_eps"))?,
        };
        c.validate()?;
        for (key, derived) in [
            ("latent_steps", c.latent_steps()),
            ("tokens_per_arm", c.tokens_per_arm()),
        ] {
            let stored = h.usize_at_most(&p(key), MAX_WIDTH)?;
            if stored != derived {
                return Err(invalid(
                    "m2tok config",
                    format!("{key} is {stored} but the geometry gives {derived}"),
                ));
            }
        }
        Ok(c)
    }
}

/// Qwen2 decoder-only language model geometry (Hugging Face `Qwen2Config`).
#[derive(Clone, Debug, PartialEq)]
pub struct Qwen2Config {
    /// Model width.
    pub hidden: usize,
    /// Decoder layers.
    pub layers: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads.
    pub kv_heads: usize,
    /// Values per head.
    pub head_dim: usize,
    /// SwiGLU width.
    pub intermediate: usize,
    /// RMSNorm epsilon.
    pub rms_eps: f32,
    /// RoPE base θ.
    pub rope_theta: f32,
    /// Embedding rows (after resizing for the added tokens).
    pub vocab: usize,
    /// Whether `lm_head` reuses `embed_tokens`.
    pub tied_embeddings: bool,
    /// Longest sequence the model was configured for.
    pub max_positions: usize,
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
    /// Writes the `m2tok.lm.*` keys.
    pub fn write(&self, w: &mut GgufWriter) {
        let p = |k: &str| format!("m2tok.lm.{k}");
        for (k, v) in [
            ("hidden", self.hidden),
            ("layers", self.layers),
            ("heads", self.heads),
            ("kv_heads", self.kv_heads),
            ("head_dim", self.head_dim),
            ("intermediate", self.intermediate),
            ("vocab", self.vocab),
            ("max_positions", self.max_positions),
        ] {
            w.set(&p(k), Value::U32(v as u32));
        }
        w.set(&p("rms_eps"), Value::F32(self.rms_eps));
        w.set(&p("rope_theta"), Value::F32(self.rope_theta));
        w.set(&p("tied_embeddings"), Value::Bool(self.tied_embeddings));
    }
    /// Reads and validates the `m2tok.lm.*` keys.
    pub fn read(h: &Gguf) -> Result<Self> {
        let p = |k: &str| format!("m2tok.lm.{k}");
        let c = Qwen2Config {
            hidden: h.dim(&p("hidden"))?,
            layers: h.dim(&p("layers"))?,
            heads: h.dim(&p("heads"))?,
            kv_heads: h.dim(&p("kv_heads"))?,
            head_dim: h.dim(&p("head_dim"))?,
            intermediate: h.dim(&p("intermediate"))?,
            rms_eps: h.float(&p("rms_eps"))?,
            rope_theta: h.float(&p("rope_theta"))?,
            vocab: h.dim(&p("vocab"))?,
            tied_embeddings: h.boolean(&p("tied_embeddings"))?,
            max_positions: h.dim(&p("max_positions"))?,
        };
        c.validate()?;
        Ok(c)
    }
}

/// SigLIP vision tower geometry (Hugging Face `SiglipVisionConfig`), with only the
/// layers the VLA uses stored.
#[derive(Clone, Debug, PartialEq)]
pub struct SiglipConfig {
    /// Model width.
    pub hidden: usize,
    /// Encoder layers stored in the file (those up to the feature layer).
    pub layers: usize,
    /// Encoder layers of the source checkpoint.
    pub source_layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP width.
    pub intermediate: usize,
    /// LayerNorm epsilon.
    pub ln_eps: f32,
    /// Patch side in pixels.
    pub patch: usize,
    /// Input image side in pixels.
    pub image_size: usize,
    /// Input channels.
    pub channels: usize,
    /// Per-channel normalisation mean.
    pub image_mean: Vec<f32>,
    /// Per-channel normalisation standard deviation.
    pub image_std: Vec<f32>,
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
    /// Writes the `m2tok.vision.*` keys.
    pub fn write(&self, w: &mut GgufWriter) {
        let p = |k: &str| format!("m2tok.vision.{k}");
        for (k, v) in [
            ("hidden", self.hidden),
            ("layers", self.layers),
            ("source_layers", self.source_layers),
            ("heads", self.heads),
            ("intermediate", self.intermediate),
            ("patch", self.patch),
            ("image_size", self.image_size),
            ("channels", self.channels),
        ] {
            w.set(&p(k), Value::U32(v as u32));
        }
        w.set(&p("ln_eps"), Value::F32(self.ln_eps));
        w.set(&p("image_mean"), floats_value(&self.image_mean));
        w.set(&p("image_std"), floats_value(&self.image_std));
    }
    /// Reads and validates the `m2tok.vision.*` keys.
    pub fn read(h: &Gguf) -> Result<Self> {
        let p = |k: &str| format!("m2tok.vision.{k}");
        let c = SiglipConfig {
            hidden: h.dim(&p("hidden"))?,
            layers: h.dim(&p("layers"))?,
            source_layers: h.dim(&p("source_layers"))?,
            heads: h.dim(&p("heads"))?,
            intermediate: h.dim(&p("intermediate"))?,
            ln_eps: h.float(&p("ln_eps"))?,
            patch: h.dim(&p("patch"))?,
            image_size: h.dim(&p("image_size"))?,
            channels: h.dim(&p("channels"))?,
            image_mean: h.floats(&p("image_mean"))?,
            image_std: h.floats(&p("image_std"))?,
        };
        c.validate()?;
        Ok(c)
    }
}

/// Widths of the two MLP projectors (`[in, hidden.., out]`).
#[derive(Clone, Debug, PartialEq)]
pub struct ProjectorConfig {
    /// Image projector: vision width → LM width (released: 1152, 1024, 1024, 896).
    pub image_dims: Vec<usize>,
    /// Action-token conversion module: code dim → LM width (released: 256, 512, 1024, 896).
    pub action_dims: Vec<usize>,
}

impl ProjectorConfig {
    /// Writes the `m2tok.projector.*` keys.
    pub fn write(&self, w: &mut GgufWriter) {
        w.set("m2tok.projector.image.dims", dims_value(&self.image_dims));
        w.set("m2tok.projector.action.dims", dims_value(&self.action_dims));
    }
    /// Reads the `m2tok.projector.*` keys.
    pub fn read(h: &Gguf) -> Result<Self> {
        let c = ProjectorConfig {
            image_dims: h.dims("m2tok.projector.image.dims")?,
            action_dims: h.dims("m2tok.projector.action.dims")?,
        };
        if c.image_dims.len() < 2 || c.action_dims.len() < 2 {
            return Err(invalid(
                "projector config",
                "a projector needs at least one layer",
            ));
        }
        Ok(c)
    }
}

/// How absolute joint targets are made from the decoded in-chunk deltas.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AnchorMode {
    /// `a[t] = qpos_now + x[t]` (SPEC §1, inferred from the training representation).
    QposNow,
    /// The decoded values are returned as they are.
    None,
}

impl AnchorMode {
    /// Name stored in the file.
    pub fn name(self) -> &'static str {
        match self {
            AnchorMode::QposNow => "qpos_now",
            AnchorMode::None => "none",
        }
    }
    /// Parses a stored name.
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "qpos_now" => Some(AnchorMode::QposNow),
            "none" => Some(AnchorMode::None),
            _ => None,
        }
    }
}

/// Ids of the tokens the VLA appends to the base tokenizer, in SPEC §2 order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SpecialTokens {
    /// Length of the base tokenizer (first appended id).
    pub base_len: u32,
    /// `<s>`
    pub bos: u32,
    /// `</s>`
    pub eos: u32,
    /// `<pad>`
    pub pad: u32,
    /// `<soi>`
    pub soi: u32,
    /// `<eoi>`
    pub eoi: u32,
    /// `<sot>`
    pub sot: u32,
    /// `<eot>`
    pub eot: u32,
    /// `<left_arm_soa>`
    pub left_soa: u32,
    /// `<left_arm_eoa>`
    pub left_eoa: u32,
    /// `<right_arm_soa>`
    pub right_soa: u32,
    /// `<right_arm_eoa>`
    pub right_eoa: u32,
    /// `<left_arm_sost>`
    pub left_sost: u32,
    /// `<left_arm_eost>`
    pub left_eost: u32,
    /// `<right_arm_sost>`
    pub right_sost: u32,
    /// `<right_arm_eost>`
    pub right_eost: u32,
    /// `<state_0>`
    pub state_base: u32,
    /// `<act_0>`; action token = `act_base + head · codes + code`.
    pub act_base: u32,
    /// One past the last appended id.
    pub vocab_size: u32,
}

/// Names of the 15 special tokens in the order they are appended.
pub const SPECIAL_TOKEN_NAMES: [&str; 15] = [
    "<s>",
    "</s>",
    "<pad>",
    "<soi>",
    "<eoi>",
    "<sot>",
    "<eot>",
    "<left_arm_soa>",
    "<left_arm_eoa>",
    "<right_arm_soa>",
    "<right_arm_eoa>",
    "<left_arm_sost>",
    "<left_arm_eost>",
    "<right_arm_sost>",
    "<right_arm_eost>",
];

impl SpecialTokens {
    /// The ids appended after a base tokenizer of `base_len` tokens, with `state_bins`
    /// state tokens and `action_tokens` (heads × codes) action tokens.
    pub fn after_base(base_len: u32, state_bins: u32, action_tokens: u32) -> Self {
        let b = base_len;
        SpecialTokens {
            base_len: b,
            bos: b,
            eos: b + 1,
            pad: b + 2,
            soi: b + 3,
            eoi: b + 4,
            sot: b + 5,
            eot: b + 6,
            left_soa: b + 7,
            left_eoa: b + 8,
            right_soa: b + 9,
            right_eoa: b + 10,
            left_sost: b + 11,
            left_eost: b + 12,
            right_sost: b + 13,
            right_eost: b + 14,
            state_base: b + 15,
            act_base: b + 15 + state_bins,
            vocab_size: b + 15 + state_bins + action_tokens,
        }
    }
    fn fields(&self) -> [(&'static str, u32); 19] {
        [
            ("base_len", self.base_len),
            ("bos", self.bos),
            ("eos", self.eos),
            ("pad", self.pad),
            ("soi", self.soi),
            ("eoi", self.eoi),
            ("sot", self.sot),
            ("eot", self.eot),
            ("left_soa", self.left_soa),
            ("left_eoa", self.left_eoa),
            ("right_soa", self.right_soa),
            ("right_eoa", self.right_eoa),
            ("left_sost", self.left_sost),
            ("left_eost", self.left_eost),
            ("right_sost", self.right_sost),
            ("right_eost", self.right_eost),
            ("state_base", self.state_base),
            ("act_base", self.act_base),
            ("vocab_size", self.vocab_size),
        ]
    }
}

/// The VLA's prompt and action conventions (SPEC §2).
#[derive(Clone, Debug, PartialEq)]
pub struct VlaConfig {
    /// Appended token ids.
    pub tokens: SpecialTokens,
    /// Instruction positions (padded/truncated to this many).
    pub text_len: usize,
    /// State bins per joint.
    pub state_bins: usize,
    /// Lowest state value binned (rad).
    pub state_min: f32,
    /// Highest state value binned (rad).
    pub state_max: f32,
    /// Anchor of the decoded deltas.
    pub anchor: AnchorMode,
    /// Factor the decoded values are multiplied by before anchoring (1.0 released).
    pub action_scale: f32,
}

impl VlaConfig {
    /// Writes the `m2tok.vla.*` keys.
    pub fn write(&self, w: &mut GgufWriter) {
        for (k, v) in self.tokens.fields() {
            w.set(&format!("m2tok.vla.token.{k}"), Value::U32(v));
        }
        w.set("m2tok.vla.text_len", Value::U32(self.text_len as u32));
        w.set("m2tok.vla.state.bins", Value::U32(self.state_bins as u32));
        w.set("m2tok.vla.state.min", Value::F32(self.state_min));
        w.set("m2tok.vla.state.max", Value::F32(self.state_max));
        w.set(
            "m2tok.vla.action.representation",
            Value::String("delta_in_chunk".into()),
        );
        w.set(
            "m2tok.vla.action.anchor",
            Value::String(self.anchor.name().into()),
        );
        w.set("m2tok.vla.action.scale", Value::F32(self.action_scale));
    }
    /// Reads and validates the `m2tok.vla.*` keys.
    pub fn read(h: &Gguf) -> Result<Self> {
        let t = |k: &str| h.id(&format!("m2tok.vla.token.{k}"));
        let tokens = SpecialTokens {
            base_len: t("base_len")?,
            bos: t("bos")?,
            eos: t("eos")?,
            pad: t("pad")?,
            soi: t("soi")?,
            eoi: t("eoi")?,
            sot: t("sot")?,
            eot: t("eot")?,
            left_soa: t("left_soa")?,
            left_eoa: t("left_eoa")?,
            right_soa: t("right_soa")?,
            right_eoa: t("right_eoa")?,
            left_sost: t("left_sost")?,
            left_eost: t("left_eost")?,
            right_sost: t("right_sost")?,
            right_eost: t("right_eost")?,
            state_base: t("state_base")?,
            act_base: t("act_base")?,
            vocab_size: t("vocab_size")?,
        };
        let rep = h.string("m2tok.vla.action.representation")?;
        if rep != "delta_in_chunk" {
            return Err(invalid(
                "vla config",
                format!("action representation {rep:?} is not supported"),
            ));
        }
        let anchor_name = h.string("m2tok.vla.action.anchor")?;
        let anchor = AnchorMode::from_name(anchor_name)
            .ok_or_else(|| invalid("vla config", format!("unknown anchor {anchor_name:?}")))?;
        let c = VlaConfig {
            tokens,
            text_len: h.dim("m2tok.vla.text_len")?,
            state_bins: h.dim("m2tok.vla.state.bins")?,
            state_min: h.float("m2tok.vla.state.min")?,
            state_max: h.float("m2tok.vla.state.max")?,
            anchor,
            action_scale: h.float("m2tok.vla.action.scale")?,
        };
        if c.state_max.is_nan() || c.state_max <= c.state_min {
            return Err(invalid("vla config", "state.max must exceed state.min"));
        }
        if c.tokens.act_base != c.tokens.state_base + c.state_bins as u32
            || c.tokens.act_base >= c.tokens.vocab_size
        {
            return Err(invalid(
                "vla config",
                "token ids disagree with the state bins",
            ));
        }
        Ok(c)
    }
}
