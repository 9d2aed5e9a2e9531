//! `cargo bench`: the VLA latency table on the tiny fixture model (converted to F32 and
//! Q8_0 here), so the bench runs on a fresh checkout; the full-size table is
//! `tools/vla_latency.sh`.

use m2tok_kernels::DType;
use m2tok_weights::convert::{self, ConvertOptions, TypeChoice};
use m2tok_weights::fixtures;

fn main() -> std::process::ExitCode {
    let dir = std::env::temp_dir().join(format!("m2tok-bench-latency-{}", std::process::id()));
    let p = fixtures::write_tiny_vla(&dir.join("src"), 5).expect("write the fixture VLA");
    let mut models = Vec::new();
    for (name, spec) in [("f32", None), ("q8_0", Some("lm=q8_0"))] {
        let out = dir.join(format!("{name}.gguf"));
        let mut o = ConvertOptions::new(p.m2tok.clone(), out.clone());
        o.lm = Some(p.lm.clone());
        o.vision = Some(p.vision.clone());
        o.projectors = Some(p.projectors.clone());
        o.tokenizer = Some(p.tokenizer.clone());
        o.types = TypeChoice::all(DType::F32);
        if let Some(s) = spec {
            o.types.set(s).expect("a valid type spec");
        }
        convert::convert(&o).expect("convert the fixture VLA");
        models.push(format!("{name}={}", out.display()));
    }
    let mut args: Vec<String> = [
        "--steps",
        "10",
        "--title",
        "tiny fixture VLA (random weights)",
    ]
    .map(String::from)
    .into();
    for m in models {
        args.extend(["--model".to_string(), m]);
    }
    let code = m2tok_benches::latency::main_with_args(args);
    std::fs::remove_dir_all(&dir).ok();
    code
}
