//! A linear layer on the kernels, and the compute context every VLA stage runs with:
//! instruction set, thread pool, and the optional AMX path for prefill-sized products.

use crate::error::Result;
use m2tok_kernels::matmul::{self, amx};
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{Isa, Matrix};
use m2tok_weights::ModelFile;

/// Where a stage runs: the ISA token, the pool (threads are explicit), and AMX.
pub struct Compute {
    /// Instruction set of the SIMD kernels.
    pub isa: Isa,
    /// Threads that share every product.
    pub pool: ThreadPool,
    /// AMX BF16 scratch when the AMX path is on (products of at least
    /// [`Compute::AMX_MIN_ROWS`] rows then round activations and weights to bfloat16).
    pub amx: Option<Vec<u16>>,
}

impl Compute {
    /// Input rows from which a product goes through AMX when it is enabled.
    pub const AMX_MIN_ROWS: usize = 32;

    /// `y = x · wᵀ (+ b)` for `m` rows of `x`.
    pub fn matmul(
        &mut self,
        w: &Matrix<'_>,
        x: &[f32],
        m: usize,
        b: Option<&[f32]>,
        y: &mut [f32],
    ) -> Result<()> {
        let (n, k) = (w.rows(), w.cols());
        let (x, y) = (&x[..m * k], &mut y[..m * n]);
        if m >= Self::AMX_MIN_ROWS
            && let Some(scratch) = self.amx.as_mut()
            && scratch.len() >= amx::scratch_len(m, k)
        {
            amx::matmul_bf16(self.isa, w, x, m, b, y, scratch)?;
            return Ok(());
        }
        matmul::matmul_par(&mut self.pool, self.isa, w, x, m, b, y)?;
        Ok(())
    }
}

/// `y = x · Wᵀ + b`, weights borrowed from the model file (any stored type).
pub struct Linear<'a> {
    /// `[out, in]`.
    pub w: Matrix<'a>,
    /// `[out]`, if the layer has a bias.
    pub b: Option<&'a [f32]>,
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
        Ok(Linear { w: t.matrix()?, b })
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.w.rows()
    }

    /// `y[..m · out] = x[..m · in] · Wᵀ + b`.
    pub fn forward(&self, c: &mut Compute, x: &[f32], m: usize, y: &mut [f32]) -> Result<()> {
        c.matmul(&self.w, x, m, self.b, y)
    }
}

/// A 1-D f32 tensor of `len` values (norm weights, biases).
pub fn vector<'a>(f: &'a ModelFile, name: &str, len: usize) -> Result<&'a [f32]> {
    let t = f.tensor(name)?;
    t.expect_shape(&[len])?;
    Ok(t.as_f32()?)
}
