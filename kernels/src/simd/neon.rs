//! AArch64 Advanced SIMD primitives (4 f32 lanes).
//!
//! Half-precision conversions go through the scalar twins: the `float16x4_t` intrinsics
//! are not stable in Rust yet.

use super::Simd;
use crate::dtype::{f16_to_f32, f32_to_bf16, f32_to_f16};
use core::arch::aarch64::*;

/// Token for NEON; only [`crate::cpu::Isa`] dispatch constructs it.
#[derive(Clone, Copy, Debug)]
pub struct Neon(());

impl Neon {
    /// # Safety
    /// The CPU must support NEON (every AArch64 Linux CPU does).
    #[inline(always)]
    pub unsafe fn new_unchecked() -> Self {
        Neon(())
    }
}

// SAFETY (whole impl): a `Neon` token exists only when the feature is present, so the
// intrinsics below are sound to call; pointer preconditions are the trait's.
impl Simd for Neon {
    type V = float32x4_t;
    const LANES: usize = 4;

    #[inline(always)]
    fn zero(self) -> float32x4_t {
        unsafe { vdupq_n_f32(0.0) }
    }
    #[inline(always)]
    fn splat(self, x: f32) -> float32x4_t {
        unsafe { vdupq_n_f32(x) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> float32x4_t {
        unsafe { vld1q_f32(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: float32x4_t) {
        unsafe { vst1q_f32(p, v) }
    }
    #[inline(always)]
    fn load_partial(self, x: &[f32]) -> float32x4_t {
        let mut buf = [0.0f32; 4];
        let n = x.len().min(4);
        buf[..n].copy_from_slice(&x[..n]);
        unsafe { vld1q_f32(buf.as_ptr()) }
    }
    #[inline(always)]
    fn store_partial(self, out: &mut [f32], v: float32x4_t) {
        let mut buf = [0.0f32; 4];
        unsafe { vst1q_f32(buf.as_mut_ptr(), v) };
        let n = out.len().min(4);
        out[..n].copy_from_slice(&buf[..n]);
    }
    #[inline(always)]
    fn add(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vaddq_f32(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vsubq_f32(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vmulq_f32(a, b) }
    }
    #[inline(always)]
    fn div(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vdivq_f32(a, b) }
    }
    #[inline(always)]
    fn fma(self, a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        unsafe { vfmaq_f32(c, a, b) }
    }
    #[inline(always)]
    fn max(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vmaxq_f32(a, b) }
    }
    #[inline(always)]
    fn min(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vminq_f32(a, b) }
    }
    #[inline(always)]
    fn abs(self, a: float32x4_t) -> float32x4_t {
        unsafe { vabsq_f32(a) }
    }
    #[inline(always)]
    fn copysign(self, mag: float32x4_t, sign: float32x4_t) -> float32x4_t {
        unsafe { vbslq_f32(vdupq_n_u32(0x8000_0000), sign, mag) }
    }
    #[inline(always)]
    fn round(self, a: float32x4_t) -> float32x4_t {
        unsafe { vrndnq_f32(a) }
    }
    #[inline(always)]
    fn pow2i(self, n: float32x4_t) -> float32x4_t {
        unsafe {
            let i = vcvtnq_s32_f32(n);
            vreinterpretq_f32_s32(vshlq_n_s32::<23>(vaddq_s32(i, vdupq_n_s32(127))))
        }
    }
    #[inline(always)]
    fn reduce_add(self, a: float32x4_t) -> f32 {
        unsafe { vaddvq_f32(a) }
    }
    #[inline(always)]
    fn reduce_max(self, a: float32x4_t) -> f32 {
        unsafe { vmaxvq_f32(a) }
    }
    #[inline(always)]
    unsafe fn load_bf16(self, p: *const u16) -> float32x4_t {
        unsafe { vreinterpretq_f32_u32(vshlq_n_u32::<16>(vmovl_u16(vld1_u16(p)))) }
    }
    #[inline(always)]
    unsafe fn store_bf16(self, p: *mut u16, v: float32x4_t) {
        let mut buf = [0.0f32; 4];
        unsafe { vst1q_f32(buf.as_mut_ptr(), v) };
        for (i, x) in buf.iter().enumerate() {
            unsafe { *p.add(i) = f32_to_bf16(*x) };
        }
    }
    #[inline(always)]
    unsafe fn load_f16(self, p: *const u16) -> float32x4_t {
        let mut buf = [0.0f32; 4];
        for (i, b) in buf.iter_mut().enumerate() {
            *b = f16_to_f32(unsafe { *p.add(i) });
        }
        unsafe { vld1q_f32(buf.as_ptr()) }
    }
    #[inline(always)]
    unsafe fn store_f16(self, p: *mut u16, v: float32x4_t) {
        let mut buf = [0.0f32; 4];
        unsafe { vst1q_f32(buf.as_mut_ptr(), v) };
        for (i, x) in buf.iter().enumerate() {
            unsafe { *p.add(i) = f32_to_f16(*x) };
        }
    }
    #[inline(always)]
    fn f16_scalar(self, h: u16) -> f32 {
        f16_to_f32(h)
    }
    #[inline(always)]
    unsafe fn load_i8(self, p: *const i8) -> float32x4_t {
        unsafe {
            // Exactly LANES bytes may be readable: load 4, not the 8 a d-register holds.
            let word = (p as *const u32).read_unaligned();
            let w = vmovl_s8(vcreate_s8(word as u64));
            vcvtq_f32_s32(vmovl_s16(vget_low_s16(w)))
        }
    }
    #[inline(always)]
    unsafe fn load_u4_lo(self, p: *const u8) -> float32x4_t {
        let mut buf = [0.0f32; 4];
        for (i, b) in buf.iter_mut().enumerate() {
            *b = ((unsafe { *p.add(i) } & 15) as i32 - 8) as f32;
        }
        unsafe { vld1q_f32(buf.as_ptr()) }
    }
    #[inline(always)]
    unsafe fn load_u4_hi(self, p: *const u8) -> float32x4_t {
        let mut buf = [0.0f32; 4];
        for (i, b) in buf.iter_mut().enumerate() {
            *b = ((unsafe { *p.add(i) } >> 4) as i32 - 8) as f32;
        }
        unsafe { vld1q_f32(buf.as_ptr()) }
    }
}
