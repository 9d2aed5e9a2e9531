//! The two MLP forms: a chain of linear layers with an activation between them (SigLIP's
//! `fc1 → gelu → fc2`, the projectors' `Linear, GELU, Linear, GELU, Linear`), and the gated
//! SwiGLU of Qwen2 and M²Tok (`down(silu(gate(x)) · up(x))`).

use super::linear::{Linear, Linears};
use crate::compute::Compute;
use crate::error::Result;
use m2tok_kernels::{Isa, activation};
use m2tok_weights::ModelFile;

/// The activation between the layers of an [`Mlp`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// GELU with the tanh approximation (SigLIP's `gelu_pytorch_tanh`).
    GeluTanh,
    /// GELU with erf (PyTorch's `nn.GELU()` default).
    GeluErf,
}

impl Activation {
    fn kernel(self) -> fn(Isa, &mut [f32]) {
        match self {
            Activation::GeluTanh => activation::gelu_tanh,
            Activation::GeluErf => activation::gelu_erf,
        }
    }
}

/// Linear layers with `act` between them (not after the last).
pub struct Mlp<'a> {
    /// The layers, input first.
    pub layers: Vec<Linear<'a>>,
    /// What runs between two layers.
    pub act: Activation,
}

impl<'a> Mlp<'a> {
    /// Loads `prefix.<names[i]>` for the widths `dims` (input first, one more than names).
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        names: &[&str],
        dims: &[usize],
        act: Activation,
    ) -> Result<Self> {
        let layers = dims
            .windows(2)
            .zip(names)
            .map(|(w, n)| Linear::load(f, &format!("{prefix}.{n}"), w[1], w[0], true))
            .collect::<Result<Vec<_>>>()?;
        Ok(Mlp { layers, act })
    }

    /// Widest output of any layer, values per row.
    pub fn widest(&self) -> usize {
        self.layers.iter().map(Linear::out).max().unwrap_or(0)
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.layers.last().map_or(0, Linear::out)
    }

    /// `y = MLP(x)` for `m` rows; the hidden activations ping-pong through the two
    /// buffers of `hidden` (`m ×` [`Mlp::widest`] each; the second is not touched by a
    /// two-layer MLP).
    pub fn forward(
        &self,
        c: &mut Compute,
        x: &[f32],
        m: usize,
        hidden: [&mut [f32]; 2],
        y: &mut [f32],
    ) -> Result<()> {
        let Some((last, inner)) = self.layers.split_last() else {
            return Ok(());
        };
        // Layer i reads what layer i - 1 wrote: x, then a, b, a, … alternately.
        let mut bufs = hidden;
        for (i, l) in inner.iter().enumerate() {
            let n = m * l.out();
            let [a, b] = &mut bufs;
            let (src, dst): (&[f32], &mut [f32]) = match i {
                0 => (x, &mut a[..n]),
                _ if i % 2 == 1 => (&a[..], &mut b[..n]),
                _ => (&b[..], &mut a[..n]),
            };
            l.forward(c, src, m, dst)?;
            c.map(dst, self.act.kernel())?;
        }
        let src: &[f32] = match inner.len() {
            0 => x,
            n if n % 2 == 1 => &*bufs[0],
            _ => &*bufs[1],
        };
        last.forward(c, src, m, &mut y[..m * last.out()])
    }
}

/// `y = down(silu(gate(x)) · up(x))`.
pub struct GatedMlp<'a> {
    /// `[hidden, in]`.
    pub gate: Linear<'a>,
    /// `[hidden, in]`.
    pub up: Linear<'a>,
    /// `[out, hidden]`.
    pub down: Linear<'a>,
}

impl<'a> GatedMlp<'a> {
    /// Loads `prefix.{gate,up,down}_proj` (without biases) for `inp → hidden → out`.
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        inp: usize,
        hidden: usize,
        out: usize,
    ) -> Result<Self> {
        let lin =
            |n: &str, o: usize, i: usize| Linear::load(f, &format!("{prefix}.{n}"), o, i, false);
        Ok(GatedMlp {
            gate: lin("gate_proj", hidden, inp)?,
            up: lin("up_proj", hidden, inp)?,
            down: lin("down_proj", out, hidden)?,
        })
    }

    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.gate.out()
    }

    /// `xy[..m · out] = MLP(xy[..m · in])` (`in == out`), through `g` and `u` (`m × hidden`
    /// each): the input is read in full by `gate` and `up` before `down` writes.
    pub fn forward_in_place(
        &self,
        c: &mut Compute,
        xy: &mut [f32],
        m: usize,
        g: &mut [f32],
        u: &mut [f32],
    ) -> Result<()> {
        let g = self.gated(c, xy, m, g, u)?;
        self.down.forward(c, g, m, xy)
    }

    /// `silu(gate(x)) · up(x)` into the first `m × hidden` values of `g`.
    fn gated<'g>(
        &self,
        c: &mut Compute,
        x: &[f32],
        m: usize,
        g: &'g mut [f32],
        u: &mut [f32],
    ) -> Result<&'g [f32]> {
        let hw = m * self.hidden();
        let (g, u) = (&mut g[..hw], &mut u[..hw]);
        self.gate.forward(c, x, m, g)?;
        self.up.forward(c, x, m, u)?;
        c.zip(g, u, activation::swiglu_inplace)?;
        Ok(g)
    }

    /// The three layers, in the order packing and byte counts walk them.
    pub fn layers_mut(&mut self) -> [&mut Linear<'a>; 3] {
        [&mut self.gate, &mut self.up, &mut self.down]
    }

    /// See [`GatedMlp::layers_mut`].
    pub fn layers(&self) -> [&Linear<'a>; 3] {
        [&self.gate, &self.up, &self.down]
    }
}

impl<'a> Linears<'a> for Mlp<'a> {
    fn each_linear(&self, f: &mut dyn FnMut(&Linear<'a>)) {
        self.layers.iter().for_each(f);
    }
    fn each_linear_mut(&mut self, f: &mut dyn FnMut(&mut Linear<'a>) -> Result<()>) -> Result<()> {
        self.layers.iter_mut().try_for_each(f)
    }
}
