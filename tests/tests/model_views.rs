//! A converted model file feeds the kernels directly: tensors are zero-copy views into the
//! mapping, and products over them match both the scalar twin and the source checkpoint.

use m2tok_kernels::{DType, Isa, matmul};
use m2tok_weights::convert::{self, ConvertOptions, TypeChoice};
use m2tok_weights::{ModelFile, fixtures};

fn source_f32(path: &std::path::Path, name: &str) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn converted_weights_are_views_that_kernels_consume() {
    let d = m2tok_tests::temp_dir("views");
    let p = fixtures::write_tiny_vla(&d, 21).unwrap();
    for dtype in [DType::F32, DType::BF16, DType::Q8_0, DType::Q4_0] {
        let mut o = ConvertOptions::new(p.m2tok.clone(), d.join(format!("{}.gguf", dtype.name())));
        o.lm = Some(p.lm.clone());
        o.vision = Some(p.vision.clone());
        o.projectors = Some(p.projectors.clone());
        o.tokenizer = Some(p.tokenizer.clone());
        o.types = TypeChoice::all(dtype);
        convert::convert(&o).unwrap();
        let f = ModelFile::open(&o.out).unwrap();
        let name = "model.layers.1.mlp.gate_proj.weight";
        let t = f.tensor(name).unwrap();
        assert_eq!(t.dtype(), dtype);
        let w = t.matrix().unwrap();
        assert_eq!((w.rows(), w.cols()), (96, 64));
        let x: Vec<f32> = (0..64)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 5.0)
            .collect();
        let mut want = vec![0.0; 96];
        matmul::scalar::matmul(&w, &x, 1, None, &mut want);
        for isa in Isa::all_supported() {
            let mut y = vec![0.0; 96];
            matmul::matvec(m2tok_kernels::Par::Seq, isa, &w, &x, None, &mut y).unwrap();
            for (a, b) in y.iter().zip(&want) {
                assert!(
                    (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                    "{dtype:?} {isa:?}: {a} vs {b}"
                );
            }
        }
        // Against the checkpoint's own f32 values: the storage type's rounding only, each
        // output within Σ_j (largest rounding of w_j) · |x_j|: bf16 rounds each weight by
        // ≤ 2^-8 of itself; Q8_0 by ≤ half a step, block max / 254, and Q4_0 by ≤ one
        // step, block max / 8 (the top code is clamped), each plus the f16 scale's own
        // rounding (≤ 2^-11 of the value).
        let src = source_f32(&p.lm.join("model.safetensors"), name);
        let wf = m2tok_kernels::Matrix::f32(&src, 96, 64).unwrap();
        let mut exact = vec![0.0; 96];
        matmul::scalar::matmul(&wf, &x, 1, None, &mut exact);
        for (i, (a, b)) in want.iter().zip(&exact).enumerate() {
            let row = &src[i * 64..(i + 1) * 64];
            let bound: f32 = row
                .iter()
                .enumerate()
                .map(|(j, w)| {
                    let block_max = row[j / 32 * 32..(j / 32 + 1) * 32]
                        .iter()
                        .fold(0.0f32, |m, v| m.max(v.abs()));
                    let e = match dtype {
                        DType::F32 => 0.0,
                        DType::BF16 => w.abs() * 2f32.powi(-8),
                        DType::Q8_0 => block_max / 254.0 + w.abs() * 2f32.powi(-11),
                        DType::Q4_0 => block_max / 8.0 + w.abs() * 2f32.powi(-11),
                        _ => unreachable!(),
                    };
                    e * x[j].abs()
                })
                .sum();
            // The f32 summation itself: 64 terms, a few ulps of the result.
            let bound = bound + 1e-6 * (1.0 + b.abs());
            assert!(
                (a - b).abs() <= bound,
                "{dtype:?}: output {i} off the source's by {} > derived bound {bound}",
                (a - b).abs()
            );
        }
        // A conv weight [out, in, k] is a matrix [out, in·k].
        let conv = f
            .tensor("encoder.model.1.0.weight")
            .unwrap()
            .matrix()
            .unwrap();
        assert_eq!((conv.rows(), conv.cols()), (32, 32 * 4));
    }
}
