//! A converted tiny VLA (the weights crate's fixtures) and observations for policy tests.

use m2tok_kernels::DType;
use m2tok_weights::DecodeMode;
use m2tok_weights::convert::{self, ConvertOptions, TypeChoice};
use m2tok_weights::fixtures;
use std::path::{Path, PathBuf};

/// Frame size the policy tests use (not the tower's: the preprocess must resize).
pub const FRAME: (usize, usize) = (64, 48);

/// Converts the tiny fixture VLA into `dir/NAME.gguf` with `types` (`CLASS=TYPE` specs
/// on top of all-F32) and returns the file's path.
pub fn tiny_vla(dir: &Path, name: &str, types: &[&str]) -> PathBuf {
    tiny_vla_chunk(dir, name, types, 8)
}

/// [`tiny_vla`] with a tokenizer that reads and writes chunks of `chunk_len` action
/// steps (SPEC's 8, or a longer horizon; a multiple of 4, the tiny tokenizer's two
/// halvings), from the same weights.
pub fn tiny_vla_chunk(dir: &Path, name: &str, types: &[&str], chunk_len: usize) -> PathBuf {
    tiny_vla_with(dir, name, types, chunk_len, DecodeMode::Autoregressive)
}

/// [`tiny_vla_chunk`] with the answer decoded as `decode` says (the same weights: a
/// random model is no better at either).
pub fn tiny_vla_with(
    dir: &Path,
    name: &str,
    types: &[&str],
    chunk_len: usize,
    decode: DecodeMode,
) -> PathBuf {
    let src = dir.join("src");
    let p = fixtures::write_tiny_vla(&src, 5).expect("write the fixtures");
    let out = dir.join(format!("{name}.gguf"));
    let mut o = ConvertOptions::new(p.m2tok, out.clone());
    o.lm = Some(p.lm);
    o.vision = Some(p.vision);
    o.projectors = Some(p.projectors);
    o.tokenizer = Some(p.tokenizer);
    o.chunk_len = chunk_len;
    o.decode = decode;
    o.types = TypeChoice::all(DType::F32);
    for t in types {
        o.types.set(t).expect("a valid type spec");
    }
    convert::convert(&o).expect("convert the fixtures");
    out
}

/// A deterministic observation: frame bytes, 14 joint values and `text_len` text ids.
pub fn observation(seed: u64, text_len: usize) -> (Vec<u8>, Vec<f32>, Vec<u32>) {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let frame = (0..FRAME.0 * FRAME.1 * 3)
        .map(|_| (next() >> 56) as u8)
        .collect();
    let qpos = (0..14)
        .map(|_| ((next() >> 40) as f32 / (1u64 << 24) as f32) * 3.0 - 1.5)
        .collect();
    let text = (0..text_len).map(|_| (next() % 100) as u32).collect();
    (frame, qpos, text)
}
