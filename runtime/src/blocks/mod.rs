//! The layers the models are built from, shared by Qwen2, SigLIP, the projectors and the
//! M²Tok decoder: a linear layer, the attention projections, and the two MLP forms. Each
//! loads its weights by the checkpoint's names and runs on a [`crate::compute::Compute`].

mod attention;
mod linear;
mod mlp;

pub use attention::{AttentionNames, AttentionProjections};
pub use linear::{Linear, Linears, pack_for_amx, vector};
pub use mlp::{Activation, GatedMlp, Mlp};
