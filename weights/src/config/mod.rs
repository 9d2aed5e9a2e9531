//! Model configurations as stored in the file's metadata, so the runtime needs no other
//! file: the action tokenizer (M²Tok), the language model (Qwen2), the vision tower
//! (SigLIP), the projectors and the VLA's token layout, state binning and action anchor.
//! One file per config; each declares its keys once ([`crate::meta::config_keys!`]), so
//! reading, writing and the list of keys cannot drift apart.

mod lm;
mod m2tok;
mod vision;
mod vla;

pub use lm::Qwen2Config;
pub use m2tok::M2TokConfig;
pub use vision::{ProjectorConfig, SiglipConfig};
pub use vla::{AnchorMode, SPECIAL_TOKEN_NAMES, SpecialTokens, VlaConfig};

use crate::error::{Result, WeightsError};
use crate::gguf::Gguf;
use crate::meta::MetaRead;

/// `general.architecture` of a file holding only the action tokenizer.
pub const ARCH_TOKENIZER: &str = "m2tok";
/// `general.architecture` of a file holding the whole VLA.
pub const ARCH_VLA: &str = "m2tok-vla";
/// Key holding the Hugging Face `tokenizer.json` text (GGUF's standard key).
pub const KEY_HF_TOKENIZER: &str = "tokenizer.huggingface.json";

pub(crate) fn invalid(what: &str, reason: impl Into<String>) -> WeightsError {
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
pub(crate) fn bounded(what: &str, limit: usize, values: &[(&str, usize)]) -> Result<()> {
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
