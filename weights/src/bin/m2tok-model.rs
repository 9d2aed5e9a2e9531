//! `m2tok-model`: convert checkpoints to a model file, list a model file, verify one.

use m2tok_weights::config::AnchorMode;
use m2tok_weights::convert::{self, ConvertOptions};
use m2tok_weights::{ModelConfig, ModelFile, WeightsError};
use std::path::PathBuf;
use std::process::ExitCode;

const USAGE: &str = "usage:
  m2tok-model convert --m2tok M2TOK.safetensors --out MODEL.gguf
        [--lm QWEN2_DIR --vision SIGLIP_DIR --projectors PROJ.safetensors --tokenizer tokenizer.json]
        [--type CLASS=TYPE]... (CLASS: lm embed vision projector m2tok all; TYPE: f32 f16 bf16 q8_0 q4_0)
        [--chunk-len 8] [--m2tok-heads 8] [--vision-feature-layer -2] [--anchor qpos_now|none]
        [--text-len 40] [--state-bins 512] [--name NAME]
  m2tok-model inspect MODEL.gguf
  m2tok-model verify MODEL.gguf
  m2tok-model dump MODEL.gguf TENSOR        (values as f32, one per line)
  m2tok-model fixtures DIR [SEED]           (tiny random checkpoints in the released layouts)";

fn parse_num<T: std::str::FromStr>(flag: &str, v: &str) -> Result<T, WeightsError> {
    v.parse()
        .map_err(|_| WeightsError::Usage(format!("{flag}: {v:?} is not a number")))
}

fn convert_cmd(args: &[String]) -> Result<(), WeightsError> {
    let mut m2tok = None;
    let mut out = None;
    let mut opts = ConvertOptions::new(PathBuf::new(), PathBuf::new());
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        let mut val = || {
            it.next()
                .cloned()
                .ok_or_else(|| WeightsError::Usage(format!("{flag} needs a value")))
        };
        match flag.as_str() {
            "--m2tok" => m2tok = Some(PathBuf::from(val()?)),
            "--out" => out = Some(PathBuf::from(val()?)),
            "--lm" => opts.lm = Some(val()?.into()),
            "--vision" => opts.vision = Some(val()?.into()),
            "--projectors" => opts.projectors = Some(val()?.into()),
            "--tokenizer" => opts.tokenizer = Some(val()?.into()),
            "--type" => opts.types.set(&val()?)?,
            "--chunk-len" => opts.chunk_len = parse_num(flag, &val()?)?,
            "--m2tok-heads" => opts.m2tok_attn_heads = parse_num(flag, &val()?)?,
            "--vision-feature-layer" => opts.vision_feature_layer = parse_num(flag, &val()?)?,
            "--text-len" => opts.text_len = parse_num(flag, &val()?)?,
            "--state-bins" => opts.state_bins = parse_num(flag, &val()?)?,
            "--name" => opts.name = val()?,
            "--anchor" => {
                let v = val()?;
                opts.anchor = AnchorMode::from_name(&v).ok_or_else(|| {
                    WeightsError::Usage(format!("--anchor: {v:?} (qpos_now, none)"))
                })?;
            }
            other => {
                return Err(WeightsError::Usage(format!(
                    "unknown flag {other:?}\n{USAGE}"
                )));
            }
        }
    }
    opts.m2tok =
        m2tok.ok_or_else(|| WeightsError::Usage(format!("--m2tok is required\n{USAGE}")))?;
    opts.out = out.ok_or_else(|| WeightsError::Usage(format!("--out is required\n{USAGE}")))?;
    let report = convert::convert(&opts)?;
    let mut by_type = std::collections::BTreeMap::new();
    for (_, t) in &report.written {
        *by_type.entry(t.name()).or_insert(0usize) += 1;
    }
    println!(
        "wrote {} ({} bytes): {} tensors {:?}",
        opts.out.display(),
        report.file_bytes,
        report.written.len(),
        by_type
    );
    if !report.skipped.is_empty() {
        println!(
            "skipped {} source tensors the runtime does not use, e.g. {:?}",
            report.skipped.len(),
            &report.skipped[..report.skipped.len().min(4)]
        );
    }
    for n in &report.notes {
        println!("note: {n}");
    }
    Ok(())
}

fn inspect_cmd(path: &str) -> Result<(), WeightsError> {
    use std::io::Write;
    let f = ModelFile::open(path)?;
    let h = f.header();
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let mut listing = || -> std::io::Result<()> {
        writeln!(
            out,
            "{path}: GGUF v3, {} bytes, alignment {}, data at {}",
            f.len(),
            h.alignment,
            h.data_offset
        )?;
        writeln!(out, "metadata ({}):", h.metadata.len())?;
        for (k, v) in &h.metadata {
            writeln!(out, "  {k} = {}", v.summary())?;
        }
        writeln!(out, "tensors ({}):", h.tensors.len())?;
        for t in &h.tensors {
            writeln!(
                out,
                "  {:<60} {:<5} {:?} {} bytes @ {}",
                t.name,
                t.dtype.name(),
                t.shape(),
                t.size,
                t.offset
            )?;
        }
        out.flush()
    };
    match listing() {
        // A reader that stops early (`| head`) is not an error of ours.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.map_err(|e| WeightsError::io("<stdout>", e)),
    }
}

fn verify_cmd(path: &str) -> Result<(), WeightsError> {
    let cfg: ModelConfig = convert::verify(std::path::Path::new(path))?;
    println!(
        "{path}: OK ({:?}; {} tensors with expected shapes, all values finite)",
        cfg.kind,
        cfg.expected_tensors().len()
    );
    Ok(())
}

fn dump_cmd(path: &str, tensor: &str) -> Result<(), WeightsError> {
    use std::io::Write;
    let f = ModelFile::open(path)?;
    let vals = f.tensor(tensor)?.to_f32_vec()?;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let written = vals
        .iter()
        .try_for_each(|v| writeln!(out, "{v:e}"))
        .and_then(|_| out.flush());
    match written {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.map_err(|e| WeightsError::io("<stdout>", e)),
    }
}

fn fixtures_cmd(dir: &str, seed: Option<&String>) -> Result<(), WeightsError> {
    let seed = seed
        .map(|s| parse_num::<u64>("SEED", s))
        .transpose()?
        .unwrap_or(1);
    let p = m2tok_weights::fixtures::write_tiny_vla(std::path::Path::new(dir), seed)?;
    println!(
        "m2tok={} lm={} vision={} projectors={} tokenizer={}",
        p.m2tok.display(),
        p.lm.display(),
        p.vision.display(),
        p.projectors.display(),
        p.tokenizer.display()
    );
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("convert") => convert_cmd(&args[1..]),
        Some("inspect") if args.len() == 2 => inspect_cmd(&args[1]),
        Some("verify") if args.len() == 2 => verify_cmd(&args[1]),
        Some("dump") if args.len() == 3 => dump_cmd(&args[1], &args[2]),
        Some("fixtures") if (2..=3).contains(&args.len()) => fixtures_cmd(&args[1], args.get(2)),
        _ => Err(WeightsError::Usage(USAGE.into())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("m2tok-model: {e}");
            ExitCode::FAILURE
        }
    }
}
