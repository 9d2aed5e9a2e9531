//! Attention (causal with a cache offset, bidirectional, masked; grouped KV heads) and the
//! nearest-codebook search, conv1d and upsampling against their scalar twins.

#![allow(clippy::needless_range_loop)] // index loops mirror the formulas under test

mod common;

use common::{Rng, assert_close, simd_isas};
use m2tok_kernels::attention::{self, AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::codebook::{self, CodebookShape};
use m2tok_kernels::conv::{self, Conv1dShape};
use m2tok_kernels::{Isa, Matrix};
use proptest::prelude::*;

/// A code choice may differ from the twin's only between codes whose similarities tie
/// within rounding.
fn check_codes(
    shape: &CodebookShape,
    x: &[f32],
    books: &[f32],
    got: &[u32],
    want: &[u32],
) -> Result<(), TestCaseError> {
    let CodebookShape {
        heads, codes, dim, ..
    } = *shape;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if g != w {
            let (b, h) = (i / heads, i % heads);
            let sl = &x[(b * heads + h) * dim..][..dim];
            let n: f32 = sl.iter().map(|v| v * v).sum::<f32>().sqrt();
            let sim = |c: u32| -> f32 {
                books[(h * codes + c as usize) * dim..][..dim]
                    .iter()
                    .zip(sl)
                    .map(|(a, b)| a * b / n)
                    .sum()
            };
            prop_assert!(
                (sim(g) - sim(w)).abs() < 1e-5,
                "vector {b} head {h}: {g} vs {w}"
            );
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn attention_matches(n_q in 1usize..6, extra in 0usize..40, kv_heads in 1usize..4, group in 1usize..11,
                         head_dim in 1usize..80, mode in 0u8..4, seed in any::<u64>(), head_major in any::<bool>()) {
        let n_kv = n_q + extra;
        let heads = kv_heads * group;
        let shape = AttnShape { n_q, n_kv, heads, kv_heads, head_dim };
        let mut rng = Rng::new(seed);
        let q = rng.values(n_q * heads * head_dim);
        let cap = n_kv + 3; // a cache with unused room, as the runtime has
        let layout = if head_major {
            KvLayout { pos_stride: head_dim, head_stride: cap * head_dim }
        } else {
            KvLayout::packed(&shape)
        };
        let k = rng.values(cap * kv_heads * head_dim);
        let v = rng.values(cap * kv_heads * head_dim);
        let mask: Vec<bool> = (0..n_kv).map(|_| !rng.next_u64().is_multiple_of(4)).collect();
        let vis = match mode {
            0 => Visibility::All,
            1 => Visibility::Causal { offset: extra },
            2 => Visibility::Masked { mask: &mask, causal_offset: Some(extra) },
            _ => Visibility::Masked { mask: &mask, causal_offset: None },
        };
        let scale = 1.0 / (head_dim as f32).sqrt();
        let mut want = vec![0.0; q.len()];
        attention::scalar::attention(&shape, &AttnInputs { q: &q, k: &k, v: &v, kv: layout, vis, scale }, &mut want);
        let mut scratch = vec![0.0; attention::gemm_scratch_len(&shape)];
        // Outputs are averages of values: their rounding scales with the values' size. The
        // weights also inherit the scores' rounding: a score s = scale·q·k summed in another
        // order moves by ~2^-24·√d·scale·|q|max·|k|max (a random walk over d terms), which
        // scales its softmax weight by that relative amount, and the output by twice that
        // times |v|max. With these generators scores reach the thousands, so this term
        // dominates (a seed found an error of 1.1e-4 where the values-only bound was 4.5e-5).
        let vmax = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let qmax = q.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let kmax = k.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let score_err = 2f32.powi(-24) * (head_dim as f32).sqrt() * scale * qmax * kmax;
        let atol = 1e-5 + 2e-6 * vmax + 2.0 * vmax * score_err;
        for isa in simd_isas() {
            let mut got = vec![f32::NAN; q.len()];
            attention::attention(m2tok_kernels::Par::Seq, isa, &shape, &AttnInputs { q: &q, k: &k, v: &v, kv: layout, vis, scale }, &mut got).unwrap();
            assert_close("attention", &got, &want, 1e-4, atol);
            // KV heads split over two threads, query by query: the same sums, bit-equal.
            let mut par = vec![f32::NAN; q.len()];
            let mut pool = m2tok_kernels::pool::ThreadPool::new(2).unwrap();
            attention::attention(m2tok_kernels::Par::Pool(&mut pool), isa, &shape, &AttnInputs { q: &q, k: &k, v: &v, kv: layout, vis, scale }, &mut par).unwrap();
            prop_assert!(par.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "attention_par differs");
            let mut got = vec![f32::NAN; q.len()];
            attention::attention_gemm(isa, &shape, &AttnInputs { q: &q, k: &k, v: &v, kv: layout, vis, scale }, &mut got, &mut scratch).unwrap();
            assert_close("attention_gemm", &got, &want, 1e-4, atol);
        }
    }

    #[test]
    fn nearest_codes_match(batch in 1usize..6, heads in 1usize..9, codes in 1usize..64, dim in 1usize..70, seed in any::<u64>()) {
        let shape = CodebookShape { batch, heads, codes, dim };
        let mut rng = Rng::new(seed);
        let mut books = rng.values(heads * codes * dim);
        codebook::scalar::l2_normalize_rows(&mut books, dim);
        let x = rng.values(batch * heads * dim);
        let mut want = vec![0u32; batch * heads];
        codebook::scalar::nearest_codes(&shape, &x, &books, &mut want);
        for isa in simd_isas() {
            let mut got = vec![u32::MAX; batch * heads];
            codebook::nearest_codes(isa, &shape, &x, &books, &mut got).unwrap();
            check_codes(&shape, &x, &books, &got, &want)?;
            let mut got_gemm = vec![u32::MAX; batch * heads];
            let mut scratch = vec![0.0; codebook::gemm_scratch_len(&shape)];
            codebook::nearest_codes_gemm(isa, &shape, &x, &books, &mut got_gemm, &mut scratch).unwrap();
            check_codes(&shape, &x, &books, &got_gemm, &want)?;
            let mut normed = books.clone();
            codebook::l2_normalize_rows(isa, &mut normed, dim).unwrap();
            assert_close("l2_normalize", &normed, &books, 1e-5, 1e-6);
        }
    }

    #[test]
    fn conv1d_matches(c_in in 1usize..40, c_out in 1usize..40, kernel in 1usize..5, stride in 1usize..3,
                      padding in 0usize..3, dilation in 1usize..3, t_in in 1usize..12, seed in any::<u64>()) {
        let shape = Conv1dShape { c_in, c_out, kernel, stride, padding, dilation, t_in };
        let Some(t_out) = shape.t_out() else { return Ok(()); };
        let mut rng = Rng::new(seed);
        let w = rng.values(c_out * c_in * kernel);
        let b = rng.values(c_out);
        let x = rng.values(t_in * c_in);
        let wm = Matrix::f32(&w, c_out, c_in * kernel).unwrap();
        let mut want = vec![0.0; t_out * c_out];
        conv::scalar::conv1d(&shape, &x, &wm, Some(&b), &mut want);
        for isa in simd_isas() {
            let mut got = vec![f32::NAN; t_out * c_out];
            let mut scratch = vec![0.0; shape.scratch_len()];
            conv::conv1d(isa, &shape, &x, &wm, Some(&b), &mut got, &mut scratch).unwrap();
            assert_close("conv1d", &got, &want, 1e-5, 1e-4);
        }
    }
}

#[test]
fn conv1d_batch_equals_one_call_per_item() {
    let shape = Conv1dShape {
        c_in: 24,
        c_out: 40,
        kernel: 3,
        stride: 1,
        padding: 1,
        dilation: 1,
        t_in: 4,
    };
    let items = 5;
    let mut rng = Rng::new(91);
    let w = rng.values(40 * 24 * 3);
    let b = rng.values(40);
    let x = rng.values(items * 4 * 24);
    let wm = Matrix::f32(&w, 40, 72).unwrap();
    let mut want = vec![0.0; items * 4 * 40];
    for i in 0..items {
        conv::scalar::conv1d(
            &shape,
            &x[i * 96..(i + 1) * 96],
            &wm,
            Some(&b),
            &mut want[i * 160..(i + 1) * 160],
        );
    }
    for isa in Isa::all_supported() {
        let mut got = vec![f32::NAN; want.len()];
        let mut scratch = vec![0.0; items * shape.scratch_len()];
        conv::conv1d_batch(
            isa,
            &shape,
            items,
            &x,
            &wm,
            Some(&b),
            &mut got,
            &mut scratch,
        )
        .unwrap();
        assert_close("conv1d_batch", &got, &want, 1e-5, 1e-4);
    }
    let mut small = vec![0.0; 3];
    assert!(
        conv::conv1d_batch(
            Isa::detect(),
            &shape,
            items,
            &x,
            &wm,
            None,
            &mut small,
            &mut []
        )
        .is_err()
    );
}

#[test]
fn conv1d_m2tok_shapes_and_definition() {
    // k=4, s=2, p=1 halves time, as in the M²Tok down blocks.
    let shape = Conv1dShape {
        c_in: 3,
        c_out: 2,
        kernel: 4,
        stride: 2,
        padding: 1,
        dilation: 1,
        t_in: 8,
    };
    assert_eq!(shape.t_out(), Some(4));
    let x: Vec<f32> = (0..24).map(|i| i as f32).collect();
    let w: Vec<f32> = (0..24).map(|i| (i % 5) as f32 - 2.0).collect();
    let wm = Matrix::f32(&w, 2, 12).unwrap();
    let mut y = vec![0.0; 8];
    conv::scalar::conv1d(&shape, &x, &wm, None, &mut y);
    // Output t=0, channel 0 by hand: taps j=1..3 read input times 0..2 (j=0 is padding).
    let mut want = 0.0;
    for c in 0..3 {
        for j in 1..4 {
            want += w[c * 4 + j] * x[(j - 1) * 3 + c];
        }
    }
    assert_eq!(y[0], want);
    let mut up = vec![0.0; 16];
    conv::upsample_nearest(&y, 2, 2, &mut up).unwrap();
    assert_eq!(&up[..4], &[y[0], y[1], y[0], y[1]]);
    assert!(conv::upsample_nearest(&y, 3, 2, &mut up).is_err());
    let short = Conv1dShape {
        t_in: 1,
        padding: 0,
        ..shape
    };
    assert_eq!(short.t_out(), None);
    assert!(conv::conv1d(Isa::detect(), &short, &x[..3], &wm, None, &mut y, &mut []).is_err());
}

#[test]
fn attention_edge_cases() {
    let shape = AttnShape {
        n_q: 1,
        n_kv: 3,
        heads: 2,
        kv_heads: 1,
        head_dim: 4,
    };
    let q = [1.0f32; 8];
    let k = [0.5f32; 12];
    let v: Vec<f32> = (0..12).map(|i| i as f32).collect();
    let layout = KvLayout::packed(&shape);
    let mut out = [f32::NAN; 8];
    // All keys masked: zero output, not NaN.
    let none = [false; 3];
    let vis = Visibility::Masked {
        mask: &none,
        causal_offset: None,
    };
    attention::attention(
        m2tok_kernels::Par::Seq,
        Isa::detect(),
        &shape,
        &AttnInputs {
            q: &q,
            k: &k,
            v: &v,
            kv: layout,
            vis,
            scale: 0.5,
        },
        &mut out,
    )
    .unwrap();
    assert_eq!(out, [0.0; 8]);
    // Equal scores: the mean of the values.
    attention::attention(
        m2tok_kernels::Par::Seq,
        Isa::detect(),
        &shape,
        &AttnInputs {
            q: &q,
            k: &k,
            v: &v,
            kv: layout,
            vis: Visibility::All,
            scale: 0.5,
        },
        &mut out,
    )
    .unwrap();
    assert_close("mean", &out[..4], &[4.0, 5.0, 6.0, 7.0], 1e-6, 1e-6);
    let bad = AttnShape {
        heads: 3,
        kv_heads: 2,
        ..shape
    };
    assert!(
        attention::attention(
            m2tok_kernels::Par::Seq,
            Isa::detect(),
            &bad,
            &AttnInputs {
                q: &q,
                k: &k,
                v: &v,
                kv: layout,
                vis: Visibility::All,
                scale: 0.5
            },
            &mut out
        )
        .is_err()
    );
    assert!(
        attention::attention(
            m2tok_kernels::Par::Seq,
            Isa::detect(),
            &shape,
            &AttnInputs {
                q: &q,
                k: &k[..8],
                v: &v,
                kv: layout,
                vis: Visibility::All,
                scale: 0.5
            },
            &mut out
        )
        .is_err()
    );
}

#[test]
fn nearest_code_of_a_code_is_itself() {
    let (heads, codes, dim) = (8, 256, 256);
    let mut rng = Rng::new(42);
    let mut books = rng.values(heads * codes * dim);
    codebook::l2_normalize_rows(Isa::detect(), &mut books, dim).unwrap();
    // Each head's slice is (a scaled copy of) one of its codes.
    let picks: Vec<usize> = (0..heads).map(|h| (h * 37 + 5) % codes).collect();
    let mut x = vec![0.0; heads * dim];
    for (h, &c) in picks.iter().enumerate() {
        for d in 0..dim {
            x[h * dim + d] = 3.0 * books[(h * codes + c) * dim + d];
        }
    }
    let mut got = vec![0u32; heads];
    let shape = CodebookShape {
        batch: 1,
        heads,
        codes,
        dim,
    };
    for isa in Isa::all_supported() {
        codebook::nearest_codes(isa, &shape, &x, &books, &mut got).unwrap();
        assert_eq!(
            got.iter().map(|&g| g as usize).collect::<Vec<_>>(),
            picks,
            "{isa:?}"
        );
    }
}
