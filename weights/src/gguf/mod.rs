//! The GGUF v3 container: metadata values, a validating parser over bytes, and a writer.
//!
//! Layout (little-endian): magic `GGUF`, version 3, tensor count (u64), metadata count
//! (u64), the metadata key/value pairs, the tensor infos (name, dims innermost first, ggml
//! type, offset into the data section), padding to `general.alignment`, then the data.

mod reader;
mod value;
mod writer;

pub use reader::{Gguf, TensorInfo};
pub use value::{Value, ValueType};
pub use writer::{GgufWriter, PendingTensor};

/// `GGUF` read as a little-endian u32.
pub const MAGIC: u32 = 0x4655_4747;
/// The only version written and read.
pub const VERSION: u32 = 3;
/// Alignment used when `general.alignment` is absent (the GGUF default).
pub const DEFAULT_ALIGNMENT: u64 = 32;
/// Alignment this project writes (cache lines and AVX-512 vectors).
pub const WRITE_ALIGNMENT: u64 = 64;
/// Key of the alignment value.
pub const KEY_ALIGNMENT: &str = "general.alignment";
/// Most dimensions a tensor may have (ggml's limit).
pub const MAX_DIMS: usize = 4;
/// Longest key accepted (the GGUF spec's limit).
pub const MAX_KEY_LEN: u64 = 65_535;
/// Deepest nesting of arrays accepted.
pub const MAX_ARRAY_DEPTH: usize = 4;
