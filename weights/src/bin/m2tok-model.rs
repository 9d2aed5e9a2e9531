//! `m2tok-model`: convert checkpoints to a model file, list a model file, verify one.

use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use m2tok_weights::config::{AnchorMode, DecodeMode};
use m2tok_weights::convert::{self, ConvertOptions};
use m2tok_weights::{ModelConfig, ModelFile, WeightsError};
use std::path::PathBuf;
use std::process::ExitCode;

const USAGE: &str = "usage:
  m2tok-model convert --m2tok M2TOK.safetensors --out MODEL.gguf
        [--lm QWEN2_DIR --vision SIGLIP_DIR --projectors PROJ.safetensors --tokenizer tokenizer.json]
        [--type CLASS=TYPE]... (CLASS: lm embed vision projector m2tok all; TYPE: f32 f16 bf16 q8_0 q4_0)
        [--chunk-len 8] [--m2tok-heads 8] [--vision-feature-layer -2] [--anchor qpos_now|none]
        [--decode autoregressive|parallel] (what the checkpoint was trained for; vla.json's \"decode\")
        [--text-len 40] [--state-bins 512] [--name NAME]
  m2tok-model inspect MODEL.gguf
  m2tok-model verify MODEL.gguf
  m2tok-model dump MODEL.gguf TENSOR        (values as f32, one per line)
  m2tok-model fixtures DIR [SEED]           (tiny random checkpoints in the released layouts)
  m2tok-model --help";

/// One parsed command line.
enum Cmd {
    Convert(Box<ConvertOptions>),
    Inspect(String),
    Verify(String),
    Dump(String, String),
    Fixtures(String, u64),
}

fn parse(p: &mut Parser) -> Result<Command<Cmd>, UsageError> {
    let mut pos = Vec::new();
    let (mut m2tok, mut out) = (None, None);
    let mut opts = ConvertOptions::new(PathBuf::new(), PathBuf::new());
    let mut convert_flags = Vec::new();
    while let Some(arg) = p.next()? {
        let Arg::Long(flag) = arg else {
            match arg {
                Arg::Value(v) => pos.push(cli::positional(v)?),
                Arg::Short('h') => return Ok(Command::Help),
                other => return Err(other.unexpected().into()),
            }
            continue;
        };
        let flag = format!("--{flag}");
        match flag.as_str() {
            "--help" => return Ok(Command::Help),
            "--m2tok" => m2tok = Some(PathBuf::from(cli::string(p, &flag)?)),
            "--out" => out = Some(PathBuf::from(cli::string(p, &flag)?)),
            "--lm" => opts.lm = Some(cli::string(p, &flag)?.into()),
            "--vision" => opts.vision = Some(cli::string(p, &flag)?.into()),
            "--projectors" => opts.projectors = Some(cli::string(p, &flag)?.into()),
            "--tokenizer" => opts.tokenizer = Some(cli::string(p, &flag)?.into()),
            "--type" => opts
                .types
                .set(&cli::string(p, &flag)?)
                .map_err(|e| UsageError(e.to_string()))?,
            "--chunk-len" => opts.chunk_len = cli::value(p, &flag)?,
            "--m2tok-heads" => opts.m2tok_attn_heads = cli::value(p, &flag)?,
            "--vision-feature-layer" => opts.vision_feature_layer = cli::value(p, &flag)?,
            "--text-len" => opts.text_len = cli::value(p, &flag)?,
            "--state-bins" => opts.state_bins = cli::value(p, &flag)?,
            "--name" => opts.name = cli::string(p, &flag)?,
            "--anchor" => {
                let v = cli::string(p, &flag)?;
                opts.anchor = AnchorMode::from_name(&v)
                    .ok_or_else(|| UsageError(format!("--anchor: {v:?} (qpos_now, none)")))?;
            }
            "--decode" => {
                let v = cli::string(p, &flag)?;
                opts.decode = DecodeMode::from_name(&v).ok_or_else(|| {
                    UsageError(format!("--decode: {v:?} (autoregressive, parallel)"))
                })?;
            }
            _ => return Err(UsageError(format!("invalid option '{flag}'"))),
        }
        convert_flags.push(flag);
    }
    let Some((cmd, rest)) = pos.split_first() else {
        return Err(UsageError("no command given".into()));
    };
    if cmd != "convert" && !convert_flags.is_empty() {
        return Err(UsageError(format!(
            "{} is an option of convert, not of {cmd}",
            convert_flags[0]
        )));
    }
    let rest = rest.to_vec();
    Ok(Command::Run(match cmd.as_str() {
        "convert" => {
            if !rest.is_empty() {
                return Err(UsageError(format!(
                    "convert takes no positional arguments, got {rest:?}"
                )));
            }
            opts.m2tok = m2tok.ok_or_else(|| UsageError("convert needs --m2tok".into()))?;
            opts.out = out.ok_or_else(|| UsageError("convert needs --out".into()))?;
            Cmd::Convert(Box::new(opts))
        }
        "inspect" => Cmd::Inspect(first(cli::exactly::<1>(rest, "MODEL.gguf")?)),
        "verify" => Cmd::Verify(first(cli::exactly::<1>(rest, "MODEL.gguf")?)),
        "dump" => {
            let [model, tensor] = cli::exactly::<2>(rest, "MODEL.gguf TENSOR")?;
            Cmd::Dump(model, tensor)
        }
        "fixtures" => match rest.as_slice() {
            [dir] => Cmd::Fixtures(dir.clone(), 1),
            [dir, seed] => Cmd::Fixtures(
                dir.clone(),
                seed.parse()
                    .map_err(|_| UsageError(format!("SEED: {seed:?} is not a number")))?,
            ),
            _ => return Err(UsageError("fixtures takes DIR [SEED]".into())),
        },
        other => return Err(UsageError(format!("unknown command {other:?}"))),
    }))
}

fn first([x]: [String; 1]) -> String {
    x
}

/// One report line on stdout ([`cli::print_line`]: a reader that left is not a failure).
fn print_line(text: &str) -> Result<(), WeightsError> {
    cli::print_line(text).map_err(|e| WeightsError::io("<stdout>", e))
}

fn convert_cmd(opts: &ConvertOptions) -> Result<(), WeightsError> {
    let report = convert::convert(opts)?;
    let mut by_type = std::collections::BTreeMap::new();
    for (_, t) in &report.written {
        *by_type.entry(t.name()).or_insert(0usize) += 1;
    }
    let mut report_lines = vec![format!(
        "wrote {} ({} bytes): {} tensors {:?}",
        opts.out.display(),
        report.file_bytes,
        report.written.len(),
        by_type
    )];
    if !report.skipped.is_empty() {
        report_lines.push(format!(
            "skipped {} source tensors the runtime does not use, e.g. {:?}",
            report.skipped.len(),
            &report.skipped[..report.skipped.len().min(4)]
        ));
    }
    report_lines.extend(report.notes.iter().map(|n| format!("note: {n}")));
    report_lines.iter().try_for_each(|l| print_line(l))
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
    print_line(&format!(
        "{path}: OK ({:?}; {} tensors with expected shapes, all values finite)",
        cfg.kind,
        cfg.expected_tensors().len()
    ))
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

fn fixtures_cmd(dir: &str, seed: u64) -> Result<(), WeightsError> {
    let p = m2tok_weights::fixtures::write_tiny_vla(std::path::Path::new(dir), seed)?;
    print_line(&format!(
        "m2tok={} lm={} vision={} projectors={} tokenizer={}",
        p.m2tok.display(),
        p.lm.display(),
        p.vision.display(),
        p.projectors.display(),
        p.tokenizer.display()
    ))
}

fn main() -> ExitCode {
    cli::main("m2tok-model", USAGE, parse, |cmd| match cmd {
        Cmd::Convert(opts) => convert_cmd(&opts),
        Cmd::Inspect(path) => inspect_cmd(&path),
        Cmd::Verify(path) => verify_cmd(&path),
        Cmd::Dump(path, tensor) => dump_cmd(&path, &tensor),
        Cmd::Fixtures(dir, seed) => fixtures_cmd(&dir, seed),
    })
}
