//! Conversion of safetensors checkpoints (Hugging Face Qwen2 and SigLIP layouts, the
//! projectors, and M²Tok state dicts exported to safetensors) into one model file, each
//! tensor class stored in the type chosen for it.

use crate::config::{
    AnchorMode, KEY_HF_TOKENIZER, M2TokConfig, ModelKind, ProjectorConfig, Qwen2Config,
    SiglipConfig, VlaConfig,
};
use crate::error::{Result, WeightsError};
use crate::gguf::{GgufWriter, PendingTensor, Value};
use crate::manifest::{self, Expected, ModelConfig};
use crate::tokenizer_json;
use m2tok_kernels::DType;
use m2tok_kernels::dtype::{
    BlockQ4_0, BlockQ8_0, QK, bf16_to_f32, f16_to_f32, f32_to_bf16, f32_to_f16, quantize_row_q4_0,
    quantize_row_q8_0,
};
use memmap2::Mmap;
use safetensors::tensor::{Dtype as StDtype, TensorInfo as StInfo};
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// Which part of the model a tensor belongs to; each class gets its own stored type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum TensorClass {
    /// Qwen2 decoder layers.
    Lm,
    /// Token embeddings and output head.
    Embed,
    /// SigLIP vision tower.
    Vision,
    /// Image projector and action conversion module.
    Projector,
    /// The M²Tok tokenizer.
    M2Tok,
}

impl TensorClass {
    /// The class of a checkpoint name.
    pub fn of(name: &str) -> TensorClass {
        if name.starts_with("model.embed_tokens") || name.starts_with("lm_head") {
            TensorClass::Embed
        } else if name.starts_with("model.") {
            TensorClass::Lm
        } else if name.starts_with("vision_model.") {
            TensorClass::Vision
        } else if name.starts_with("image_projector.") || name.starts_with("action_projector.") {
            TensorClass::Projector
        } else {
            TensorClass::M2Tok
        }
    }
    /// Name accepted by `--type CLASS=TYPE`.
    pub fn name(self) -> &'static str {
        match self {
            TensorClass::Lm => "lm",
            TensorClass::Embed => "embed",
            TensorClass::Vision => "vision",
            TensorClass::Projector => "projector",
            TensorClass::M2Tok => "m2tok",
        }
    }
    /// Parses a class name.
    pub fn from_name(s: &str) -> Option<TensorClass> {
        [
            TensorClass::Lm,
            TensorClass::Embed,
            TensorClass::Vision,
            TensorClass::Projector,
            TensorClass::M2Tok,
        ]
        .into_iter()
        .find(|c| c.name() == s)
    }
}

/// Stored type per tensor class. Vectors (norms, biases), codebooks and position
/// embeddings always stay F32; tensors whose rows are not whole 32-value blocks fall back
/// to F32 when a quantized type is asked for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TypeChoice(pub BTreeMap<TensorClass, DType>);

impl Default for TypeChoice {
    fn default() -> Self {
        TypeChoice(BTreeMap::from([
            (TensorClass::Lm, DType::Q8_0),
            (TensorClass::Embed, DType::Q8_0),
            (TensorClass::Vision, DType::BF16),
            (TensorClass::Projector, DType::BF16),
            (TensorClass::M2Tok, DType::F32),
        ]))
    }
}

impl TypeChoice {
    /// Every class F32 (reference numerics).
    pub fn all(dtype: DType) -> Self {
        let mut t = TypeChoice::default();
        for v in t.0.values_mut() {
            *v = dtype;
        }
        t
    }
    /// Applies `CLASS=TYPE` (or `all=TYPE`).
    pub fn set(&mut self, spec: &str) -> Result<()> {
        let (c, t) = spec
            .split_once('=')
            .ok_or_else(|| WeightsError::Usage(format!("--type wants CLASS=TYPE, got {spec:?}")))?;
        let dtype = DType::from_name(t).ok_or_else(|| {
            WeightsError::Usage(format!("unknown type {t:?} (f32, f16, bf16, q8_0, q4_0)"))
        })?;
        if c == "all" {
            *self = TypeChoice::all(dtype);
            return Ok(());
        }
        let class = TensorClass::from_name(c).ok_or_else(|| {
            WeightsError::Usage(format!(
                "unknown class {c:?} (lm, embed, vision, projector, m2tok, all)"
            ))
        })?;
        self.0.insert(class, dtype);
        Ok(())
    }
    /// The type tensor `name` of `shape` is stored in.
    pub fn for_tensor(&self, name: &str, shape: &[usize]) -> DType {
        let wanted = self
            .0
            .get(&TensorClass::of(name))
            .copied()
            .unwrap_or(DType::F32);
        let always_f32 =
            shape.len() < 2 || name.contains("codebook") || name.contains("position_embedding");
        if always_f32 {
            return DType::F32;
        }
        let inner = shape.last().copied().unwrap_or(0);
        if wanted.is_quantized() && (shape.len() != 2 || inner % QK != 0) {
            return DType::F32;
        }
        wanted
    }
}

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

/// One opened safetensors file.
struct StFile {
    path: PathBuf,
    map: Mmap,
    data_start: usize,
    infos: BTreeMap<String, StInfo>,
}

/// Every tensor of a set of safetensors files, by name.
struct Sources {
    files: Vec<StFile>,
    index: BTreeMap<String, usize>,
    /// Canonical name → name in the sources, for checkpoints saved without a prefix.
    aliases: BTreeMap<String, String>,
}

impl Sources {
    fn new() -> Self {
        Sources {
            files: Vec::new(),
            index: BTreeMap::new(),
            aliases: BTreeMap::new(),
        }
    }

    /// A SigLIP tower saved on its own (`SiglipVisionModel.save_pretrained` in recent
    /// transformers) names its tensors `embeddings.*`/`encoder.*`; the full SigLIP
    /// checkpoints say `vision_model.embeddings.*`. Both are accepted.
    fn add_vision_path(&mut self, path: &Path) -> Result<()> {
        self.add_path(path)?;
        let bare: Vec<String> = self
            .index
            .keys()
            .filter(|n| {
                ["embeddings.", "encoder.", "post_layernorm."]
                    .iter()
                    .any(|p| n.starts_with(p))
            })
            .cloned()
            .collect();
        for n in bare {
            self.aliases.insert(format!("vision_model.{n}"), n);
        }
        Ok(())
    }

    fn resolve<'n>(&'n self, name: &'n str) -> &'n str {
        if self.index.contains_key(name) {
            name
        } else {
            self.aliases.get(name).map_or(name, String::as_str)
        }
    }

    fn add_file(&mut self, path: &Path) -> Result<()> {
        let file = File::open(path).map_err(|e| WeightsError::io(path, e))?;
        // SAFETY: read-only mapping of an input file that is not modified during conversion.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| WeightsError::io(path, e))?;
        let (header_len, meta) = safetensors::SafeTensors::read_metadata(&map).map_err(|e| {
            WeightsError::input(
                path.display().to_string(),
                format!("not a valid safetensors file: {e}"),
            )
        })?;
        let data_start = 8 + header_len;
        let i = self.files.len();
        let mut infos = BTreeMap::new();
        for (name, info) in meta.tensors() {
            if self.index.insert(name.clone(), i).is_some() {
                return Err(WeightsError::input(
                    path.display().to_string(),
                    format!("tensor {name:?} appears in two input files"),
                ));
            }
            infos.insert(name, info.clone());
        }
        self.files.push(StFile {
            path: path.to_path_buf(),
            map,
            data_start,
            infos,
        });
        Ok(())
    }

    /// Adds every `*.safetensors` file of a directory (sharded checkpoints), or one file.
    fn add_path(&mut self, path: &Path) -> Result<()> {
        if path.is_dir() {
            let mut shards: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| WeightsError::io(path, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .collect();
            shards.sort();
            if shards.is_empty() {
                return Err(WeightsError::input(
                    path.display().to_string(),
                    "no .safetensors files",
                ));
            }
            for s in shards {
                self.add_file(&s)?;
            }
            Ok(())
        } else {
            self.add_file(path)
        }
    }

    fn shape(&self, name: &str) -> Option<Vec<usize>> {
        let name = self.resolve(name);
        self.index
            .get(name)
            .map(|&i| self.files[i].infos[name].shape.clone())
    }

    fn names(&self) -> impl Iterator<Item = &String> {
        self.index.keys()
    }

    /// The tensor's values as f32; rejects unsupported dtypes and non-finite values.
    fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        let name = self.resolve(name);
        let &i = self
            .index
            .get(name)
            .ok_or_else(|| WeightsError::MissingTensor(name.to_string()))?;
        let f = &self.files[i];
        let info = &f.infos[name];
        let src = f.path.display().to_string();
        let (a, b) = info.data_offsets;
        let bytes = f
            .map
            .get(f.data_start + a..f.data_start + b)
            .ok_or_else(|| {
                WeightsError::input(&src, format!("tensor {name:?} lies outside the file"))
            })?;
        let n: usize = info.shape.iter().product();
        let width = match info.dtype {
            StDtype::F32 => 4,
            StDtype::F16 | StDtype::BF16 => 2,
            StDtype::F64 => 8,
            other => {
                return Err(WeightsError::input(
                    &src,
                    format!("tensor {name:?} has unsupported dtype {other:?}"),
                ));
            }
        };
        if bytes.len() != n * width {
            return Err(WeightsError::input(
                &src,
                format!("tensor {name:?} has {} bytes for {n} values", bytes.len()),
            ));
        }
        let vals: Vec<f32> = match info.dtype {
            StDtype::F32 => bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            StDtype::F16 => bytes
                .chunks_exact(2)
                .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            StDtype::BF16 => bytes
                .chunks_exact(2)
                .map(|c| bf16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            _ => bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
        };
        if let Some(p) = vals.iter().position(|v| !v.is_finite()) {
            return Err(WeightsError::NonFinite {
                tensor: name.to_string(),
                index: p,
            });
        }
        Ok(vals)
    }
}

/// Encodes f32 values (rows of `inner` values) as `dtype` bytes, little-endian.
pub fn encode(vals: &[f32], inner: usize, dtype: DType) -> Vec<u8> {
    match dtype {
        DType::F32 => vals.iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F16 => vals
            .iter()
            .flat_map(|&v| f32_to_f16(v).to_le_bytes())
            .collect(),
        DType::BF16 => vals
            .iter()
            .flat_map(|&v| f32_to_bf16(v).to_le_bytes())
            .collect(),
        DType::Q8_0 => {
            let mut blocks = vec![BlockQ8_0 { d: 0, qs: [0; QK] }; inner / QK];
            let mut out = Vec::with_capacity(vals.len() / QK * 34);
            for row in vals.chunks_exact(inner) {
                quantize_row_q8_0(row, &mut blocks);
                for b in &blocks {
                    out.extend_from_slice(&b.d.to_le_bytes());
                    out.extend(b.qs.iter().map(|&q| q as u8));
                }
            }
            out
        }
        DType::Q4_0 => {
            let mut blocks = vec![
                BlockQ4_0 {
                    d: 0,
                    qs: [0; QK / 2]
                };
                inner / QK
            ];
            let mut out = Vec::with_capacity(vals.len() / QK * 18);
            for row in vals.chunks_exact(inner) {
                quantize_row_q4_0(row, &mut blocks);
                for b in &blocks {
                    out.extend_from_slice(&b.d.to_le_bytes());
                    out.extend_from_slice(&b.qs);
                }
            }
            out
        }
    }
}

fn input_err(what: &str, reason: impl Into<String>) -> WeightsError {
    WeightsError::input(what, reason)
}

/// Counts `fmt(i)` names present from i = start on.
fn count_present(src: &Sources, start: usize, fmt: impl Fn(usize) -> String) -> usize {
    (start..)
        .take_while(|&i| src.shape(&fmt(i)).is_some())
        .count()
}

/// Infers the M²Tok geometry from tensor shapes; `chunk_len` and attention heads are not
/// visible in the weights and come from the options.
fn infer_m2tok(src: &Sources, opts: &ConvertOptions) -> Result<M2TokConfig> {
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

fn qwen2_config(dir: &Path, src: &Sources) -> Result<Qwen2Config> {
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

fn siglip_config(dir: &Path, feature_layer: i64) -> Result<SiglipConfig> {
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

fn projector_config(src: &Sources) -> Result<ProjectorConfig> {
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
            report.notes.push(format!(
                "{}: stored {} ({} rows are not whole {}-value blocks)",
                e.name,
                dtype.name(),
                wanted.name(),
                QK
            ));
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
