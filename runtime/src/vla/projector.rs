//! The projectors: `nn.Sequential(Linear, GELU, Linear, GELU, Linear)` (keys `.0`, `.2`,
//! `.4`), with PyTorch's default (erf) GELU *(inferred)*. The image projector maps vision
//! features to LM width; the action projector ("conversion module") maps a normalised
//! M²Tok code vector to the embedding that replaces an action token's.

use crate::blocks::{Activation, Mlp};
use crate::error::Result;
use m2tok_weights::ModelFile;

/// One projector: an [`Mlp`] with erf GELUs.
pub type Projector<'a> = Mlp<'a>;

/// Loads `prefix.{0,2,4,…}` for the widths `dims` (input first).
pub fn load<'a>(f: &'a ModelFile, prefix: &str, dims: &[usize]) -> Result<Projector<'a>> {
    let names: Vec<String> = (0..dims.len().saturating_sub(1))
        .map(|i| (2 * i).to_string())
        .collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    Mlp::load(f, prefix, &names, dims, Activation::GeluErf)
}
