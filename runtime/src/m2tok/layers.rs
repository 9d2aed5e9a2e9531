//! The M²Tok building blocks with their weights borrowed from the model file: Conv1d,
//! the residual block, and the ProcessLayer (parallel attention + SwiGLU, then a
//! post-norm SwiGLU), each run on time-major activations `[time, channels]`.

use crate::error::Result;
use m2tok_kernels::attention::{self, AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::conv::{self, Conv1dShape};
use m2tok_kernels::{Isa, Matrix, activation, elementwise, matmul, norm};
use m2tok_weights::{ModelFile, WeightsError};

fn vector<'a>(f: &'a ModelFile, name: &str, len: usize) -> Result<&'a [f32]> {
    let t = f.tensor(name)?;
    t.expect_shape(&[len])?;
    Ok(t.as_f32()?)
}

fn matrix<'a>(f: &'a ModelFile, name: &str, shape: &[usize]) -> Result<Matrix<'a>> {
    let t = f.tensor(name)?;
    t.expect_shape(shape)?;
    Ok(t.matrix()?)
}

/// A Conv1d with bias (`prefix.weight` `[out, in, k]`, `prefix.bias` `[out]`).
pub struct Conv<'a> {
    w: Matrix<'a>,
    b: &'a [f32],
    /// Output channels.
    pub c_out: usize,
    c_in: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl<'a> Conv<'a> {
    /// Loads `prefix.{weight,bias}` and checks their shapes.
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        Ok(Conv {
            w: matrix(f, &format!("{prefix}.weight"), &[c_out, c_in, kernel])?,
            b: vector(f, &format!("{prefix}.bias"), c_out)?,
            c_out,
            c_in,
            kernel,
            stride,
            padding,
        })
    }

    /// The kernel geometry for an input of `t_in` steps.
    pub fn shape(&self, t_in: usize) -> Conv1dShape {
        Conv1dShape {
            c_in: self.c_in,
            c_out: self.c_out,
            kernel: self.kernel,
            stride: self.stride,
            padding: self.padding,
            dilation: 1,
            t_in,
        }
    }

    /// Output steps for `t_in` input steps.
    pub fn t_out(&self, t_in: usize) -> usize {
        self.shape(t_in).t_out().unwrap_or(0)
    }

    /// `y = conv(x)` for `items` stacked sequences: `x` `[items, t_in, c_in]`, `y`
    /// `[items, t_out, c_out]`, `scratch` `items ×` the im2col size.
    pub fn forward(
        &self,
        isa: Isa,
        items: usize,
        t_in: usize,
        x: &[f32],
        y: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<()> {
        let shape = self.shape(t_in);
        let need = items * shape.scratch_len();
        let t_out = shape.t_out().unwrap_or(0);
        conv::conv1d_batch(
            isa,
            &shape,
            items,
            &x[..items * t_in * self.c_in],
            &self.w,
            Some(self.b),
            &mut y[..items * t_out * self.c_out],
            &mut scratch[..need],
        )?;
        Ok(())
    }
}

/// `x + conv_k1(GELU(conv_k3(GELU(x))))`, keys `prefix.model.{1,3}`.
pub struct ResBlock<'a> {
    c1: Conv<'a>,
    c2: Conv<'a>,
}

impl<'a> ResBlock<'a> {
    /// Loads one residual block of width `c` with hidden width `hidden`.
    pub fn load(f: &'a ModelFile, prefix: &str, c: usize, hidden: usize) -> Result<Self> {
        Ok(ResBlock {
            c1: Conv::load(f, &format!("{prefix}.model.1"), c, hidden, 3, 1, 1)?,
            c2: Conv::load(f, &format!("{prefix}.model.3"), hidden, c, 1, 1, 0)?,
        })
    }

    /// In place on `items` stacked sequences `x` (`[items, t, c]`), using `a` (same size),
    /// `h` (`[items, t, hidden]`) and `scratch`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        isa: Isa,
        items: usize,
        t: usize,
        x: &mut [f32],
        a: &mut [f32],
        h: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<()> {
        let n = items * t * self.c2.c_out;
        let a = &mut a[..n];
        a.copy_from_slice(&x[..n]);
        activation::gelu_erf(isa, a);
        let hid = &mut h[..items * t * self.c1.c_out];
        self.c1.forward(isa, items, t, a, hid, scratch)?;
        activation::gelu_erf(isa, hid);
        self.c2.forward(isa, items, t, hid, a, scratch)?;
        elementwise::add_inplace(isa, &mut x[..n], a)?;
        Ok(())
    }
}

/// SwiGLU MLP without biases: `down(silu(gate(x)) · up(x))`.
pub struct SwiGlu<'a> {
    gate: Matrix<'a>,
    up: Matrix<'a>,
    down: Matrix<'a>,
}

impl<'a> SwiGlu<'a> {
    /// Loads `prefix.{gate,up,down}_proj.weight`: gate/up `[hidden, d_in]`, down `[d_out, hidden]`.
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        d_in: usize,
        hidden: usize,
        d_out: usize,
    ) -> Result<Self> {
        Ok(SwiGlu {
            gate: matrix(f, &format!("{prefix}.gate_proj.weight"), &[hidden, d_in])?,
            up: matrix(f, &format!("{prefix}.up_proj.weight"), &[hidden, d_in])?,
            down: matrix(f, &format!("{prefix}.down_proj.weight"), &[d_out, hidden])?,
        })
    }

    /// `y = mlp(x)` for `m` rows; `g` and `u` hold `m × hidden` values each.
    pub fn forward(
        &self,
        isa: Isa,
        m: usize,
        x: &[f32],
        y: &mut [f32],
        g: &mut [f32],
        u: &mut [f32],
    ) -> Result<()> {
        let hid = self.gate.rows();
        let (g, u) = (&mut g[..m * hid], &mut u[..m * hid]);
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &self.gate, x, m, None, g)?;
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &self.up, x, m, None, u)?;
        activation::silu(isa, g);
        elementwise::mul_inplace(isa, g, u)?;
        matmul::matmul(
            m2tok_kernels::Par::Seq,
            isa,
            &self.down,
            g,
            m,
            None,
            &mut y[..m * self.down.rows()],
        )?;
        Ok(())
    }
}

/// Working buffers of one ProcessLayer call, each at least `rows × max width` long.
pub struct ProcessBuffers<'b> {
    /// Normalised input, then normalised hidden state.
    pub norm: &'b mut [f32],
    /// Queries, then attention output.
    pub q: &'b mut [f32],
    /// Keys.
    pub k: &'b mut [f32],
    /// Values.
    pub v: &'b mut [f32],
    /// Attention branch after `o_proj`, then the second MLP's output.
    pub a: &'b mut [f32],
    /// MLP gate product.
    pub g: &'b mut [f32],
    /// MLP up product.
    pub u: &'b mut [f32],
}

/// One ProcessLayer `in → out` (SPEC §1): `h = Attn(n(x)) + MLP_a(n(x))`,
/// `y = h + MLP_b(n'(h))`; 8-head bidirectional attention without positions.
pub struct ProcessLayer<'a> {
    norm_in: &'a [f32],
    q: Matrix<'a>,
    k: Matrix<'a>,
    v: Matrix<'a>,
    o: Matrix<'a>,
    mlp_input: SwiGlu<'a>,
    norm_post: &'a [f32],
    mlp_hidden: SwiGlu<'a>,
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
    heads: usize,
    eps: f32,
}

impl<'a> ProcessLayer<'a> {
    /// Loads `prefix.*` for a layer `d_in → d_out` with `heads` attention heads.
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        d_in: usize,
        d_out: usize,
        heads: usize,
        eps: f32,
    ) -> Result<Self> {
        if heads == 0 || !d_out.is_multiple_of(heads) {
            return Err(WeightsError::input(
                prefix,
                format!("width {d_out} is not divisible by {heads} heads"),
            )
            .into());
        }
        let m = |n: &str, s: &[usize]| matrix(f, &format!("{prefix}.attn.{n}.weight"), s);
        Ok(ProcessLayer {
            norm_in: vector(f, &format!("{prefix}.input_layernorm.weight"), d_in)?,
            q: m("q_proj", &[d_out, d_in])?,
            k: m("k_proj", &[d_out, d_in])?,
            v: m("v_proj", &[d_out, d_in])?,
            o: m("o_proj", &[d_out, d_out])?,
            mlp_input: SwiGlu::load(f, &format!("{prefix}.mlp_input"), d_in, d_out, d_out)?,
            norm_post: vector(
                f,
                &format!("{prefix}.post_attention_layernorm.weight"),
                d_out,
            )?,
            mlp_hidden: SwiGlu::load(f, &format!("{prefix}.mlp_hidden"), d_out, d_out, d_out)?,
            d_in,
            d_out,
            heads,
            eps,
        })
    }

    /// `y = layer(x)` for `items` independent sequences of `r` positions each, stacked
    /// (`x` `[items·r, d_in]`, `y` `[items·r, d_out]`): the products run over all rows at
    /// once, attention within each sequence.
    pub fn forward(
        &self,
        isa: Isa,
        items: usize,
        r: usize,
        x: &[f32],
        y: &mut [f32],
        b: ProcessBuffers<'_>,
    ) -> Result<()> {
        let rows = items * r;
        let (di, d) = (self.d_in, self.d_out);
        let xn = &mut b.norm[..rows * di];
        norm::rmsnorm(isa, &x[..rows * di], self.norm_in, self.eps, xn)?;
        let (q, k, v) = (
            &mut b.q[..rows * d],
            &mut b.k[..rows * d],
            &mut b.v[..rows * d],
        );
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &self.q, xn, rows, None, q)?;
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &self.k, xn, rows, None, k)?;
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &self.v, xn, rows, None, v)?;
        let hd = d / self.heads;
        let shape = AttnShape {
            n_q: r,
            n_kv: r,
            heads: self.heads,
            kv_heads: self.heads,
            head_dim: hd,
        };
        let layout = KvLayout::packed(&shape);
        let scale = 1.0 / (hd as f32).sqrt();
        // Attention output goes to `a`, then through o_proj into `y`.
        let attn = &mut b.a[..rows * d];
        for i in 0..items {
            let s = i * r * d..(i + 1) * r * d;
            let (qi, ki, vi) = (&q[s.clone()], &k[s.clone()], &v[s.clone()]);
            attention::attention(
                m2tok_kernels::Par::Seq,
                isa,
                &shape,
                &AttnInputs {
                    q: qi,
                    k: ki,
                    v: vi,
                    kv: layout,
                    vis: Visibility::All,
                    scale,
                },
                &mut attn[s],
            )?;
        }
        let h = &mut y[..rows * d];
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &self.o, attn, rows, None, h)?;
        // Parallel branch: MLP_a on the same normalised input, added to the attention.
        self.mlp_input.forward(isa, rows, xn, attn, b.g, b.u)?;
        elementwise::add_inplace(isa, h, attn)?;
        let hn = &mut b.q[..rows * d];
        norm::rmsnorm(isa, h, self.norm_post, self.eps, hn)?;
        self.mlp_hidden.forward(isa, rows, hn, attn, b.g, b.u)?;
        elementwise::add_inplace(isa, h, attn)?;
        Ok(())
    }
}
