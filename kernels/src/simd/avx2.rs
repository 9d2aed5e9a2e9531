//! AVX2 primitives (8 f32 lanes). Needs AVX2, FMA and F16C.

use super::Simd;
use core::arch::x86_64::*;

/// Token for AVX2; only [`crate::cpu::Isa`] dispatch constructs it.
#[derive(Clone, Copy, Debug)]
pub struct Avx2(());

impl Avx2 {
    /// # Safety
    /// The CPU must support AVX2, FMA and F16C.
    #[inline(always)]
    pub unsafe fn new_unchecked() -> Self {
        Avx2(())
    }
}

#[inline(always)]
fn tail_mask(n: usize) -> __m256i {
    // Lane i is enabled when i < n.
    unsafe {
        let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), idx)
    }
}

// SAFETY (whole impl): an `Avx2` token exists only when the features are present, so the
// intrinsics below are sound to call; pointer preconditions are the trait's.
impl Simd for Avx2 {
    type V = __m256;
    const LANES: usize = 8;

    #[inline(always)]
    fn zero(self) -> __m256 {
        unsafe { _mm256_setzero_ps() }
    }
    #[inline(always)]
    fn splat(self, x: f32) -> __m256 {
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m256 {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m256) {
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[inline(always)]
    fn load_partial(self, x: &[f32]) -> __m256 {
        unsafe { _mm256_maskload_ps(x.as_ptr(), tail_mask(x.len().min(8))) }
    }
    #[inline(always)]
    fn store_partial(self, out: &mut [f32], v: __m256) {
        unsafe { _mm256_maskstore_ps(out.as_mut_ptr(), tail_mask(out.len().min(8)), v) }
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_div_ps(a, b) }
    }
    #[inline(always)]
    fn fma(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    fn abs(self, a: __m256) -> __m256 {
        unsafe { _mm256_andnot_ps(_mm256_set1_ps(-0.0), a) }
    }
    #[inline(always)]
    fn copysign(self, mag: __m256, sign: __m256) -> __m256 {
        unsafe {
            let m = _mm256_set1_ps(-0.0);
            _mm256_or_ps(_mm256_andnot_ps(m, mag), _mm256_and_ps(m, sign))
        }
    }
    #[inline(always)]
    fn round(self, a: __m256) -> __m256 {
        unsafe { _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m256) -> __m256 {
        unsafe {
            let i = _mm256_cvtps_epi32(n);
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                i,
                _mm256_set1_epi32(127),
            )))
        }
    }
    #[inline(always)]
    fn reduce_add(self, a: __m256) -> f32 {
        unsafe {
            let s = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_movehdup_ps(s));
            _mm_cvtss_f32(s)
        }
    }
    #[inline(always)]
    fn reduce_max(self, a: __m256) -> f32 {
        unsafe {
            let s = _mm_max_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
            let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_max_ss(s, _mm_movehdup_ps(s));
            _mm_cvtss_f32(s)
        }
    }
    #[inline(always)]
    unsafe fn load_bf16(self, p: *const u16) -> __m256 {
        unsafe {
            let h = _mm_loadu_si128(p as *const __m128i);
            _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(h)))
        }
    }
    #[inline(always)]
    unsafe fn store_bf16(self, p: *mut u16, v: __m256) {
        unsafe {
            let bits = _mm256_castps_si256(v);
            let lsb = _mm256_and_si256(_mm256_srli_epi32::<16>(bits), _mm256_set1_epi32(1));
            let rounded = _mm256_add_epi32(bits, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7fff)));
            let hi = _mm256_srli_epi32::<16>(rounded);
            let nan = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_UNORD_Q>(v, v));
            let quiet = _mm256_or_si256(_mm256_srli_epi32::<16>(bits), _mm256_set1_epi32(0x40));
            let hi = _mm256_blendv_epi8(hi, quiet, nan);
            // packus works within 128-bit lanes; gather the two halves afterwards.
            let packed = _mm256_packus_epi32(hi, hi);
            let packed = _mm256_permute4x64_epi64::<0b1000>(packed);
            _mm_storeu_si128(p as *mut __m128i, _mm256_castsi256_si128(packed));
        }
    }
    #[inline(always)]
    unsafe fn load_f16(self, p: *const u16) -> __m256 {
        unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)) }
    }
    #[inline(always)]
    unsafe fn store_f16(self, p: *mut u16, v: __m256) {
        unsafe {
            let h = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v);
            _mm_storeu_si128(p as *mut __m128i, h)
        }
    }
    #[inline(always)]
    fn prefetch<T>(self, p: *const T) {
        // SAFETY: prefetch never faults, whatever the address.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p as *const i8) }
    }
    const HAS_TRANSPOSE8: bool = true;
    #[inline(always)]
    fn transpose8(self, v: [__m256; 8]) -> Option<[__m256; 8]> {
        // SAFETY: AVX is proven by the token.
        Some(unsafe { transpose8x8(v) })
    }
    #[inline(always)]
    fn f16_scalar(self, h: u16) -> f32 {
        unsafe { _mm_cvtss_f32(_mm_cvtph_ps(_mm_cvtsi32_si128(h as i32))) }
    }
    #[inline(always)]
    unsafe fn load_i8(self, p: *const i8) -> __m256 {
        unsafe { _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(p as *const __m128i))) }
    }
    #[inline(always)]
    unsafe fn load_u4_lo(self, p: *const u8) -> __m256 {
        unsafe {
            let b = _mm256_cvtepu8_epi32(_mm_loadl_epi64(p as *const __m128i));
            let q = _mm256_sub_epi32(
                _mm256_and_si256(b, _mm256_set1_epi32(15)),
                _mm256_set1_epi32(8),
            );
            _mm256_cvtepi32_ps(q)
        }
    }
    #[inline(always)]
    unsafe fn load_u4_hi(self, p: *const u8) -> __m256 {
        unsafe {
            let b = _mm256_cvtepu8_epi32(_mm_loadl_epi64(p as *const __m128i));
            let q = _mm256_sub_epi32(_mm256_srli_epi32::<4>(b), _mm256_set1_epi32(8));
            _mm256_cvtepi32_ps(q)
        }
    }
}

/// The 8 × 8 transpose of eight 8-lane vectors (lane `c` of output `r` = lane `r` of input
/// `c`): unpacks of 32- and 64-bit pairs, then 128-bit lane swaps. Also the int8 panel
/// packing's dword transpose (`matmul/int8/avx2.rs`), through casts.
///
/// # Safety
/// The CPU has AVX.
#[inline(always)]
pub(crate) unsafe fn transpose8x8(v: [__m256; 8]) -> [__m256; 8] {
    unsafe {
        let t: [__m256; 8] = std::array::from_fn(|i| {
            let (a, b) = (v[2 * (i / 2)], v[2 * (i / 2) + 1]);
            if i % 2 == 0 {
                _mm256_unpacklo_ps(a, b)
            } else {
                _mm256_unpackhi_ps(a, b)
            }
        });
        // u[4g + e], 128-bit lane h: element 4h + e of inputs 4g .. 4g + 4.
        let u: [__m256; 8] = std::array::from_fn(|i| {
            let (g, e) = (i / 4, i % 4);
            let (a, b) = (t[4 * g + e / 2], t[4 * g + 2 + e / 2]);
            let (a, b) = (_mm256_castps_pd(a), _mm256_castps_pd(b));
            _mm256_castpd_ps(if e % 2 == 0 {
                _mm256_unpacklo_pd(a, b)
            } else {
                _mm256_unpackhi_pd(a, b)
            })
        });
        std::array::from_fn(|r| {
            if r < 4 {
                _mm256_permute2f128_ps::<0x20>(u[r], u[4 + r])
            } else {
                _mm256_permute2f128_ps::<0x31>(u[r - 4], u[r])
            }
        })
    }
}
