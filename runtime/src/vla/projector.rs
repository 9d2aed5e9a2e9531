//! The projectors: `nn.Sequential(Linear, GELU, Linear, GELU, Linear)` (keys `.0`, `.2`,
//! `.4`), with PyTorch's default (erf) GELU *(inferred)*. The image projector maps vision
//! features to LM width; the action projector ("conversion module") maps a normalised
//! M²Tok code vector to the embedding that replaces an action token's.

use super::linear::{Compute, Linear};
use crate::error::Result;
use m2tok_kernels::activation;
use m2tok_weights::ModelFile;

/// One projector MLP.
pub struct Projector<'a> {
    layers: Vec<Linear<'a>>,
}

impl<'a> Projector<'a> {
    /// Loads `prefix.{0,2,4,…}` for the widths `dims` (input first).
    pub fn load(f: &'a ModelFile, prefix: &str, dims: &[usize]) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::load(f, &format!("{prefix}.{}", 2 * i), w[1], w[0], true))
            .collect::<Result<Vec<_>>>()?;
        Ok(Projector { layers })
    }

    /// Lays the layers' weights out as AMX tiles ([`Linear::pack_for_amx`]); returns the
    /// bytes added.
    pub fn pack_for_amx(
        &mut self,
        pool: &mut m2tok_kernels::pool::ThreadPool,
        isa: m2tok_kernels::Isa,
    ) -> Result<usize> {
        let mut bytes = 0;
        for l in &mut self.layers {
            bytes += l.pack_for_amx(pool, isa)?;
        }
        Ok(bytes)
    }

    /// Widest activation, values per row.
    pub fn widest(&self) -> usize {
        self.layers.iter().map(|l| l.out()).max().unwrap_or(0)
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out())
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
        let last = self.layers.len() - 1;
        let mut src_is_x = true;
        let mut in_a = false;
        for (i, l) in self.layers.iter().enumerate() {
            let n = m * l.out();
            if i == last {
                let src: &[f32] = if src_is_x {
                    x
                } else if in_a {
                    a
                } else {
                    b
                };
                l.forward(c, src, m, &mut y[..n])?;
            } else {
                let (src, dst): (&[f32], &mut [f32]) = if src_is_x {
                    (x, &mut a[..n])
                } else if in_a {
                    (&a[..], &mut b[..n])
                } else {
                    (&b[..], &mut a[..n])
                };
                l.forward(c, src, m, dst)?;
                activation::gelu_erf(c.isa, dst);
                in_a = if src_is_x { true } else { !in_a };
                src_is_x = false;
            }
        }
        Ok(())
    }
}
