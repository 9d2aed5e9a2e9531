//! What each tensor becomes: its class in the model, the stored type chosen per class,
//! and the encoding of f32 values into that type.

use crate::error::{Result, WeightsError};
use m2tok_kernels::DType;
use m2tok_kernels::dtype::{
    BlockQ4_0, BlockQ8_0, QK, f32_to_bf16, f32_to_f16, quantize_row_q4_0, quantize_row_q8_0,
};
use std::collections::BTreeMap;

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
/// embeddings always stay F32. When a quantized type is asked for, matrices whose rows
/// are not whole 32-value blocks (SigLIP's `fc2`, 4304 inputs) are stored BF16 instead
/// (half of F32's bytes, and every product kernel reads it); other shapes (the patch
/// convolution) stay F32.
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
        if wanted.is_quantized() && shape.len() != 2 {
            return DType::F32;
        }
        if wanted.is_quantized() && inner % QK != 0 {
            return DType::BF16;
        }
        wanted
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ragged_rows_fall_back_to_bf16_and_other_shapes_to_f32() {
        let t = TypeChoice::all(DType::Q8_0);
        let fc2 = "vision_model.encoder.layers.0.mlp.fc2.weight";
        assert_eq!(t.for_tensor(fc2, &[1152, 4304]), DType::BF16);
        assert_eq!(t.for_tensor(fc2, &[1152, 4288]), DType::Q8_0);
        let conv = "vision_model.embeddings.patch_embedding.weight";
        assert_eq!(t.for_tensor(conv, &[1152, 3, 14, 14]), DType::F32);
        assert_eq!(t.for_tensor("model.norm.weight", &[896]), DType::F32);
    }
}
