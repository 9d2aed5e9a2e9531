//! The VLA's prompt and action conventions (`m2tok.vla.*`, SPEC §2): the appended token
//! ids, instruction length, state binning and the action anchor.

use super::invalid;
use crate::error::Result;
use crate::gguf::{Gguf, GgufWriter, Value};
use crate::meta::{MetaRead, config_keys, kinds};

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

/// How the policy decodes its answer (`m2tok.vla.decode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeMode {
    /// Greedy, one LM pass per action token, each chosen code fed back (SPEC §2).
    Autoregressive,
    /// One LM pass over the whole answer after the prefill's first `<soa>`: action inputs
    /// zeroed, specials in place, the block's positions attending to each other
    /// (bidirectional) and to the prompt; each slot's own state chooses its code. SPEC's
    /// optional one-pass mode, for checkpoints trained for it (`vla.train --decode parallel`).
    Parallel,
}

impl DecodeMode {
    /// Name stored in the file.
    pub fn name(self) -> &'static str {
        match self {
            DecodeMode::Autoregressive => "autoregressive",
            DecodeMode::Parallel => "parallel",
        }
    }
    /// Parses a stored name.
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "autoregressive" => Some(DecodeMode::Autoregressive),
            "parallel" => Some(DecodeMode::Parallel),
            _ => None,
        }
    }
}

config_keys! {
    /// Ids of the tokens the VLA appends to the base tokenizer, in SPEC §2 order.
    #[derive(Clone, Debug, PartialEq, Eq)]
    pub struct SpecialTokens under "m2tok.vla.token" {
        /// Length of the base tokenizer (first appended id).
        base_len: kinds::Id = "base_len",
        /// `<s>`
        bos: kinds::Id = "bos",
        /// `</s>`
        eos: kinds::Id = "eos",
        /// `<pad>`
        pad: kinds::Id = "pad",
        /// `<soi>`
        soi: kinds::Id = "soi",
        /// `<eoi>`
        eoi: kinds::Id = "eoi",
        /// `<sot>`
        sot: kinds::Id = "sot",
        /// `<eot>`
        eot: kinds::Id = "eot",
        /// `<left_arm_soa>`
        left_soa: kinds::Id = "left_soa",
        /// `<left_arm_eoa>`
        left_eoa: kinds::Id = "left_eoa",
        /// `<right_arm_soa>`
        right_soa: kinds::Id = "right_soa",
        /// `<right_arm_eoa>`
        right_eoa: kinds::Id = "right_eoa",
        /// `<left_arm_sost>`
        left_sost: kinds::Id = "left_sost",
        /// `<left_arm_eost>`
        left_eost: kinds::Id = "left_eost",
        /// `<right_arm_sost>`
        right_sost: kinds::Id = "right_sost",
        /// `<right_arm_eost>`
        right_eost: kinds::Id = "right_eost",
        /// `<state_0>`
        state_base: kinds::Id = "state_base",
        /// `<act_0>`; action token = `act_base + head · codes + code`.
        act_base: kinds::Id = "act_base",
        /// One past the last appended id.
        vocab_size: kinds::Id = "vocab_size",
    }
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
    /// Ids are checked against the state bins by [`VlaConfig::read`].
    pub fn validate(&self) -> Result<()> {
        Ok(())
    }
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
}

config_keys! {
    /// The numeric part of the VLA's conventions.
    #[derive(Clone, Debug, PartialEq)]
    struct VlaNumbers under "m2tok.vla" {
        /// Instruction positions (padded/truncated to this many).
        text_len: kinds::Dim = "text_len",
        /// State bins per joint.
        state_bins: kinds::Dim = "state.bins",
        /// Lowest state value binned (rad).
        state_min: kinds::Float = "state.min",
        /// Highest state value binned (rad).
        state_max: kinds::Float = "state.max",
        /// Factor the decoded values are multiplied by before anchoring (1.0 released).
        action_scale: kinds::Float = "action.scale",
    }
}

impl VlaNumbers {
    /// Checked with the token ids by [`VlaConfig::read`].
    fn validate(&self) -> Result<()> {
        Ok(())
    }
}

/// The only action representation the runtime decodes.
const REPRESENTATION: &str = "delta_in_chunk";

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
    /// How the answer is decoded.
    pub decode: DecodeMode,
}

impl VlaConfig {
    /// Every `m2tok.vla.*` key.
    pub fn keys() -> impl Iterator<Item = &'static str> {
        SpecialTokens::KEYS
            .iter()
            .chain(VlaNumbers::KEYS)
            .copied()
            .chain([
                "m2tok.vla.action.representation",
                "m2tok.vla.action.anchor",
                "m2tok.vla.decode",
            ])
    }
    /// Writes the `m2tok.vla.*` keys.
    pub fn write(&self, w: &mut GgufWriter) {
        self.tokens.write(w);
        VlaNumbers {
            text_len: self.text_len,
            state_bins: self.state_bins,
            state_min: self.state_min,
            state_max: self.state_max,
            action_scale: self.action_scale,
        }
        .write(w);
        w.set(
            "m2tok.vla.action.representation",
            Value::String(REPRESENTATION.into()),
        );
        w.set(
            "m2tok.vla.action.anchor",
            Value::String(self.anchor.name().into()),
        );
        w.set("m2tok.vla.decode", Value::String(self.decode.name().into()));
    }
    /// Reads and validates the `m2tok.vla.*` keys.
    pub fn read(h: &Gguf) -> Result<Self> {
        let tokens = SpecialTokens::read(h)?;
        let rep = h.string("m2tok.vla.action.representation")?;
        if rep != REPRESENTATION {
            return Err(invalid(
                "vla config",
                format!("action representation {rep:?} is not supported"),
            ));
        }
        let anchor_name = h.string("m2tok.vla.action.anchor")?;
        let anchor = AnchorMode::from_name(anchor_name)
            .ok_or_else(|| invalid("vla config", format!("unknown anchor {anchor_name:?}")))?;
        if h.get("m2tok.vla.decode").is_none() {
            // Files converted before the decoding was recorded: say how to make one.
            return Err(invalid(
                "vla config",
                "metadata key \"m2tok.vla.decode\" is missing: convert the checkpoint again \
                 (m2tok-model convert --decode autoregressive|parallel, as it was trained)",
            ));
        }
        let decode_name = h.string("m2tok.vla.decode")?;
        let decode = DecodeMode::from_name(decode_name).ok_or_else(|| {
            invalid(
                "vla config",
                format!("unknown decode {decode_name:?} (autoregressive, parallel)"),
            )
        })?;
        let n = VlaNumbers::read(h)?;
        let c = VlaConfig {
            tokens,
            text_len: n.text_len,
            state_bins: n.state_bins,
            state_min: n.state_min,
            state_max: n.state_max,
            anchor,
            action_scale: n.action_scale,
            decode,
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
