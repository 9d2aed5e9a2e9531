//! Whole policy steps with speculative decoding, per model file, beside plain decoding in
//! the same run: drafts that are the model's own answer (*oracle*, the upper bound),
//! drafts wrong at every slot (*never*, the worst case of a drafted step), and drafts
//! right at each slot with a given probability (`--accept NAME=RATE`, e.g. the token
//! acceptance a drafter reached on a trained policy; errors placed independently, so a
//! label, not a measurement of that drafter on this model). Every drafted step's ids and
//! chunk are checked bit-identical to the plain step's before its time counts.
//!
//! Usage: [`USAGE`].

use crate::model_flags::ModelFlags;
use m2tok_kernels::Isa;
use m2tok_runtime::stats::Summary;
use m2tok_runtime::vla::{Policy, StepReport};
use m2tok_weights::DecodeMode;
use m2tok_weights::ModelFile;
use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use std::fmt::Write as _;

/// The usage text (`--help`).
pub const USAGE: &str =
    "usage: spec_step --model NAME=FILE.gguf ... [--accept NAME=RATE ...] [--steps 5]
       [--max-draft 8] [--threads 2] [--seed 1] [--no-int8] [--no-amx] [--no-bf16-dot]
       [--out FILE.md]
       spec_step --help";

struct Args {
    m: ModelFlags,
    accept: Vec<(String, f64)>,
    steps: usize,
    max_draft: usize,
    seed: u64,
}

fn rate(p: &mut Parser) -> Result<(String, f64), UsageError> {
    let v = cli::string(p, "--accept")?;
    let bad = || {
        UsageError(format!(
            "--accept: {v:?} is not NAME=RATE with RATE in [0, 1]"
        ))
    };
    let (n, r) = v.split_once('=').ok_or_else(bad)?;
    let r: f64 = r.parse().map_err(|_| bad())?;
    if !(0.0..=1.0).contains(&r) || n.is_empty() {
        return Err(bad());
    }
    Ok((n.to_string(), r))
}

fn parse(p: &mut Parser) -> Result<Command<Args>, UsageError> {
    let mut a = Args {
        m: ModelFlags::default(),
        accept: Vec::new(),
        steps: 5,
        max_draft: 8,
        seed: 1,
    };
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            Arg::Long(f) if ModelFlags::has(f) => {
                let f = f.to_string();
                a.m.set(&f, p)?
            }
            Arg::Long("accept") => a.accept.push(rate(p)?),
            Arg::Long("steps") => a.steps = cli::positive(p, "--steps")?,
            Arg::Long("max-draft") => a.max_draft = cli::positive(p, "--max-draft")?,
            Arg::Long("seed") => a.seed = cli::value(p, "--seed")?,
            other => return Err(other.unexpected().into()),
        }
    }
    a.m.check()?;
    if a.max_draft < 2 {
        return Err(UsageError(
            "--max-draft must be at least 2 (1 is plain decoding)".into(),
        ));
    }
    Ok(Command::Run(a))
}

/// The program: parses the process's arguments (see [`USAGE`]) and prints the table.
/// (No `cargo bench` target runs it, so it takes no other arguments.)
pub fn main() -> std::process::ExitCode {
    cli::main_with_args(std::env::args_os().skip(1), "spec_step", USAGE, parse, run)
}

/// A draft of `answer` (ids `head · codes + code`): slot `i` keeps its id where `right(i)`,
/// else the next code of the same head (in its head, so verification does not stop at it).
pub fn draft_of(answer: &[u32], codes: u32, mut right: impl FnMut(usize) -> bool) -> Vec<u32> {
    answer
        .iter()
        .enumerate()
        .map(|(i, &id)| {
            if right(i) {
                id
            } else {
                let head = id / codes;
                head * codes + (id % codes + 1) % codes
            }
        })
        .collect()
}

/// One row's medians over its steps.
struct Row {
    drafts: String,
    total_ms: f64,
    decode_ms: f64,
    passes: f64,
    drafted: usize,
    accepted: usize,
}

fn row(drafts: &str, reps: &[StepReport]) -> Row {
    let med = |f: &dyn Fn(&StepReport) -> f64| {
        Summary::of(&reps.iter().map(f).collect::<Vec<_>>()).median
    };
    Row {
        drafts: drafts.to_string(),
        total_ms: med(&|r| r.times.total_us / 1e3),
        decode_ms: med(&|r| r.times.decode_total_us / 1e3),
        passes: med(&|r| r.times.decode_passes as f64),
        drafted: reps.iter().map(|r| r.spec.drafted).sum(),
        accepted: reps.iter().map(|r| r.spec.accepted).sum(),
    }
}

fn run(a: Args) -> Result<(), String> {
    let isa = Isa::detect();
    let bench_obs = crate::BenchObservation::new();
    let obs = bench_obs.get();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Whole policy steps with exact speculative decoding\n\n\
         {} threads, {} (int8 activations {}, AMX {}, AVX-512 BF16 {}); window up to {} slots \
         per verify pass (doubling while all accepted, 2 after a miss). Cells: median over {} \
         steps of the bench observation; every drafted step's ids and chunk were checked equal \
         to plain decoding's bit for bit. *oracle*: the draft is the model's own answer; \
         *never*: every slot wrong (in its head); a rate: each slot right with that \
         probability, independently (seed {}).\n",
        a.m.threads,
        isa.name(),
        a.m.int8,
        a.m.amx,
        a.m.bf16_dot,
        a.max_draft,
        a.steps,
        a.seed
    );
    let _ = writeln!(
        out,
        "| model | drafts | step ms | decode ms | LM passes | accepted / drafted | step vs plain |\n\
         |---|---|---|---|---|---|---|"
    );
    print!("{out}");
    for (name, path) in &a.m.models {
        let file = ModelFile::open(path).map_err(|e| format!("{name}: {e}"))?;
        let mut p =
            Policy::load(&file, a.m.policy_options()).map_err(|e| format!("{name}: {e}"))?;
        if p.vla_config().decode != DecodeMode::Autoregressive {
            return Err(format!(
                "{name}: decodes its answer in one parallel pass: there is nothing to draft"
            ));
        }
        let mut chunk = vec![0.0; p.chunk_len()];
        let mut got = vec![0.0; p.chunk_len()];
        let e = |e: m2tok_runtime::RuntimeError| format!("{name}: {e}");
        // Warm-up (packs, caches), then the answer every draft is built from.
        p.step(&obs, &mut chunk).map_err(e)?;
        let answer = p.stages().map_err(e)?.action_ids.to_vec();
        let codes = (p.stages().map_err(e)?.step_logits.len() / answer.len()) as u32;
        let mut plain = Vec::new();
        for _ in 0..a.steps {
            plain.push(p.step(&obs, &mut chunk).map_err(e)?);
        }
        let mut rows = vec![row("plain", &plain)];
        let mut kinds: Vec<(String, f64)> = vec![("oracle".into(), 1.0), ("never".into(), 0.0)];
        kinds.extend(a.accept.iter().map(|(n, r)| (format!("{n} ({r:.2})"), *r)));
        // Independent draws in [0, 1), one per slot and step, for placing a draft's errors.
        let draws: Vec<f64> = crate::values(answer.len() * a.steps, a.seed)
            .into_iter()
            .map(|v| (f64::from(v) + 1.0) / 2.0)
            .collect();
        for (kind, r) in kinds {
            let mut reps = Vec::new();
            for step in 0..a.steps {
                let at = &draws[step * answer.len()..(step + 1) * answer.len()];
                let draft = draft_of(&answer, codes, |i| at[i] < r);
                let rep = p
                    .step_with_draft(&obs, &mut got, &draft, a.max_draft)
                    .map_err(e)?;
                let ids = p.stages().map_err(e)?.action_ids;
                if ids != answer.as_slice()
                    || got
                        .iter()
                        .zip(&chunk)
                        .any(|(x, y)| x.to_bits() != y.to_bits())
                {
                    return Err(format!(
                        "{name}: a step with {kind} drafts differs from plain decoding"
                    ));
                }
                reps.push(rep);
            }
            rows.push(row(&kind, &reps));
        }
        let base = rows[0].total_ms;
        let mut text = String::new();
        for r in &rows {
            let acc = if r.drafted == 0 {
                "—".to_string()
            } else {
                format!("{} / {}", r.accepted, r.drafted)
            };
            let _ = writeln!(
                text,
                "| {name} | {} | {:.1} | {:.1} | {:.0} | {acc} | {:.2}× |",
                r.drafts,
                r.total_ms,
                r.decode_ms,
                r.passes,
                r.total_ms / base
            );
        }
        print!("{text}");
        out.push_str(&text);
    }
    a.m.write_out(&out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrong_draft_ids_stay_in_their_head_and_differ() {
        let codes = 5;
        let answer: Vec<u32> = (0..40).map(|i| (i % 8) * codes + (i * 7) % codes).collect();
        let never = draft_of(&answer, codes, |_| false);
        for (a, n) in answer.iter().zip(&never) {
            assert_ne!(a, n);
            assert_eq!(a / codes, n / codes, "same head");
        }
        assert_eq!(draft_of(&answer, codes, |_| true), answer);
        let half = draft_of(&answer, codes, |i| i % 2 == 0);
        assert!(
            half.iter()
                .zip(&answer)
                .enumerate()
                .all(|(i, (h, a))| (h == a) == (i % 2 == 0))
        );
    }
}
