//! `y = x · Wᵀ + b` with weights borrowed from the model file, and the walk over a
//! model's linear layers that packing and byte counting share.

use crate::compute::Compute;
use crate::error::Result;
use m2tok_kernels::Matrix;
use m2tok_kernels::matmul::amx::PackedWeights;
use m2tok_weights::ModelFile;

/// `y = x · Wᵀ + b`, weights borrowed from the model file (any stored type).
pub struct Linear<'a> {
    /// `[out, in]`.
    pub w: Matrix<'a>,
    /// `[out]`, if the layer has a bias.
    pub b: Option<&'a [f32]>,
    /// `w` as AMX BF16 tiles, once [`pack_for_amx`] has run (~2 bytes per weight).
    pub packed: Option<PackedWeights>,
}

impl<'a> Linear<'a> {
    /// Loads `prefix.weight` (`[out, in]`) and, with `bias`, `prefix.bias` (`[out]`).
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        out: usize,
        inp: usize,
        bias: bool,
    ) -> Result<Self> {
        let t = f.tensor(&format!("{prefix}.weight"))?;
        t.expect_shape(&[out, inp])?;
        let b = if bias {
            Some(vector(f, &format!("{prefix}.bias"), out)?)
        } else {
            None
        };
        Ok(Linear {
            w: t.matrix()?,
            b,
            packed: None,
        })
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.w.rows()
    }

    /// `y[..m · out] = x[..m · in] · Wᵀ + b`.
    pub fn forward(&self, c: &mut Compute, x: &[f32], m: usize, y: &mut [f32]) -> Result<()> {
        c.product(&self.w, self.packed.as_ref(), x, m, self.b, y)
    }
}

/// A model (or a part of one) that can list its linear layers: the one walk behind weight
/// packing and byte counting.
pub trait Linears<'a> {
    /// Calls `f` on every linear layer, in a fixed order.
    fn each_linear(&self, f: &mut dyn FnMut(&Linear<'a>));
    /// Calls `f` on every linear layer mutably, in the same order; stops at its first error.
    fn each_linear_mut(&mut self, f: &mut dyn FnMut(&mut Linear<'a>) -> Result<()>) -> Result<()>;

    /// Bytes of every weight matrix (what one pass over all the layers reads).
    fn weight_bytes(&self) -> usize {
        let mut bytes = 0;
        self.each_linear(&mut |l| bytes += l.w.bytes());
        bytes
    }
}

/// Lays every product weight of `model` out once as AMX tiles, so prefill-sized products
/// skip expanding them on every call (decode keeps reading the file's weights). Returns
/// the bytes this adds. Needs AMX on `c`.
pub fn pack_for_amx<'a>(c: &mut Compute, model: &mut dyn Linears<'a>) -> Result<usize> {
    let mut bytes = 0;
    let isa = c.isa();
    model.each_linear_mut(&mut |l| {
        let p = PackedWeights::pack(c.par(), isa, &l.w)?;
        bytes += p.bytes();
        l.packed = Some(p);
        Ok(())
    })?;
    Ok(bytes)
}

/// A 1-D f32 tensor of `len` values (norm weights, biases).
pub fn vector<'a>(f: &'a ModelFile, name: &str, len: usize) -> Result<&'a [f32]> {
    let t = f.tensor(name)?;
    t.expect_shape(&[len])?;
    Ok(t.as_f32()?)
}
