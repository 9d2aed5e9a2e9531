//! The prompt of SPEC §2, slot by slot, and the state tokens.
//!
//! `<s> <sot> text[text_len] <eot> <left_arm_sost> state[7] <left_arm_eost>
//! <right_arm_sost> state[7] <right_arm_eost> <soi> image[tokens] <eoi>`, then the
//! answer's first (forced) `<left_arm_soa>`, which the prefill runs too. Text beyond
//! `text_len` ids is cut (the first ids are kept, as the reference tokenizer truncates);
//! shorter text is right-padded with `<pad>`, and pads are invisible to attention.

use m2tok_weights::{SpecialTokens, VlaConfig};

/// Joint values per arm in the prompt's state block.
pub const STATE_PER_ARM: usize = 7;

/// Where each part of the prompt sits (absolute positions).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PromptLayout {
    /// First text slot.
    pub text_at: usize,
    /// Text slots.
    pub text_len: usize,
    /// First image slot.
    pub image_at: usize,
    /// Image slots.
    pub image_len: usize,
    /// Positions through `<eoi>`.
    pub prompt_len: usize,
}

impl PromptLayout {
    /// The layout for `text_len` text slots and `image_len` image embeddings.
    pub fn new(text_len: usize, image_len: usize) -> Self {
        let text_at = 2;
        let after_text = text_at + text_len + 1; // <eot>
        let image_at = after_text + 2 * (STATE_PER_ARM + 2) + 1; // two state blocks, <soi>
        PromptLayout {
            text_at,
            text_len,
            image_at,
            image_len,
            prompt_len: image_at + image_len + 1,
        }
    }

    /// Positions the prefill runs: the prompt and the forced first `<left_arm_soa>`.
    pub fn prefill_len(&self) -> usize {
        self.prompt_len + 1
    }

    /// Positions that depend only on the instruction (`<s> <sot> text <eot>`): their
    /// keys and values can be kept while the instruction does not change.
    pub fn text_prefix_len(&self) -> usize {
        self.text_at + self.text_len + 1
    }
}

/// State token bin of one joint value: clipped to `[min, max]`, `bins` uniform bins.
pub fn state_bin(v: f32, bins: usize, min: f32, max: f32) -> u32 {
    let q = (v.clamp(min, max) as f64 - min as f64) / (max as f64 - min as f64);
    ((q * bins as f64).floor() as usize).min(bins - 1) as u32
}

/// Writes the prefill's token ids into `ids` and whether each slot is visible into
/// `visible` (both `prefill_len` long). Image slots get `<pad>` ids (their embeddings
/// are the projected features). Returns true if the text was truncated.
pub fn fill(
    layout: &PromptLayout,
    vla: &VlaConfig,
    text: &[u32],
    qpos: &[f32],
    ids: &mut [u32],
    visible: &mut [bool],
) -> bool {
    let t: &SpecialTokens = &vla.tokens;
    let n = layout.prefill_len();
    let (ids, visible) = (&mut ids[..n], &mut visible[..n]);
    visible.fill(true);
    let kept = text.len().min(layout.text_len);
    ids[0] = t.bos;
    ids[1] = t.sot;
    let slots = layout.text_at..layout.text_at + layout.text_len;
    ids[slots.clone()].fill(t.pad);
    ids[layout.text_at..layout.text_at + kept].copy_from_slice(&text[..kept]);
    visible[layout.text_at + kept..slots.end].fill(false);
    let mut p = layout.text_at + layout.text_len;
    let mut put = |id: u32, p: &mut usize| {
        ids[*p] = id;
        *p += 1;
    };
    put(t.eot, &mut p);
    for (arm, (open, close)) in [(t.left_sost, t.left_eost), (t.right_sost, t.right_eost)]
        .into_iter()
        .enumerate()
    {
        put(open, &mut p);
        for j in 0..STATE_PER_ARM {
            let v = qpos[arm * STATE_PER_ARM + j];
            put(
                t.state_base + state_bin(v, vla.state_bins, vla.state_min, vla.state_max),
                &mut p,
            );
        }
        put(close, &mut p);
    }
    put(t.soi, &mut p);
    for _ in 0..layout.image_len {
        put(t.pad, &mut p);
    }
    put(t.eoi, &mut p);
    put(t.left_soa, &mut p);
    debug_assert_eq!(p, n);
    text.len() > layout.text_len
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_counts_match_the_spec() {
        let l = PromptLayout::new(40, 256);
        // <s> <sot> 40 <eot> = 43; two state blocks of 9 = 61; <soi> 256 <eoi> = 319.
        assert_eq!(l.prompt_len, 319);
        assert_eq!(l.image_at, 62);
        assert_eq!(l.text_prefix_len(), 43);
        assert_eq!(PromptLayout::new(38, 256).prompt_len, 317);
    }

    #[test]
    fn state_bins_clip_and_cover_the_range() {
        assert_eq!(state_bin(-5.0, 512, -3.0, 3.0), 0);
        assert_eq!(state_bin(-3.0, 512, -3.0, 3.0), 0);
        assert_eq!(state_bin(3.0, 512, -3.0, 3.0), 511);
        assert_eq!(state_bin(9.0, 512, -3.0, 3.0), 511);
        assert_eq!(state_bin(0.0, 512, -3.0, 3.0), 256);
        assert_eq!(state_bin(-0.001, 512, -3.0, 3.0), 255);
    }
}
