//! The projectors: `nn.Sequential(Linear, GELU, Linear, GELU, Linear)` (keys `.0`, `.2`,
//! `.4`), with PyTorch's default (erf) GELU *(inferred)*. The image projector maps vision
//! features to LM width; the action projector ("conversion module") maps a normalised
//! M²Tok code vector to the embedding that replaces an action token's.

use crate::blocks::{Activation, Linear, Linears, Mlp};
use crate::compute::Compute;
use crate::error::Result;
use m2tok_weights::ModelFile;

/// One projector MLP.
pub struct Projector<'a> {
    mlp: Mlp<'a>,
}

impl<'a> Projector<'a> {
    /// Loads `prefix.{0,2,4,…}` for the widths `dims` (input first).
    pub fn load(f: &'a ModelFile, prefix: &str, dims: &[usize]) -> Result<Self> {
        let names: Vec<String> = (0..dims.len().saturating_sub(1))
            .map(|i| (2 * i).to_string())
            .collect();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        Ok(Projector {
            mlp: Mlp::load(f, prefix, &names, dims, Activation::GeluErf)?,
        })
    }

    /// Widest activation, values per row.
    pub fn widest(&self) -> usize {
        self.mlp.widest()
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.mlp.out()
    }

    /// `y = MLP(x)` for `m` rows, ping-ponging through `a`/`b` (`m × widest` each).
    pub fn forward(
        &self,
        c: &mut Compute,
        x: &[f32],
        m: usize,
        a: &mut [f32],
        b: &mut [f32],
        y: &mut [f32],
    ) -> Result<()> {
        self.mlp.forward(c, x, m, a, b, y)
    }
}

impl<'a> Linears<'a> for Projector<'a> {
    fn each_linear(&self, f: &mut dyn FnMut(&Linear<'a>)) {
        self.mlp.layers.iter().for_each(f);
    }
    fn each_linear_mut(&mut self, f: &mut dyn FnMut(&mut Linear<'a>) -> Result<()>) -> Result<()> {
        self.mlp.layers.iter_mut().try_for_each(f)
    }
}
