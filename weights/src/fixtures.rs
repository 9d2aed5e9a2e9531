//! Tiny random checkpoints in the released layouts (M²Tok state dict, Hugging Face Qwen2
//! and SigLIP directories, projectors, a BPE `tokenizer.json`), for tests, CI and demos
//! on machines that cannot download real ones. Same names and shape rules as the real
//! models; only the sizes are small.

use crate::config::{M2TokConfig, SPECIAL_TOKEN_NAMES};
use crate::error::{Result, WeightsError};
use crate::manifest::{self, Expected};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Deterministic xorshift generator for fixture values.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Paths of a written fixture set.
#[derive(Clone, Debug)]
pub struct FixturePaths {
    /// M²Tok state dict.
    pub m2tok: PathBuf,
    /// Qwen2 directory.
    pub lm: PathBuf,
    /// SigLIP directory.
    pub vision: PathBuf,
    /// Projectors.
    pub projectors: PathBuf,
    /// tokenizer.json.
    pub tokenizer: PathBuf,
}

/// A small M²Tok config: the released structure with narrow widths.
pub fn tiny_m2tok_config() -> M2TokConfig {
    M2TokConfig {
        hidden: 32,
        resnet_width: 96,
        quant_dims: vec![32, 64, 64],
        post_quant_dims: vec![64, 64, 32],
        codes: 16,
        code_dim: 8,
        ..M2TokConfig::released()
    }
}

fn write_safetensors(path: &Path, tensors: &[Expected], rng: &mut Rng, scale: f32) -> Result<()> {
    let mut bufs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for e in tensors {
        let n: usize = e.shape.iter().product();
        // Norm weights near 1, everything else small and centred.
        let is_norm = e.name.contains("norm") && e.name.ends_with("weight");
        let vals: Vec<u8> = (0..n)
            .flat_map(|_| {
                let v = if is_norm {
                    1.0 + 0.1 * rng.next()
                } else {
                    scale * rng.next()
                };
                v.to_le_bytes()
            })
            .collect();
        bufs.push((e.name.clone(), e.shape.clone(), vals));
    }
    let views: Vec<(String, TensorView<'_>)> = bufs
        .iter()
        .map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| WeightsError::input(path.display().to_string(), e.to_string()))?;
    safetensors::serialize_to_file(views, &None::<HashMap<String, String>>, path)
        .map_err(|e| WeightsError::input(path.display().to_string(), e.to_string()))
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(|e| WeightsError::io(path, e))
}

/// Tokens of [`tiny_tokenizer_json`] before the VLA's appended ones.
pub const TINY_BASE_TOKENS: usize = 260;

/// A byte-level BPE `tokenizer.json`: the 256 byte tokens, three merges (`th`, `the`,
/// ` the`) and `<|endoftext|>`, with Qwen's kind of pre-tokenizer (byte level), so the
/// runtime's text tokenizer runs on it.
pub fn tiny_tokenizer_json() -> String {
    let alphabet = crate::tokenizer_json::byte_level_alphabet();
    let esc = |c: char| match c {
        '"' => "\\\"".to_string(),
        '\\' => "\\\\".to_string(),
        c => c.to_string(),
    };
    let mut vocab: Vec<String> = alphabet
        .iter()
        .enumerate()
        .map(|(i, &c)| format!("\"{}\": {i}", esc(c)))
        .collect();
    let sp = alphabet[b' ' as usize];
    vocab.push("\"th\": 256".into());
    vocab.push("\"the\": 257".into());
    vocab.push(format!("\"{sp}the\": 258"));
    format!(
        r#"{{"version":"1.0","added_tokens":[{{"id":259,"content":"<|endoftext|>","special":true}}],"normalizer":null,"pre_tokenizer":{{"type":"ByteLevel","add_prefix_space":false,"trim_offsets":false,"use_regex":false}},"model":{{"type":"BPE","vocab":{{{}}},"merges":["t h","th e","{sp} the"]}}}}"#,
        vocab.join(",")
    )
}

/// Writes the M²Tok state dict of `config` with random values to `path`.
pub fn write_m2tok(path: &Path, config: &M2TokConfig, seed: u64) -> Result<()> {
    write_safetensors(path, &manifest::m2tok(config), &mut Rng(seed | 1), 0.2)
}

/// Writes a whole tiny VLA checkpoint set under `dir` (created if needed).
pub fn write_tiny_vla(dir: &Path, seed: u64) -> Result<FixturePaths> {
    std::fs::create_dir_all(dir.join("lm")).map_err(|e| WeightsError::io(dir, e))?;
    std::fs::create_dir_all(dir.join("vision")).map_err(|e| WeightsError::io(dir, e))?;
    let mut rng = Rng(seed | 1);
    let m2 = tiny_m2tok_config();
    let paths = FixturePaths {
        m2tok: dir.join("m2tok.safetensors"),
        lm: dir.join("lm"),
        vision: dir.join("vision"),
        projectors: dir.join("projectors.safetensors"),
        tokenizer: dir.join("tokenizer.json"),
    };
    write_safetensors(&paths.m2tok, &manifest::m2tok(&m2), &mut rng, 0.2)?;

    // 259 base tokens + 1 added; the VLA appends 15 specials, 512 state and 128 action tokens.
    let base = TINY_BASE_TOKENS;
    let vocab = base + SPECIAL_TOKEN_NAMES.len() + 512 + m2.quant_heads * m2.codes;
    write_text(&paths.tokenizer, &tiny_tokenizer_json())?;
    let lm = crate::Qwen2Config {
        hidden: 64,
        layers: 2,
        heads: 4,
        kv_heads: 2,
        head_dim: 16,
        intermediate: 96,
        rms_eps: 1e-6,
        rope_theta: 1e6,
        vocab,
        tied_embeddings: true,
        max_positions: 512,
    };
    write_text(
        &paths.lm.join("config.json"),
        &format!(
            r#"{{"architectures":["Qwen2ForCausalLM"],"hidden_size":64,"num_hidden_layers":2,"num_attention_heads":4,"num_key_value_heads":2,"intermediate_size":96,"rms_norm_eps":1e-6,"rope_theta":1000000.0,"vocab_size":{vocab},"tie_word_embeddings":true,"max_position_embeddings":512}}"#
        ),
    )?;
    write_safetensors(
        &paths.lm.join("model.safetensors"),
        &manifest::qwen2(&lm),
        &mut rng,
        0.1,
    )?;

    let vis = crate::SiglipConfig {
        hidden: 48,
        layers: 3,
        source_layers: 3,
        heads: 4,
        intermediate: 80,
        ln_eps: 1e-6,
        patch: 8,
        image_size: 32,
        channels: 3,
        image_mean: vec![0.5; 3],
        image_std: vec![0.5; 3],
    };
    write_text(
        &paths.vision.join("config.json"),
        r#"{"model_type":"siglip_vision_model","hidden_size":48,"num_hidden_layers":3,"num_attention_heads":4,"intermediate_size":80,"patch_size":8,"image_size":32,"layer_norm_eps":1e-6,"hidden_act":"gelu_pytorch_tanh"}"#,
    )?;
    let mut vt = manifest::siglip(&vis);
    // Real towers also carry these; the converter must skip them.
    vt.push(Expected {
        name: "vision_model.post_layernorm.weight".into(),
        shape: vec![48],
    });
    vt.push(Expected {
        name: "vision_model.post_layernorm.bias".into(),
        shape: vec![48],
    });
    write_safetensors(&paths.vision.join("model.safetensors"), &vt, &mut rng, 0.1)?;

    let proj = crate::ProjectorConfig {
        image_dims: vec![48, 40, 40, 64],
        action_dims: vec![m2.code_dim, 24, 40, 64],
    };
    write_safetensors(
        &paths.projectors,
        &manifest::projectors(&proj),
        &mut rng,
        0.2,
    )?;
    Ok(paths)
}
