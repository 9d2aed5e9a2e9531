//! The int8-activation products (Q8_0 / Q4_0 weights) of every kernel this CPU can run
//! (each family with and without its dot-product extension) against their scalar twin
//! on random shapes (odd and even block counts, ragged output counts, 1–4 rows, with
//! and without bias, 1 and 2 threads), the activation quantizer's rounding and layout,
//! the distance to the f32-activation product, and shape errors.

mod common;

use common::{Rng, make, view};
use m2tok_kernels::dtype::QK;
use m2tok_kernels::matmul::int8::{self, ActLayout, Int8Kernel, QuantizedActs, acts_len};
use m2tok_kernels::matmul::{self, Matrix};
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{Cap, DType, Isa, IsaKind};
use proptest::prelude::*;

/// The weight type of a case: Q4_0 (`q4`) or Q8_0.
fn dtype(q4: bool) -> DType {
    if q4 { DType::Q4_0 } else { DType::Q8_0 }
}

struct Acts {
    qs: Vec<i8>,
    corr: Vec<i32>,
    scale: Vec<f32>,
}

impl Acts {
    fn new(m: usize, k: usize) -> Acts {
        let (nq, nl) = acts_len(m, k);
        Acts {
            qs: vec![0; nq],
            corr: vec![0; nl],
            scale: vec![0.0; nl],
        }
    }
    fn view(&mut self) -> QuantizedActs<'_> {
        QuantizedActs {
            qs: &mut self.qs,
            corr: &mut self.corr,
            scale: &mut self.scale,
        }
    }
}

/// Every token this CPU supports, each also without the extension its int8 kernel uses,
/// so both kernels of a family run where the better one is present. Under
/// `M2TOK_EXPECT` the expected extension's kernel must be among them.
fn tokens() -> Vec<Isa> {
    let mut out: Vec<Isa> = Vec::new();
    for isa in Isa::all_supported() {
        for t in [
            isa,
            isa.without(Cap::I8mm),
            isa.without(Cap::Vnni512)
                .without(Cap::AvxVnni)
                .without(Cap::DotProd),
        ] {
            if !out.contains(&t) {
                out.push(t);
            }
        }
    }
    let kernels: Vec<Int8Kernel> = out.iter().map(|&t| Int8Kernel::for_isa(t)).collect();
    m2tok_kernels::cpu::require("vnni", kernels.contains(&Int8Kernel::Avx512Vnni));
    m2tok_kernels::cpu::require("avxvnni", kernels.contains(&Int8Kernel::AvxVnni));
    let gemm_kernels: Vec<Int8Kernel> = out.iter().map(|&t| int8::gemm_kernel(t)).collect();
    m2tok_kernels::cpu::require("i8mm", gemm_kernels.contains(&Int8Kernel::NeonI8mm));
    if m2tok_kernels::cpu::expected("avx512") {
        assert!(kernels.contains(&Int8Kernel::Avx512Bw));
    }
    if m2tok_kernels::cpu::expected("avx2") {
        assert!(kernels.contains(&Int8Kernel::Avx2));
    }
    if m2tok_kernels::cpu::expected("neon") {
        assert!(kernels.contains(&Int8Kernel::Neon));
    }
    out
}

/// Σ_k |w_jk| |x_rk| per output: the scale rounding differences are measured against.
fn bounds(w: &Matrix<'_>, x: &[f32], m: usize) -> Vec<f32> {
    let (n, k) = (w.rows(), w.cols());
    let mut out = vec![0.0; m * n];
    for r in 0..m {
        for j in 0..n {
            out[r * n + j] = (0..k).map(|i| (w.get(j, i) * x[r * k + i]).abs()).sum();
        }
    }
    out
}

fn run_case(q4: bool, m: usize, n: usize, kb: usize, bias: bool, seed: u64) {
    let k = kb * QK;
    let mut rng = Rng::new(seed);
    let wv = rng.values(n * k);
    let x = rng.values(m * k);
    let b = bias.then(|| rng.values(n));
    let ws = make(dtype(q4), &wv, n, k);
    let w = view(&ws, dtype(q4), n, k);
    let layout = ActLayout::for_weights(&w).unwrap();
    let mut twin = Acts::new(m, k);
    int8::scalar::quantize(layout, &x, m, k, &mut twin.view()).unwrap();
    for isa in tokens() {
        let mut acts = Acts::new(m, k);
        int8::quantize(isa, layout, &x, m, k, &mut acts.view()).unwrap();
        assert_eq!(
            (&acts.qs, &acts.corr, &acts.scale),
            (&twin.qs, &twin.corr, &twin.scale),
            "the {} quantizer equals its twin",
            Int8Kernel::for_isa(isa).name()
        );
    }
    let mut acts = twin;
    let a = acts.view();
    let mut want = vec![0.0; m * n];
    int8::scalar::matmul(&w, &a, m, b.as_deref(), &mut want).unwrap();
    let bound = bounds(&w, &x, m);
    let check = |what: &str, got: &[f32]| {
        for i in 0..m * n {
            let tol = 1e-5 * bound[i] + 1e-5;
            assert!(
                (got[i] - want[i]).abs() <= tol,
                "{what} (q4 {q4}, m {m}, n {n}, k {k}): output {i}: {} vs {}",
                got[i],
                want[i]
            );
        }
    };
    for isa in tokens() {
        let mut got = vec![f32::NAN; m * n];
        int8::matmul(
            m2tok_kernels::Par::Seq,
            isa,
            &w,
            &a,
            m,
            b.as_deref(),
            &mut got,
        )
        .unwrap();
        check(Int8Kernel::for_isa(isa).name(), &got);
        let mut pool = ThreadPool::new(2).unwrap();
        let mut got2 = vec![f32::NAN; m * n];
        int8::matmul(
            m2tok_kernels::Par::Pool(&mut pool),
            isa,
            &w,
            &a,
            m,
            b.as_deref(),
            &mut got2,
        )
        .unwrap();
        assert_eq!(got, got2, "two threads give the one-thread result");
    }
    // Against the f32-activation product: within the activations' rounding, which moves
    // each value by at most half its block's step.
    let mut f = vec![0.0; m * n];
    matmul::matmul(
        m2tok_kernels::Par::Seq,
        Isa::SCALAR,
        &w,
        &x,
        m,
        b.as_deref(),
        &mut f,
    )
    .unwrap();
    for i in 0..m * n {
        let (r, j) = (i / n, i % n);
        let worst: f32 = (0..k)
            .map(|c| {
                let blk = &x[r * k + c / QK * QK..r * k + (c / QK + 1) * QK];
                let step = blk.iter().fold(0.0f32, |a, v| a.max(v.abs())) / 127.0;
                w.get(j, c).abs() * step * 0.5
            })
            .sum();
        assert!(
            (f[i] - want[i]).abs() <= worst * 1.001 + 1e-5 * bound[i] + 1e-5,
            "int8 vs f32 activations (q4 {q4}, m {m}, n {n}, k {k}): output {i}: {} vs {}, bound {}",
            want[i],
            f[i],
            bound[i]
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn int8_products_match_the_scalar_twin(q4 in any::<bool>(), m in 1usize..=4, n in 1usize..40,
                                          kb in 1usize..12, bias in any::<bool>(), seed in any::<u64>()) {
        run_case(q4, m, n, kb, bias, seed);
    }
}

#[test]
fn decode_sized_products_match() {
    for (q4, m, n, k) in [
        (false, 1, 131, 896),
        (true, 2, 67, 896),
        (false, 1, 29, 4864),
        (true, 1, 45, 4864),
    ] {
        run_case(q4, m, n, k / QK, true, 7);
    }
}

#[test]
fn quantizer_rounds_per_block_and_lays_out_pairs() {
    let mut rng = Rng::new(3);
    let k = 96; // three blocks: one pair and a padded one
    let x = rng.values(k);
    for layout in [ActLayout::Q8_0, ActLayout::Q4_0] {
        let mut acts = Acts::new(1, k);
        int8::quantize(Isa::detect(), layout, &x, 1, k, &mut acts.view()).unwrap();
        // Every value is recoverable to half a step, from the position the layout names.
        for (b, blk) in x.chunks_exact(QK).enumerate() {
            let amax = blk.iter().fold(0.0f32, |a, v| a.max(v.abs()));
            let d = amax / 127.0;
            for (v, &xv) in blk.iter().enumerate() {
                let (p, half) = (b / 2, b % 2);
                let i = half * QK + v;
                let pos = p * 64
                    + match layout {
                        ActLayout::Q8_0 => i,
                        ActLayout::Q4_0 => (v / 16) * QK + half * 16 + v % 16,
                    };
                let q = acts.qs[pos] as f32;
                assert!(
                    (xv - d * q).abs() <= d * 0.5 + 1e-6,
                    "{layout:?} block {b} value {v}"
                );
                assert_eq!(acts.scale[pos / 4], d);
            }
        }
        let off = if layout == ActLayout::Q8_0 { 128 } else { 8 };
        for (l, c) in acts.corr.iter().enumerate() {
            let s: i32 = acts.qs[4 * l..4 * l + 4].iter().map(|&q| q as i32).sum();
            assert_eq!(*c, -off * s);
        }
        // The padding block (block 1 of pair 1) is zero.
        for v in 0..QK {
            let pos = 64
                + match layout {
                    ActLayout::Q8_0 => QK + v,
                    ActLayout::Q4_0 => (v / 16) * QK + 16 + v % 16,
                };
            assert_eq!(acts.qs[pos], 0);
        }
    }
    // A zero block quantizes to zeros with scale 0, not NaN.
    let mut acts = Acts::new(1, 32);
    int8::quantize(
        Isa::detect(),
        ActLayout::Q8_0,
        &[0.0; 32],
        1,
        32,
        &mut acts.view(),
    )
    .unwrap();
    assert!(acts.qs.iter().all(|&q| q == 0) && acts.scale.iter().all(|&s| s == 0.0));
}

#[test]
fn shape_errors_are_reported_not_panicked() {
    let f = [0.0f32; 64];
    let wf = Matrix::f32(&f, 1, 64).unwrap();
    let mut acts = Acts::new(1, 64);
    let mut y = [0.0; 1];
    assert!(
        int8::matmul(
            m2tok_kernels::Par::Seq,
            Isa::SCALAR,
            &wf,
            &acts.view(),
            1,
            None,
            &mut y
        )
        .is_err()
    );
    let ws = make(DType::Q8_0, &f, 1, 64);
    let w = view(&ws, DType::Q8_0, 1, 64);
    assert!(
        int8::matmul(
            m2tok_kernels::Par::Seq,
            Isa::SCALAR,
            &w,
            &acts.view(),
            2,
            None,
            &mut y
        )
        .is_err()
    );
    assert!(
        int8::matmul(
            m2tok_kernels::Par::Seq,
            Isa::SCALAR,
            &w,
            &acts.view(),
            1,
            None,
            &mut [0.0; 2]
        )
        .is_err()
    );
    assert!(int8::quantize(Isa::detect(), ActLayout::Q8_0, &f, 1, 48, &mut acts.view()).is_err());
    assert!(int8::quantize(Isa::detect(), ActLayout::Q8_0, &f, 5, 64, &mut acts.view()).is_err());
}

/// Extreme bytes where `vpmaddubsw` would saturate if the operands were arranged
/// naively: Q8_0 weights of −128 and 127 against activations of ±127, and Q4_0 nibbles of
/// 0 and 15. Every kernel must give the twin's result exactly (the sums are integers).
#[test]
fn extreme_bytes_do_not_saturate() {
    use m2tok_kernels::dtype::{BlockQ4_0, BlockQ8_0, f32_to_f16};
    let (n, k) = (3, 96);
    let one = f32_to_f16(1.0);
    let q8: Vec<BlockQ8_0> = (0..n * k / QK)
        .map(|b| BlockQ8_0 {
            d: one,
            qs: std::array::from_fn(|i| if (i + b) % 3 == 0 { 127 } else { -128 }),
        })
        .collect();
    let q4: Vec<BlockQ4_0> = (0..n * k / QK)
        .map(|b| BlockQ4_0 {
            d: one,
            qs: std::array::from_fn(|i| if (i + b) % 2 == 0 { 0xF0 } else { 0x0F }),
        })
        .collect();
    // Activations at the ends of their range, signs mixed so that pairs add up.
    let x: Vec<f32> = (0..k)
        .map(|i| if i % 5 == 0 { 1.0 } else { -1.0 })
        .collect();
    for w in [
        Matrix::new(m2tok_kernels::WeightData::Q8_0(&q8), n, k).unwrap(),
        Matrix::new(m2tok_kernels::WeightData::Q4_0(&q4), n, k).unwrap(),
    ] {
        let layout = ActLayout::for_weights(&w).unwrap();
        let mut acts = Acts::new(1, k);
        int8::scalar::quantize(layout, &x, 1, k, &mut acts.view()).unwrap();
        let mut want = vec![0.0; n];
        int8::scalar::matmul(&w, &acts.view(), 1, None, &mut want).unwrap();
        for isa in tokens() {
            let mut got = vec![f32::NAN; n];
            int8::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                &w,
                &acts.view(),
                1,
                None,
                &mut got,
            )
            .unwrap();
            assert_eq!(
                got,
                want,
                "{layout:?} on {}",
                Int8Kernel::for_isa(isa).name()
            );
        }
    }
}

/// No default leaves int8 products on the scalar twin where a vector kernel exists: every
/// vector family this CPU supports has one, and the detected token's is the best its
/// capabilities allow.
#[test]
fn every_vector_family_has_a_vector_int8_kernel() {
    for isa in Isa::all_supported() {
        let kernel = Int8Kernel::for_isa(isa);
        let want = match isa.kind() {
            IsaKind::Scalar => Int8Kernel::Scalar,
            IsaKind::Avx512 if isa.has(Cap::Vnni512) => Int8Kernel::Avx512Vnni,
            IsaKind::Avx512 => Int8Kernel::Avx512Bw,
            IsaKind::Avx2 if isa.has(Cap::AvxVnni) => Int8Kernel::AvxVnni,
            IsaKind::Avx2 => Int8Kernel::Avx2,
            IsaKind::Neon if isa.has(Cap::DotProd) => Int8Kernel::NeonDot,
            IsaKind::Neon => Int8Kernel::Neon,
        };
        assert_eq!(kernel, want, "{}", isa.name());
        assert_eq!(int8::has_vector_kernel(isa), isa.kind() != IsaKind::Scalar);
    }
}

/// The many-row product of every kernel against its twin: shapes ragged against the
/// panels (32 or 8 columns), the row tiles (4) and the depth chunks (8 blocks for 32-column
/// panels, 32 for 8-column ones).
fn run_gemm_case(q4: bool, m: usize, n: usize, kb: usize, bias: bool, seed: u64) {
    let k = kb * QK;
    let mut rng = Rng::new(seed);
    let wv = rng.values(n * k);
    let x = rng.values(m * k);
    let b = bias.then(|| rng.values(n));
    let ws = make(dtype(q4), &wv, n, k);
    let w = view(&ws, dtype(q4), n, k);
    let (nq, nd) = int8::gemm_acts_len(m, k);
    let (mut qs, mut d) = (vec![0i8; nq], vec![0f32; nd]);
    int8::quantize_blocks(Isa::SCALAR, &x, m, k, &mut qs, &mut d).unwrap();
    for isa in tokens() {
        let (mut q2, mut d2) = (vec![0i8; nq], vec![0f32; nd]);
        int8::quantize_blocks(isa, &x, m, k, &mut q2, &mut d2).unwrap();
        assert_eq!((&q2, &d2), (&qs, &d), "{}: block quantizer", isa.name());
    }
    // The decode quantizer's values and scales, in its Q8_0 (natural-order) layout.
    for r in 0..m.min(int8::MAX_ROWS) {
        let mut acts = Acts::new(1, k);
        int8::scalar::quantize(
            ActLayout::Q8_0,
            &x[r * k..(r + 1) * k],
            1,
            k,
            &mut acts.view(),
        )
        .unwrap();
        assert_eq!(&acts.qs[..k], &qs[r * k..(r + 1) * k], "row {r}: values");
        for blk in 0..kb {
            assert_eq!(
                acts.scale[8 * blk],
                d[r * kb + blk],
                "row {r} block {blk}: scale"
            );
        }
    }
    let mut want = vec![0.0; m * n];
    int8::scalar_gemm(&w, &qs, &d, m, b.as_deref(), &mut want).unwrap();
    let bound = bounds(&w, &x, m);
    for isa in tokens() {
        let name = int8::gemm_kernel(isa).name();
        let mut got = vec![f32::NAN; m * n];
        int8::gemm(
            m2tok_kernels::Par::Seq,
            isa,
            &w,
            &qs,
            &d,
            m,
            b.as_deref(),
            &mut got,
        )
        .unwrap();
        for i in 0..m * n {
            assert!(
                (got[i] - want[i]).abs() <= 1e-5 * bound[i] + 1e-5,
                "{name} (q4 {q4}, m {m}, n {n}, k {k}): output {i}: {} vs {}",
                got[i],
                want[i]
            );
        }
        let mut pool = ThreadPool::new(3).unwrap();
        let mut got3 = vec![f32::NAN; m * n];
        int8::gemm(
            m2tok_kernels::Par::Pool(&mut pool),
            isa,
            &w,
            &qs,
            &d,
            m,
            b.as_deref(),
            &mut got3,
        )
        .unwrap();
        assert_eq!(
            got, got3,
            "{name}: three threads give the one-thread result"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]
    #[test]
    fn int8_many_row_products_match_the_twin(q4 in any::<bool>(), m in 1usize..14, n in 1usize..75,
                                             kb in 1usize..40, bias in any::<bool>(), seed in any::<u64>()) {
        run_gemm_case(q4, m, n, kb, bias, seed);
    }
}

/// The block sums the many-row quantizer writes after the scales (the unsigned-weight
/// tiles subtract `c · Σ x` with them) are the sums of the quantized values, on every
/// instruction set, and the scales are those of the decode quantizer's blocks.
#[test]
fn block_quantizer_writes_each_blocks_sum() {
    let mut rng = Rng::new(17);
    let (m, k) = (7, 5 * QK);
    let x = rng.values(m * k);
    let (nq, nd) = int8::gemm_acts_len(m, k);
    assert_eq!(nd, 2 * m * (k / QK), "scales then sums");
    for isa in tokens().into_iter().chain([Isa::SCALAR]) {
        let (mut qs, mut d) = (vec![0i8; nq], vec![f32::NAN; nd]);
        int8::quantize_blocks(isa, &x, m, k, &mut qs, &mut d).unwrap();
        let (scales, sums) = d.split_at(nd / 2);
        for (b, (q, &s)) in qs.chunks_exact(QK).zip(sums).enumerate() {
            let want: i32 = q.iter().map(|&v| v as i32).sum();
            assert_eq!(s, want as f32, "{}: block {b}", isa.name());
            assert!(scales[b] > 0.0, "{}: block {b} scale", isa.name());
        }
    }
}

#[test]
fn prefill_sized_int8_products_match() {
    for (q4, m, n, k) in [(false, 37, 131, 1152), (true, 33, 70, 1152)] {
        run_gemm_case(q4, m, n, k / QK, true, 11);
    }
}

/// Every many-row kernel's product of `w` with `x` (`m` rows) equals the twin's exactly.
fn many_row_products_equal_the_twin(w: &Matrix<'_>, x: &[f32], m: usize, what: &str) {
    let (n, k) = (w.rows(), w.cols());
    let (nq, nd) = int8::gemm_acts_len(m, k);
    let (mut qs, mut d) = (vec![0i8; nq], vec![0f32; nd]);
    int8::quantize_blocks(Isa::SCALAR, x, m, k, &mut qs, &mut d).unwrap();
    let mut want = vec![0.0; m * n];
    int8::scalar_gemm(w, &qs, &d, m, None, &mut want).unwrap();
    for isa in tokens() {
        let mut got = vec![f32::NAN; m * n];
        int8::gemm(m2tok_kernels::Par::Seq, isa, w, &qs, &d, m, None, &mut got).unwrap();
        assert_eq!(got, want, "{} on {what}", int8::gemm_kernel(isa).name());
    }
}

/// The many-row kernels on the bytes that would saturate a naive `vpmaddubsw` (as
/// [`extreme_bytes_do_not_saturate`] for decode): exact integers on every kernel.
#[test]
fn many_row_products_do_not_saturate() {
    use m2tok_kernels::dtype::{BlockQ4_0, BlockQ8_0, f32_to_f16};
    let (m, n, k) = (5, 40, 96);
    let q8: Vec<BlockQ8_0> = (0..n * k / QK)
        .map(|b| BlockQ8_0 {
            d: f32_to_f16(1.0),
            qs: std::array::from_fn(|i| if (i + b) % 3 == 0 { 127 } else { -128 }),
        })
        .collect();
    let w = Matrix::new(m2tok_kernels::WeightData::Q8_0(&q8), n, k).unwrap();
    let x: Vec<f32> = (0..m * k)
        .map(|i| if i % 5 == 0 { 1.0 } else { -1.0 })
        .collect();
    many_row_products_equal_the_twin(&w, &x, m, "Q8_0");
    // Q4_0 at its extremes (nibbles 0 and 15: −8 and 7) against activations at ±127: the
    // Q4_0 tiles add a whole block's pair sums in 16 bits (at most 32 640).
    let q4: Vec<BlockQ4_0> = (0..n * k / QK)
        .map(|b| BlockQ4_0 {
            d: f32_to_f16(1.0),
            qs: std::array::from_fn(|i| {
                if b % 4 == 0 && i % 7 == 3 {
                    0xF0
                } else if b % 2 == 0 {
                    0x00
                } else {
                    0xFF
                }
            }),
        })
        .collect();
    let w4 = Matrix::new(m2tok_kernels::WeightData::Q4_0(&q4), n, k).unwrap();
    let x4: Vec<f32> = (0..m * k)
        .map(|i| {
            if (i / k) % 2 == 0 || i % 11 == 0 {
                -1.0
            } else {
                1.0
            }
        })
        .collect();
    many_row_products_equal_the_twin(&w4, &x4, m, "Q4_0");
}
