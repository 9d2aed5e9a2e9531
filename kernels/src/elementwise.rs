//! Residual add, scaling and the f32 ⇄ bf16/f16 slice conversions.

use crate::cpu::Isa;
use crate::dispatch::simd_dispatch;
use crate::error::{KernelError, check_len};
use crate::simd::{self, Simd};

/// Scalar twins.
pub mod scalar {
    use crate::dtype::{bf16_to_f32, f16_to_f32, f32_to_bf16, f32_to_f16};

    /// `y[i] += x[i]`.
    pub fn add_inplace(y: &mut [f32], x: &[f32]) {
        for (a, b) in y.iter_mut().zip(x) {
            *a += b;
        }
    }
    /// `y[i] *= s`.
    pub fn scale_inplace(y: &mut [f32], s: f32) {
        for a in y.iter_mut() {
            *a *= s;
        }
    }
    /// `y[i] *= x[i]`.
    pub fn mul_inplace(y: &mut [f32], x: &[f32]) {
        for (a, b) in y.iter_mut().zip(x) {
            *a *= b;
        }
    }
    /// Sum of the elements (f64 accumulation).
    pub fn sum(x: &[f32]) -> f32 {
        x.iter().map(|&v| v as f64).sum::<f64>() as f32
    }
    /// f32 → bfloat16 bits, nearest even.
    pub fn f32_to_bf16_slice(x: &[f32], out: &mut [u16]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = f32_to_bf16(v);
        }
    }
    /// bfloat16 bits → f32.
    pub fn bf16_to_f32_slice(x: &[u16], out: &mut [f32]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = bf16_to_f32(v);
        }
    }
    /// f32 → binary16 bits, nearest even.
    pub fn f32_to_f16_slice(x: &[f32], out: &mut [u16]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = f32_to_f16(v);
        }
    }
    /// binary16 bits → f32.
    pub fn f16_to_f32_slice(x: &[u16], out: &mut [f32]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = f16_to_f32(v);
        }
    }
}

#[inline(always)]
fn add_simd<S: Simd>(s: S, y: &mut [f32], x: &[f32]) {
    let n = y.len();
    let l = S::LANES;
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe {
            let v = s.add(s.load(y.as_ptr().add(i)), s.load(x.as_ptr().add(i)));
            s.store(y.as_mut_ptr().add(i), v);
        }
        i += l;
    }
    if i < n {
        let v = s.add(s.load_partial(&y[i..]), s.load_partial(&x[i..n]));
        s.store_partial(&mut y[i..], v);
    }
}

#[inline(always)]
fn mul_simd<S: Simd>(s: S, y: &mut [f32], x: &[f32]) {
    let n = y.len();
    let l = S::LANES;
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe {
            let v = s.mul(s.load(y.as_ptr().add(i)), s.load(x.as_ptr().add(i)));
            s.store(y.as_mut_ptr().add(i), v);
        }
        i += l;
    }
    if i < n {
        let v = s.mul(s.load_partial(&y[i..]), s.load_partial(&x[i..n]));
        s.store_partial(&mut y[i..], v);
    }
}

#[inline(always)]
fn scale_simd<S: Simd>(s: S, y: &mut [f32], k: f32) {
    let kv = s.splat(k);
    simd::map_inplace!(s, y, |v| s.mul(v, kv));
}

#[inline(always)]
fn to_bf16_simd<S: Simd>(s: S, x: &[f32], out: &mut [u16]) {
    let l = S::LANES;
    let n = out.len();
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe { s.store_bf16(out.as_mut_ptr().add(i), s.load(x.as_ptr().add(i))) };
        i += l;
    }
    scalar::f32_to_bf16_slice(&x[i..], &mut out[i..]);
}

#[inline(always)]
fn from_bf16_simd<S: Simd>(s: S, x: &[u16], out: &mut [f32]) {
    let l = S::LANES;
    let n = out.len();
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe { s.store(out.as_mut_ptr().add(i), s.load_bf16(x.as_ptr().add(i))) };
        i += l;
    }
    scalar::bf16_to_f32_slice(&x[i..], &mut out[i..]);
}

#[inline(always)]
fn to_f16_simd<S: Simd>(s: S, x: &[f32], out: &mut [u16]) {
    let l = S::LANES;
    let n = out.len();
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe { s.store_f16(out.as_mut_ptr().add(i), s.load(x.as_ptr().add(i))) };
        i += l;
    }
    scalar::f32_to_f16_slice(&x[i..], &mut out[i..]);
}

#[inline(always)]
fn from_f16_simd<S: Simd>(s: S, x: &[u16], out: &mut [f32]) {
    let l = S::LANES;
    let n = out.len();
    let mut i = 0;
    while i + l <= n {
        // SAFETY: [i, i + LANES) lies inside both slices (equal lengths checked).
        unsafe { s.store(out.as_mut_ptr().add(i), s.load_f16(x.as_ptr().add(i))) };
        i += l;
    }
    scalar::f16_to_f32_slice(&x[i..], &mut out[i..]);
}

#[inline(always)]
fn sum_simd<S: Simd>(s: S, x: &[f32]) -> f32 {
    crate::simd::sum(s, x)
}

simd_dispatch! {
    /// Sum of the elements of `x`.
    pub fn sum(x: &[f32]) -> f32 = sum_simd, scalar scalar::sum;
}
simd_dispatch! { fn add_d(y: &mut [f32], x: &[f32]) = add_simd, scalar scalar::add_inplace; }
simd_dispatch! { fn mul_d(y: &mut [f32], x: &[f32]) = mul_simd, scalar scalar::mul_inplace; }
simd_dispatch! { fn scale_d(y: &mut [f32], k: f32) = scale_simd, scalar scalar::scale_inplace; }
simd_dispatch! {
    /// f32 → bfloat16 bits (nearest even); lengths must match (the caller checks).
    pub(crate) fn f32_to_bf16_slice(x: &[f32], out: &mut [u16]) = to_bf16_simd, scalar scalar::f32_to_bf16_slice;
}
simd_dispatch! { fn bf16_d(x: &[u16], out: &mut [f32]) = from_bf16_simd, scalar scalar::bf16_to_f32_slice; }
simd_dispatch! { fn to_f16_d(x: &[f32], out: &mut [u16]) = to_f16_simd, scalar scalar::f32_to_f16_slice; }
simd_dispatch! { fn f16_d(x: &[u16], out: &mut [f32]) = from_f16_simd, scalar scalar::f16_to_f32_slice; }

/// Residual add: `y[i] += x[i]`.
pub fn add_inplace(isa: Isa, y: &mut [f32], x: &[f32]) -> Result<(), KernelError> {
    check_len("add_inplace", "x", x.len(), y.len())?;
    add_d(isa, y, x);
    Ok(())
}

/// Element-wise product in place: `y[i] *= x[i]`.
pub fn mul_inplace(isa: Isa, y: &mut [f32], x: &[f32]) -> Result<(), KernelError> {
    check_len("mul_inplace", "x", x.len(), y.len())?;
    mul_d(isa, y, x);
    Ok(())
}

/// `y[i] *= k`.
pub fn scale_inplace(isa: Isa, y: &mut [f32], k: f32) {
    scale_d(isa, y, k);
}

/// f32 → bfloat16 bits, round to nearest even.
pub fn to_bf16(isa: Isa, x: &[f32], out: &mut [u16]) -> Result<(), KernelError> {
    check_len("to_bf16", "out", out.len(), x.len())?;
    f32_to_bf16_slice(isa, x, out);
    Ok(())
}

/// bfloat16 bits → f32.
pub fn from_bf16(isa: Isa, x: &[u16], out: &mut [f32]) -> Result<(), KernelError> {
    check_len("from_bf16", "out", out.len(), x.len())?;
    bf16_d(isa, x, out);
    Ok(())
}

/// f32 → binary16 bits, round to nearest even.
pub fn to_f16(isa: Isa, x: &[f32], out: &mut [u16]) -> Result<(), KernelError> {
    check_len("to_f16", "out", out.len(), x.len())?;
    to_f16_d(isa, x, out);
    Ok(())
}

/// binary16 bits → f32.
pub fn from_f16(isa: Isa, x: &[u16], out: &mut [f32]) -> Result<(), KernelError> {
    check_len("from_f16", "out", out.len(), x.len())?;
    f16_d(isa, x, out);
    Ok(())
}
