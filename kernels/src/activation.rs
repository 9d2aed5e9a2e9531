//! Activation functions, in place: ReLU, SiLU, GELU (tanh and erf forms), and the SwiGLU
//! gate product.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check_len};
use crate::simd::{self, Simd};

/// `sqrt(2 / π)`, the tanh-GELU constant.
const SQRT_2_OVER_PI: f32 = 0.797_884_6;

/// Scalar twins (libm `exp`/`tanh`; erf by Abramowitz & Stegun 7.1.26, |error| < 1.5e-7).
pub mod scalar {
    use super::SQRT_2_OVER_PI;

    /// erf(x), absolute error below 1.5e-7.
    pub fn erf(x: f32) -> f32 {
        let a = (x as f64).abs();
        let t = 1.0 / (1.0 + 0.327_591_1 * a);
        let p = ((((1.061_405_429 * t - 1.453_152_027) * t + 1.421_413_741) * t - 0.284_496_736)
            * t
            + 0.254_829_592)
            * t;
        let y = 1.0 - p * (-a * a).exp();
        (y as f32).copysign(x)
    }
    /// `max(x, 0)`.
    pub fn relu(x: &mut [f32]) {
        for v in x {
            *v = v.max(0.0);
        }
    }
    /// `x · sigmoid(x)`.
    pub fn silu(x: &mut [f32]) {
        for v in x {
            *v /= 1.0 + (-*v).exp();
        }
    }
    /// `0.5 x (1 + tanh(√(2/π) (x + 0.044715 x³)))` (PyTorch `approximate="tanh"`).
    pub fn gelu_tanh(x: &mut [f32]) {
        for v in x {
            let u = SQRT_2_OVER_PI * (*v + 0.044_715 * *v * *v * *v);
            *v = 0.5 * *v * (1.0 + u.tanh());
        }
    }
    /// `0.5 x (1 + erf(x / √2))` (PyTorch's default GELU).
    pub fn gelu_erf(x: &mut [f32]) {
        for v in x {
            *v = 0.5 * *v * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
    /// `gate = silu(gate) · up`.
    pub fn swiglu_inplace(gate: &mut [f32], up: &[f32]) {
        for (g, &u) in gate.iter_mut().zip(up) {
            *g = *g / (1.0 + (-*g).exp()) * u;
        }
    }
    /// `out = silu(gate) · up`.
    pub fn swiglu(gate: &[f32], up: &[f32], out: &mut [f32]) {
        for ((o, &g), &u) in out.iter_mut().zip(gate).zip(up) {
            *o = g / (1.0 + (-g).exp()) * u;
        }
    }
}

#[inline(always)]
fn relu_simd<S: Simd>(s: S, x: &mut [f32]) {
    simd::map_inplace!(s, x, |v| s.max(v, s.zero()));
}

#[inline(always)]
fn silu_simd<S: Simd>(s: S, x: &mut [f32]) {
    simd::map_inplace!(s, x, |v| s.mul(v, simd::sigmoid(s, v)));
}

#[inline(always)]
fn gelu_tanh_simd<S: Simd>(s: S, x: &mut [f32]) {
    // 0.5 (1 + tanh(u)) == sigmoid(2u): same function, no cancellation near 0.
    simd::map_inplace!(s, x, |v| {
        let v3 = s.mul(s.mul(v, v), v);
        let u = s.mul(
            s.splat(2.0 * SQRT_2_OVER_PI),
            s.fma(s.splat(0.044_715), v3, v),
        );
        s.mul(v, simd::sigmoid(s, u))
    });
}

#[inline(always)]
fn gelu_erf_simd<S: Simd>(s: S, x: &mut [f32]) {
    simd::map_inplace!(s, x, |v| {
        let e = simd::erf(s, s.mul(v, s.splat(std::f32::consts::FRAC_1_SQRT_2)));
        s.mul(s.mul(s.splat(0.5), v), s.add(s.splat(1.0), e))
    });
}

#[inline(always)]
fn swiglu_inplace_simd<S: Simd>(s: S, gate: &mut [f32], up: &[f32]) {
    let n = gate.len();
    let l = S::LANES;
    let f = |g: S::V, u: S::V| s.mul(s.mul(g, simd::sigmoid(s, g)), u);
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe {
            let v = f(s.load(gate.as_ptr().add(i)), s.load(up.as_ptr().add(i)));
            s.store(gate.as_mut_ptr().add(i), v);
        }
        i += l;
    }
    if i < n {
        let v = f(s.load_partial(&gate[i..]), s.load_partial(&up[i..n]));
        s.store_partial(&mut gate[i..], v);
    }
}

#[inline(always)]
fn swiglu_simd<S: Simd>(s: S, gate: &[f32], up: &[f32], out: &mut [f32]) {
    simd::zip_map!(s, gate, up, out, |g, u| {
        s.mul(s.mul(g, simd::sigmoid(s, g)), u)
    });
}

simd_dispatch! {
    /// ReLU in place.
    pub fn relu(x: &mut [f32]) = relu_simd, scalar scalar::relu;
}
simd_dispatch! {
    /// SiLU (swish) in place.
    pub fn silu(x: &mut [f32]) = silu_simd, scalar scalar::silu;
}
simd_dispatch! {
    /// tanh-approximated GELU in place (SigLIP's `gelu_pytorch_tanh`).
    pub fn gelu_tanh(x: &mut [f32]) = gelu_tanh_simd, scalar scalar::gelu_tanh;
}
simd_dispatch! {
    /// Exact (erf) GELU in place (`nn.GELU()`).
    pub fn gelu_erf(x: &mut [f32]) = gelu_erf_simd, scalar scalar::gelu_erf;
}
simd_dispatch! {
    fn swiglu_d(gate: &[f32], up: &[f32], out: &mut [f32]) = swiglu_simd, scalar scalar::swiglu;
}

simd_dispatch! {
    fn swiglu_inplace_d(gate: &mut [f32], up: &[f32]) = swiglu_inplace_simd, scalar scalar::swiglu_inplace;
}

/// SwiGLU gate in place: `gate[i] = silu(gate[i]) · up[i]` (one pass instead of SiLU then
/// a product).
pub fn swiglu_inplace(isa: Isa, gate: &mut [f32], up: &[f32]) -> Result<(), KernelError> {
    check_len("swiglu_inplace", "up", up.len(), gate.len())?;
    swiglu_inplace_d(isa, gate, up);
    Ok(())
}

/// SwiGLU gate: `out[i] = silu(gate[i]) · up[i]`.
pub fn swiglu(isa: Isa, gate: &[f32], up: &[f32], out: &mut [f32]) -> Result<(), KernelError> {
    check_len("swiglu", "up", up.len(), gate.len())?;
    check_len("swiglu", "out", out.len(), gate.len())?;
    swiglu_d(isa, gate, up, out);
    Ok(())
}
