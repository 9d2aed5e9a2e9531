//! The vector primitives every SIMD kernel body is written against.
//!
//! Kernel bodies are generic over [`Simd`] and marked `#[inline(always)]`; the dispatch
//! macro instantiates them inside `#[target_feature]` functions, so each instruction set
//! gets its own compiled copy of one body (the ggml split: generic code above, per-ISA
//! primitive files below).

#[cfg(target_arch = "x86_64")]
pub mod avx2;
#[cfg(target_arch = "x86_64")]
pub mod avx512;
#[cfg(target_arch = "aarch64")]
pub mod neon;

/// A vector instruction set: a zero-sized token whose existence proves CPU support.
///
/// Pointer-based loads and stores are `unsafe`: the caller guarantees `LANES` readable or
/// writable elements (bytes for the `i8`/`u4` loads) at the pointer.
pub trait Simd: Copy {
    /// A vector of `LANES` f32.
    type V: Copy;
    /// f32 lanes per vector.
    const LANES: usize;

    /// `LANES`, read through a value (lets macros name it without naming the type).
    #[inline(always)]
    #[allow(non_snake_case)]
    fn LANES_OF(self) -> usize {
        Self::LANES
    }
    /// All lanes zero.
    fn zero(self) -> Self::V;
    /// All lanes `x`.
    fn splat(self, x: f32) -> Self::V;
    /// Loads `LANES` f32.
    /// # Safety
    /// `p` must point to `LANES` readable f32.
    unsafe fn load(self, p: *const f32) -> Self::V;
    /// Stores `LANES` f32.
    /// # Safety
    /// `p` must point to `LANES` writable f32.
    unsafe fn store(self, p: *mut f32, v: Self::V);
    /// Loads the first `n < LANES` elements of `x`, zero in the other lanes.
    fn load_partial(self, x: &[f32]) -> Self::V;
    /// Stores the first `out.len() < LANES` lanes of `v`.
    fn store_partial(self, out: &mut [f32], v: Self::V);
    /// `a + b`.
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a - b`.
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a * b`.
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a / b`.
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c`, fused.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// Lane-wise maximum.
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    /// Lane-wise minimum.
    fn min(self, a: Self::V, b: Self::V) -> Self::V;
    /// Lane-wise absolute value.
    fn abs(self, a: Self::V) -> Self::V;
    /// `|mag|` with the sign of `sign`.
    fn copysign(self, mag: Self::V, sign: Self::V) -> Self::V;
    /// Round to nearest integer (ties to even).
    fn round(self, a: Self::V) -> Self::V;
    /// `2^n` for lanes holding integers in `[-126, 127]`.
    fn pow2i(self, n: Self::V) -> Self::V;
    /// Sum of all lanes.
    fn reduce_add(self, a: Self::V) -> f32;
    /// Maximum of all lanes.
    fn reduce_max(self, a: Self::V) -> f32;
    /// Loads `LANES` bfloat16 and widens them.
    /// # Safety
    /// `p` must point to `LANES` readable u16.
    unsafe fn load_bf16(self, p: *const u16) -> Self::V;
    /// Rounds to bfloat16 (nearest even, NaN kept quiet) and stores `LANES` u16.
    /// # Safety
    /// `p` must point to `LANES` writable u16.
    unsafe fn store_bf16(self, p: *mut u16, v: Self::V);
    /// Loads `LANES` binary16 and widens them.
    /// # Safety
    /// `p` must point to `LANES` readable u16.
    unsafe fn load_f16(self, p: *const u16) -> Self::V;
    /// Rounds to binary16 (nearest even) and stores `LANES` u16.
    /// # Safety
    /// `p` must point to `LANES` writable u16.
    unsafe fn store_f16(self, p: *mut u16, v: Self::V);
    /// One binary16 value to f32.
    fn f16_scalar(self, h: u16) -> f32;
    /// Loads `LANES` int8 and converts them to f32.
    /// # Safety
    /// `p` must point to `LANES` readable bytes.
    unsafe fn load_i8(self, p: *const i8) -> Self::V;
    /// Loads `LANES` bytes and converts their low nibbles minus 8 to f32.
    /// # Safety
    /// `p` must point to `LANES` readable bytes.
    unsafe fn load_u4_lo(self, p: *const u8) -> Self::V;
    /// Hints that the cache line holding `p` will be read soon (no fault if invalid).
    #[inline(always)]
    fn prefetch<T>(self, p: *const T) {
        let _ = p;
    }
    /// Whether [`Simd::transpose8`] has a register form (`LANES` is then 8).
    const HAS_TRANSPOSE8: bool = false;
    /// The 8 × 8 transpose of eight vectors (lane `c` of output `r` = lane `r` of input
    /// `c`) where [`Simd::HAS_TRANSPOSE8`]; `None` elsewhere (callers keep a scalar path).
    #[inline(always)]
    fn transpose8(self, v: [Self::V; 8]) -> Option<[Self::V; 8]> {
        let _ = v;
        None
    }
    /// Loads `LANES` bytes and converts their high nibbles minus 8 to f32.
    /// # Safety
    /// `p` must point to `LANES` readable bytes.
    unsafe fn load_u4_hi(self, p: *const u8) -> Self::V;
}

/// `e^x` to about 2 ulp over the f32 range; underflows to 0 below -87.3, saturates above 88.7.
#[inline(always)]
pub fn exp<S: Simd>(s: S, x: S::V) -> S::V {
    let x = s.min(s.max(x, s.splat(-87.336_55)), s.splat(88.722_83));
    let n = s.round(s.mul(x, s.splat(std::f32::consts::LOG2_E)));
    // Cody-Waite split of ln 2 keeps r exact enough for the polynomial.
    let r = s.fma(n, s.splat(-0.693_145_75), x);
    let r = s.fma(n, s.splat(-1.428_606_8e-6), r);
    let mut p = s.splat(1.987_569_2e-4);
    p = s.fma(p, r, s.splat(1.398_2e-3));
    p = s.fma(p, r, s.splat(8.333_452e-3));
    p = s.fma(p, r, s.splat(4.166_579_6e-2));
    p = s.fma(p, r, s.splat(0.166_666_66));
    p = s.fma(p, r, s.splat(0.5));
    let r2 = s.mul(r, r);
    let p = s.fma(p, r2, s.add(r, s.splat(1.0)));
    // n can reach 128 at the top clamp; split the scale so 2^n never overflows the exponent.
    let half = s.round(s.mul(n, s.splat(0.5)));
    s.mul(s.mul(p, s.pow2i(half)), s.pow2i(s.sub(n, half)))
}

/// `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid<S: Simd>(s: S, x: S::V) -> S::V {
    let e = exp(s, s.sub(s.zero(), x));
    s.div(s.splat(1.0), s.add(s.splat(1.0), e))
}

/// erf(x) by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7), the same formula
/// as the scalar twin [`crate::activation::scalar::erf`].
#[inline(always)]
pub fn erf<S: Simd>(s: S, x: S::V) -> S::V {
    let a = s.abs(x);
    let t = s.div(s.splat(1.0), s.fma(s.splat(0.327_591_1), a, s.splat(1.0)));
    let mut p = s.splat(1.061_405_4);
    p = s.fma(p, t, s.splat(-1.453_152_1));
    p = s.fma(p, t, s.splat(1.421_413_7));
    p = s.fma(p, t, s.splat(-0.284_496_72));
    p = s.fma(p, t, s.splat(0.254_829_6));
    p = s.mul(p, t);
    let e = exp(s, s.sub(s.zero(), s.mul(a, a)));
    let y = s.sub(s.splat(1.0), s.mul(p, e));
    s.copysign(y, x)
}

/// Dot product of two equal-length slices, four accumulators.
#[inline(always)]
pub fn dot<S: Simd>(s: S, a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let l = S::LANES;
    let mut acc = [s.zero(); 4];
    let mut i = 0;
    // SAFETY: every load reads [i, i + LANES) with i + LANES <= n.
    unsafe {
        while i + 4 * l <= n {
            for (j, a_acc) in acc.iter_mut().enumerate() {
                let o = i + j * l;
                *a_acc = s.fma(s.load(a.as_ptr().add(o)), s.load(b.as_ptr().add(o)), *a_acc);
            }
            i += 4 * l;
        }
        while i + l <= n {
            acc[0] = s.fma(s.load(a.as_ptr().add(i)), s.load(b.as_ptr().add(i)), acc[0]);
            i += l;
        }
    }
    if i < n {
        acc[1] = s.fma(s.load_partial(&a[i..n]), s.load_partial(&b[i..n]), acc[1]);
    }
    let t = s.add(s.add(acc[0], acc[1]), s.add(acc[2], acc[3]));
    s.reduce_add(t)
}

/// Sum of squares of `a`.
#[inline(always)]
pub fn sum_sq<S: Simd>(s: S, a: &[f32]) -> f32 {
    dot(s, a, a)
}

/// Sum of `a`, four accumulators (enough to stream from memory at full bandwidth).
#[inline(always)]
pub fn sum<S: Simd>(s: S, a: &[f32]) -> f32 {
    let l = S::LANES;
    let mut acc = [s.zero(); 4];
    let mut chunks = a.chunks_exact(4 * l);
    for c in &mut chunks {
        for (j, v) in acc.iter_mut().enumerate() {
            // SAFETY: c has 4 * LANES elements.
            *v = s.add(*v, unsafe { s.load(c.as_ptr().add(j * l)) });
        }
    }
    let rest = chunks.remainder();
    let mut i = 0;
    while i + l <= rest.len() {
        // SAFETY: [i, i + LANES) lies inside rest.
        acc[0] = s.add(acc[0], unsafe { s.load(rest.as_ptr().add(i)) });
        i += l;
    }
    if i < rest.len() {
        acc[1] = s.add(acc[1], s.load_partial(&rest[i..]));
    }
    s.reduce_add(s.add(s.add(acc[0], acc[1]), s.add(acc[2], acc[3])))
}

/// Applies a lane-wise expression to a slice in place, with a partial vector for the
/// tail: `map_inplace!(s, x, |v| expr)`.
///
/// A macro, not a function taking a closure: a closure body is compiled without the
/// caller's target features, so the intrinsics in it would not inline.
#[macro_export]
#[doc(hidden)]
macro_rules! map_inplace {
    ($s:expr, $x:expr, |$v:ident| $body:expr) => {{
        let s = $s;
        let x: &mut [f32] = $x;
        let l = <_ as $crate::simd::Simd>::LANES_OF(s);
        let n = x.len();
        let mut i = 0;
        while i + l <= n {
            // SAFETY: [i, i + LANES) lies inside x.
            unsafe {
                let $v = $crate::simd::Simd::load(s, x.as_ptr().add(i));
                let r = $body;
                $crate::simd::Simd::store(s, x.as_mut_ptr().add(i), r);
            }
            i += l;
        }
        if i < n {
            let $v = $crate::simd::Simd::load_partial(s, &x[i..]);
            let r = $body;
            $crate::simd::Simd::store_partial(s, &mut x[i..], r);
        }
    }};
}

/// `out[i] = expr(a[i], b[i])` lane-wise over the common length, with a partial vector
/// for the tail: `zip_map!(s, a, b, out, |x, y| expr)`. A macro for the reason given at
/// [`map_inplace!`].
#[macro_export]
#[doc(hidden)]
macro_rules! zip_map {
    ($s:expr, $a:expr, $b:expr, $out:expr, |$x:ident, $y:ident| $body:expr) => {{
        let s = $s;
        let (a, b): (&[f32], &[f32]) = ($a, $b);
        let out: &mut [f32] = $out;
        let l = <_ as $crate::simd::Simd>::LANES_OF(s);
        let n = out.len().min(a.len()).min(b.len());
        let mut i = 0;
        while i + l <= n {
            // SAFETY: [i, i + LANES) lies inside all three slices.
            unsafe {
                let $x = $crate::simd::Simd::load(s, a.as_ptr().add(i));
                let $y = $crate::simd::Simd::load(s, b.as_ptr().add(i));
                let r = $body;
                $crate::simd::Simd::store(s, out.as_mut_ptr().add(i), r);
            }
            i += l;
        }
        if i < n {
            let $x = $crate::simd::Simd::load_partial(s, &a[i..n]);
            let $y = $crate::simd::Simd::load_partial(s, &b[i..n]);
            let r = $body;
            $crate::simd::Simd::store_partial(s, &mut out[i..n], r);
        }
    }};
}

pub use crate::{map_inplace, zip_map};

/// Stores the first `out.len() <= LANES` lanes of `v`, full-width when it fits exactly.
#[inline(always)]
pub fn store_slice<S: Simd>(s: S, out: &mut [f32], v: S::V) {
    if out.len() == S::LANES {
        // SAFETY: out has exactly LANES elements.
        unsafe { s.store(out.as_mut_ptr(), v) }
    } else {
        s.store_partial(out, v)
    }
}
