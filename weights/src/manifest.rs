//! The tensors each component must have, by checkpoint name and shape (outermost first),
//! derived from the configs. `verify` and the runtime check files against this, and
//! `convert` uses it to pick tensors out of checkpoints.

use crate::config::{
    M2TokConfig, ModelKind, ProjectorConfig, Qwen2Config, SiglipConfig, VlaConfig,
};
use crate::error::{Result, WeightsError};
use crate::gguf::Gguf;
use crate::model_file::ModelFile;

/// One required tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expected {
    /// Checkpoint name.
    pub name: String,
    /// Shape, outermost first.
    pub shape: Vec<usize>,
}

fn push(out: &mut Vec<Expected>, name: String, shape: &[usize]) {
    out.push(Expected {
        name,
        shape: shape.to_vec(),
    });
}

fn conv(out: &mut Vec<Expected>, prefix: &str, c_out: usize, c_in: usize, k: usize) {
    push(out, format!("{prefix}.weight"), &[c_out, c_in, k]);
    push(out, format!("{prefix}.bias"), &[c_out]);
}

fn resnet(out: &mut Vec<Expected>, prefix: &str, c: &M2TokConfig) {
    for b in 0..c.resnet_blocks {
        conv(
            out,
            &format!("{prefix}.model.{b}.model.1"),
            c.resnet_width,
            c.hidden,
            3,
        );
        conv(
            out,
            &format!("{prefix}.model.{b}.model.3"),
            c.hidden,
            c.resnet_width,
            1,
        );
    }
}

fn process_layers(out: &mut Vec<Expected>, prefix: &str, dims: &[usize]) {
    for (i, w) in dims.windows(2).enumerate() {
        let (i_dim, o_dim) = (w[0], w[1]);
        let p = format!("{prefix}.{i}");
        push(out, format!("{p}.input_layernorm.weight"), &[i_dim]);
        for q in ["q", "k", "v"] {
            push(out, format!("{p}.attn.{q}_proj.weight"), &[o_dim, i_dim]);
        }
        push(out, format!("{p}.attn.o_proj.weight"), &[o_dim, o_dim]);
        push(
            out,
            format!("{p}.mlp_input.gate_proj.weight"),
            &[o_dim, i_dim],
        );
        push(
            out,
            format!("{p}.mlp_input.up_proj.weight"),
            &[o_dim, i_dim],
        );
        push(
            out,
            format!("{p}.mlp_input.down_proj.weight"),
            &[o_dim, o_dim],
        );
        push(
            out,
            format!("{p}.post_attention_layernorm.weight"),
            &[o_dim],
        );
        for m in ["gate", "up", "down"] {
            push(
                out,
                format!("{p}.mlp_hidden.{m}_proj.weight"),
                &[o_dim, o_dim],
            );
        }
    }
}

/// The M²Tok tokenizer's tensors (SPEC §1 key names).
pub fn m2tok(c: &M2TokConfig) -> Vec<Expected> {
    let mut out = Vec::new();
    conv(&mut out, "encoder.model.0.0", c.hidden, c.action_dim, 3);
    for d in 1..=c.down_blocks {
        conv(
            &mut out,
            &format!("encoder.model.{d}.0"),
            c.hidden,
            c.hidden,
            4,
        );
        resnet(&mut out, &format!("encoder.model.{d}.1"), c);
    }
    conv(
        &mut out,
        &format!("encoder.model.{}", c.down_blocks + 1),
        c.hidden,
        c.hidden,
        3,
    );
    process_layers(&mut out, "quant_proj", &c.quant_dims);
    for h in 0..c.quant_heads {
        push(
            &mut out,
            format!("quantizer.codebooks.{h}.codebook.weight"),
            &[c.codes, c.code_dim],
        );
    }
    process_layers(&mut out, "post_quant_proj", &c.post_quant_dims);
    for u in 0..c.down_blocks {
        resnet(&mut out, &format!("decoder.model.{u}.0"), c);
        conv(
            &mut out,
            &format!("decoder.model.{u}.2"),
            c.hidden,
            c.hidden,
            3,
        );
    }
    conv(
        &mut out,
        &format!("decoder.model.{}", c.down_blocks),
        c.action_dim,
        c.hidden,
        3,
    );
    out
}

/// The Qwen2 language model's tensors (Hugging Face names).
pub fn qwen2(c: &Qwen2Config) -> Vec<Expected> {
    let mut out = Vec::new();
    let (h, q, kv) = (c.hidden, c.heads * c.head_dim, c.kv_heads * c.head_dim);
    push(&mut out, "model.embed_tokens.weight".into(), &[c.vocab, h]);
    for l in 0..c.layers {
        let p = format!("model.layers.{l}");
        push(&mut out, format!("{p}.input_layernorm.weight"), &[h]);
        push(&mut out, format!("{p}.self_attn.q_proj.weight"), &[q, h]);
        push(&mut out, format!("{p}.self_attn.q_proj.bias"), &[q]);
        for n in ["k", "v"] {
            push(&mut out, format!("{p}.self_attn.{n}_proj.weight"), &[kv, h]);
            push(&mut out, format!("{p}.self_attn.{n}_proj.bias"), &[kv]);
        }
        push(&mut out, format!("{p}.self_attn.o_proj.weight"), &[h, q]);
        push(
            &mut out,
            format!("{p}.post_attention_layernorm.weight"),
            &[h],
        );
        push(
            &mut out,
            format!("{p}.mlp.gate_proj.weight"),
            &[c.intermediate, h],
        );
        push(
            &mut out,
            format!("{p}.mlp.up_proj.weight"),
            &[c.intermediate, h],
        );
        push(
            &mut out,
            format!("{p}.mlp.down_proj.weight"),
            &[h, c.intermediate],
        );
    }
    push(&mut out, "model.norm.weight".into(), &[h]);
    if !c.tied_embeddings {
        push(&mut out, "lm_head.weight".into(), &[c.vocab, h]);
    }
    out
}

/// The SigLIP vision tower's tensors up to the stored layer count (Hugging Face names).
pub fn siglip(c: &SiglipConfig) -> Vec<Expected> {
    let mut out = Vec::new();
    let h = c.hidden;
    let e = "vision_model.embeddings";
    push(
        &mut out,
        format!("{e}.patch_embedding.weight"),
        &[h, c.channels, c.patch, c.patch],
    );
    push(&mut out, format!("{e}.patch_embedding.bias"), &[h]);
    push(
        &mut out,
        format!("{e}.position_embedding.weight"),
        &[c.tokens(), h],
    );
    for l in 0..c.layers {
        let p = format!("vision_model.encoder.layers.{l}");
        for n in ["layer_norm1", "layer_norm2"] {
            push(&mut out, format!("{p}.{n}.weight"), &[h]);
            push(&mut out, format!("{p}.{n}.bias"), &[h]);
        }
        for n in ["q", "k", "v", "out"] {
            push(&mut out, format!("{p}.self_attn.{n}_proj.weight"), &[h, h]);
            push(&mut out, format!("{p}.self_attn.{n}_proj.bias"), &[h]);
        }
        push(
            &mut out,
            format!("{p}.mlp.fc1.weight"),
            &[c.intermediate, h],
        );
        push(&mut out, format!("{p}.mlp.fc1.bias"), &[c.intermediate]);
        push(
            &mut out,
            format!("{p}.mlp.fc2.weight"),
            &[h, c.intermediate],
        );
        push(&mut out, format!("{p}.mlp.fc2.bias"), &[h]);
    }
    out
}

/// The projectors' tensors: `nn.Sequential(Linear, GELU, Linear, GELU, Linear)`, so the
/// linear layers sit at indices 0, 2, 4 *(inferred naming)*.
pub fn projectors(c: &ProjectorConfig) -> Vec<Expected> {
    let mut out = Vec::new();
    for (prefix, dims) in [
        ("image_projector", &c.image_dims),
        ("action_projector", &c.action_dims),
    ] {
        for (i, w) in dims.windows(2).enumerate() {
            push(
                &mut out,
                format!("{prefix}.{}.weight", 2 * i),
                &[w[1], w[0]],
            );
            push(&mut out, format!("{prefix}.{}.bias", 2 * i), &[w[1]]);
        }
    }
    out
}

/// Every config a model file carries, read from its metadata and cross-checked.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    /// What the file contains.
    pub kind: ModelKind,
    /// The action tokenizer (always present).
    pub m2tok: M2TokConfig,
    /// The language model (VLA files).
    pub lm: Option<Qwen2Config>,
    /// The vision tower (VLA files).
    pub vision: Option<SiglipConfig>,
    /// The projectors (VLA files).
    pub projector: Option<ProjectorConfig>,
    /// Prompt and action conventions (VLA files).
    pub vla: Option<VlaConfig>,
}

fn disagree(reason: String) -> WeightsError {
    WeightsError::input("model config", reason)
}

impl ModelConfig {
    /// Reads every config the file's kind requires and checks they fit together.
    pub fn read(h: &Gguf) -> Result<Self> {
        let kind = ModelKind::from_header(h)?;
        let m2tok = M2TokConfig::read(h)?;
        if kind == ModelKind::ActionTokenizer {
            return Ok(ModelConfig {
                kind,
                m2tok,
                lm: None,
                vision: None,
                projector: None,
                vla: None,
            });
        }
        let lm = Qwen2Config::read(h)?;
        let vision = SiglipConfig::read(h)?;
        let projector = ProjectorConfig::read(h)?;
        let vla = VlaConfig::read(h)?;
        let (pi, pa) = (&projector.image_dims, &projector.action_dims);
        if pi[0] != vision.hidden || pi.last() != Some(&lm.hidden) {
            return Err(disagree(format!(
                "image projector {pi:?} must map {} to {}",
                vision.hidden, lm.hidden
            )));
        }
        if pa[0] != m2tok.code_dim || pa.last() != Some(&lm.hidden) {
            return Err(disagree(format!(
                "action projector {pa:?} must map {} to {}",
                m2tok.code_dim, lm.hidden
            )));
        }
        if (vla.tokens.vocab_size as usize) > lm.vocab {
            return Err(disagree(format!(
                "token ids reach {} but the LM has {} embeddings",
                vla.tokens.vocab_size, lm.vocab
            )));
        }
        if vla.tokens.vocab_size - vla.tokens.act_base != (m2tok.quant_heads * m2tok.codes) as u32 {
            return Err(disagree(
                "action token count differs from heads × codes".into(),
            ));
        }
        Ok(ModelConfig {
            kind,
            m2tok,
            lm: Some(lm),
            vision: Some(vision),
            projector: Some(projector),
            vla: Some(vla),
        })
    }

    /// Every tensor the file must hold.
    pub fn expected_tensors(&self) -> Vec<Expected> {
        let mut out = m2tok(&self.m2tok);
        if let Some(v) = &self.vision {
            out.extend(siglip(v));
        }
        if let Some(p) = &self.projector {
            out.extend(projectors(p));
        }
        if let Some(l) = &self.lm {
            out.extend(qwen2(l));
        }
        out
    }

    /// Fails on the first expected tensor that is absent or has another shape.
    pub fn check_tensors(&self, file: &ModelFile) -> Result<()> {
        for e in self.expected_tensors() {
            file.tensor(&e.name)?.expect_shape(&e.shape)?;
        }
        Ok(())
    }
}
