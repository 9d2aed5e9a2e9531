//! 1-D convolution (groups = 1) and nearest-neighbour upsampling, on time-major
//! activations `[time, channels]` as the M²Tok encoder and decoder use them.
//!
//! The fast path lowers the convolution to im2col + [`crate::matmul::matmul`], so it runs
//! for every weight type; the scalar twin loops over the definition directly.

use crate::cpu::Isa;
use crate::error::{KernelError, check, check_len};
use crate::matmul::{self, Matrix};

/// Geometry of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv1dShape {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel width.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on each side.
    pub padding: usize,
    /// Dilation.
    pub dilation: usize,
    /// Input length (time steps).
    pub t_in: usize,
}

impl Conv1dShape {
    /// Output length, `(t_in + 2p - d(k-1) - 1) / s + 1`, or `None` if it would be < 1.
    pub fn t_out(&self) -> Option<usize> {
        let span = self
            .dilation
            .checked_mul(self.kernel.checked_sub(1)?)?
            .checked_add(1)?;
        let padded = self.t_in.checked_add(self.padding.checked_mul(2)?)?;
        if self.stride == 0 || padded < span {
            return None;
        }
        Some((padded - span) / self.stride + 1)
    }

    /// Scratch (f32 elements) that [`conv1d`] needs: the im2col matrix.
    pub fn scratch_len(&self) -> usize {
        self.t_out().unwrap_or(0) * self.c_in * self.kernel
    }

    /// Input time index read by output `t`, tap `j`, or `None` in the zero padding.
    #[inline]
    fn source(&self, t: usize, j: usize) -> Option<usize> {
        let pos = (t * self.stride + j * self.dilation) as isize - self.padding as isize;
        (pos >= 0 && (pos as usize) < self.t_in).then_some(pos as usize)
    }
}

/// Scalar twin.
pub mod scalar {
    use super::Conv1dShape;
    use crate::matmul::Matrix;

    /// Direct convolution; `w` is `[c_out, c_in · kernel]` (PyTorch `[out, in, k]`).
    pub fn conv1d(
        shape: &Conv1dShape,
        x: &[f32],
        w: &Matrix<'_>,
        bias: Option<&[f32]>,
        y: &mut [f32],
    ) {
        let t_out = shape.t_out().unwrap_or(0);
        let kw = shape.kernel;
        for t in 0..t_out {
            for o in 0..shape.c_out {
                let mut acc = bias.map_or(0.0, |b| b[o] as f64);
                for c in 0..shape.c_in {
                    for j in 0..kw {
                        if let Some(src) = shape.source(t, j) {
                            acc += w.get(o, c * kw + j) as f64 * x[src * shape.c_in + c] as f64;
                        }
                    }
                }
                y[t * shape.c_out + o] = acc as f32;
            }
        }
    }
}

fn check_conv(
    shape: &Conv1dShape,
    items: usize,
    x: &[f32],
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &[f32],
) -> Result<usize, KernelError> {
    const K: &str = "conv1d";
    check(
        K,
        items > 0 && shape.c_in > 0 && shape.c_out > 0 && shape.kernel > 0,
        "sizes must be positive",
    )?;
    check(K, shape.dilation > 0, "dilation must be positive")?;
    let t_out = shape.t_out().ok_or(KernelError::Shape {
        kernel: K,
        reason: "input shorter than the kernel span",
    })?;
    check_len(K, "x", x.len(), items * shape.t_in * shape.c_in)?;
    check_len(K, "weight rows", w.rows(), shape.c_out)?;
    check_len(K, "weight cols", w.cols(), shape.c_in * shape.kernel)?;
    check_len(K, "y", y.len(), items * t_out * shape.c_out)?;
    if let Some(b) = bias {
        check_len(K, "bias", b.len(), shape.c_out)?;
    }
    Ok(t_out)
}

/// `y[t, o] = b[o] + Σ_{c,j} w[o, c, j] · x[t·stride + j·dilation − padding, c]`, with
/// `x` `[t_in, c_in]`, `y` `[t_out, c_out]`, and `scratch` at least
/// [`Conv1dShape::scratch_len`] long.
pub fn conv1d(
    isa: Isa,
    shape: &Conv1dShape,
    x: &[f32],
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [f32],
) -> Result<(), KernelError> {
    conv1d_batch(isa, shape, 1, x, w, bias, y, scratch)
}

/// [`conv1d`] over `items` independent sequences stacked in `x` (`[items, t_in, c_in]`)
/// and `y` (`[items, t_out, c_out]`): one matrix product for all of them, so the weights
/// are read once. `scratch` must hold `items ×` [`Conv1dShape::scratch_len`] values.
#[allow(clippy::too_many_arguments)]
pub fn conv1d_batch(
    isa: Isa,
    shape: &Conv1dShape,
    items: usize,
    x: &[f32],
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [f32],
) -> Result<(), KernelError> {
    let t_out = check_conv(shape, items, x, w, bias, y)?;
    let (xi, yo) = (shape.t_in * shape.c_in, t_out * shape.c_out);
    if isa == Isa::SCALAR {
        for i in 0..items {
            scalar::conv1d(
                shape,
                &x[i * xi..(i + 1) * xi],
                w,
                bias,
                &mut y[i * yo..(i + 1) * yo],
            );
        }
        return Ok(());
    }
    let row = shape.c_in * shape.kernel;
    let need = items * t_out * row;
    crate::error::check_scratch("conv1d", scratch.len(), need)?;
    let cols = &mut scratch[..need];
    for i in 0..items {
        let xs = &x[i * xi..(i + 1) * xi];
        for t in 0..t_out {
            let r = &mut cols[(i * t_out + t) * row..(i * t_out + t + 1) * row];
            for j in 0..shape.kernel {
                match shape.source(t, j) {
                    Some(src) => {
                        for (c, &v) in xs[src * shape.c_in..(src + 1) * shape.c_in]
                            .iter()
                            .enumerate()
                        {
                            r[c * shape.kernel + j] = v;
                        }
                    }
                    None => {
                        for c in 0..shape.c_in {
                            r[c * shape.kernel + j] = 0.0;
                        }
                    }
                }
            }
        }
    }
    matmul::matmul(crate::par::Par::Seq, isa, w, cols, items * t_out, bias, y)
}

/// Nearest-neighbour upsampling along time by `factor`: `y[t] = x[t / factor]` for rows
/// of `channels` values. A pure copy, so one implementation serves every ISA.
pub fn upsample_nearest(
    x: &[f32],
    channels: usize,
    factor: usize,
    y: &mut [f32],
) -> Result<(), KernelError> {
    const K: &str = "upsample_nearest";
    check(
        K,
        channels > 0 && factor > 0 && x.len().is_multiple_of(channels),
        "x is not whole rows",
    )?;
    check_len(K, "y", y.len(), x.len() * factor)?;
    for (src, dst) in x
        .chunks_exact(channels)
        .zip(y.chunks_exact_mut(channels * factor))
    {
        for d in dst.chunks_exact_mut(channels) {
            d.copy_from_slice(src);
        }
    }
    Ok(())
}
