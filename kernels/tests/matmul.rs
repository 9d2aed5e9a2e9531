//! Every matmul path (streaming and packed, all weight types, every ISA) against the
//! scalar twin, on random shapes with ragged tails.

#![allow(clippy::needless_range_loop)] // index loops mirror the formulas under test

mod common;

use common::{Rng, assert_close, make, simd_isas, view};
use m2tok_kernels::dtype::{QK, f32_to_bf16};
use m2tok_kernels::matmul::{self, Matrix, WeightData, amx, scalar};
use m2tok_kernels::{DType, Isa};
use proptest::prelude::*;

/// Per-output tolerance: relative to Σ|w||x| of that output, which bounds rounding error.
fn check_against_reference(
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    got: &[f32],
    want: &[f32],
    rel: f32,
) {
    let (n, k) = (w.rows(), w.cols());
    for i in 0..m {
        for j in 0..n {
            let mag: f32 = (0..k).map(|c| (w.get(j, c) * x[i * k + c]).abs()).sum();
            let (g, r) = (got[i * n + j], want[i * n + j]);
            assert!(
                (g - r).abs() <= rel * mag + 1e-6,
                "{:?} m={m} n={n} k={k} out ({i},{j}): got {g}, want {r}, scale {mag}",
                w.dtype()
            );
        }
    }
}

fn run_case(dtype: DType, m: usize, n: usize, k: usize, seed: u64, with_bias: bool) {
    let mut rng = Rng::new(seed);
    let wv = rng.values(n * k);
    let x = rng.values(m * k);
    let bias = rng.values(n);
    let owned = make(dtype, &wv, n, k);
    let w = view(&owned, dtype, n, k);
    let b = with_bias.then_some(bias.as_slice());
    let mut want = vec![0.0; m * n];
    scalar::matmul(&w, &x, m, b, &mut want);
    for isa in simd_isas() {
        let mut got = vec![f32::NAN; m * n];
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &w, &x, m, b, &mut got)
            .expect("shapes are valid");
        check_against_reference(&w, &x, m, &got, &want, 2e-6 * (k as f32).sqrt().max(1.0));
    }
}

fn dtype_strategy() -> impl Strategy<Value = DType> {
    prop_oneof![
        Just(DType::F32),
        Just(DType::BF16),
        Just(DType::F16),
        Just(DType::Q8_0),
        Just(DType::Q4_0)
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn matmul_matches_scalar(dtype in dtype_strategy(), m in 1usize..14, n in 1usize..70,
                             kb in 1usize..12, tail in 0usize..32, seed in any::<u64>(), bias in any::<bool>()) {
        // Quantized rows are whole blocks; float rows get ragged tails.
        let k = if dtype.is_quantized() { kb * QK } else { kb * 16 + tail };
        run_case(dtype, m, n, k, seed, bias);
    }
}

#[test]
fn decode_and_prefill_sized_products_match() {
    // Real shapes cut down in n to keep the scalar reference quick.
    for dtype in [DType::F32, DType::BF16, DType::Q8_0, DType::Q4_0] {
        run_case(dtype, 1, 24, 896, 1, true);
        run_case(dtype, 2, 8, 4864, 2, false);
        run_case(dtype, 37, 40, 896, 3, true); // packed path, several K panels
    }
}

/// The packed kernel's panels: whole (written by vector moves, transposed 8 × 8 where
/// the set has it) and ragged ones, a second depth chunk with a tail that is not a
/// multiple of 8 (the transpose takes the multiple, the scalar path the rest).
#[test]
fn packed_panels_with_depth_tails_match() {
    for dtype in [DType::F32, DType::BF16, DType::F16] {
        run_case(dtype, 13, 53, 256 + 37, 12, true);
        run_case(dtype, 7, 64, 512 + 8, 13, false);
    }
    for dtype in [DType::Q8_0, DType::Q4_0] {
        run_case(dtype, 13, 53, 256 + 96, 14, true);
    }
}

#[test]
fn one_by_one_and_long_rows() {
    run_case(DType::F32, 1, 1, 1, 9, true);
    run_case(DType::F32, 7, 1, 1, 10, false);
    run_case(DType::BF16, 5, 3, 300, 11, true);
}

#[test]
fn quantized_matrix_values_follow_ggml_layout() {
    let mut rng = Rng::new(5);
    let v = rng.values(64);
    let o = make(DType::Q4_0, &v, 1, 64);
    let w = view(&o, DType::Q4_0, 1, 64);
    // Q4_0 keeps values within half a step (d/2) of the original.
    for c in 0..64 {
        let blk = &o.q4[c / QK];
        let d = m2tok_kernels::dtype::f16_to_f32(blk.d).abs();
        assert!((w.get(0, c) - v[c]).abs() <= d * 0.5 + 1e-6, "col {c}");
    }
    let o = make(DType::Q8_0, &v, 1, 64);
    let w = view(&o, DType::Q8_0, 1, 64);
    for c in 0..64 {
        let d = m2tok_kernels::dtype::f16_to_f32(o.q8[c / QK].d);
        assert!((w.get(0, c) - v[c]).abs() <= d * 0.5 + 1e-4, "col {c}");
    }
}

#[test]
fn shape_errors_are_reported_not_panicked() {
    let w = vec![0.5f32; 12];
    let m = Matrix::f32(&w, 3, 4).unwrap();
    let mut y = vec![0.0; 3];
    assert!(
        matmul::matvec(
            m2tok_kernels::Par::Seq,
            Isa::detect(),
            &m,
            &[1.0; 3],
            None,
            &mut y
        )
        .is_err()
    );
    assert!(
        matmul::matvec(
            m2tok_kernels::Par::Seq,
            Isa::detect(),
            &m,
            &[1.0; 4],
            Some(&[0.0; 2]),
            &mut y
        )
        .is_err()
    );
    assert!(
        matmul::matmul(
            m2tok_kernels::Par::Seq,
            Isa::detect(),
            &m,
            &[1.0; 8],
            2,
            None,
            &mut y
        )
        .is_err()
    );
    assert!(Matrix::f32(&w, 4, 4).is_err());
    assert!(Matrix::new(WeightData::Q8_0(&[]), 1, 33).is_err());
    assert!(m.row_range(2, 2).is_err());
    let sub = m.row_range(1, 2).unwrap();
    assert_eq!(sub.rows(), 2);
}

#[test]
fn row_range_selects_the_same_outputs() {
    let mut rng = Rng::new(77);
    let wv = rng.values(40 * 64);
    let o = make(DType::Q8_0, &wv, 40, 64);
    let w = view(&o, DType::Q8_0, 40, 64);
    let x = rng.values(64);
    let mut full = vec![0.0; 40];
    let mut part = vec![0.0; 8];
    let isa = Isa::detect();
    matmul::matvec(m2tok_kernels::Par::Seq, isa, &w, &x, None, &mut full).unwrap();
    matmul::matvec(
        m2tok_kernels::Par::Seq,
        isa,
        &w.row_range(16, 8).unwrap(),
        &x,
        None,
        &mut part,
    )
    .unwrap();
    assert_close("row_range", &part, &full[16..24], 0.0, 0.0);
}

/// Elements whose bits differ between `a` and `b`.
fn bits_differ(a: &[f32], b: &[f32]) -> usize {
    a.iter()
        .zip(b)
        .filter(|(x, y)| x.to_bits() != y.to_bits())
        .count()
}

#[test]
fn amx_bf16_matches_rounded_reference() {
    if !m2tok_kernels::cpu::require("amx", amx::is_available()) {
        return;
    }
    for (m, n, k, dtype) in [
        (33, 45, 70, DType::F32),
        (64, 32, 896, DType::BF16),
        (5, 17, 64, DType::Q8_0),
        (40, 3, 96, DType::Q4_0),
        (97, 130, 1150, DType::BF16),
        (16, 64, 32, DType::F32),
        (64, 96, 64, DType::BF16),
    ] {
        let mut rng = Rng::new((m * n * k) as u64);
        let wv = rng.values(n * k);
        let x = rng.values(m * k);
        // Whole 32 × 32 blocks go straight to y, from the bias or from zero: one shape
        // without a bias covers the second start.
        let bias_values = rng.values(n);
        let bias: Option<&[f32]> = if (m, n) == (64, 96) {
            None
        } else {
            Some(&bias_values)
        };
        let owned = make(dtype, &wv, n, k);
        let w = view(&owned, dtype, n, k);
        // The reference: f64 product of the bf16-rounded operands.
        let xr: Vec<f32> = x
            .iter()
            .map(|&v| m2tok_kernels::dtype::bf16_to_f32(f32_to_bf16(v)))
            .collect();
        let wr: Vec<f32> = (0..n * k)
            .map(|i| m2tok_kernels::dtype::bf16_to_f32(f32_to_bf16(w.get(i / k, i % k))))
            .collect();
        let wm = Matrix::f32(&wr, n, k).unwrap();
        let mut want = vec![0.0; m * n];
        scalar::matmul(&wm, &xr, m, bias, &mut want);
        let mut scratch = vec![0u16; amx::scratch_len(m, k, 1)];
        let mut got = vec![f32::NAN; m * n];
        amx::matmul(
            m2tok_kernels::Par::Seq,
            Isa::detect(),
            amx::AmxWeights::Expand(&w),
            &x,
            m,
            bias,
            &mut got,
            &mut scratch,
        )
        .unwrap();
        check_against_reference(&wm, &xr, m, &got, &want, 1e-5);
        // Both threads: packing split by row blocks, panels split by columns; the
        // per-element sums are the same, so the result must be bit-equal.
        let mut pool = m2tok_kernels::pool::ThreadPool::new(2).unwrap();
        let mut scratch = vec![0u16; amx::scratch_len(m, k, 2)];
        let mut par = vec![f32::NAN; m * n];
        amx::matmul(
            m2tok_kernels::Par::Pool(&mut pool),
            Isa::detect(),
            amx::AmxWeights::Expand(&w),
            &x,
            m,
            bias,
            &mut par,
            &mut scratch,
        )
        .unwrap();
        let differ = bits_differ(&par, &got);
        assert_eq!(
            differ, 0,
            "{m}×{k}→{n} on 2 threads: {differ} elements differ"
        );
        // Weights packed once: the layout reads back every weight, and the products on
        // one and two threads equal the per-call packing bit for bit.
        let isa = Isa::detect();
        let packed = amx::PackedWeights::pack(m2tok_kernels::Par::Seq, isa, &w).unwrap();
        assert_eq!((packed.rows(), packed.cols()), (n, k));
        let mut row = vec![0u16; k];
        for j in 0..n {
            matmul::row_to_bf16(isa, &w, j, &mut row).unwrap();
            for (kk, &want) in row.iter().enumerate() {
                assert_eq!(
                    packed.get(j, kk),
                    Some(want),
                    "packed ({j}, {kk}) of {n}×{k}"
                );
            }
        }
        // Packing on two threads lays out the same tiles.
        let mut pool2 = m2tok_kernels::pool::ThreadPool::new(2).unwrap();
        let packed2 =
            amx::PackedWeights::pack(m2tok_kernels::Par::Pool(&mut pool2), isa, &w).unwrap();
        for j in 0..n {
            for kk in 0..k {
                assert_eq!(
                    packed2.get(j, kk),
                    packed.get(j, kk),
                    "pack_par ({j}, {kk})"
                );
            }
        }
        assert_eq!(packed.get(n, 0), None);
        assert_eq!(packed.get(0, k), None);
        let mut scratch = vec![0u16; amx::packed_scratch_len(m, k)];
        for threads in [1, 2] {
            let mut pool = m2tok_kernels::pool::ThreadPool::new(threads).unwrap();
            let mut out = vec![f32::NAN; m * n];
            amx::matmul(
                m2tok_kernels::Par::Pool(&mut pool),
                isa,
                amx::AmxWeights::Packed(&packed),
                &x,
                m,
                bias,
                &mut out,
                &mut scratch,
            )
            .unwrap();
            let differ = bits_differ(&out, &got);
            assert_eq!(
                differ, 0,
                "{m}×{k}→{n} packed, {threads} threads: {differ} differ"
            );
        }
        // Wrong shapes and short scratch are errors, not panics.
        let mut out = vec![0.0; m * n];
        assert!(
            amx::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                amx::AmxWeights::Packed(&packed),
                &x[..m * k - 1],
                m,
                bias,
                &mut out,
                &mut scratch
            )
            .is_err()
        );
        assert!(
            amx::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                amx::AmxWeights::Packed(&packed),
                &x,
                m,
                bias,
                &mut out[..m * n - 1],
                &mut scratch
            )
            .is_err()
        );
        assert!(
            amx::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                amx::AmxWeights::Packed(&packed),
                &x,
                m,
                bias,
                &mut out,
                &mut scratch[..1]
            )
            .is_err()
        );
        assert!(
            amx::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                amx::AmxWeights::Packed(&packed),
                &x,
                0,
                bias,
                &mut out,
                &mut scratch
            )
            .is_err()
        );
    }
}
