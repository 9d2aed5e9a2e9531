//! Hand-written compute kernels for the M²Tok VLA runtime.
//!
//! Every kernel has a plain scalar twin (`<kernel>::scalar`) and generic SIMD bodies
//! compiled per instruction set (AVX-512, AVX2, NEON) and chosen at run time through an
//! [`Isa`] token. Kernels write into caller-provided buffers, never allocate, and check
//! their shapes once at their boundary, returning [`KernelError`] on mismatch.

#![warn(missing_docs)]

pub mod activation;
pub mod attention;
pub mod codebook;
pub mod conv;
pub mod cpu;
mod dispatch;
pub mod dtype;
pub mod elementwise;
pub mod error;
pub mod fpenv;
pub mod matmul;
pub mod norm;
pub mod par;
pub mod pool;
pub mod probe;
pub mod rope;
pub mod simd;
pub mod softmax;

pub use cpu::{Cap, Isa, IsaKind};
pub use dtype::DType;
pub use error::KernelError;
pub use matmul::{Matrix, WeightData};
pub use par::Par;
