//! The paper's latency table (Table 6) on this machine: one VLA policy step of the full-size
//! model, per stage, median and p99 over repeated steps, for each weight type, beside the
//! same loop in PyTorch (results passed in as JSON from `tools/vla/latency_torch.py`, run
//! in the same session), the loop at the baseline tokenizers' answer lengths, the paper's
//! RTX 4090 figures, and this machine's floors measured in the same run.
//!
//! Usage: [`USAGE`].

use crate::{amx_ceiling, peak_flops, read_bandwidth};
use m2tok_kernels::Isa;
use m2tok_runtime::vla::{Policy, PolicyOptions, StageTimes};
use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use m2tok_weights::{ModelConfig, ModelFile};
use std::fmt::Write as _;
use std::path::PathBuf;

/// RTX 4090 figures of the paper's Table 6 (ms per step, bimanual RoboTwin).
const PAPER: [(&str, f64); 6] = [
    ("Binning", 485.3),
    ("FAST", 42.7),
    ("VQ-BET", 30.7),
    ("VQ-VLA", 81.2),
    ("M²Tok", 121.6),
    ("M²Tok + vLLM", 17.8),
];

struct Args {
    models: Vec<(String, PathBuf)>,
    torch: Vec<(String, PathBuf)>,
    steps: usize,
    threads: usize,
    fast_len: f64,
    baselines_on: Option<String>,
    no_amx_row: Option<String>,
    int8_rows: Vec<String>,
    int8_all_rows: Vec<String>,
    out: Option<PathBuf>,
    title: String,
}

/// One column of the table: a model file under one set of options.
struct Run {
    label: String,
    path: PathBuf,
    amx: bool,
    reuse: bool,
    int8: bool,
    many_rows: Option<bool>,
}

impl Run {
    /// AMX where usable, text-prefix reuse, f32 activations.
    fn plain(label: String, path: &std::path::Path) -> Run {
        Run {
            label,
            path: path.to_path_buf(),
            amx: true,
            reuse: true,
            int8: false,
            many_rows: None,
        }
    }
}

/// The usage text (`--help`).
pub const USAGE: &str = "usage: vla_latency --model NAME=FILE.gguf ... [--torch NAME=FILE.json ...]
       [--steps 5] [--threads 2] [--fast-len 69.2] [--baselines-on NAME] [--out FILE.md] [--title TEXT]
       [--no-amx-row NAME]   (that model also without AMX, and without text-prefix reuse)
       [--int8-row NAME ...] (that model also with int8 activations for decode products)
       [--int8-all-row NAME ...] (that model also with int8 activations for every
                                 quantized product, forced where the default is off)
       vla_latency --help";

pub(crate) fn pair(p: &mut Parser, flag: &str) -> Result<(String, PathBuf), UsageError> {
    let v = cli::string(p, flag)?;
    let (n, path) = v
        .split_once('=')
        .ok_or_else(|| UsageError(format!("{flag}: {v:?} is not NAME=PATH")))?;
    Ok((n.to_string(), PathBuf::from(path)))
}

fn parse(p: &mut Parser) -> Result<Command<Args>, UsageError> {
    let mut a = Args {
        models: Vec::new(),
        torch: Vec::new(),
        steps: 5,
        threads: 2,
        fast_len: 69.2,
        baselines_on: None,
        no_amx_row: None,
        int8_rows: Vec::new(),
        int8_all_rows: Vec::new(),
        out: None,
        title: "full-size shapes (Qwen2.5-0.5B + SigLIP so400m + released M²Tok, random weights)"
            .into(),
    };
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            Arg::Long("model") => a.models.push(pair(p, "--model")?),
            Arg::Long("torch") => a.torch.push(pair(p, "--torch")?),
            Arg::Long("steps") => a.steps = cli::positive(p, "--steps")?,
            Arg::Long("threads") => a.threads = cli::positive(p, "--threads")?,
            Arg::Long("fast-len") => a.fast_len = cli::value(p, "--fast-len")?,
            Arg::Long("baselines-on") => a.baselines_on = Some(cli::string(p, "--baselines-on")?),
            Arg::Long("no-amx-row") => a.no_amx_row = Some(cli::string(p, "--no-amx-row")?),
            Arg::Long("int8-row") => a.int8_rows.push(cli::string(p, "--int8-row")?),
            Arg::Long("int8-all-row") => a.int8_all_rows.push(cli::string(p, "--int8-all-row")?),
            Arg::Long("out") => a.out = Some(PathBuf::from(cli::string(p, "--out")?)),
            Arg::Long("title") => a.title = cli::string(p, "--title")?,
            other => return Err(other.unexpected().into()),
        }
    }
    crate::require_models(&a.models)?;
    Ok(Command::Run(a))
}

/// The program: parses the process's arguments (see [`USAGE`]) and prints the table;
/// a usage error exits 2.
pub fn main() -> std::process::ExitCode {
    main_with_args(std::env::args_os().skip(1))
}

/// [`main`] on the given arguments (the `cargo bench` targets pass their own).
pub fn main_with_args(
    args: impl IntoIterator<Item = impl Into<std::ffi::OsString>>,
) -> std::process::ExitCode {
    cli::main_with_args(args, "vla_latency", USAGE, parse, |a| {
        run(a);
        Ok::<(), String>(())
    })
}

/// Median and p99 of a sample, in the sample's unit.
fn stats(v: &[f64]) -> (f64, f64) {
    let s = m2tok_runtime::stats::Summary::of(v);
    (s.median, s.p99)
}

/// Per-stage samples (ms) of repeated steps.
#[derive(Default)]
struct Samples {
    pre: Vec<f64>,
    vision: Vec<f64>,
    proj: Vec<f64>,
    prefill: Vec<f64>,
    single: Vec<f64>,
    triple: Vec<f64>,
    decode: Vec<f64>,
    m2tok: Vec<f64>,
    total: Vec<f64>,
}

impl Samples {
    fn push(&mut self, t: &StageTimes, heads: usize) {
        self.pre.push(t.preprocess_us / 1e3);
        self.vision.push(t.vision_us / 1e3);
        self.proj.push(t.projector_us / 1e3);
        self.prefill.push(t.prefill_us / 1e3);
        let n = t.decode_passes;
        for (i, &d) in t.decode_us[..n].iter().enumerate() {
            if i + 1 == n {
                continue; // the last code needs only its logits
            }
            if i % heads == heads - 1 {
                self.triple.push(d / 1e3);
            } else {
                self.single.push(d / 1e3);
            }
        }
        self.decode.push(t.decode_total_us / 1e3);
        self.m2tok.push(t.m2tok_us / 1e3);
        self.total.push(t.total_us / 1e3);
    }
    fn rows(&self) -> [(&'static str, &Vec<f64>); 9] {
        [
            ("preprocess (resize + normalise)", &self.pre),
            ("vision tower", &self.vision),
            ("image projector", &self.proj),
            ("prefill (prompt + first <soa>)", &self.prefill),
            ("decode pass, 1 token", &self.single),
            (
                "decode pass, 3 tokens (code + forced <eoa> <soa>)",
                &self.triple,
            ),
            ("all decode passes", &self.decode),
            ("M²Tok decode + anchor", &self.m2tok),
            ("total step", &self.total),
        ]
    }
}

/// The PyTorch loop's samples from `latency_torch.py`'s JSON.
fn torch_samples(path: &PathBuf) -> Result<Samples, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let j: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
    let mut s = Samples::default();
    let steps = j["steps"].as_array().ok_or("no steps")?;
    let ms = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN) * 1e3;
    for st in steps {
        s.pre.push(ms(&st["preprocess"]));
        s.vision.push(ms(&st["vision"]));
        s.proj.push(ms(&st["projector"]));
        s.prefill.push(ms(&st["prefill"]));
        let d: Vec<f64> = st["decode"]
            .as_array()
            .map(|a| a.iter().map(ms).collect())
            .unwrap_or_default();
        // Passes of 3 tokens are every 8th (the torch loop feeds the same structure).
        for (i, v) in d.iter().enumerate() {
            if i % 8 == 7 {
                s.triple.push(*v);
            } else {
                s.single.push(*v);
            }
        }
        s.decode.push(d.iter().sum());
        s.m2tok.push(ms(&st["m2tok"]));
        s.total.push(ms(&st["total"]));
    }
    Ok(s)
}

/// FLOPs of the products and attention of the vision tower + projector and of the prefill.
fn front_flops(cfg: &ModelConfig, prefill_positions: usize) -> (f64, f64) {
    let (Some(v), Some(l), Some(p)) = (&cfg.vision, &cfg.lm, &cfg.projector) else {
        return (0.0, 0.0);
    };
    let t = v.tokens() as f64;
    let (hv, vi) = (v.hidden as f64, v.intermediate as f64);
    let patch = (v.channels * v.patch * v.patch) as f64;
    let mut vis = 2.0 * t * patch * hv;
    vis += v.layers as f64 * (2.0 * t * (4.0 * hv * hv + 2.0 * hv * vi) + 4.0 * t * t * hv);
    for w in p.image_dims.windows(2) {
        vis += 2.0 * t * (w[0] * w[1]) as f64;
    }
    let n = prefill_positions as f64;
    let (h, q, kv, i) = (
        l.hidden as f64,
        (l.heads * l.head_dim) as f64,
        (l.kv_heads * l.head_dim) as f64,
        l.intermediate as f64,
    );
    let per_tok = 2.0 * (h * q + 2.0 * h * kv + q * h + 3.0 * h * i);
    let attn = 2.0 * 2.0 * q * n * n / 2.0;
    (vis, l.layers as f64 * (n * per_tok + attn))
}

fn cell(v: &[f64]) -> String {
    let (m, p) = stats(v);
    if m.is_nan() {
        "—".into()
    } else {
        format!("{m:.1} / {p:.1}")
    }
}

/// Runs the table.
fn run(a: Args) {
    let isa = Isa::detect();
    let bw = read_bandwidth(1 << 30, 2);
    let bw1 = read_bandwidth(1 << 30, 1);
    let peak = peak_flops(isa);
    let amx_rate = amx_ceiling(a.threads);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# One VLA policy step, {}\n\n\
         Machine ceilings measured in this run: read bandwidth {:.1} GB/s (2 threads; {:.1} with 1), \
         f32 FMA peak {:.0} GFLOP/s ({}). {} threads; AMX BF16 for products of ≥ 32 rows (weights packed \
         as AMX tiles at load), denormals flushed during a step, and the \
         instruction's keys/values kept between steps (the same instruction every step), unless marked. \
         Cells: median / p99 in ms over {} steps after one warm-up; frame 640×480, 12 text ids.\n",
        a.title,
        bw / 1e9,
        bw1 / 1e9,
        peak / 1e9,
        isa.name(),
        a.threads,
        a.steps
    );
    let bench_obs = crate::BenchObservation::new();
    let obs = bench_obs.get();
    let mut columns: Vec<(String, Samples)> = Vec::new();
    let mut floors = String::new();
    let mut baselines = String::new();
    let mut runs: Vec<Run> = a
        .models
        .iter()
        .map(|(n, p)| Run::plain(n.clone(), p))
        .collect();
    if let Some(n) = &a.no_amx_row
        && let Some((_, p)) = a.models.iter().find(|(m, _)| m == n)
    {
        runs.push(Run {
            amx: false,
            ..Run::plain(format!("{n}, AMX off"), p)
        });
        runs.push(Run {
            reuse: false,
            ..Run::plain(format!("{n}, no prefix reuse"), p)
        });
    }
    for n in &a.int8_rows {
        if let Some((_, p)) = a.models.iter().find(|(m, _)| m == n) {
            runs.push(Run {
                int8: true,
                ..Run::plain(format!("{n} + int8 act."), p)
            });
        }
    }
    for n in &a.int8_all_rows {
        if let Some((_, p)) = a.models.iter().find(|(m, _)| m == n) {
            runs.push(Run {
                int8: true,
                many_rows: Some(true),
                ..Run::plain(format!("{n} + int8 act. everywhere"), p)
            });
        }
    }
    for run in &runs {
        let (name, path) = (&run.label, &run.path);
        let file = match ModelFile::open(path) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("{name}: {e}");
                continue;
            }
        };
        let cfg = match ModelConfig::read(file.header()) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{name}: {e}");
                continue;
            }
        };
        let opts = PolicyOptions {
            threads: a.threads,
            amx: run.amx,
            reuse_text_prefix: run.reuse,
            int8_activations: run.int8,
            int8_many_rows: run.many_rows,
            extra_positions: 8 * 14 + 8,
            ..PolicyOptions::default()
        };
        let mut p = match Policy::load(&file, opts) {
            Ok(p) => p,
            Err(e) => {
                eprintln!("{name}: {e}");
                continue;
            }
        };
        let heads = cfg.m2tok.quant_heads;
        let mut chunk = vec![0.0; p.chunk_len()];
        let mut s = Samples::default();
        let mut ok = p.step(&obs, &mut chunk).is_ok();
        for _ in 0..a.steps {
            match p.step(&obs, &mut chunk) {
                Ok(r) => s.push(&r.times, heads),
                Err(e) => {
                    eprintln!("{name}: {e}");
                    ok = false;
                    break;
                }
            }
        }
        if !ok {
            continue;
        }
        eprintln!("{name}: total {:.0} ms", stats(&s.total).0);
        let bytes = p.lm().decode_bytes(cfg.m2tok.codes);
        let floor = bytes as f64 / bw * 1e3;
        let single = stats(&s.single).0;
        let (vf, pf) = front_flops(&cfg, p.layout().prefill_len());
        let _ = writeln!(
            floors,
            "| {name} | {:.0} MB | {floor:.1} | {single:.1} | **{:.2}** | {:.0} + {:.0} GFLOP | {:.0} | {} | {:.0} |",
            bytes as f64 / 1e6,
            single / floor,
            vf / 1e9,
            pf / 1e9,
            (vf + pf) / peak * 1e3,
            amx_rate.map_or("-".to_string(), |r| format!("{:.0}", (vf + pf) / r * 1e3)),
            stats(&s.vision).0 + stats(&s.prefill).0
        );
        if a.baselines_on.as_deref() == Some(name.as_str()) {
            let fast = a.fast_len.round() as usize;
            for (label, tokens, rows) in [
                ("Binning (8 × 14 tokens, 256 bins)", 8 * 14, 256),
                ("FAST (mean length on our data)", fast, 1024),
                ("VQ-BET (2 arms × 2 RVQ layers)", 4, 256),
                ("VQ-VLA (2 arms × 2 steps × 4 layers)", 16, 256),
            ] {
                let mut tot = Vec::new();
                let mut dec = Vec::new();
                for _ in 0..a.steps.min(3) {
                    match p.bench_answer(&obs, tokens, rows) {
                        Ok(r) => {
                            tot.push(r.times.total_us / 1e3);
                            dec.push(r.times.decode_total_us / 1e3);
                        }
                        Err(e) => eprintln!("{label}: {e}"),
                    }
                }
                let _ = writeln!(
                    baselines,
                    "| {label} | {tokens} | {} | {} |",
                    cell(&dec),
                    cell(&tot)
                );
            }
            let _ = writeln!(
                baselines,
                "| M²Tok (32 action tokens + forced specials, 31 passes) | 32 | {} | {} |",
                cell(&s.decode),
                cell(&s.total)
            );
        }
        columns.push((format!("Rust {name}"), s));
    }
    for (name, path) in &a.torch {
        match torch_samples(path) {
            Ok(s) => columns.push((format!("PyTorch {name}"), s)),
            Err(e) => eprintln!("torch {name}: {e}"),
        }
    }
    let _ = write!(out, "| stage |");
    for (n, _) in &columns {
        let _ = write!(out, " {n} |");
    }
    let _ = write!(out, "\n|---|");
    for _ in &columns {
        let _ = write!(out, "---|");
    }
    out.push('\n');
    if let Some((_, first)) = columns.first() {
        for (r, (label, _)) in first.rows().iter().enumerate() {
            let _ = write!(out, "| {label} |");
            for (_, s) in &columns {
                let _ = write!(out, " {} |", cell(s.rows()[r].1));
            }
            out.push('\n');
        }
    }
    let torch_bf16 = columns
        .iter()
        .find(|(n, _)| n == "PyTorch bf16")
        .map(|(_, s)| stats(&s.total).0);
    if let Some(tb) = torch_bf16 {
        let _ = writeln!(
            out,
            "\nSpeed-up of the whole step over PyTorch BF16 (same machine, same run):\n"
        );
        for (n, s) in &columns {
            if n.starts_with("Rust") {
                let _ = writeln!(
                    out,
                    "- {n}: **{:.2}×** ({:.0} ms vs {tb:.0} ms)",
                    tb / stats(&s.total).0,
                    stats(&s.total).0
                );
            }
        }
    }
    let _ = writeln!(
        out,
        "\nFloors: a decode pass must read every LM weight once (bytes / measured 2-thread bandwidth); \
         vision + prefill need their FLOPs at the f32 FMA peak, or at the AMX product's in-cache \
         rate ({}; tile loads bound it), every other operation left out.\n\n\
         | weights | LM bytes per pass | floor ms | measured 1-token pass ms | × floor | vision + prefill FLOPs | FLOP floor ms (f32 peak) | FLOP floor ms (AMX rate) | measured vision + prefill ms |\n\
         |---|---|---|---|---|---|---|---|---|\n{floors}",
        amx_rate.map_or("no AMX here".to_string(), |r| format!(
            "{:.0} GFLOP/s on {} threads, packed 256×1152→1152",
            r / 1e9,
            a.threads
        ))
    );
    if !baselines.is_empty() {
        let _ = writeln!(
            out,
            "\nThe same loop with each tokenizer's answer length ({}; plain greedy passes of one token):\n\n\
             | tokenizer | answer tokens | decode ms | total step ms |\n|---|---|---|---|\n{baselines}",
            a.baselines_on.as_deref().unwrap_or("")
        );
    }
    let _ = writeln!(
        out,
        "\nThe paper's Table 6 (one RTX 4090, bimanual RoboTwin):\n\n| tokenizer | ms per step |\n|---|---|"
    );
    for (n, v) in PAPER {
        let _ = writeln!(out, "| {n} | {v} |");
    }
    print!("{out}");
    if let Some(p) = &a.out
        && let Err(e) = std::fs::write(p, &out)
    {
        eprintln!("{}: {e}", p.display());
    }
}
