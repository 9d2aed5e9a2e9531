//! AArch64 kernels: `sdot` where the dot-product extension exists (Cortex-A76 and later:
//! Jetson Orin, Raspberry Pi 5), widening multiplies (`smull` + pairwise adds) on plain
//! NEON. Both are signed × signed, so Q4_0 nibbles go in as `q − 8` and no offset
//! correction is needed; the integers are the scalar twin's.
//!
//! `sdot` is written as inline assembly: its intrinsic (`vdotq_s32`) is not stable in
//! Rust. As on x86, each variant is a thin `#[target_feature]` entry around one inlined
//! loop.

use super::*;
use core::arch::aarch64::*;

/// The four 16-byte quarters of a block pair, signed, in the activation layout, and
/// each quarter's weight scale.
///
/// # Safety
/// `row` points to `nb` blocks and `2p < nb`.
trait PairLoad: Sized {
    unsafe fn quarters(row: *const Self, p: usize, nb: usize) -> ([int8x16_t; 4], [f32; 4]);
}

impl PairLoad for BlockQ8_0 {
    #[inline(always)]
    unsafe fn quarters(row: *const Self, p: usize, nb: usize) -> ([int8x16_t; 4], [f32; 4]) {
        unsafe {
            let b0 = &*row.add(2 * p);
            let (q0, q1) = (vld1q_s8(b0.qs.as_ptr()), vld1q_s8(b0.qs.as_ptr().add(16)));
            let d0 = f16_to_f32(b0.d);
            let (q2, q3, d1) = if 2 * p + 1 < nb {
                let b1 = &*row.add(2 * p + 1);
                let q = b1.qs.as_ptr();
                (vld1q_s8(q), vld1q_s8(q.add(16)), f16_to_f32(b1.d))
            } else {
                (vdupq_n_s8(0), vdupq_n_s8(0), 0.0)
            };
            ([q0, q1, q2, q3], [d0, d0, d1, d1])
        }
    }
}

impl PairLoad for BlockQ4_0 {
    #[inline(always)]
    unsafe fn quarters(row: *const Self, p: usize, nb: usize) -> ([int8x16_t; 4], [f32; 4]) {
        unsafe {
            let nibbles = |b: &BlockQ4_0| {
                let v = vld1q_u8(b.qs.as_ptr());
                let eight = vdupq_n_s8(8);
                let lo = vreinterpretq_s8_u8(vandq_u8(v, vdupq_n_u8(15)));
                let hi = vreinterpretq_s8_u8(vshrq_n_u8::<4>(v));
                (vsubq_s8(lo, eight), vsubq_s8(hi, eight))
            };
            let b0 = &*row.add(2 * p);
            let (l0, h0) = nibbles(b0);
            let d0 = f16_to_f32(b0.d);
            let (l1, h1, d1) = if 2 * p + 1 < nb {
                let b1 = &*row.add(2 * p + 1);
                let (l, h) = nibbles(b1);
                (l, h, f16_to_f32(b1.d))
            } else {
                (vdupq_n_s8(0), vdupq_n_s8(0), 0.0)
            };
            ([l0, l1, h0, h1], [d0, d1, d0, d1])
        }
    }
}

/// Sums of 4 adjacent signed byte products per 32-bit lane, on plain NEON: the pair
/// sums fit 16 bits (`2 · 128 · 127`).
#[inline(always)]
unsafe fn dot4_widening(acc: int32x4_t, w: int8x16_t, x: int8x16_t) -> int32x4_t {
    unsafe {
        let lo = vmull_s8(vget_low_s8(w), vget_low_s8(x));
        let hi = vmull_high_s8(w, x);
        vaddq_s32(acc, vpaddlq_s16(vpaddq_s16(lo, hi)))
    }
}

/// An accumulating int8 instruction `INSN acc.4s, a.16b, b.16b` as a function: the
/// intrinsics of `sdot` and `smmla` are not stable in Rust.
macro_rules! accumulate_asm {
    ($(#[$doc:meta])* $name:ident, $insn:literal) => {
        $(#[$doc])*
        #[inline(always)]
        unsafe fn $name(mut acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
            unsafe {
                std::arch::asm!(
                    concat!($insn, " {acc:v}.4s, {a:v}.16b, {b:v}.16b"),
                    acc = inout(vreg) acc,
                    a = in(vreg) a,
                    b = in(vreg) b,
                    options(pure, nomem, nostack, preserves_flags)
                );
            }
            acc
        }
    };
}

accumulate_asm!(
    /// `sdot`: the same sums in one instruction.
    ///
    /// # Safety
    /// The CPU has the dot-product extension (the caller's target features say so).
    dot4_sdot,
    "sdot"
);

/// One block's 32 values quantized to two 16-byte halves, and the scale.
#[inline(always)]
unsafe fn block(x: *const f32) -> (int8x16_t, int8x16_t, f32) {
    unsafe {
        let v: [float32x4_t; 8] = std::array::from_fn(|i| vld1q_f32(x.add(4 * i)));
        let m = v
            .iter()
            .fold(vdupq_n_f32(0.0), |m, &a| vmaxq_f32(m, vabsq_f32(a)));
        let d = vmaxvq_f32(m) / 127.0;
        let id = vdupq_n_f32(if d > 0.0 { 1.0 / d } else { 0.0 });
        let q = v.map(|a| {
            let c = vminq_f32(
                vmaxq_f32(vmulq_f32(a, id), vdupq_n_f32(-127.0)),
                vdupq_n_f32(127.0),
            );
            vcvtnq_s32_f32(c)
        });
        let h = |i: usize| {
            let a = vcombine_s16(vmovn_s32(q[i]), vmovn_s32(q[i + 1]));
            let b = vcombine_s16(vmovn_s32(q[i + 2]), vmovn_s32(q[i + 3]));
            vcombine_s8(vmovn_s16(a), vmovn_s16(b))
        };
        (h(0), h(4), d)
    }
}

/// [`super::quantize`] on NEON.
///
/// # Safety
/// Shapes were checked.
#[target_feature(enable = "neon")]
pub(super) unsafe fn quantize(
    layout: ActLayout,
    x: &[f32],
    m: usize,
    k: usize,
    out: &mut QuantizedActs<'_>,
) {
    let (nb, np) = (k / QK, pairs(k));
    let off = vdupq_n_s32(-layout.offset());
    for r in 0..m {
        for p in 0..np {
            let o = (r * np + p) * LANES;
            // SAFETY: x has m × k values and the buffers m × np pairs (checked).
            unsafe {
                let qs = out.qs.as_mut_ptr().add(o * 4);
                let (q0, q1, d0) = block(x.as_ptr().add(r * k + 2 * p * QK));
                let (q2, q3, d1) = if 2 * p + 1 < nb {
                    block(x.as_ptr().add(r * k + (2 * p + 1) * QK))
                } else {
                    (vdupq_n_s8(0), vdupq_n_s8(0), 0.0)
                };
                let (parts, s) = match layout {
                    ActLayout::Q8_0 => ([q0, q1, q2, q3], [d0, d0, d1, d1]),
                    ActLayout::Q4_0 => ([q0, q2, q1, q3], [d0, d1, d0, d1]),
                };
                for (i, (part, d)) in parts.into_iter().zip(s).enumerate() {
                    vst1q_s8(qs.add(16 * i), part);
                    vst1q_f32(out.scale.as_mut_ptr().add(o + 4 * i), vdupq_n_f32(d));
                    let sum4 = vpaddlq_s16(vpaddlq_s8(part));
                    vst1q_s32(out.corr.as_mut_ptr().add(o + 4 * i), vmulq_s32(sum4, off));
                }
            }
        }
    }
}

/// Output columns `js` with `sdot`.
///
/// # Safety
/// As [`super::rows`], and the CPU has the dot-product extension.
#[target_feature(enable = "neon,dotprod")]
pub(super) unsafe fn rows_dot(job: &RowsJob<'_>) {
    let dot = |a, w, x| unsafe { dot4_sdot(a, w, x) };
    match job.w.data() {
        WeightData::Q8_0(d) => unsafe { for_rows!(job.m, rows_m::<_, _>(d, job, dot)) },
        WeightData::Q4_0(d) => unsafe { for_rows!(job.m, rows_m::<_, _>(d, job, dot)) },
        _ => {}
    }
}

/// Output columns `js` on plain NEON.
///
/// # Safety
/// As [`super::rows`].
#[target_feature(enable = "neon")]
pub(super) unsafe fn rows_neon(job: &RowsJob<'_>) {
    let dot = |a, w, x| unsafe { dot4_widening(a, w, x) };
    match job.w.data() {
        WeightData::Q8_0(d) => unsafe { for_rows!(job.m, rows_m::<_, _>(d, job, dot)) },
        WeightData::Q4_0(d) => unsafe { for_rows!(job.m, rows_m::<_, _>(d, job, dot)) },
        _ => {}
    }
}

#[inline(always)]
unsafe fn rows_m<const M: usize, B: PairLoad>(
    w: &[B],
    job: &RowsJob<'_>,
    dot: impl Fn(int32x4_t, int8x16_t, int8x16_t) -> int32x4_t,
) {
    let (k, n, bias, y) = (job.w.cols(), job.n, job.bias, job.y);
    let (nb, np) = (k / QK, pairs(k));
    let qs = job.qs.as_ptr();
    let scale = job.scale.as_ptr();
    for j in job.js.clone() {
        let row = w.as_ptr().wrapping_add(j * nb);
        let mut acc = [unsafe { vdupq_n_f32(0.0) }; M];
        for p in 0..np {
            // SAFETY: row j has nb blocks (checked shapes) and 2p < nb.
            let (wq, dw) = unsafe { B::quarters(row, p, nb) };
            for (r, a) in acc.iter_mut().enumerate() {
                let o = (r * np + p) * LANES;
                for (i, (&wv, &d)) in wq.iter().zip(&dw).enumerate() {
                    // SAFETY: the activation buffers hold m rows of np pairs (checked).
                    unsafe {
                        let xv = vld1q_s8(qs.add(o * 4 + 16 * i));
                        let s = vmulq_n_f32(vld1q_f32(scale.add(o + 4 * i)), d);
                        let dotv = dot(vdupq_n_s32(0), wv, xv);
                        *a = vfmaq_f32(*a, vcvtq_f32_s32(dotv), s);
                    }
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            // SAFETY: the caller's promise (r < m, j < n).
            unsafe { *y.add(r * n + j) = vaddvq_f32(*a) + bias.map_or(0.0, |b| b[j]) };
        }
    }
}

/// `sdot` by element: lane `L`'s 4 bytes of `x` against each 4-byte column of `w`.
///
/// # Safety
/// As [`dot4_sdot`].
#[inline(always)]
unsafe fn sdot_lane<const L: u32>(mut acc: int32x4_t, w: int8x16_t, x: int8x16_t) -> int32x4_t {
    unsafe {
        std::arch::asm!(
            "sdot {acc:v}.4s, {w:v}.16b, {x:v}.4b[{l}]",
            acc = inout(vreg) acc,
            w = in(vreg) w,
            x = in(vreg) x,
            l = const L,
            options(pure, nomem, nostack, preserves_flags)
        );
    }
    acc
}

/// The many-row kernel's tiles (`gemm.rs`), 4 rows × 8 columns: with `MMLA` false, one
/// 16-byte load per row for 4 quads, each quad by `sdot` by element against both column
/// vectors of 4; with `MMLA` (i8mm: Neoverse V1/N2, Graviton 3, Apple M2 and later), 2 row
/// pairs × 4 column pairs, each `smmla` a 2 × 2 block of outputs over 8 values — twice the
/// multiply-adds of an `sdot` by element — on a panel that holds, per block and 8-value
/// step `s`, each column pair's 16 bytes (column `2c` values `8s..8s+8`, then column
/// `2c + 1`'s, packed so by [`gemm::pack_as`]); scales as the shared layout has them.
struct Tile<const MMLA: bool>;

impl<const MMLA: bool> gemm::GemmTile for Tile<MMLA> {
    const NC: usize = 8;
    const MR: usize = 4;
    #[inline(always)]
    unsafe fn tile(
        panel: &gemm::Panel,
        nblk: usize,
        x: *const i8,
        kx: usize,
        d: *const f32,
        _sums: *const f32,
        nd: usize,
        rows: usize,
        out: &mut [f32; gemm::MAX_MR * gemm::MAX_NC],
    ) {
        unsafe {
            if MMLA {
                for_rows!(rows, mmla_tile_r::<_>(panel, nblk, x, kx, d, nd, out))
            } else {
                for_rows!(rows, tile_r::<_>(panel, nblk, x, kx, d, nd, out))
            }
        }
    }
    #[inline(always)]
    unsafe fn pack(w: &Matrix<'_>, j0: usize, b0: usize, nblk: usize, panel: &mut gemm::Panel) {
        if MMLA {
            // Column `c`'s values `4q..4q+4` at [step q/2][pair c/2][column c%2][(q%2)·4].
            gemm::pack_as(w, j0, 8, b0, nblk, panel, |c, q| {
                (((q / 2) * 4 + c / 2) * 2 + c % 2) * 8 + (q % 2) * 4
            });
        } else {
            gemm::pack(w, j0, 8, b0, nblk, panel);
        }
    }
}

#[inline(always)]
unsafe fn tile_r<const R: usize>(
    panel: &gemm::Panel,
    nblk: usize,
    x: *const i8,
    kx: usize,
    d: *const f32,
    nd: usize,
    out: &mut [f32; gemm::MAX_MR * gemm::MAX_NC],
) {
    const NC: usize = 8;
    unsafe {
        let mut facc = [[vdupq_n_f32(0.0); 2]; R];
        for b in 0..nblk {
            let mut iacc = [[vdupq_n_s32(0); 2]; R];
            let qb = panel.qs.as_ptr().add(b * (QK / 4) * NC * 4);
            for g in 0..2 {
                let xs: [int8x16_t; R] =
                    std::array::from_fn(|r| vld1q_s8(x.add(r * kx + b * QK + 16 * g)));
                let quad = |l: usize| {
                    let p = qb.add((4 * g + l) * NC * 4);
                    (vld1q_s8(p), vld1q_s8(p.add(16)))
                };
                let (w0, w1) = quad(0);
                for (acc, &xv) in iacc.iter_mut().zip(&xs) {
                    acc[0] = sdot_lane::<0>(acc[0], w0, xv);
                    acc[1] = sdot_lane::<0>(acc[1], w1, xv);
                }
                let (w0, w1) = quad(1);
                for (acc, &xv) in iacc.iter_mut().zip(&xs) {
                    acc[0] = sdot_lane::<1>(acc[0], w0, xv);
                    acc[1] = sdot_lane::<1>(acc[1], w1, xv);
                }
                let (w0, w1) = quad(2);
                for (acc, &xv) in iacc.iter_mut().zip(&xs) {
                    acc[0] = sdot_lane::<2>(acc[0], w0, xv);
                    acc[1] = sdot_lane::<2>(acc[1], w1, xv);
                }
                let (w0, w1) = quad(3);
                for (acc, &xv) in iacc.iter_mut().zip(&xs) {
                    acc[0] = sdot_lane::<3>(acc[0], w0, xv);
                    acc[1] = sdot_lane::<3>(acc[1], w1, xv);
                }
            }
            let dw = [0, 4].map(|c| vld1q_f32(panel.dw.as_ptr().add(b * NC + c)));
            for (r, (f, i)) in facc.iter_mut().zip(&iacc).enumerate() {
                let dx = *d.add(r * nd + b);
                for c in 0..2 {
                    f[c] = vfmaq_f32(f[c], vcvtq_f32_s32(i[c]), vmulq_n_f32(dw[c], dx));
                }
            }
        }
        for (r, f) in facc.iter().enumerate() {
            vst1q_f32(out.as_mut_ptr().add(r * NC), f[0]);
            vst1q_f32(out.as_mut_ptr().add(r * NC + 4), f[1]);
        }
    }
}

/// Columns `cols` of [`gemm::gemm`] with `sdot`.
///
/// # Safety
/// As `gemm::drive`, and the CPU has the dot-product extension.
#[target_feature(enable = "neon,dotprod")]
pub(super) unsafe fn gemm_dot(job: &gemm::GemmJob<'_>) {
    unsafe { gemm::drive::<Tile<false>>(job) }
}

accumulate_asm!(
    /// `smmla`: the 2 × 2 int32 product of two 2 × 8 int8 matrices, `acc[2i + j] += Σ_t
    /// a[8i + t] · b[8j + t]` (rows of `a`: two activation rows; rows of `b`: two columns).
    ///
    /// # Safety
    /// The CPU has the int8 matrix-multiply extension (the caller's `#[target_feature]`).
    smmla,
    "smmla"
);

// The pair indices address memory (rows, panel offsets, scales) as well as the arrays.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn mmla_tile_r<const R: usize>(
    panel: &gemm::Panel,
    nblk: usize,
    x: *const i8,
    kx: usize,
    d: *const f32,
    nd: usize,
    out: &mut [f32; gemm::MAX_MR * gemm::MAX_NC],
) {
    const NC: usize = 8;
    unsafe {
        // Row pairs; an odd last row is paired with zeros (never read past row R).
        let pairs = R.div_ceil(2);
        let mut facc = [[vdupq_n_f32(0.0); 4]; 2];
        for b in 0..nblk {
            let mut iacc = [[vdupq_n_s32(0); 4]; 2];
            let qb = panel.qs.as_ptr().add(b * QK * NC);
            for step in 0..QK / 8 {
                let xs: [int8x16_t; 2] = std::array::from_fn(|p| {
                    let (r0, r1) = (2 * p, 2 * p + 1);
                    if r0 >= R {
                        return vdupq_n_s8(0);
                    }
                    let lo = vld1_s8(x.add(r0 * kx + b * QK + 8 * step));
                    let hi = if r1 < R {
                        vld1_s8(x.add(r1 * kx + b * QK + 8 * step))
                    } else {
                        vdup_n_s8(0)
                    };
                    vcombine_s8(lo, hi)
                });
                for pair in 0..4 {
                    let wv = vld1q_s8(qb.add((step * 4 + pair) * 16));
                    for p in 0..pairs {
                        iacc[p][pair] = smmla(iacc[p][pair], xs[p], wv);
                    }
                }
            }
            for p in 0..pairs {
                let dx0 = *d.add(2 * p * nd + b);
                let dx1 = if 2 * p + 1 < R {
                    *d.add((2 * p + 1) * nd + b)
                } else {
                    0.0
                };
                let dx = vcombine_f32(vdup_n_f32(dx0), vdup_n_f32(dx1));
                for pair in 0..4 {
                    let dw2 = vld1_f32(panel.dw.as_ptr().add(b * NC + 2 * pair));
                    // dw · dx, as the other tiles round it: one product per output.
                    let scale = vmulq_f32(vcombine_f32(dw2, dw2), dx);
                    facc[p][pair] = vfmaq_f32(facc[p][pair], vcvtq_f32_s32(iacc[p][pair]), scale);
                }
            }
        }
        for p in 0..pairs {
            for pair in 0..4 {
                let mut lanes = [0.0f32; 4];
                vst1q_f32(lanes.as_mut_ptr(), facc[p][pair]);
                for (i, &v) in lanes.iter().enumerate() {
                    let (r, c) = (2 * p + i / 2, 2 * pair + i % 2);
                    if r < R {
                        out[r * NC + c] = v;
                    }
                }
            }
        }
    }
}

/// Columns `cols` of [`gemm::gemm`] with `smmla`.
///
/// # Safety
/// As `gemm::drive`, and the CPU has the dot-product and int8 matrix-multiply extensions.
#[target_feature(enable = "neon,dotprod,i8mm")]
pub(super) unsafe fn gemm_mmla(job: &gemm::GemmJob<'_>) {
    unsafe { gemm::drive::<Tile<true>>(job) }
}

/// [`gemm::quantize_blocks`] on NEON: `x.len() / 32` blocks into `qs`, `d` and `sums`.
///
/// # Safety
/// `qs` holds `x.len()` bytes, `d` and `sums` `x.len() / 32` floats.
#[target_feature(enable = "neon")]
pub(super) unsafe fn quantize_blocks(x: &[f32], qs: &mut [i8], d: &mut [f32], sums: &mut [f32]) {
    for (b, (db, sb)) in d.iter_mut().zip(sums).enumerate().take(x.len() / QK) {
        // SAFETY: block b lies inside x and qs (the caller's lengths).
        unsafe {
            let (lo, hi, s) = block(x.as_ptr().add(b * QK));
            vst1q_s8(qs.as_mut_ptr().add(b * QK), lo);
            vst1q_s8(qs.as_mut_ptr().add(b * QK + 16), hi);
            *db = s;
            *sb = (vaddlvq_s8(lo) as i32 + vaddlvq_s8(hi) as i32) as f32;
        }
    }
}
