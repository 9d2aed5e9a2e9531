//! Mutation fuzzing of the reader: bit flips, byte overwrites, truncations, inserted and
//! deleted spans and inflated counts applied to a real converted file. Every input must
//! give `Ok` or an error, never a panic or an out-of-bounds read, and an accepted file's
//! tensors must all be readable. `M2TOK_FUZZ_CASES` sets the number of inputs.

use m2tok_weights::convert::{self, ConvertOptions};
use m2tok_weights::{ModelConfig, ModelFile, fixtures};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(base: &[u8], header_len: usize, rng: &mut Rng) -> Vec<u8> {
    let mut b = base.to_vec();
    // Most mutations aim at the header, where the parser's decisions are.
    let pick = |rng: &mut Rng, len: usize| {
        if rng.below(4) == 0 {
            rng.below(len)
        } else {
            rng.below(header_len.min(len))
        }
    };
    for _ in 0..1 + rng.below(4) {
        let len = b.len().max(1);
        match rng.below(7) {
            0 => {
                let i = pick(rng, len);
                if i < b.len() {
                    b[i] ^= 1 << rng.below(8);
                }
            }
            1 => {
                let i = pick(rng, len);
                if i < b.len() {
                    b[i] = rng.next() as u8;
                }
            }
            2 => b.truncate(rng.below(len)),
            3 => {
                let i = pick(rng, len).min(b.len());
                let n = rng.below(64);
                let ins: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                b.splice(i..i, ins);
            }
            4 => {
                let i = pick(rng, len).min(b.len());
                let j = (i + rng.below(64)).min(b.len());
                b.drain(i..j);
            }
            5 => {
                // Overwrite an aligned u64 with an extreme count or offset.
                let i = pick(rng, len) & !7;
                let v = [u64::MAX, u64::MAX / 2, 1 << 40, 1 << 32, 0, 4096][rng.below(6)];
                if i + 8 <= b.len() {
                    b[i..i + 8].copy_from_slice(&v.to_le_bytes());
                }
            }
            _ => {
                let i = pick(rng, len) & !3;
                let v = [u32::MAX, 0, 9, 13, 30, 2, 8][rng.below(7)];
                if i + 4 <= b.len() {
                    b[i..i + 4].copy_from_slice(&v.to_le_bytes());
                }
            }
        }
    }
    b
}

#[test]
fn mutated_files_never_crash_the_reader() {
    let d = std::env::temp_dir().join(format!("m2tok-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = fixtures::write_tiny_vla(&d, 11).unwrap();
    let mut o = ConvertOptions::new(p.m2tok.clone(), d.join("f.gguf"));
    o.lm = Some(p.lm);
    o.vision = Some(p.vision);
    o.projectors = Some(p.projectors);
    o.tokenizer = Some(p.tokenizer);
    convert::convert(&o).unwrap();
    let base = std::fs::read(&o.out).unwrap();
    let header_len = m2tok_weights::gguf::Gguf::parse(&base).unwrap().data_offset;

    let cases: usize = std::env::var("M2TOK_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3000);
    let mut rng = Rng(0x5eed_1234_abcd_0001);
    let (mut accepted, mut rejected, mut config_ok) = (0usize, 0usize, 0usize);
    for _ in 0..cases {
        let input = mutate(&base, header_len, &mut rng);
        match ModelFile::from_bytes(input) {
            Ok(f) => {
                accepted += 1;
                for info in f.tensor_infos() {
                    let t = f.tensor(&info.name).expect("listed tensors are readable");
                    assert_eq!(t.bytes().len(), info.size);
                    let _ = t.matrix();
                }
                if let Ok(cfg) = ModelConfig::read(f.header()) {
                    config_ok += 1;
                    let _ = cfg.check_tensors(&f);
                }
            }
            Err(e) => {
                rejected += 1;
                assert!(!e.to_string().is_empty());
            }
        }
    }
    println!(
        "fuzz_reader: {cases} mutated inputs, {accepted} accepted ({config_ok} with a full config), {rejected} rejected, 0 crashes"
    );
    assert_eq!(accepted + rejected, cases);
    assert!(rejected > cases / 4, "mutations must mostly break the file");
}
