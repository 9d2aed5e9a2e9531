//! Conversion of safetensors checkpoints (Hugging Face Qwen2 and SigLIP layouts, the
//! projectors, and M²Tok state dicts exported to safetensors) into one model file, each
//! tensor class stored in the type chosen for it.

mod infer;
mod sources;
mod types;

pub use types::{TensorClass, TypeChoice, encode};

use crate::config::{AnchorMode, DecodeMode, KEY_HF_TOKENIZER, M2TokConfig, ModelKind, VlaConfig};
use crate::error::{Result, WeightsError};
use crate::gguf::{GgufWriter, PendingTensor, Value};
use crate::manifest::{self, Expected, ModelConfig};
use crate::tokenizer_json;
use infer::{infer_m2tok, projector_config, qwen2_config, siglip_config};
use m2tok_kernels::DType;
use m2tok_kernels::dtype::QK;
use sources::Sources;
use std::path::{Path, PathBuf};

/// What to convert and how.
#[derive(Clone, Debug)]
pub struct ConvertOptions {
    /// Output model file.
    pub out: PathBuf,
    /// M²Tok state dict exported to safetensors (required).
    pub m2tok: PathBuf,
    /// Chunk length k the tokenizer was trained with (not visible in the weights).
    pub chunk_len: usize,
    /// Attention heads of the ProcessLayers (not visible in the weights).
    pub m2tok_attn_heads: usize,
    /// Hugging Face Qwen2 directory (`config.json` + `*.safetensors`); VLA only.
    pub lm: Option<PathBuf>,
    /// Hugging Face SigLIP directory; VLA only.
    pub vision: Option<PathBuf>,
    /// Projectors in safetensors (`image_projector.*`, `action_projector.*`); VLA only.
    pub projectors: Option<PathBuf>,
    /// The VLA's `tokenizer.json`; VLA only.
    pub tokenizer: Option<PathBuf>,
    /// Which vision hidden state feeds the projector (-2: before the last layer).
    pub vision_feature_layer: i64,
    /// Stored type per class.
    pub types: TypeChoice,
    /// Anchor of decoded deltas.
    pub anchor: AnchorMode,
    /// How the policy decodes its answer (what the checkpoint was trained for).
    pub decode: DecodeMode,
    /// Instruction positions.
    pub text_len: usize,
    /// State bins per joint.
    pub state_bins: usize,
    /// `general.name`.
    pub name: String,
}

impl ConvertOptions {
    /// Options with the released defaults for the given M²Tok checkpoint and output.
    pub fn new(m2tok: PathBuf, out: PathBuf) -> Self {
        ConvertOptions {
            out,
            m2tok,
            chunk_len: 8,
            m2tok_attn_heads: 8,
            lm: None,
            vision: None,
            projectors: None,
            tokenizer: None,
            vision_feature_layer: -2,
            types: TypeChoice::default(),
            anchor: AnchorMode::QposNow,
            decode: DecodeMode::Autoregressive,
            text_len: 40,
            state_bins: 512,
            name: "m2tok".into(),
        }
    }
}

/// What a conversion wrote.
#[derive(Clone, Debug, Default)]
pub struct ConvertReport {
    /// Tensors written, with their stored type.
    pub written: Vec<(String, DType)>,
    /// Source tensors not needed by the runtime (not written).
    pub skipped: Vec<String>,
    /// Tensors stored in another type than their class asked for, and why.
    pub notes: Vec<String>,
    /// Bytes of the output file.
    pub file_bytes: u64,
}

fn input_err(what: &str, reason: impl Into<String>) -> WeightsError {
    WeightsError::input(what, reason)
}

/// Converts the checkpoints named in `opts` into one model file.
pub fn convert(opts: &ConvertOptions) -> Result<ConvertReport> {
    let mut src = Sources::new();
    src.add_path(&opts.m2tok)?;
    let parts = [&opts.lm, &opts.vision, &opts.projectors, &opts.tokenizer];
    let vla = parts.iter().any(|p| p.is_some());
    if vla && parts.iter().any(|p| p.is_none()) {
        return Err(WeightsError::Usage(
            "a VLA file needs --lm, --vision, --projectors and --tokenizer together".into(),
        ));
    }
    let m2tok = infer_m2tok(&src, opts)?;
    let mut w = GgufWriter::new();
    let mut config = ModelConfig {
        kind: ModelKind::ActionTokenizer,
        m2tok,
        lm: None,
        vision: None,
        projector: None,
        vla: None,
    };
    let mut tokenizer_text = None;
    if let (Some(lm_dir), Some(vis_dir), Some(proj), Some(tok)) =
        (&opts.lm, &opts.vision, &opts.projectors, &opts.tokenizer)
    {
        src.add_path(lm_dir)?;
        src.add_vision_path(vis_dir)?;
        src.add_path(proj)?;
        let text = std::fs::read_to_string(tok).map_err(|e| WeightsError::io(tok, e))?;
        let action_tokens = (config.m2tok.quant_heads * config.m2tok.codes) as u32;
        let tokens = tokenizer_json::special_tokens(&text, opts.state_bins as u32, action_tokens)?;
        config.kind = ModelKind::Vla;
        config.lm = Some(qwen2_config(lm_dir, &src)?);
        config.vision = Some(siglip_config(vis_dir, opts.vision_feature_layer)?);
        config.projector = Some(projector_config(&src)?);
        config.vla = Some(VlaConfig {
            tokens,
            text_len: opts.text_len,
            state_bins: opts.state_bins,
            state_min: -3.0,
            state_max: 3.0,
            anchor: opts.anchor,
            action_scale: 1.0,
            decode: opts.decode,
        });
        tokenizer_text = Some(text);
    }

    // Everything the runtime needs must be in the sources with the right shape.
    let expected: Vec<Expected> = config.expected_tensors();
    for e in &expected {
        let found = src
            .shape(&e.name)
            .ok_or_else(|| WeightsError::MissingTensor(e.name.clone()))?;
        if found != e.shape {
            return Err(WeightsError::ShapeMismatch {
                tensor: e.name.clone(),
                expected: e.shape.clone(),
                found,
            });
        }
    }

    w.set(
        "general.architecture",
        Value::String(config.kind.arch().into()),
    );
    w.set("general.name", Value::String(opts.name.clone()));
    w.set("m2tok.format_version", Value::U32(1));
    config.m2tok.write(&mut w);
    if let (Some(lm), Some(v), Some(p), Some(vl)) =
        (&config.lm, &config.vision, &config.projector, &config.vla)
    {
        lm.write(&mut w);
        v.write(&mut w);
        p.write(&mut w);
        vl.write(&mut w);
    }
    if let Some(text) = tokenizer_text {
        w.set(KEY_HF_TOKENIZER, Value::String(text));
    }
    // The written file must read back as a complete config of its kind.
    let mut report = ConvertReport::default();
    for e in &expected {
        let dtype = opts.types.for_tensor(&e.name, &e.shape);
        let wanted = opts
            .types
            .0
            .get(&TensorClass::of(&e.name))
            .copied()
            .unwrap_or(DType::F32);
        if dtype != wanted
            && e.shape.len() >= 2
            && !e.name.contains("codebook")
            && !e.name.contains("position_embedding")
        {
            let why = if e.shape.len() == 2 {
                format!("{} rows are not whole {QK}-value blocks", wanted.name())
            } else {
                format!("{} is for matrices", wanted.name())
            };
            report
                .notes
                .push(format!("{}: stored {} ({why})", e.name, dtype.name()));
        }
        w.add_tensor(PendingTensor {
            name: e.name.clone(),
            dtype,
            shape: e.shape.clone(),
        })?;
        report.written.push((e.name.clone(), dtype));
    }
    let wanted: std::collections::HashSet<&str> =
        expected.iter().map(|e| src.resolve(&e.name)).collect();
    report.skipped = src
        .names()
        .filter(|n| !wanted.contains(n.as_str()))
        .cloned()
        .collect();

    w.write(&opts.out, |_, t| {
        let vals = src.read_f32(&t.name)?;
        Ok(encode(&vals, *t.shape.last().unwrap_or(&1), t.dtype))
    })?;
    report.file_bytes = std::fs::metadata(&opts.out)
        .map_err(|e| WeightsError::io(&opts.out, e))?
        .len();
    Ok(report)
}

/// Checks a written file end to end: parse, configs, expected tensors, finite values.
pub fn verify(path: &Path) -> Result<ModelConfig> {
    let file = crate::ModelFile::open(path)?;
    let config = ModelConfig::read(file.header())?;
    config.check_tensors(&file)?;
    for info in file.tensor_infos() {
        if let Some(i) = file.tensor(&info.name)?.first_non_finite()? {
            return Err(WeightsError::NonFinite {
                tensor: info.name.clone(),
                index: i,
            });
        }
    }
    Ok(config)
}

/// Re-exported for the CLI: the manifest of a tokenizer-only config.
pub fn m2tok_manifest(c: &M2TokConfig) -> Vec<Expected> {
    manifest::m2tok(c)
}
