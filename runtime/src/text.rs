//! The instruction's text tokenizer: Hugging Face byte-level BPE as `tokenizer.json`
//! describes it (Qwen2/Qwen2.5/Qwen3), giving the same ids as transformers' fast tokenizer.
//!
//! Steps, as the `tokenizers` library runs them: split out added tokens (exact matches),
//! normalise the rest (NFC, when the file says so), cut it with the pre-tokenizer's
//! `Split` regex (each match and each gap a piece), map each piece's UTF-8 bytes to the
//! byte-level alphabet, and merge by the lowest-ranked pair until no merge applies.
//! Anything in the file outside that family (other models, normalisers, byte fallback,
//! subword prefixes) is refused at load rather than tokenized differently.
//!
//! It runs when the instruction changes, outside the control loop, and may allocate.

use crate::error::{Result, RuntimeError};
use fancy_regex::Regex;
use serde_json::Value as Json;
use std::collections::HashMap;
use unicode_normalization::UnicodeNormalization;

fn bad(reason: impl Into<String>) -> RuntimeError {
    RuntimeError::WrongModel(format!("tokenizer.json: {}", reason.into()))
}

use m2tok_weights::tokenizer_json::byte_level_alphabet as byte_alphabet;

/// A loaded byte-level BPE tokenizer.
pub struct TextTokenizer {
    vocab: HashMap<String, u32>,
    ranks: HashMap<(String, String), u32>,
    added: Vec<(String, u32)>,
    split: Option<Regex>,
    nfc: bool,
    bytes: [char; 256],
}

impl std::fmt::Debug for TextTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "TextTokenizer({} tokens, {} merges, {} added)",
            self.vocab.len(),
            self.ranks.len(),
            self.added.len()
        )
    }
}

fn normalizer_is_nfc(n: &Json) -> Result<bool> {
    match n {
        Json::Null => Ok(false),
        j if j["type"] == "NFC" => Ok(true),
        j if j["type"] == "Sequence" => {
            let parts = j["normalizers"]
                .as_array()
                .ok_or_else(|| bad("bad normalizer"))?;
            match parts.as_slice() {
                [] => Ok(false),
                [one] => normalizer_is_nfc(one),
                _ => Err(bad("only an NFC normalizer is supported")),
            }
        }
        j => Err(bad(format!("normalizer {} is not supported", j["type"]))),
    }
}

/// The `Split` regex of the pre-tokenizer, after checking the rest is plain byte-level.
fn split_regex(p: &Json) -> Result<Option<Regex>> {
    let parts: Vec<&Json> = match p["type"].as_str() {
        Some("Sequence") => p["pretokenizers"]
            .as_array()
            .ok_or_else(|| bad("bad pre_tokenizer"))?
            .iter()
            .collect(),
        Some(_) => vec![p],
        None => return Err(bad("no pre_tokenizer")),
    };
    let mut split = None;
    let mut byte_level = false;
    for part in parts {
        match part["type"].as_str() {
            Some("Split") => {
                let pat = part["pattern"]["Regex"]
                    .as_str()
                    .ok_or_else(|| bad("Split without a Regex pattern"))?;
                if part["behavior"] != "Isolated" || part["invert"] == true {
                    return Err(bad("only Split with behavior Isolated is supported"));
                }
                split = Some(Regex::new(pat).map_err(|e| bad(format!("split regex: {e}")))?);
            }
            Some("ByteLevel") => {
                if part["add_prefix_space"] == true || part["use_regex"] == true {
                    return Err(bad(
                        "ByteLevel with add_prefix_space or use_regex is not supported",
                    ));
                }
                byte_level = true;
            }
            other => return Err(bad(format!("pre-tokenizer {other:?} is not supported"))),
        }
    }
    if !byte_level {
        return Err(bad("only byte-level BPE tokenizers are supported"));
    }
    Ok(split)
}

impl TextTokenizer {
    /// Parses a `tokenizer.json`.
    pub fn from_json(text: &str) -> Result<Self> {
        let j: Json = serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
        let m = &j["model"];
        if m["type"] != "BPE" {
            return Err(bad("only BPE models are supported"));
        }
        for (k, ok) in [
            ("byte_fallback", m["byte_fallback"] != true),
            (
                "continuing_subword_prefix",
                m["continuing_subword_prefix"].is_null() || m["continuing_subword_prefix"] == "",
            ),
            (
                "end_of_word_suffix",
                m["end_of_word_suffix"].is_null() || m["end_of_word_suffix"] == "",
            ),
            ("ignore_merges", m["ignore_merges"] != true),
        ] {
            if !ok {
                return Err(bad(format!("model.{k} is not supported")));
            }
        }
        let vocab: HashMap<String, u32> = m["vocab"]
            .as_object()
            .ok_or_else(|| bad("no model.vocab"))?
            .iter()
            .map(|(k, v)| {
                v.as_u64()
                    .filter(|&i| i <= u32::MAX as u64)
                    .map(|i| (k.clone(), i as u32))
                    .ok_or_else(|| bad(format!("token {k:?} has no id")))
            })
            .collect::<Result<_>>()?;
        let mut ranks = HashMap::new();
        for (r, mg) in m["merges"]
            .as_array()
            .ok_or_else(|| bad("no merges"))?
            .iter()
            .enumerate()
        {
            let pair = match mg {
                Json::String(s) => s
                    .split_once(' ')
                    .map(|(a, b)| (a.to_string(), b.to_string())),
                Json::Array(a) if a.len() == 2 => match (a[0].as_str(), a[1].as_str()) {
                    (Some(x), Some(y)) => Some((x.to_string(), y.to_string())),
                    _ => None,
                },
                _ => None,
            }
            .ok_or_else(|| bad(format!("merge {r} is malformed")))?;
            ranks.entry(pair).or_insert(r as u32);
        }
        let mut added: Vec<(String, u32)> = Vec::new();
        if let Some(list) = j["added_tokens"].as_array() {
            for t in list {
                let (Some(c), Some(id)) = (t["content"].as_str(), t["id"].as_u64()) else {
                    return Err(bad("added token without content or id"));
                };
                if t["lstrip"] == true || t["rstrip"] == true || t["single_word"] == true {
                    return Err(bad(format!(
                        "added token {c:?}: lstrip/rstrip/single_word not supported"
                    )));
                }
                added.push((c.to_string(), id as u32));
            }
        }
        // Longest first, so that a token containing another is matched whole.
        added.sort_by_key(|a| std::cmp::Reverse(a.0.len()));
        Ok(TextTokenizer {
            nfc: normalizer_is_nfc(&j["normalizer"])?,
            split: split_regex(&j["pre_tokenizer"])?,
            vocab,
            ranks,
            added,
            bytes: byte_alphabet(),
        })
    }

    /// The tokenizer stored in a model file (GGUF key `tokenizer.huggingface.json`).
    pub fn from_model_file(f: &m2tok_weights::ModelFile) -> Result<Self> {
        use m2tok_weights::meta::MetaRead;
        let text = f.header().string("tokenizer.huggingface.json")?;
        Self::from_json(text)
    }

    /// Token ids of `text` (no special tokens added), as transformers' fast tokenizer
    /// gives them.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let mut out = Vec::new();
        let mut rest = text;
        while !rest.is_empty() {
            // The earliest added token in the rest (longest at a tie).
            let hit = self
                .added
                .iter()
                .filter_map(|(c, id)| rest.find(c.as_str()).map(|at| (at, c.len(), *id)))
                .min_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)));
            let (plain, after) = match hit {
                Some((at, len, id)) => {
                    self.encode_plain(&rest[..at], &mut out)?;
                    out.push(id);
                    ("", &rest[at + len..])
                }
                None => (rest, ""),
            };
            self.encode_plain(plain, &mut out)?;
            rest = after;
        }
        Ok(out)
    }

    fn encode_plain(&self, text: &str, out: &mut Vec<u32>) -> Result<()> {
        if text.is_empty() {
            return Ok(());
        }
        let norm: String = if self.nfc {
            text.nfc().collect()
        } else {
            text.to_string()
        };
        match &self.split {
            None => self.encode_piece(&norm, out),
            Some(re) => {
                let mut last = 0;
                for m in re.find_iter(&norm) {
                    let m = m.map_err(|e| bad(format!("split regex failed: {e}")))?;
                    if m.start() > last {
                        self.encode_piece(&norm[last..m.start()], out)?;
                    }
                    self.encode_piece(m.as_str(), out)?;
                    last = m.end();
                }
                if last < norm.len() {
                    self.encode_piece(&norm[last..], out)?;
                }
                Ok(())
            }
        }
    }

    /// Byte-level BPE of one pre-token.
    fn encode_piece(&self, piece: &str, out: &mut Vec<u32>) -> Result<()> {
        let mut syms: Vec<String> = piece
            .bytes()
            .map(|b| self.bytes[b as usize].to_string())
            .collect();
        loop {
            let best = syms
                .windows(2)
                .enumerate()
                .filter_map(|(i, w)| {
                    self.ranks
                        .get(&(w[0].clone(), w[1].clone()))
                        .map(|&r| (r, i))
                })
                .min();
            let Some((_, i)) = best else { break };
            let merged = format!("{}{}", syms[i], syms[i + 1]);
            syms[i] = merged;
            syms.remove(i + 1);
        }
        for s in syms {
            let id = self
                .vocab
                .get(&s)
                .ok_or_else(|| bad(format!("symbol {s:?} is not in the vocabulary")))?;
            out.push(*id);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_alphabet_is_a_bijection() {
        let m = byte_alphabet();
        let mut seen = std::collections::HashSet::new();
        assert!(m.iter().all(|c| seen.insert(*c)));
        assert_eq!(m[b'a' as usize], 'a');
        assert_eq!(m[b' ' as usize], 'Ġ');
        assert_eq!(m[b'\n' as usize], 'Ċ');
    }

    #[test]
    fn merges_apply_by_rank() {
        let json = r#"{"model":{"type":"BPE","vocab":{"a":0,"b":1,"ab":2,"c":3,"abc":4,"bc":5},
            "merges":["b c","a b","ab c"]},"pre_tokenizer":{"type":"ByteLevel","add_prefix_space":false,"use_regex":false},
            "added_tokens":[{"id":9,"content":"<x>"}]}"#;
        let t = TextTokenizer::from_json(json).unwrap();
        // "b c" ranks first: a + bc, and "a bc" is no merge.
        assert_eq!(t.encode("abc").unwrap(), vec![0, 5]);
        assert_eq!(t.encode("ab<x>c").unwrap(), vec![2, 9, 3]);
    }

    #[test]
    fn unsupported_files_are_refused() {
        assert!(TextTokenizer::from_json("{}").is_err());
        assert!(TextTokenizer::from_json(r#"{"model":{"type":"WordPiece"}}"#).is_err());
    }
}
