//! `convert` on tiny checkpoints in the released layouts: tokenizer-only and full VLA,
//! every stored type, read back and compared with the source values.

use m2tok_kernels::DType;
use m2tok_weights::config::AnchorMode;
use m2tok_weights::convert::{self, ConvertOptions, TypeChoice};
use m2tok_weights::fixtures;
use m2tok_weights::{ModelConfig, ModelFile, ModelKind, WeightsError};
use std::path::PathBuf;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("m2tok-convert-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn vla_opts(d: &std::path::Path, out: &str) -> (ConvertOptions, fixtures::FixturePaths) {
    let p = fixtures::write_tiny_vla(d, 7).unwrap();
    let mut o = ConvertOptions::new(p.m2tok.clone(), d.join(out));
    o.lm = Some(p.lm.clone());
    o.vision = Some(p.vision.clone());
    o.projectors = Some(p.projectors.clone());
    o.tokenizer = Some(p.tokenizer.clone());
    (o, p)
}

#[test]
fn tokenizer_only_file_round_trips_exactly_in_f32() {
    let d = dir("tok");
    let src = d.join("m2tok.safetensors");
    let cfg = fixtures::tiny_m2tok_config();
    fixtures::write_m2tok(&src, &cfg, 3).unwrap();
    let mut o = ConvertOptions::new(src.clone(), d.join("tok.gguf"));
    o.types = TypeChoice::all(DType::F32);
    let report = convert::convert(&o).unwrap();
    assert!(report.skipped.is_empty());
    let read = convert::verify(&o.out).unwrap();
    assert_eq!(read.kind, ModelKind::ActionTokenizer);
    assert_eq!(read.m2tok, cfg);
    assert_eq!(read.m2tok.tokens_per_arm(), 16);
    // Values identical to the source.
    let bytes = std::fs::read(&src).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let f = ModelFile::open(&o.out).unwrap();
    for name in [
        "encoder.model.0.0.weight",
        "quant_proj.1.mlp_hidden.down_proj.weight",
        "quantizer.codebooks.7.codebook.weight",
    ] {
        let want: Vec<f32> = st
            .tensor(name)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(
            f.tensor(name).unwrap().as_f32().unwrap(),
            &want[..],
            "{name}"
        );
    }
}

#[test]
fn vla_file_carries_every_config_and_the_tokenizer() {
    let d = dir("vla");
    let (mut o, p) = vla_opts(&d, "vla.gguf");
    o.anchor = AnchorMode::None;
    let report = convert::convert(&o).unwrap();
    // The tower's last layer and post-layernorm are not needed for hidden_states[-2].
    assert!(
        report
            .skipped
            .iter()
            .any(|s| s.starts_with("vision_model.encoder.layers.2."))
    );
    assert!(report.skipped.iter().any(|s| s.contains("post_layernorm")));
    let cfg = convert::verify(&o.out).unwrap();
    assert_eq!(cfg.kind, ModelKind::Vla);
    let vla = cfg.vla.as_ref().unwrap();
    let base = m2tok_weights::fixtures::TINY_BASE_TOKENS as u32;
    assert_eq!(vla.tokens.bos, base, "<s> follows the base tokenizer");
    assert_eq!(vla.tokens.act_base, base + 15 + 512);
    assert_eq!(vla.anchor, AnchorMode::None);
    assert_eq!(cfg.vision.as_ref().unwrap().layers, 2);
    let f = ModelFile::open(&o.out).unwrap();
    let tok = f
        .get("tokenizer.huggingface.json")
        .unwrap()
        .as_str()
        .unwrap();
    assert_eq!(tok, std::fs::read_to_string(&p.tokenizer).unwrap());
    // Default types: LM Q8_0, vision BF16, norms and codebooks F32, convs fall back to F32.
    assert_eq!(
        f.tensor("model.layers.0.mlp.up_proj.weight")
            .unwrap()
            .dtype(),
        DType::Q8_0
    );
    assert_eq!(
        f.tensor("vision_model.encoder.layers.0.mlp.fc1.weight")
            .unwrap()
            .dtype(),
        DType::BF16
    );
    assert_eq!(
        f.tensor("model.layers.0.input_layernorm.weight")
            .unwrap()
            .dtype(),
        DType::F32
    );
    assert_eq!(
        f.tensor("quantizer.codebooks.0.codebook.weight")
            .unwrap()
            .dtype(),
        DType::F32
    );
    assert_eq!(ModelConfig::read(f.header()).unwrap(), cfg);
}

#[test]
fn quantized_types_stay_close_to_the_source() {
    let d = dir("quant");
    for dtype in [DType::Q8_0, DType::Q4_0, DType::BF16, DType::F16] {
        let (mut o, p) = vla_opts(&d, &format!("{}.gguf", dtype.name()));
        o.types = TypeChoice::all(dtype);
        convert::convert(&o).unwrap();
        let f = ModelFile::open(&o.out).unwrap();
        let bytes = std::fs::read(p.lm.join("model.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let name = "model.layers.1.mlp.down_proj.weight";
        let want: Vec<f32> = st
            .tensor(name)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let t = f.tensor(name).unwrap();
        assert_eq!(t.dtype(), dtype);
        let got = t.to_f32_vec().unwrap();
        // Each value within its type's rounding: bf16 2^-8 and f16 2^-11 of itself (f16
        // subnormals: 2^-25 absolute); Q8_0 half a step, block max / 254; Q4_0 one step,
        // block max / 8 (half a step, but code 16 is clamped to 15 on the side opposite the
        // block's extreme); each plus the f16 block scale's rounding (2^-11 of the value).
        for (i, (a, b)) in got.iter().zip(&want).enumerate() {
            let block_max = want[i / 32 * 32..(i / 32 + 1) * 32]
                .iter()
                .fold(0.0f32, |m, v| m.max(v.abs()));
            let bound = match dtype {
                DType::BF16 => b.abs() * 2f32.powi(-8),
                DType::F16 => b.abs() * 2f32.powi(-11) + 2f32.powi(-25),
                DType::Q8_0 => block_max / 254.0 + b.abs() * 2f32.powi(-11),
                DType::Q4_0 => block_max / 8.0 + b.abs() * 2f32.powi(-11),
                _ => unreachable!(),
            } * (1.0 + 1e-6);
            assert!(
                (a - b).abs() <= bound,
                "{dtype:?}: value {i}: {a} vs {b}, off by more than its rounding {bound}"
            );
        }
    }
}

#[test]
fn bad_inputs_are_errors_and_leave_no_output() {
    let d = dir("bad");
    let (o, p) = vla_opts(&d, "x.gguf");
    // VLA parts must come together.
    let mut partial = o.clone();
    partial.vision = None;
    assert!(matches!(
        convert::convert(&partial),
        Err(WeightsError::Usage(_))
    ));
    // A tokenizer-only checkpoint missing a tensor.
    let cfg = fixtures::tiny_m2tok_config();
    let mut small = cfg.clone();
    small.resnet_blocks = 2; // writes blocks 0..2, so block 2 is absent ...
    fixtures::write_m2tok(&d.join("short.safetensors"), &small, 1).unwrap();
    let o2 = ConvertOptions::new(d.join("short.safetensors"), d.join("short.gguf"));
    // ... which is inferred, so the file converts with 2 blocks.
    assert_eq!(
        convert::convert(&o2).unwrap().written.len(),
        m2tok_weights::convert::m2tok_manifest(&small).len()
    );
    // Not a safetensors file at all.
    std::fs::write(d.join("junk.safetensors"), b"definitely not").unwrap();
    let o3 = ConvertOptions::new(d.join("junk.safetensors"), d.join("junk.gguf"));
    assert!(matches!(
        convert::convert(&o3),
        Err(WeightsError::Input { .. })
    ));
    assert!(!d.join("junk.gguf").exists());
    // An LM config whose head count does not divide.
    std::fs::write(p.lm.join("config.json"), r#"{"hidden_size":64,"num_hidden_layers":2,"num_attention_heads":3,"num_key_value_heads":2,"intermediate_size":96}"#).unwrap();
    assert!(convert::convert(&o).is_err());
    assert!(!o.out.exists());
    // Unknown --type specs.
    let mut t = TypeChoice::default();
    assert!(t.set("lm=q2_k").is_err());
    assert!(t.set("brain=f32").is_err());
    assert!(t.set("lm").is_err());
    t.set("vision=q4_0").unwrap();
}
