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
pub use vla::{AnchorMode, DecodeMode, SPECIAL_TOKEN_NAMES, SpecialTokens, VlaConfig};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gguf::GgufWriter;

    /// Each config writes exactly its declared keys and reads back equal; a file missing
    /// any one key is refused with that key's name.
    #[test]
    fn every_declared_key_round_trips_and_is_required() {
        let m2 = M2TokConfig::released();
        let vla = VlaConfig {
            tokens: SpecialTokens::after_base(100, 256, 2048),
            text_len: 12,
            state_bins: 256,
            state_min: -3.2,
            state_max: 3.2,
            anchor: AnchorMode::QposNow,
            action_scale: 1.0,
            decode: DecodeMode::Parallel,
        };
        let mut w = GgufWriter::new();
        m2.write(&mut w);
        vla.write(&mut w);
        let dir = std::env::temp_dir().join(format!("m2tok-config-keys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("keys.gguf");
        let parse = |w: &GgufWriter| {
            w.write(&path, |_, _| unreachable!("no tensors")).unwrap();
            Gguf::parse(&std::fs::read(&path).unwrap()).unwrap()
        };
        let h = parse(&w);
        assert_eq!(M2TokConfig::read(&h).unwrap(), m2);
        assert_eq!(VlaConfig::read(&h).unwrap(), vla);
        let written: Vec<&str> = h.metadata.iter().map(|(k, _)| k.as_str()).collect();
        let declared = M2TokConfig::KEYS.iter().copied().chain(VlaConfig::keys());
        for key in declared {
            assert!(written.contains(&key), "{key} declared but not written");
            let mut w2 = GgufWriter::new();
            for (k, v) in h.metadata.iter().filter(|(k, _)| k != key) {
                w2.set(k, v.clone());
            }
            let without = parse(&w2);
            let e = M2TokConfig::read(&without)
                .err()
                .or(VlaConfig::read(&without).err())
                .unwrap_or_else(|| panic!("a file without {key} was accepted"));
            assert!(e.to_string().contains(key), "{key}: {e}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
