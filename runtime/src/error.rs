//! The runtime's error type.

use m2tok_kernels::KernelError;
use m2tok_weights::WeightsError;

/// Everything the runtime can refuse or fail at. Bad inputs never panic: they come back
/// as one of these, and the object that returned it stays usable.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The model file is unusable.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// A kernel rejected its shapes (a bug if it happens after load).
    #[error(transparent)]
    Kernel(#[from] KernelError),
    /// The working buffers could not be allocated or addressed.
    #[error(transparent)]
    Arena(#[from] crate::arena::ArenaError),
    /// An input has the wrong size.
    #[error("{what}: {got} values, expected {expected}")]
    WrongSize {
        /// Which input.
        what: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
    },
    /// An input value is NaN or infinite.
    #[error("{what}: value {index} is not finite")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Flat index of the first bad value.
        index: usize,
    },
    /// An input value outside its accepted range.
    #[error("{what}: value {index} is {value}, outside ±{limit}")]
    OutOfRange {
        /// Which input.
        what: &'static str,
        /// Flat index of the first bad value.
        index: usize,
        /// The value given.
        value: f32,
        /// The accepted bound.
        limit: f32,
    },
    /// A token id outside what its position can hold.
    #[error("token {index}: id {id} is not a code of head {head} (expected {lo}..{hi})")]
    BadToken {
        /// Position in the token sequence.
        index: usize,
        /// The id given.
        id: u32,
        /// The head that position belongs to.
        head: usize,
        /// Lowest valid id there.
        lo: u32,
        /// One past the highest valid id there.
        hi: u32,
    },
    /// The compute threads could not be started.
    #[error("cannot start {threads} compute threads: {source}")]
    Threads {
        /// Threads asked for.
        threads: usize,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The model file holds another kind of model than the caller needs.
    #[error("model file: {0}")]
    WrongModel(String),
    /// An input file a program was given (an `.npy` array) has the wrong type or shape.
    #[error("{what}: {reason}")]
    Input {
        /// The file or array.
        what: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl RuntimeError {
    /// An [`RuntimeError::Input`] error.
    pub fn input(what: impl Into<String>, reason: impl Into<String>) -> Self {
        RuntimeError::Input {
            what: what.into(),
            reason: reason.into(),
        }
    }
}

impl m2tok_weights::cli::ExitStatus for RuntimeError {}

/// Result alias of this crate.
pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;

/// Fails with [`RuntimeError::NonFinite`] at the first NaN or infinity.
pub fn check_finite(what: &'static str, x: &[f32]) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(RuntimeError::NonFinite { what, index }),
        None => Ok(()),
    }
}
