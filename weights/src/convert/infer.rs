//! The configs a conversion writes, inferred from tensor shapes (M²Tok, projectors) or
//! read from the checkpoints' `config.json` (Qwen2, SigLIP).

use super::sources::Sources;
use super::{ConvertOptions, input_err};
use crate::config::{M2TokConfig, ProjectorConfig, Qwen2Config, SiglipConfig};
use crate::error::{Result, WeightsError};
use std::path::Path;

/// Counts `fmt(i)` names present from i = start on.
fn count_present(src: &Sources, start: usize, fmt: impl Fn(usize) -> String) -> usize {
    (start..)
        .take_while(|&i| src.shape(&fmt(i)).is_some())
        .count()
}

/// Infers the M²Tok geometry from tensor shapes; `chunk_len` and attention heads are not
/// visible in the weights and come from the options.
pub(super) fn infer_m2tok(src: &Sources, opts: &ConvertOptions) -> Result<M2TokConfig> {
    let w = "m2tok checkpoint";
    let first = src.shape("encoder.model.0.0.weight").ok_or_else(|| {
        input_err(
            w,
            "no encoder.model.0.0.weight (is this an M²Tok state dict?)",
        )
    })?;
    let [hidden, action_dim, _] = first[..] else {
        return Err(input_err(
            w,
            "encoder.model.0.0.weight is not a Conv1d weight",
        ));
    };
    let down_blocks = count_present(src, 1, |d| format!("encoder.model.{d}.0.weight"));
    let resnet_blocks = count_present(src, 0, |b| {
        format!("encoder.model.1.1.model.{b}.model.1.weight")
    });
    let resnet_width = src
        .shape("encoder.model.1.1.model.0.model.1.weight")
        .map_or(0, |s| s[0]);
    let dims = |prefix: &str| -> Vec<usize> {
        let n = count_present(src, 0, |i| format!("{prefix}.{i}.attn.q_proj.weight"));
        let mut d = Vec::new();
        for i in 0..n {
            if let Some(s) = src.shape(&format!("{prefix}.{i}.attn.q_proj.weight")) {
                if i == 0 {
                    d.push(s[1]);
                }
                d.push(s[0]);
            }
        }
        d
    };
    let quant_heads = count_present(src, 0, |h| {
        format!("quantizer.codebooks.{h}.codebook.weight")
    });
    let book = src
        .shape("quantizer.codebooks.0.codebook.weight")
        .unwrap_or_default();
    let c = M2TokConfig {
        action_dim,
        chunk_len: opts.chunk_len,
        hidden,
        down_blocks,
        resnet_blocks,
        resnet_width,
        quant_dims: dims("quant_proj"),
        post_quant_dims: dims("post_quant_proj"),
        attn_heads: opts.m2tok_attn_heads,
        quant_heads,
        codes: book.first().copied().unwrap_or(0),
        code_dim: book.get(1).copied().unwrap_or(0),
        rms_eps: 1e-6,
    };
    c.validate()?;
    Ok(c)
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| WeightsError::io(path, e))?;
    serde_json::from_str(&text)
        .map_err(|e| input_err(&path.display().to_string(), format!("not valid JSON: {e}")))
}

fn json_usize(
    j: &serde_json::Value,
    key: &str,
    default: Option<usize>,
    src: &str,
) -> Result<usize> {
    match j.get(key) {
        Some(v) => v
            .as_u64()
            .map(|x| x as usize)
            .ok_or_else(|| input_err(src, format!("{key} is not an integer"))),
        None => default.ok_or_else(|| input_err(src, format!("{key} is missing"))),
    }
}

fn json_f32(j: &serde_json::Value, key: &str, default: f32) -> f32 {
    j.get(key)
        .and_then(|v| v.as_f64())
        .map_or(default, |v| v as f32)
}

/// RoPE base: `rope_theta` (transformers 4) or `rope_parameters.rope_theta` (5); only
/// the plain rotary embedding is supported.
fn rope_theta(j: &serde_json::Value, src: &str) -> Result<f32> {
    let params = j.get("rope_parameters").or_else(|| j.get("rope_scaling"));
    if let Some(p) = params.filter(|p| !p.is_null()) {
        let kind = p
            .get("rope_type")
            .or_else(|| p.get("type"))
            .and_then(|v| v.as_str())
            .unwrap_or("default");
        if kind != "default" {
            return Err(input_err(
                src,
                format!("rope type {kind:?} is not supported (default only)"),
            ));
        }
        if let Some(t) = p.get("rope_theta").and_then(|v| v.as_f64()) {
            return Ok(t as f32);
        }
    }
    Ok(json_f32(j, "rope_theta", 10_000.0))
}

pub(super) fn qwen2_config(dir: &Path, src: &Sources) -> Result<Qwen2Config> {
    let path = dir.join("config.json");
    let s = path.display().to_string();
    let j = read_json(&path)?;
    let hidden = json_usize(&j, "hidden_size", None, &s)?;
    let heads = json_usize(&j, "num_attention_heads", None, &s)?;
    let embed = src
        .shape("model.embed_tokens.weight")
        .ok_or_else(|| input_err(&s, "no model.embed_tokens.weight in the LM checkpoint"))?;
    let c = Qwen2Config {
        hidden,
        layers: json_usize(&j, "num_hidden_layers", None, &s)?,
        heads,
        kv_heads: json_usize(&j, "num_key_value_heads", Some(heads), &s)?,
        head_dim: json_usize(&j, "head_dim", Some(hidden / heads.max(1)), &s)?,
        intermediate: json_usize(&j, "intermediate_size", None, &s)?,
        rms_eps: json_f32(&j, "rms_norm_eps", 1e-6),
        rope_theta: rope_theta(&j, &s)?,
        vocab: embed[0],
        tied_embeddings: j
            .get("tie_word_embeddings")
            .and_then(|v| v.as_bool())
            .unwrap_or(true),
        max_positions: json_usize(&j, "max_position_embeddings", Some(32_768), &s)?,
    };
    c.validate()?;
    Ok(c)
}

pub(super) fn siglip_config(dir: &Path, feature_layer: i64) -> Result<SiglipConfig> {
    let path = dir.join("config.json");
    let s = path.display().to_string();
    let top = read_json(&path)?;
    let j = top.get("vision_config").cloned().unwrap_or(top);
    let source_layers = json_usize(&j, "num_hidden_layers", Some(12), &s)?;
    // hidden_states has source_layers + 1 entries; entry i is the output of layer i - 1.
    let idx = if feature_layer < 0 {
        source_layers as i64 + 1 + feature_layer
    } else {
        feature_layer
    };
    if idx < 0 || idx > source_layers as i64 {
        return Err(input_err(
            &s,
            format!("feature layer {feature_layer} outside 0..={source_layers}"),
        ));
    }
    let channels = json_usize(&j, "num_channels", Some(3), &s)?;
    let (mut mean, mut std) = (vec![0.5; channels], vec![0.5; channels]);
    let pre = dir.join("preprocessor_config.json");
    if pre.exists() {
        let p = read_json(&pre)?;
        let arr = |k: &str| {
            p.get(k).and_then(|v| v.as_array()).map(|a| {
                a.iter()
                    .filter_map(|x| x.as_f64())
                    .map(|x| x as f32)
                    .collect::<Vec<_>>()
            })
        };
        if let (Some(m), Some(sd)) = (arr("image_mean"), arr("image_std")) {
            mean = m;
            std = sd;
        }
    }
    let act = j
        .get("hidden_act")
        .and_then(|v| v.as_str())
        .unwrap_or("gelu_pytorch_tanh");
    if act != "gelu_pytorch_tanh" {
        return Err(input_err(
            &s,
            format!("hidden_act {act:?} is not supported (gelu_pytorch_tanh)"),
        ));
    }
    let c = SiglipConfig {
        hidden: json_usize(&j, "hidden_size", Some(768), &s)?,
        layers: idx as usize,
        source_layers,
        heads: json_usize(&j, "num_attention_heads", Some(12), &s)?,
        intermediate: json_usize(&j, "intermediate_size", Some(3072), &s)?,
        ln_eps: json_f32(&j, "layer_norm_eps", 1e-6),
        patch: json_usize(&j, "patch_size", Some(16), &s)?,
        image_size: json_usize(&j, "image_size", Some(224), &s)?,
        channels,
        image_mean: mean,
        image_std: std,
    };
    c.validate()?;
    Ok(c)
}

pub(super) fn projector_config(src: &Sources) -> Result<ProjectorConfig> {
    let dims = |prefix: &str| -> Result<Vec<usize>> {
        let mut d = Vec::new();
        let mut i = 0;
        while let Some(s) = src.shape(&format!("{prefix}.{i}.weight")) {
            if s.len() != 2 {
                return Err(input_err(
                    "projectors",
                    format!("{prefix}.{i}.weight is not a matrix"),
                ));
            }
            if d.is_empty() {
                d.push(s[1]);
            }
            d.push(s[0]);
            i += 2;
        }
        if d.is_empty() {
            return Err(input_err("projectors", format!("no {prefix}.0.weight")));
        }
        Ok(d)
    };
    Ok(ProjectorConfig {
        image_dims: dims("image_projector")?,
        action_dims: dims("action_projector")?,
    })
}
