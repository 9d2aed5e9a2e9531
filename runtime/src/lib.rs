//! The M²Tok VLA runtime. So far: the [`arena`] every model's buffers come from, sized
//! once at load so that the control loop allocates nothing. The policy, the tokenizer
//! encode/decode and the daemon build on it (see the issues).

#![warn(missing_docs)]

pub mod arena;
pub mod blocks;
pub mod compute;
pub mod daemon;
pub mod error;
pub mod logging;
pub mod m2tok;
pub mod npy;
pub mod robot;
pub mod stats;
pub mod text;
pub mod vla;

pub use arena::{Arena, ArenaError, ArenaLayout, Buf, Split};
pub use error::{Result, RuntimeError};
pub use m2tok::M2Tok;
pub use vla::{Observation, Policy, PolicyOptions};
