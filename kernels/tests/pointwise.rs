//! Element-wise kernels, conversions, norms, softmax and RoPE against their scalar twins.

#![allow(clippy::needless_range_loop)] // index loops mirror the formulas under test

mod common;

use common::{Rng, assert_close, simd_isas};
use m2tok_kernels::dtype::{bf16_to_f32, f16_to_f32, f32_to_bf16, f32_to_f16};
use m2tok_kernels::{activation, elementwise, norm, rope, softmax};
use proptest::prelude::*;

type Act = fn(m2tok_kernels::Isa, &mut [f32]);
type Twin = fn(&mut [f32]);
type ActCase = (&'static str, Act, Twin, f32);

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn activations_match(n in 1usize..300, seed in any::<u64>()) {
        let x = Rng::new(seed).values(n);
        let cases: [ActCase; 4] = [
            ("relu", activation::relu, activation::scalar::relu, 0.0),
            ("silu", activation::silu, activation::scalar::silu, 2e-6),
            ("gelu_tanh", activation::gelu_tanh, activation::scalar::gelu_tanh, 2e-6),
            ("gelu_erf", activation::gelu_erf, activation::scalar::gelu_erf, 2e-6),
        ];
        for (name, fast, twin, tol) in cases {
            let mut want = x.clone();
            twin(&mut want);
            for isa in simd_isas() {
                let mut got = x.clone();
                fast(isa, &mut got);
                assert_close(name, &got, &want, tol, tol);
            }
        }
        let up = Rng::new(seed ^ 1).values(n);
        let mut want = vec![0.0; n];
        activation::scalar::swiglu(&x, &up, &mut want);
        for isa in simd_isas() {
            let mut got = vec![0.0; n];
            activation::swiglu(isa, &x, &up, &mut got).unwrap();
            assert_close("swiglu", &got, &want, 4e-6, 4e-6);
            let mut inplace = x.clone();
            activation::swiglu_inplace(isa, &mut inplace, &up).unwrap();
            assert_close("swiglu_inplace", &inplace, &want, 4e-6, 4e-6);
        }
        let mut twin = x.clone();
        activation::scalar::swiglu_inplace(&mut twin, &up);
        assert_eq!(twin, want, "the in-place twin equals the out-of-place one");
    }

    #[test]
    fn elementwise_and_conversions_match(n in 1usize..300, seed in any::<u64>()) {
        let mut rng = Rng::new(seed);
        let a = rng.values(n);
        let b = rng.values(n);
        let mut want = a.clone();
        elementwise::scalar::add_inplace(&mut want, &b);
        let mut want_mul = a.clone();
        elementwise::scalar::mul_inplace(&mut want_mul, &b);
        for isa in simd_isas() {
            let mut got = a.clone();
            elementwise::add_inplace(isa, &mut got, &b).unwrap();
            assert_close("add", &got, &want, 0.0, 0.0);
            let mut got = a.clone();
            elementwise::mul_inplace(isa, &mut got, &b).unwrap();
            assert_close("mul", &got, &want_mul, 0.0, 0.0);
            let mut bf = vec![0u16; n];
            elementwise::to_bf16(isa, &a, &mut bf).unwrap();
            let twin: Vec<u16> = a.iter().map(|&v| f32_to_bf16(v)).collect();
            prop_assert_eq!(&bf, &twin);
            let mut back = vec![0.0; n];
            elementwise::from_bf16(isa, &bf, &mut back).unwrap();
            let twin_back: Vec<f32> = bf.iter().map(|&h| bf16_to_f32(h)).collect();
            assert_close("from_bf16", &back, &twin_back, 0.0, 0.0);
            let mut h = vec![0u16; n];
            elementwise::to_f16(isa, &a, &mut h).unwrap();
            let twin_h: Vec<u16> = a.iter().map(|&v| f32_to_f16(v)).collect();
            prop_assert_eq!(&h, &twin_h);
            elementwise::from_f16(isa, &h, &mut back).unwrap();
            let twin_back: Vec<f32> = h.iter().map(|&v| f16_to_f32(v)).collect();
            assert_close("from_f16", &back, &twin_back, 0.0, 0.0);
        }
    }

    #[test]
    fn norms_match(rows in 1usize..5, dim in 1usize..200, seed in any::<u64>()) {
        let mut rng = Rng::new(seed);
        let x = rng.values(rows * dim);
        let w = rng.values(dim);
        let b = rng.values(dim);
        let mut want = vec![0.0; rows * dim];
        norm::scalar::rmsnorm(&x, &w, 1e-6, &mut want);
        let mut want_ln = vec![0.0; rows * dim];
        norm::scalar::layernorm(&x, &w, &b, 1e-6, &mut want_ln);
        for isa in simd_isas() {
            let mut got = vec![0.0; rows * dim];
            norm::rmsnorm(isa, &x, &w, 1e-6, &mut got).unwrap();
            assert_close("rmsnorm", &got, &want, 1e-5, 1e-5);
            norm::layernorm(isa, &x, &w, &b, 1e-6, &mut got).unwrap();
            assert_close("layernorm", &got, &want_ln, 1e-5, 2e-5);
        }
    }

    #[test]
    fn softmax_matches(n in 1usize..400, seed in any::<u64>(), shift in -50.0f32..50.0) {
        let x: Vec<f32> = Rng::new(seed).values(n).iter().map(|v| v * 3.0 + shift).collect();
        let mut want = x.clone();
        softmax::scalar::softmax(&mut want);
        prop_assert!((want.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        for isa in simd_isas() {
            let mut got = x.clone();
            softmax::softmax(isa, &mut got);
            assert_close("softmax", &got, &want, 1e-5, 1e-7);
        }
    }

    #[test]
    fn rope_matches(heads in 1usize..6, half in 1usize..80, pos in 0usize..400, seed in any::<u64>()) {
        let d = 2 * half;
        let mut cos = vec![0.0; (pos + 1) * half];
        let mut sin = vec![0.0; (pos + 1) * half];
        rope::rope_tables(1_000_000.0, d, &mut cos, &mut sin).unwrap();
        let (c, s) = (&cos[pos * half..], &sin[pos * half..]);
        let x = Rng::new(seed).values(heads * d);
        let mut want = x.clone();
        rope::scalar::rope(&mut want, d, c, s);
        for isa in simd_isas() {
            let mut got = x.clone();
            rope::rope(isa, &mut got, d, c, s).unwrap();
            assert_close("rope", &got, &want, 1e-6, 1e-6);
        }
    }
}

#[test]
fn conversions_agree_with_the_half_crate() {
    let mut rng = Rng::new(3);
    let mut vals = rng.values(4096);
    vals.extend([
        0.0,
        -0.0,
        1e-8,
        -6.1e-5,
        65504.0,
        65519.0,
        65520.0,
        1e30,
        f32::INFINITY,
        f32::NEG_INFINITY,
        5.9604645e-8,
        2.9802322e-8,
    ]);
    for v in vals {
        assert_eq!(
            f32_to_f16(v),
            half::f16::from_f32(v).to_bits(),
            "f16 of {v}"
        );
        assert_eq!(
            f32_to_bf16(v),
            half::bf16::from_f32(v).to_bits(),
            "bf16 of {v}"
        );
    }
    for h in 0..=u16::MAX {
        let a = f16_to_f32(h);
        let b = half::f16::from_bits(h).to_f32();
        assert!(
            a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
            "f16 bits {h:#x}"
        );
    }
    assert!(bf16_to_f32(f32_to_bf16(f32::NAN)).is_nan());
}

#[test]
fn rope_tables_follow_the_definition() {
    let (d, half) = (64, 32);
    let mut cos = vec![0.0; 10 * half];
    let mut sin = vec![0.0; 10 * half];
    rope::rope_tables(10_000.0, d, &mut cos, &mut sin).unwrap();
    for p in 0..10 {
        for i in 0..half {
            let ang = p as f64 / 10_000f64.powf(2.0 * i as f64 / d as f64);
            assert!((cos[p * half + i] as f64 - ang.cos()).abs() < 1e-5);
            assert!((sin[p * half + i] as f64 - ang.sin()).abs() < 1e-5);
        }
    }
    assert!(rope::rope_tables(1e4, 7, &mut cos, &mut sin).is_err());
}

#[test]
fn erf_twin_is_accurate() {
    // Reference values of erf.
    for (x, e) in [
        (0.0, 0.0),
        (0.5, 0.520_499_9),
        (1.0, 0.842_700_8),
        (2.0, 0.995_322_3),
        (-1.5, -0.966_105_1),
    ] {
        assert!((activation::scalar::erf(x) - e).abs() < 2e-7, "erf({x})");
    }
}
