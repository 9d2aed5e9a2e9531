//! Load a VLA model file and run one policy step on a synthetic observation.
//!
//! `cargo run --release -p m2tok-examples --example one_step [MODEL.gguf]`: without a
//! path, the tiny random fixture VLA is converted into a temporary folder first.

use m2tok_runtime::vla::{Observation, Policy, PolicyOptions};
use m2tok_weights::ModelFile;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = match std::env::args().nth(1) {
        Some(p) => PathBuf::from(p),
        None => tiny_model()?,
    };
    // The weights stay in the mapped file; the policy borrows them.
    let file = ModelFile::open(&path)?;
    let opts = PolicyOptions {
        frame_width: 64,
        frame_height: 48,
        ..PolicyOptions::default()
    };
    let mut policy = Policy::load(&file, opts)?;

    // An observation: an RGB frame (height × width × 3 bytes), 14 joint positions
    // (radians) and the instruction's token ids.
    let frame: Vec<u8> = (0..64 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect();
    let qpos = [0.1f32; 14];
    let text = [1u32, 2, 3];
    let obs = Observation {
        frame: &frame,
        qpos: &qpos,
        text: &text,
    };

    // The chunk: `chunk_len` rows of 14 absolute joint targets.
    let mut chunk = vec![0.0f32; policy.chunk_len()];
    let report = policy.step(&obs, &mut chunk)?;
    let t = report.times;
    println!(
        "step {:.1} ms: vision {:.1}, prefill {:.1}, {} decode passes {:.1}, M²Tok {:.1}",
        t.total_us / 1e3,
        t.vision_us / 1e3,
        t.prefill_us / 1e3,
        t.decode_passes,
        t.decode_total_us / 1e3,
        t.m2tok_us / 1e3
    );
    for (i, row) in chunk.chunks_exact(14).take(3).enumerate() {
        println!("target {i}: {row:.3?}");
    }
    Ok(())
}

/// Converts the weights crate's tiny random VLA into a temporary model file.
fn tiny_model() -> Result<PathBuf, Box<dyn std::error::Error>> {
    use m2tok_weights::convert::{self, ConvertOptions, TypeChoice};
    let dir = std::env::temp_dir().join(format!("m2tok-one-step-{}", std::process::id()));
    let p = m2tok_weights::fixtures::write_tiny_vla(&dir.join("src"), 1)?;
    let out = dir.join("tiny.gguf");
    let mut o = ConvertOptions::new(p.m2tok, out.clone());
    o.lm = Some(p.lm);
    o.vision = Some(p.vision);
    o.projectors = Some(p.projectors);
    o.tokenizer = Some(p.tokenizer);
    o.types = TypeChoice::all(m2tok_kernels::DType::F32);
    convert::convert(&o)?;
    Ok(out)
}
