//! The Rust M²Tok on a converted tiny model: deterministic encode/decode, batch = one by
//! one, bad inputs are errors (and the workspace stays usable), no allocation per call.

use m2tok_kernels::Isa;
use m2tok_runtime::RuntimeError;
use m2tok_runtime::m2tok::{ARMS, M2Tok};
use m2tok_weights::convert::{self, ConvertOptions, TypeChoice};
use m2tok_weights::{ModelFile, fixtures};

fn tiny_model(name: &str) -> (std::path::PathBuf, ModelFile) {
    let d = m2tok_tests::temp_dir(name);
    let src = d.join("m2tok.safetensors");
    fixtures::write_m2tok(&src, &fixtures::tiny_m2tok_config(), 17).unwrap();
    let mut o = ConvertOptions::new(src, d.join("m2tok.gguf"));
    o.types = TypeChoice::all(m2tok_kernels::DType::F32);
    convert::convert(&o).unwrap();
    let f = ModelFile::open(&o.out).unwrap();
    (d, f)
}

fn chunks(n: usize) -> Vec<f32> {
    (0..n * 8 * 14)
        .map(|i| ((i * 2654435761usize) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}

#[test]
fn batch_and_single_calls_agree_and_are_deterministic() {
    let (_d, f) = tiny_model("tok-batch");
    let m = M2Tok::load(&f, Isa::detect()).unwrap();
    assert_eq!(m.tokens_per_arm(), 16);
    let n = 6;
    let x = chunks(n);
    let per = ARMS * m.tokens_per_arm();
    let mut ws = m.batch_workspace(ARMS * n).unwrap();
    let mut ids = vec![0u32; n * per];
    m.encode_chunks(&mut ws, &x, &mut ids).unwrap();
    let mut one = m.workspace().unwrap();
    for i in 0..n {
        let mut ids1 = vec![0u32; per];
        m.encode_chunk(&mut one, &x[i * 112..(i + 1) * 112], &mut ids1)
            .unwrap();
        assert_eq!(ids1, ids[i * per..(i + 1) * per], "chunk {i}");
    }
    // Ids carry the head offset: position p belongs to head p % 8.
    for (p, &id) in ids.iter().enumerate() {
        assert_eq!(id as usize / 16, p % 8);
    }
    let mut dec = vec![0.0; n * 112];
    m.decode_chunks(&mut ws, &ids, &mut dec).unwrap();
    let mut dec1 = vec![0.0; 112];
    m.decode_chunk(&mut one, &ids[..per], &mut dec1).unwrap();
    for (a, b) in dec1.iter().zip(&dec[..112]) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()));
    }
    let mut again = vec![0u32; n * per];
    m.encode_chunks(&mut ws, &x, &mut again).unwrap();
    assert_eq!(again, ids);
}

#[test]
fn bad_inputs_are_errors_and_the_workspace_stays_usable() {
    let (_d, f) = tiny_model("tok-bad");
    let m = M2Tok::load(&f, Isa::detect()).unwrap();
    let mut ws = m.workspace().unwrap();
    let x = chunks(1);
    let mut ids = vec![0u32; 32];
    assert!(matches!(
        m.encode_chunk(&mut ws, &x[..100], &mut ids),
        Err(RuntimeError::WrongSize { .. })
    ));
    let mut nan = x.clone();
    nan[17] = f32::NAN;
    assert!(matches!(
        m.encode_chunk(&mut ws, &nan, &mut ids),
        Err(RuntimeError::NonFinite { index: 17, .. })
    ));
    let mut inf = x.clone();
    inf[3] = f32::INFINITY;
    assert!(m.encode_chunk(&mut ws, &inf, &mut ids).is_err());
    // Two chunks do not fit a one-chunk workspace.
    let two = chunks(2);
    let mut ids2 = vec![0u32; 64];
    assert!(m.encode_chunks(&mut ws, &two, &mut ids2).is_err());
    m.encode_chunk(&mut ws, &x, &mut ids).unwrap();
    let mut out = vec![0.0; 112];
    let mut bad = ids.clone();
    bad[9] = 0; // position 9 is head 1: ids 16..32
    assert!(matches!(
        m.decode_chunk(&mut ws, &bad, &mut out),
        Err(RuntimeError::BadToken {
            index: 9,
            head: 1,
            ..
        })
    ));
    bad[9] = 10_000;
    assert!(m.decode_chunk(&mut ws, &bad, &mut out).is_err());
    assert!(m.decode_chunk(&mut ws, &ids[..31], &mut out).is_err());
    m.decode_chunk(&mut ws, &ids, &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn a_vla_file_carries_a_usable_tokenizer_too() {
    let d = m2tok_tests::temp_dir("tok-vla");
    let p = fixtures::write_tiny_vla(&d, 3).unwrap();
    let mut o = ConvertOptions::new(p.m2tok, d.join("vla.gguf"));
    o.lm = Some(p.lm);
    o.vision = Some(p.vision);
    o.projectors = Some(p.projectors);
    o.tokenizer = Some(p.tokenizer);
    convert::convert(&o).unwrap();
    let f = ModelFile::open(&o.out).unwrap();
    let m = M2Tok::load(&f, Isa::detect()).unwrap();
    let mut ws = m.workspace().unwrap();
    let mut ids = vec![0u32; 32];
    m.encode_chunk(&mut ws, &chunks(1), &mut ids).unwrap();
}
