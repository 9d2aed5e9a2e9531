//! Reading the ids the VLA needs from a Hugging Face `tokenizer.json`: the base length and,
//! when the file already holds the appended tokens, their recorded ids.

use crate::config::{SPECIAL_TOKEN_NAMES, SpecialTokens};
use crate::error::{Result, WeightsError};
use serde_json::Value as Json;

fn bad(reason: impl Into<String>) -> WeightsError {
    WeightsError::input("tokenizer.json", reason)
}

/// Every `(token, id)` the file defines: the model vocabulary and the added tokens.
fn all_ids(json: &Json) -> Result<Vec<(String, u32)>> {
    let mut out = Vec::new();
    let vocab = json
        .pointer("/model/vocab")
        .and_then(Json::as_object)
        .ok_or_else(|| bad("no model.vocab object (only BPE tokenizers are supported)"))?;
    for (tok, id) in vocab {
        let id = id
            .as_u64()
            .filter(|&i| i <= u32::MAX as u64)
            .ok_or_else(|| bad(format!("token {tok:?} has no valid id")))?;
        out.push((tok.clone(), id as u32));
    }
    if let Some(added) = json.get("added_tokens").and_then(Json::as_array) {
        for t in added {
            let content = t
                .get("content")
                .and_then(Json::as_str)
                .ok_or_else(|| bad("added token without content"))?;
            let id = t
                .get("id")
                .and_then(Json::as_u64)
                .filter(|&i| i <= u32::MAX as u64)
                .ok_or_else(|| bad(format!("added token {content:?} has no valid id")))?;
            out.push((content.to_string(), id as u32));
        }
    }
    Ok(out)
}

/// The VLA's special-token ids for this tokenizer: read from the file when it already
/// contains `<s>` … `<act_N>` (a VLA tokenizer saved after adding them), otherwise placed
/// right after the base tokenizer's last id, as the released code's `add_tokens` does.
pub fn special_tokens(text: &str, state_bins: u32, action_tokens: u32) -> Result<SpecialTokens> {
    let json: Json = serde_json::from_str(text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
    let ids = all_ids(&json)?;
    let find = |name: &str| ids.iter().find(|(t, _)| t == name).map(|&(_, id)| id);
    if let Some(first) = find(SPECIAL_TOKEN_NAMES[0]).filter(|_| find("<soi>").is_some()) {
        // Already present: they must be the contiguous block SPEC §2 describes.
        let t = SpecialTokens::after_base(first, state_bins, action_tokens);
        for (i, name) in SPECIAL_TOKEN_NAMES.iter().enumerate() {
            if find(name) != Some(first + i as u32) {
                return Err(bad(format!("{name} is not at id {}", first + i as u32)));
            }
        }
        for (name, id) in [
            ("<state_0>".to_string(), t.state_base),
            (format!("<act_{}>", action_tokens - 1), t.vocab_size - 1),
        ] {
            if find(&name) != Some(id) {
                return Err(bad(format!("{name} is not at id {id}")));
            }
        }
        return Ok(t);
    }
    let base = ids
        .iter()
        .map(|&(_, id)| id)
        .max()
        .ok_or_else(|| bad("empty vocabulary"))?;
    let base_len = base.checked_add(1).ok_or_else(|| bad("ids overflow"))?;
    let end = base_len as u64 + 15 + state_bins as u64 + action_tokens as u64;
    if end > u32::MAX as u64 {
        return Err(bad("appended ids overflow u32"));
    }
    Ok(SpecialTokens::after_base(
        base_len,
        state_bins,
        action_tokens,
    ))
}

/// GPT-2's map from bytes to printable characters, the alphabet of byte-level BPE
/// vocabularies (Qwen's among them): printable Latin-1 bytes map to themselves, the rest
/// to U+0100 onwards in byte order.
pub fn byte_level_alphabet() -> [char; 256] {
    let mut map = ['\0'; 256];
    let mut next = 256u32;
    for b in 0..256u32 {
        let printable = (b'!' as u32..=b'~' as u32).contains(&b)
            || (0xA1..=0xAC).contains(&b)
            || (0xAE..=0xFF).contains(&b);
        let code = if printable {
            b
        } else {
            next += 1;
            next - 1
        };
        map[b as usize] = char::from_u32(code).unwrap_or('\0');
    }
    map
}
