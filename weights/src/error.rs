//! Errors of reading, validating, writing and converting model files.

use std::path::PathBuf;

/// Everything that can be wrong with a model file or a conversion input. Each variant
/// names the key, tensor or byte offset concerned.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The operating system refused a file operation.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Not a GGUF file.
    #[error("not a GGUF file (magic {0:#010x})")]
    BadMagic(u32),
    /// A GGUF version this reader does not handle.
    #[error("unsupported GGUF version {0} (expected 3)")]
    UnsupportedVersion(u32),
    /// The file ends inside a structure.
    #[error("file truncated while reading {what} at byte {offset}")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Where.
        offset: usize,
    },
    /// A count or length read from the file exceeds what the file can hold.
    #[error("{what} is {value}, more than the limit {limit}")]
    TooLarge {
        /// Which count.
        what: String,
        /// The value read.
        value: u64,
        /// The largest value accepted there.
        limit: u64,
    },
    /// A string is not valid UTF-8.
    #[error("{what} at byte {offset} is not valid UTF-8")]
    InvalidUtf8 {
        /// Which string.
        what: &'static str,
        /// Where.
        offset: usize,
    },
    /// A metadata value has a type code outside the GGUF spec, or a bool is not 0/1.
    #[error("metadata key {key:?}: invalid value type or value ({detail})")]
    BadValue {
        /// The key.
        key: String,
        /// What is wrong.
        detail: String,
    },
    /// A metadata key occurs twice.
    #[error("metadata key {0:?} occurs twice")]
    DuplicateKey(String),
    /// A tensor name occurs twice.
    #[error("tensor {0:?} occurs twice")]
    DuplicateTensor(String),
    /// A tensor's element type is not one the runtime supports.
    #[error("tensor {tensor:?}: unsupported ggml type code {code}")]
    UnsupportedType {
        /// The tensor.
        tensor: String,
        /// The type code.
        code: u32,
    },
    /// A tensor's dimensions are invalid (zero, too many, not whole blocks, overflow).
    #[error("tensor {tensor:?}: bad shape: {reason}")]
    BadShape {
        /// The tensor.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// A tensor's data lies outside the file or is misaligned.
    #[error("tensor {tensor:?}: data {reason}")]
    BadOffset {
        /// The tensor.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// Two tensors' data ranges overlap.
    #[error("tensors {a:?} and {b:?} overlap")]
    Overlap {
        /// One tensor.
        a: String,
        /// The other.
        b: String,
    },
    /// A required metadata key is absent.
    #[error("metadata key {0:?} is missing")]
    MissingKey(String),
    /// A metadata key holds a value of another type or out of range.
    #[error("metadata key {key:?}: expected {expected}, found {found}")]
    WrongKey {
        /// The key.
        key: String,
        /// What the runtime needs.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// A required tensor is absent.
    #[error("tensor {0:?} is missing")]
    MissingTensor(String),
    /// A tensor has another shape than the config implies.
    #[error("tensor {tensor:?}: shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        /// The tensor.
        tensor: String,
        /// The shape the config implies (outermost first).
        expected: Vec<usize>,
        /// The shape in the file (outermost first).
        found: Vec<usize>,
    },
    /// A tensor has an element type the caller cannot use.
    #[error("tensor {tensor:?}: element type {found}, expected {expected}")]
    DTypeMismatch {
        /// The tensor.
        tensor: String,
        /// What the caller accepts.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// A float tensor holds NaN or infinity.
    #[error("tensor {tensor:?}: element {index} is not finite")]
    NonFinite {
        /// The tensor.
        tensor: String,
        /// Flat index of the first such element.
        index: usize,
    },
    /// A conversion input (safetensors, config.json, tokenizer.json) is unusable.
    #[error("{source_name}: {reason}")]
    Input {
        /// The input file or component.
        source_name: String,
        /// What is wrong.
        reason: String,
    },
    /// Command-line usage error.
    #[error("{0}")]
    Usage(String),
}

impl WeightsError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        WeightsError::Io {
            path: path.into(),
            source,
        }
    }
    /// An unusable conversion input.
    pub fn input(source_name: impl Into<String>, reason: impl Into<String>) -> Self {
        WeightsError::Input {
            source_name: source_name.into(),
            reason: reason.into(),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = WeightsError> = std::result::Result<T, E>;
