//! Products of BF16 weights on AVX-512 BF16 (`vdpbf16ps`), for CPUs that have it without
//! AMX (AMD Zen 4 and later): the vision tower, the projector, M²Tok's BF16 layers and a
//! BF16 LM, which otherwise run as f32 FMAs on weights widened one by one.
//!
//! The activations are rounded to bfloat16 once per call (ties to even, as the AMX path
//! and [`crate::dtype::f32_to_bf16`] round), the weights are read as stored, and each
//! `vdpbf16ps` adds 16 lanes × 2 exact products into f32 accumulators: twice the
//! multiply-adds of an FMA per instruction, with no widening of the weights. A register
//! tile is 4 input rows × 4 weight rows (16 accumulators) marching along the depth in
//! steps of 32 values; a masked step covers the tail. Each output's 16 lanes are summed
//! by one shuffle tree for all 16 outputs of a tile.
//!
//! Every output depends only on its input row and weight row, never on the tile or the
//! thread that computed it, so the result is the same for any row count, row offset and
//! thread count (the products of a partial prefill equal the full prefill's).
//!
//! The scalar twin, [`scalar_matmul`], rounds the activations the same way and sums the
//! exact products in depth order in f32; the two differ only by f32 summation order,
//! which the tests bound.

#[cfg(target_arch = "x86_64")]
mod avx512;

use crate::cpu::{Cap, Isa, IsaKind};
use crate::dtype::{bf16_to_f32, f32_to_bf16};
use crate::error::{KernelError, check, check_scratch};
use crate::matmul::{Matrix, WeightData};
use crate::par::Par;
use crate::pool::{SendPtr, split_range};

/// Input rows (and weight rows) of one register tile.
pub const TILE: usize = 4;
/// Depth values per `vdpbf16ps` (32 bfloat16 in a 512-bit vector).
pub const STEP: usize = 32;
/// Output columns per thread share are a multiple of this, so that two threads never
/// write the same cache line of an output row (16 f32 = 64 bytes).
const SHARE_COLUMNS: usize = 16;
const _: () = assert!(SHARE_COLUMNS.is_multiple_of(TILE));

/// Whether `isa` runs this kernel: AVX-512 with [`Cap::Bf16`].
pub fn is_available(isa: Isa) -> bool {
    isa.kind() == IsaKind::Avx512 && isa.has(Cap::Bf16)
}

/// bfloat16 scratch (u16 elements) a product of `m` rows of depth `k` needs: the
/// rounded activations.
pub fn scratch_len(m: usize, k: usize) -> usize {
    m.saturating_mul(k)
}

fn check_product(
    kernel: &'static str,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &[f32],
) -> Result<(), KernelError> {
    crate::matmul::check_shapes(kernel, w, x, m, bias, y)?;
    check(
        kernel,
        matches!(w.data(), WeightData::Bf16(_)),
        "weights must be bfloat16",
    )
}

/// `y[i, j] = Σ_k bf16(x[i, k]) · w[j, k] (+ bias[j])` for BF16 weights `w` (`[n, k]`),
/// `x` `[m, k]` row-major, `y` `[m, n]`; f32 accumulation. The activations are rounded
/// into `scratch` on the calling thread (a few µs even for the vision tower's 256 × 4304,
/// less than a pool dispatch), then the threads of `par` take disjoint ranges of output
/// columns. Needs [`is_available`]; `scratch` holds [`scratch_len`] elements.
#[allow(clippy::too_many_arguments)] // the product's operands, the threads and the scratch
pub fn matmul(
    mut par: Par<'_>,
    isa: Isa,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_bf16dot";
    check_product(K, w, x, m, bias, y)?;
    let (n, k) = (w.rows(), w.cols());
    check_scratch(K, scratch.len(), scratch_len(m, k))?;
    if !is_available(isa) {
        return Err(KernelError::Unsupported {
            kernel: K,
            reason: "no AVX-512 BF16 under this instruction-set token",
        });
    }
    let WeightData::Bf16(wd) = w.data() else {
        unreachable!("checked above")
    };
    let t = par.threads();
    let xb = &mut scratch[..m * k];
    crate::elementwise::f32_to_bf16_slice(isa, &x[..m * k], xb);
    let xb: &[u16] = xb;
    let out = SendPtr(y.as_mut_ptr());
    let work = |i: usize| {
        let cols = split_range(n, t, SHARE_COLUMNS, i);
        if cols.is_empty() {
            return;
        }
        // SAFETY: `is_available` was checked; the column ranges of different threads are
        // disjoint, so they write disjoint elements of `y` (m × n, checked); `xb` holds
        // m × k values and `wd` n × k.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx512::columns(xb, m, k, wd, n, cols, bias, out.get())
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (cols, wd, &out, xb);
    };
    par.run(K, &work)
}

/// The scalar twin of [`matmul`]: activations rounded to bfloat16, exact products summed
/// in depth order in f32. Shapes as in [`matmul`].
pub fn scalar_matmul(
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check_product("scalar_bf16dot", w, x, m, bias, y)?;
    let WeightData::Bf16(wd) = w.data() else {
        unreachable!("checked above")
    };
    let (n, k) = (w.rows(), w.cols());
    for i in 0..m {
        let xr = &x[i * k..(i + 1) * k];
        for j in 0..n {
            let wr = &wd[j * k..(j + 1) * k];
            let mut acc = 0.0f32;
            for (&a, &b) in xr.iter().zip(wr) {
                acc += bf16_to_f32(f32_to_bf16(a)) * bf16_to_f32(b);
            }
            y[i * n + j] = acc + bias.map_or(0.0, |b| b[j]);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }

    /// The kernel against its twin on ragged shapes (row and column counts off the tile,
    /// depths off the 32-value step, below one step), one and two threads, with and
    /// without bias; the bound is f32 summation-order error on Σ|x·w|.
    #[test]
    fn kernel_matches_twin_on_ragged_shapes() {
        let isa = Isa::detect();
        if !crate::cpu::require("bf16", is_available(isa)) {
            return;
        }
        let mut pool = crate::pool::ThreadPool::new(2).unwrap();
        for (m, n, k, seed) in [
            (1, 1, 1, 1u64),
            (5, 7, 31, 2),
            (4, 4, 32, 3),
            (9, 17, 33, 4),
            (13, 37, 96, 5),
            (33, 20, 200, 6),
            (6, 70, 1000, 7),
        ] {
            let wf = values(n * k, seed);
            let wb: Vec<u16> = wf.iter().map(|&v| f32_to_bf16(v)).collect();
            let w = Matrix::new(WeightData::Bf16(&wb), n, k).unwrap();
            let x = values(m * k, seed + 100);
            let bias = values(n, seed + 200);
            let mut want = vec![0.0; m * n];
            scalar_matmul(&w, &x, m, Some(&bias), &mut want).unwrap();
            let mut scratch = vec![0u16; scratch_len(m, k)];
            for (threads, with_bias) in [(1, true), (2, true), (1, false)] {
                let mut got = vec![f32::NAN; m * n];
                let par = if threads == 1 {
                    Par::Seq
                } else {
                    Par::Pool(&mut pool)
                };
                let b = with_bias.then_some(&bias[..]);
                matmul(par, isa, &w, &x, m, b, &mut got, &mut scratch).unwrap();
                for i in 0..m {
                    for j in 0..n {
                        let mag: f32 = (0..k)
                            .map(|c| (x[i * k + c] * wf[j * k + c]).abs())
                            .sum::<f32>()
                            + bias[j].abs();
                        let bound = 2.0 * k as f32 * f32::EPSILON * mag + 1e-6;
                        let w_ij = want[i * n + j] - if with_bias { 0.0 } else { bias[j] };
                        let g = got[i * n + j];
                        assert!(
                            (g - w_ij).abs() <= bound,
                            "{m}×{n}×{k}, {threads} threads, bias {with_bias}: \
                             y[{i},{j}] = {g}, twin {w_ij}, bound {bound}"
                        );
                    }
                }
            }
        }
    }

    /// Each output depends only on its own rows: a product of many rows gives every row
    /// the bits of that row alone, and the thread count changes no bit.
    #[test]
    fn rows_and_threads_change_no_bit() {
        let isa = Isa::detect();
        if !crate::cpu::require("bf16", is_available(isa)) {
            return;
        }
        let (m, n, k) = (11, 45, 130);
        let wb: Vec<u16> = values(n * k, 9).iter().map(|&v| f32_to_bf16(v)).collect();
        let w = Matrix::new(WeightData::Bf16(&wb), n, k).unwrap();
        let x = values(m * k, 10);
        let mut scratch = vec![0u16; scratch_len(m, k)];
        let mut all = vec![0.0; m * n];
        matmul(Par::Seq, isa, &w, &x, m, None, &mut all, &mut scratch).unwrap();
        let mut pool = crate::pool::ThreadPool::new(2).unwrap();
        let mut two = vec![0.0; m * n];
        matmul(
            Par::Pool(&mut pool),
            isa,
            &w,
            &x,
            m,
            None,
            &mut two,
            &mut scratch,
        )
        .unwrap();
        assert_eq!(all, two, "two threads changed bits");
        for i in 0..m {
            let mut one = vec![0.0; n];
            let xi = &x[i * k..(i + 1) * k];
            matmul(Par::Seq, isa, &w, xi, 1, None, &mut one, &mut scratch).unwrap();
            assert_eq!(one, all[i * n..(i + 1) * n], "row {i} alone differs");
        }
    }

    /// Wrong inputs are errors, not panics: other weight types, short buffers, an ISA
    /// without the extension.
    #[test]
    fn bad_inputs_are_errors() {
        let isa = Isa::detect();
        let wf = vec![0.5f32; 64];
        let f = Matrix::f32(&wf, 2, 32).unwrap();
        let wb = vec![0x3f00u16; 64];
        let b = Matrix::new(WeightData::Bf16(&wb), 2, 32).unwrap();
        let x = vec![1.0f32; 64];
        let mut y = vec![0.0f32; 4];
        let mut s = vec![0u16; 64];
        assert!(matmul(Par::Seq, isa, &f, &x, 2, None, &mut y, &mut s).is_err());
        assert!(matmul(Par::Seq, isa, &b, &x, 2, None, &mut y, &mut s[..63]).is_err());
        assert!(matmul(Par::Seq, isa, &b, &x[..63], 2, None, &mut y, &mut s).is_err());
        assert!(matmul(Par::Seq, Isa::SCALAR, &b, &x, 2, None, &mut y, &mut s).is_err());
        assert!(scalar_matmul(&f, &x, 2, None, &mut y).is_err());
    }
}
