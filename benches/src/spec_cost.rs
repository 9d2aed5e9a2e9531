//! The cost curve of speculative verify passes: one LM pass over `k = 1 … max_k`
//! positions after the prompt, per model file, with every row on the decode arithmetic
//! (what an exact verify pass runs: groups of `DECODE_ROWS` rows per product, attention
//! query by query) and on the many-row paths (what prefill runs, not row-exact), beside
//! the bandwidth floor of the exact pass (the LM's weights read once per row group, at
//! the read bandwidth measured in the same run) and the plain-decoding cost of the same
//! tokens (`k` one-token passes). What a draft of `k` must save to pay.
//!
//! Usage: [`USAGE`].

use crate::model_flags::ModelFlags;
use crate::read_bandwidth;
use m2tok_kernels::Isa;
use m2tok_runtime::compute::paths::DECODE_ROWS;
use m2tok_runtime::vla::{Policy, PolicyOptions};
use m2tok_weights::ModelFile;
use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use std::fmt::Write as _;

/// The usage text (`--help`).
pub const USAGE: &str =
    "usage: spec_cost --model NAME=FILE.gguf ... [--max-k 35] [--reps 5] [--threads 2]
       [--no-int8] [--no-amx] [--no-bf16-dot] [--out FILE.md]
       spec_cost --help";

struct Args {
    m: ModelFlags,
    max_k: usize,
    reps: usize,
}

fn parse(p: &mut Parser) -> Result<Command<Args>, UsageError> {
    let mut a = Args {
        m: ModelFlags::default(),
        max_k: 35,
        reps: 5,
    };
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            Arg::Long(f) if ModelFlags::has(f) => {
                let f = f.to_string();
                a.m.set(&f, p)?
            }
            Arg::Long("max-k") => a.max_k = cli::positive(p, "--max-k")?,
            Arg::Long("reps") => a.reps = cli::positive(p, "--reps")?,
            other => return Err(other.unexpected().into()),
        }
    }
    a.m.check()?;
    Ok(Command::Run(a))
}

/// The program: parses the process's arguments (see [`USAGE`]) and prints the table.
pub fn main() -> std::process::ExitCode {
    main_with_args(std::env::args_os().skip(1))
}

/// [`main`] on the given arguments.
pub fn main_with_args(
    args: impl IntoIterator<Item = impl Into<std::ffi::OsString>>,
) -> std::process::ExitCode {
    cli::main_with_args(args, "spec_cost", USAGE, parse, run)
}

/// One model's curve: (exact µs, many-row µs) per k, its LM bytes per row group, and
/// the rows an exact pass reads the weights once for.
struct Curve {
    name: String,
    exact: Vec<f64>,
    many: Vec<f64>,
    bytes: usize,
    group: usize,
}

fn run(a: Args) -> Result<(), String> {
    let isa = Isa::detect();
    let bw = read_bandwidth(1 << 30, a.m.threads);
    let ks: Vec<usize> = (1..=a.max_k).collect();
    let bench_obs = crate::BenchObservation::new();
    let obs = bench_obs.get();
    let mut curves = Vec::new();
    for (name, path) in &a.m.models {
        let file = ModelFile::open(path).map_err(|e| format!("{name}: {e}"))?;
        let opts = PolicyOptions {
            extra_positions: a.max_k,
            ..a.m.policy_options()
        };
        let mut p = Policy::load(&file, opts).map_err(|e| format!("{name}: {e}"))?;
        let mut exact = vec![0.0; ks.len()];
        let mut many = vec![0.0; ks.len()];
        p.bench_pass(&obs, &ks, a.reps, true, &mut exact)
            .map_err(|e| format!("{name}: {e}"))?;
        p.bench_pass(&obs, &ks, a.reps, false, &mut many)
            .map_err(|e| format!("{name}: {e}"))?;
        curves.push(Curve {
            name: name.clone(),
            exact,
            many,
            bytes: p.lm().decode_bytes(0),
            // A BF16 LM (its tied embeddings tell) on the AVX-512 BF16 path keeps verify
            // products whole: one weight read per pass.
            group: if p.uses_bf16_dot() && p.lm().embed.dtype() == m2tok_kernels::DType::BF16 {
                usize::MAX
            } else {
                DECODE_ROWS
            },
        });
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Cost of one LM pass over k positions (speculative verify)\n\n\
         {} threads, {} (int8 activations {}, AMX {}, AVX-512 BF16 {}); read bandwidth {:.1} GB/s measured in this run. \
         Cells: median ms over {} passes. *exact*: every row on the decode arithmetic (groups of {} rows, \
         attention per query) — what a verify pass runs; *many-row*: prefill's paths (not row-exact); \
         *floor*: the LM's weights read once per group of {} rows (once per pass for a BF16 LM on AVX-512 BF16, whose rows are exact whole); *plain*: k one-token passes (k × the k = 1 \
         exact pass), what decoding the same tokens costs without a draft.\n",
        a.m.threads,
        isa.name(),
        a.m.int8,
        a.m.amx,
        a.m.bf16_dot,
        bw / 1e9,
        a.reps,
        DECODE_ROWS,
        DECODE_ROWS
    );
    let _ = write!(out, "| k |");
    for c in &curves {
        let _ = write!(
            out,
            " {0} exact | {0} many-row | {0} floor | {0} plain |",
            c.name
        );
    }
    let _ = write!(out, "\n|---|");
    for _ in &curves {
        let _ = write!(out, "---|---|---|---|");
    }
    out.push('\n');
    for (i, &k) in ks.iter().enumerate() {
        let _ = write!(out, "| {k} |");
        for c in &curves {
            let floor = c.bytes as f64 * k.div_ceil(c.group) as f64 / bw * 1e3;
            let _ = write!(
                out,
                " {:.2} | {:.2} | {:.2} | {:.2} |",
                c.exact[i] / 1e3,
                c.many[i] / 1e3,
                floor,
                k as f64 * c.exact[0] / 1e3
            );
        }
        out.push('\n');
    }
    print!("{out}");
    a.m.write_out(&out)?;
    Ok(())
}
