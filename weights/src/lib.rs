//! Model files of the M²Tok VLA runtime: GGUF v3 containers, memory-mapped and validated,
//! with the configs the runtime needs in their metadata and tensors under their
//! checkpoint names; plus the writer and the safetensors converter behind `m2tok-model`.

#![warn(missing_docs)]

pub mod cli;
pub mod config;
pub mod convert;
pub mod error;
pub mod fixtures;
pub mod gguf;
pub mod manifest;
pub mod meta;
pub mod model_file;
pub mod tokenizer_json;

pub use config::{
    AnchorMode, DecodeMode, M2TokConfig, ModelKind, ProjectorConfig, Qwen2Config, SiglipConfig,
    SpecialTokens, VlaConfig,
};
pub use error::{Result, WeightsError};
pub use manifest::ModelConfig;
pub use model_file::{ModelFile, TensorView};
