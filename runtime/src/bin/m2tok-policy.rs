//! `m2tok-policy`: run VLA policy steps from a model file.
//!
//! `step` runs one observation and writes every stage's output as `.npy` (for the
//! comparison with the PyTorch reference); `bench` times repeated steps and prints each
//! stage's median and p99; `replay` runs recorded observations in order, plainly and with
//! the speculative drafter, checks the answers are identical and reports the acceptance.

use m2tok_runtime::npy::{self, NpyArray};
use m2tok_runtime::vla::{Drafter, Observation, Policy, PolicyOptions, StepReport};
use m2tok_runtime::{Result, RuntimeError};
use m2tok_weights::ModelFile;
use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

const USAGE: &str = "usage:
  m2tok-policy step MODEL.gguf IN_DIR OUT_DIR [options]
      IN_DIR: frame.npy (u8 [H, W, 3]), qpos.npy (f32 [14]), text.npy (u32 [n]);
      OUT_DIR gets resized, vision, image_embeddings, prefill_hidden, step_logits,
      action_ids, deltas, chunk, prompt_ids (.npy) and times.json
  m2tok-policy bench MODEL.gguf [--steps N] [--text-len N] [options]
      random observation of the configured frame size, N steps (default 10), per-stage
      median and p99 in ms
  m2tok-policy replay MODEL.gguf IN_DIR [--drafter D] [--max-draft N] [--executed N] [--no-fallback] [options]
      IN_DIR: frames.npy (u8 [N, H, W, 3]), qpos.npy (f32 [N, 14]), text.npy (u32 [n]):
      the N observations in order, decoded plainly and with drafter D (previous: the
      last answer, default; motion / motion-hold: the last chunk from action N (--executed,
      default the whole chunk) continued at constant velocity / held, encoded by M²Tok;
      jacobi: the last answer refined by each verify pass, Jacobi iteration);
      --no-fallback: draft every step, even where drafts stop paying (a drafter's own
      acceptance); fails if any answer differs, else prints the acceptance (drafted, accepted, LM
      passes per step) and the decode times
options: --threads N (2)  --amx  --bf16-dot (AVX-512 BF16 for products of BF16 weights)  --no-int8 (f32 activations for Q8_0/Q4_0 decode; int8 is the default on every vector instruction set)  --no-int8-rows / --int8-rows (int8 activations for many-row products off / forced; default where the kernel pays)  --no-prefix-cache  --no-pack (AMX: expand weights per product, not once at load)  --repeat N (step: run N times, keep last)
  m2tok-policy --help";

struct Args {
    cmd: Cmd,
    opts: PolicyOptions,
    executed: Option<usize>,
    steps: usize,
    repeat: usize,
    text_len: usize,
}

enum Cmd {
    Step {
        model: String,
        input: String,
        out: String,
    },
    Bench {
        model: String,
    },
    Replay {
        model: String,
        input: String,
    },
}

fn parse(p: &mut Parser) -> std::result::Result<Command<Args>, UsageError> {
    let (mut opts, mut steps, mut repeat, mut text_len) = (PolicyOptions::default(), 10, 1, 12);
    let mut executed = None;
    let mut pos = Vec::new();
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Value(v) => pos.push(cli::positional(v)?),
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            Arg::Long("threads") => opts.threads = cli::positive(p, "--threads")?,
            Arg::Long("steps") => steps = cli::positive(p, "--steps")?,
            Arg::Long("repeat") => repeat = cli::positive(p, "--repeat")?,
            Arg::Long("text-len") => text_len = cli::value(p, "--text-len")?,
            Arg::Long("amx") => opts.amx = true,
            Arg::Long("bf16-dot") => opts.bf16_dot = true,
            Arg::Long("int8") => opts.int8_activations = true,
            Arg::Long("no-int8") => opts.int8_activations = false,
            Arg::Long("no-int8-rows") => opts.int8_many_rows = Some(false),
            Arg::Long("int8-rows") => opts.int8_many_rows = Some(true),
            Arg::Long("no-prefix-cache") => opts.reuse_text_prefix = false,
            Arg::Long("no-pack") => opts.pack_amx_weights = false,
            Arg::Long("max-draft") => opts.max_draft = cli::positive(p, "--max-draft")?,
            Arg::Long("no-fallback") => opts.draft_fallback = false,
            Arg::Long("executed") => executed = Some(cli::value(p, "--executed")?),
            Arg::Long("drafter") => {
                opts.drafter = match cli::string(p, "--drafter")?.as_str() {
                    "previous" => Drafter::PreviousAnswer,
                    "motion" => Drafter::MotionVelocity,
                    "motion-hold" => Drafter::MotionHold,
                    "jacobi" => Drafter::Jacobi,
                    d => {
                        return Err(UsageError(format!(
                            "--drafter: {d:?} is not previous, motion, motion-hold or jacobi"
                        )));
                    }
                }
            }
            other => return Err(other.unexpected().into()),
        }
    }
    let cmd = match pos.first().map(String::as_str) {
        Some("step") => {
            let [_, model, input, out] = cli::exactly::<4>(pos, "step MODEL IN_DIR OUT_DIR")?;
            Cmd::Step { model, input, out }
        }
        Some("bench") => {
            let [_, model] = cli::exactly::<2>(pos, "bench MODEL")?;
            Cmd::Bench { model }
        }
        Some("replay") => {
            let [_, model, input] = cli::exactly::<3>(pos, "replay MODEL IN_DIR")?;
            Cmd::Replay { model, input }
        }
        Some(other) => return Err(UsageError(format!("unknown command {other:?}"))),
        None => return Err(UsageError("no command given".into())),
    };
    Ok(Command::Run(Args {
        cmd,
        opts,
        executed,
        steps,
        repeat,
        text_len,
    }))
}

/// One report line on stdout ([`cli::print_line`]: a reader that left is not a failure).
fn print_line(text: &str) -> Result<()> {
    cli::print_line(text).map_err(|e| m2tok_weights::WeightsError::io("<stdout>", e).into())
}

fn read(dir: &Path, name: &str) -> Result<NpyArray> {
    NpyArray::read(&dir.join(name))
}

/// `dir/name` as f32 values, or an input error naming the file.
fn read_f32(dir: &Path, name: &'static str) -> Result<Vec<f32>> {
    read(dir, name)?
        .to_f32()
        .ok_or_else(|| RuntimeError::input(name, "must be float32"))
}

/// `dir/name` as u32 values, or an input error naming the file.
fn read_u32(dir: &Path, name: &'static str) -> Result<Vec<u32>> {
    read(dir, name)?
        .to_u32()
        .ok_or_else(|| RuntimeError::input(name, "must be uint32"))
}

fn step_cmd(model: &str, input: &Path, out: &Path, mut a: Args) -> Result<()> {
    let frame = read(input, "frame.npy")?;
    if frame.shape.len() != 3 || frame.shape[2] != 3 {
        return Err(RuntimeError::input("frame.npy", "must be u8 [H, W, 3]"));
    }
    a.opts.frame_height = frame.shape[0];
    a.opts.frame_width = frame.shape[1];
    let frame_bytes = frame
        .as_u8()
        .ok_or_else(|| RuntimeError::input("frame.npy", "must be uint8"))?;
    let qpos = read_f32(input, "qpos.npy")?;
    let text = read_u32(input, "text.npy")?;
    let file = ModelFile::open(model)?;
    let t = Instant::now();
    let mut policy = Policy::load(&file, a.opts.clone())?;
    eprintln!("loaded in {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    let mut chunk = vec![0.0f32; policy.chunk_len()];
    let obs = Observation {
        frame: frame_bytes,
        qpos: &qpos,
        text: &text,
    };
    let mut rep = StepReport::default();
    for _ in 0..a.repeat {
        rep = policy.step(&obs, &mut chunk)?;
    }
    std::fs::create_dir_all(out)
        .map_err(|e| RuntimeError::Weights(m2tok_weights::WeightsError::io(out, e)))?;
    let s = policy.stages()?;
    let lm_h = policy.lm().cfg.hidden;
    let tokens = s.image_embeddings.len() / lm_h;
    let rows = |v: &[f32], w: usize| [v.len() / w, w];
    let vis_w = s.vision.len() / tokens;
    npy::write_f32(&out.join("vision.npy"), &rows(s.vision, vis_w), s.vision)?;
    npy::write_f32(
        &out.join("image_embeddings.npy"),
        &rows(s.image_embeddings, lm_h),
        s.image_embeddings,
    )?;
    npy::write_f32(&out.join("prefill_hidden.npy"), &[lm_h], s.prefill_hidden)?;
    let passes = s.action_ids.len();
    npy::write_f32(
        &out.join("step_logits.npy"),
        &[passes, s.step_logits.len() / passes],
        s.step_logits,
    )?;
    npy::write_u32(&out.join("action_ids.npy"), &[passes], s.action_ids)?;
    npy::write_f32(
        &out.join("deltas.npy"),
        &[s.deltas.len() / 14, 14],
        s.deltas,
    )?;
    npy::write_f32(&out.join("chunk.npy"), &[chunk.len() / 14, 14], &chunk)?;
    npy::write_u32(
        &out.join("prompt_ids.npy"),
        &[s.prompt_ids.len()],
        s.prompt_ids,
    )?;
    let side = ((s.resized.len() / 3) as f64).sqrt() as usize;
    npy::write_u8(&out.join("resized.npy"), &[side, side, 3], s.resized)?;
    let json = format!(
        "{{\"total_ms\": {:.3}, \"decode_passes\": {}, \"text_truncated\": {}, \"reused_text_prefix\": {}, \"amx\": {}, \"int8\": {}}}\n",
        rep.times.total_us / 1e3,
        rep.times.decode_passes,
        rep.text_truncated,
        rep.reused_text_prefix,
        policy.uses_amx(),
        policy.uses_int8()
    );
    std::fs::write(out.join("times.json"), json)
        .map_err(|e| RuntimeError::Weights(m2tok_weights::WeightsError::io(out, e)))?;
    Ok(())
}

/// Median and 99th percentile of `v`.
fn med_p99(v: &mut [f64]) -> (f64, f64) {
    let s = m2tok_runtime::stats::Summary::of(v);
    (s.median, s.p99)
}

fn bench_cmd(model: &str, a: Args) -> Result<()> {
    let file = ModelFile::open(model)?;
    let t = Instant::now();
    let mut policy = Policy::load(&file, a.opts.clone())?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut seed = 0x9e3779b97f4a7c15u64;
    let mut next = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let frame: Vec<u8> = (0..a.opts.frame_width * a.opts.frame_height * 3)
        .map(|_| (next() >> 56) as u8)
        .collect();
    let qpos: Vec<f32> = (0..14)
        .map(|_| ((next() >> 40) as f32 / (1u64 << 24) as f32) - 0.5)
        .collect();
    let base = policy.vla_config().tokens.base_len as u64;
    let text: Vec<u32> = (0..a.text_len).map(|_| (next() % base) as u32).collect();
    let obs = Observation {
        frame: &frame,
        qpos: &qpos,
        text: &text,
    };
    let mut chunk = vec![0.0f32; policy.chunk_len()];
    policy.step(&obs, &mut chunk)?; // warm-up
    let n = a.steps;
    let mut cols: Vec<Vec<f64>> = (0..8).map(|_| Vec::with_capacity(n)).collect();
    for _ in 0..n {
        let r = policy.step(&obs, &mut chunk)?.times;
        let vals = [
            r.preprocess_us,
            r.vision_us,
            r.projector_us,
            r.prefill_us,
            r.decode_total_us,
            r.decode_total_us / r.decode_passes.max(1) as f64,
            r.m2tok_us,
            r.total_us,
        ];
        for (c, v) in cols.iter_mut().zip(vals) {
            c.push(v / 1e3);
        }
    }
    print_line(&format!(
        "model {model}: loaded in {load_ms:.1} ms; {} threads; AMX {} ({:.1} MB of weights packed as tiles); AVX-512 BF16 {}; int8 activations {}; {n} steps after one warm-up",
        policy.threads(),
        if policy.uses_amx() { "on" } else { "off" },
        policy.packed_weight_bytes() as f64 / 1e6,
        if policy.uses_bf16_dot() { "on" } else { "off" },
        if policy.uses_int8() { "on" } else { "off" }
    ))?;
    print_line("| stage | median ms | p99 ms |\n|---|---|---|")?;
    let names = [
        "preprocess",
        "vision tower",
        "image projector",
        "prefill",
        "decode (all passes)",
        "decode (per pass)",
        "M²Tok decode + anchor",
        "total",
    ];
    for (name, c) in names.iter().zip(cols.iter_mut()) {
        let (m, p) = med_p99(c);
        print_line(&format!("| {name} | {m:.3} | {p:.3} |"))?;
    }
    Ok(())
}

fn replay_cmd(model: &str, input: &Path, mut a: Args) -> Result<()> {
    let frames = read(input, "frames.npy")?;
    if frames.shape.len() != 4 || frames.shape[3] != 3 || frames.shape[0] == 0 {
        return Err(RuntimeError::input(
            "frames.npy",
            "must be u8 [N, H, W, 3], N > 0",
        ));
    }
    let (n, h, w) = (frames.shape[0], frames.shape[1], frames.shape[2]);
    let bytes = frames
        .as_u8()
        .ok_or_else(|| RuntimeError::input("frames.npy", "must be uint8"))?;
    let qpos = read_f32(input, "qpos.npy")?;
    if qpos.len() != n * 14 {
        return Err(RuntimeError::input(
            "qpos.npy",
            "must be f32 [N, 14], N as frames.npy",
        ));
    }
    let text = read_u32(input, "text.npy")?;
    a.opts.frame_height = h;
    a.opts.frame_width = w;
    let file = ModelFile::open(model)?;
    let mut plain = Policy::load(
        &file,
        PolicyOptions {
            drafter: Drafter::Off,
            ..a.opts.clone()
        },
    )?;
    let drafter = match a.opts.drafter {
        Drafter::Off => Drafter::PreviousAnswer,
        d => d,
    };
    let mut spec = Policy::load(
        &file,
        PolicyOptions {
            drafter,
            ..a.opts.clone()
        },
    )?;
    if let Some(e) = a.executed {
        spec.set_executed(e);
    }
    let mut chunk = vec![0.0f32; plain.chunk_len()];
    let mut chunk2 = chunk.clone();
    let (mut drafted, mut accepted, mut plain_steps) = (0, 0, 0);
    let (mut passes_plain, mut passes_spec) = (0, 0);
    let (mut dec_plain, mut dec_spec) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let obs = Observation {
            frame: &bytes[i * h * w * 3..(i + 1) * h * w * 3],
            qpos: &qpos[i * 14..(i + 1) * 14],
            text: &text,
        };
        let rp = plain.step(&obs, &mut chunk)?;
        let rs = spec.step(&obs, &mut chunk2)?;
        let same_ids = plain.stages()?.action_ids == spec.stages()?.action_ids;
        let same_chunk = chunk
            .iter()
            .zip(&chunk2)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        if !(same_ids && same_chunk) {
            return Err(RuntimeError::input(
                "replay",
                "the speculative answer differs from plain decoding (a defect: please report it)",
            ));
        }
        passes_plain += rp.times.decode_passes;
        passes_spec += rs.times.decode_passes;
        drafted += rs.spec.drafted;
        accepted += rs.spec.accepted;
        plain_steps += usize::from(rs.spec.plain);
        dec_plain.push(rp.times.decode_total_us / 1e3);
        dec_spec.push(rs.times.decode_total_us / 1e3);
    }
    let (mp, _) = med_p99(&mut dec_plain);
    let (ms, _) = med_p99(&mut dec_spec);
    print_line(&format!(
        "{n} observations from {}: answers identical to plain decoding in all {n}",
        input.display()
    ))?;
    print_line(
        "| decoding | LM passes per step | drafted / accepted tokens | decode ms (median) |\n|---|---|---|---|",
    )?;
    print_line(&format!(
        "| plain | {:.2} | — | {mp:.2} |",
        passes_plain as f64 / n as f64
    ))?;
    print_line(&format!(
        "| {drafter:?} draft (max {} slots per pass; {plain_steps} steps fell back to plain) | {:.2} | {drafted} / {accepted} ({:.1} %) | {ms:.2} |",
        a.opts.max_draft,
        passes_spec as f64 / n as f64,
        100.0 * accepted as f64 / drafted.max(1) as f64
    ))?;
    Ok(())
}

fn main() -> ExitCode {
    cli::main("m2tok-policy", USAGE, parse, |a: Args| match &a.cmd {
        Cmd::Step { model, input, out } => {
            let (model, input, out) = (model.clone(), input.clone(), out.clone());
            step_cmd(&model, Path::new(&input), Path::new(&out), a)
        }
        Cmd::Bench { model } => {
            let model = model.clone();
            bench_cmd(&model, a)
        }
        Cmd::Replay { model, input } => {
            let (model, input) = (model.clone(), input.clone());
            replay_cmd(&model, Path::new(&input), a)
        }
    })
}
