//! `m2tok-tokenize`: encode a dataset of bimanual action chunks to M²Tok token ids, decode
//! ids back to chunks, and report reconstruction error, with a converted model file.

use m2tok_kernels::Isa;
use m2tok_runtime::m2tok::{ARMS, M2Tok, Workspace};
use m2tok_runtime::npy::{self, NpyArray};
use m2tok_runtime::{Result, RuntimeError};
use m2tok_weights::ModelFile;
use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

const USAGE: &str = "usage:
  m2tok-tokenize encode MODEL.gguf CHUNKS.npy IDS.npy     CHUNKS: [N, T, 14] f32 absolute actions → IDS: [N, 2·R·h] u32
  m2tok-tokenize decode MODEL.gguf IDS.npy DELTAS.npy     → DELTAS: [N, T, 14] f32 in-chunk deltas
  m2tok-tokenize roundtrip MODEL.gguf CHUNKS.npy          encode + decode, print L1 / max error per arm
  m2tok-tokenize latency MODEL.gguf IDS.npy              decode one chunk at a time on one thread (the
                                                         policy's case); print median / p99 µs per chunk
Options: --threads N (default 2).
  m2tok-tokenize --help";

/// The subcommand and its positional arguments (after MODEL.gguf).
struct Args {
    cmd: String,
    model: String,
    files: Vec<String>,
    threads: usize,
}

fn parse(p: &mut Parser) -> std::result::Result<Command<Args>, UsageError> {
    let mut threads = 2;
    let mut pos = Vec::new();
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Value(v) => pos.push(cli::positional(v)?),
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            Arg::Long("threads") => threads = cli::positive(p, "--threads")?,
            other => return Err(other.unexpected().into()),
        }
    }
    let files_wanted = match pos.first().map(String::as_str) {
        Some("encode" | "decode") => 2,
        Some("roundtrip" | "latency") => 1,
        Some(other) => return Err(UsageError(format!("unknown command {other:?}"))),
        None => return Err(UsageError("no command given".into())),
    };
    if pos.len() != 2 + files_wanted {
        return Err(UsageError(format!(
            "{} takes MODEL.gguf and {files_wanted} file(s), got {} argument(s)",
            pos[0],
            pos.len() - 1
        )));
    }
    let mut it = pos.into_iter();
    let (cmd, model) = (it.next().unwrap_or_default(), it.next().unwrap_or_default());
    Ok(Command::Run(Args {
        cmd,
        model,
        files: it.collect(),
        threads,
    }))
}

fn input_err(path: &Path, reason: impl Into<String>) -> RuntimeError {
    RuntimeError::input(path.display().to_string(), reason)
}

/// Bimanual chunks per batch call: the ProcessLayers' weights are read once per batch.
const BATCH: usize = 32;

/// Splits `n` chunks over `threads` workers, each with its own batch workspace;
/// `f(model, ws, first, count)` handles chunks `first .. first + count`.
fn parallel(
    model: &M2Tok<'_>,
    n: usize,
    threads: usize,
    f: impl Fn(&M2Tok<'_>, &mut Workspace, usize, usize) -> Result<()> + Sync,
) -> Result<()> {
    let per = n.div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .step_by(per)
            .map(|start| {
                let f = &f;
                s.spawn(move || -> Result<()> {
                    let mut ws = model.batch_workspace(ARMS * BATCH)?;
                    let end = (start + per).min(n);
                    let mut i = start;
                    while i < end {
                        let count = BATCH.min(end - i);
                        f(model, &mut ws, i, count)?;
                        i += count;
                    }
                    Ok(())
                })
            })
            .collect();
        handles.into_iter().try_for_each(|h| {
            h.join()
                .unwrap_or_else(|_| Err(RuntimeError::WrongModel("worker thread panicked".into())))
        })
    })
}

/// An output vector that workers fill in disjoint ranges.
struct Shared<T>(std::cell::UnsafeCell<Vec<T>>);
// SAFETY: workers write disjoint index ranges only, and the vector is not resized.
unsafe impl<T: Send> Sync for Shared<T> {}
impl<T> Shared<T> {
    /// # Safety
    /// Concurrent callers must use disjoint ranges.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, start: usize, len: usize) -> &mut [T] {
        unsafe { &mut (&mut *self.0.get())[start..start + len] }
    }
}

/// One report line on stdout ([`cli::print_line`]: a reader that left is not a failure).
fn print_line(text: &str) -> Result<()> {
    cli::print_line(text).map_err(|e| m2tok_weights::WeightsError::io("<stdout>", e).into())
}

fn load_chunks(path: &Path, model: &M2Tok<'_>) -> Result<(usize, Vec<f32>)> {
    let c = model.config();
    let arr = NpyArray::read(path)?;
    let want = [c.chunk_len, ARMS * c.action_dim];
    if arr.shape.len() != 3 || arr.shape[1..] != want {
        return Err(input_err(
            path,
            format!(
                "shape {:?}, expected [N, {}, {}]",
                arr.shape, want[0], want[1]
            ),
        ));
    }
    let data = arr
        .to_f32()
        .ok_or_else(|| input_err(path, "chunks must be float32"))?;
    Ok((arr.shape[0], data))
}

fn encode_all(model: &M2Tok<'_>, n: usize, chunks: &[f32], threads: usize) -> Result<Vec<u32>> {
    let c = model.config();
    let (per_chunk, per_ids) = (
        c.chunk_len * ARMS * c.action_dim,
        ARMS * model.tokens_per_arm(),
    );
    let ids = Shared(std::cell::UnsafeCell::new(vec![0u32; n * per_ids]));
    parallel(model, n, threads, |m, ws, i, count| {
        // SAFETY: chunks i .. i + count are handled by exactly one worker.
        let out = unsafe { ids.slice(i * per_ids, count * per_ids) };
        m.encode_chunks(ws, &chunks[i * per_chunk..(i + count) * per_chunk], out)
    })?;
    Ok(ids.0.into_inner())
}

fn decode_all(model: &M2Tok<'_>, n: usize, ids: &[u32], threads: usize) -> Result<Vec<f32>> {
    let c = model.config();
    let (per_chunk, per_ids) = (
        c.chunk_len * ARMS * c.action_dim,
        ARMS * model.tokens_per_arm(),
    );
    let out = Shared(std::cell::UnsafeCell::new(vec![0.0f32; n * per_chunk]));
    parallel(model, n, threads, |m, ws, i, count| {
        // SAFETY: chunks i .. i + count are handled by exactly one worker.
        let o = unsafe { out.slice(i * per_chunk, count * per_chunk) };
        m.decode_chunks(ws, &ids[i * per_ids..(i + count) * per_ids], o)
    })?;
    Ok(out.0.into_inner())
}

fn run(a: Args) -> Result<()> {
    let (cmd, model_path, threads) = (a.cmd.as_str(), a.model.as_str(), a.threads);
    let files: Vec<&str> = a.files.iter().map(String::as_str).collect();
    let t0 = Instant::now();
    let file = ModelFile::open(model_path)?;
    let model = M2Tok::load(&file, Isa::detect())?;
    let c = model.config().clone();
    eprintln!(
        "loaded {model_path} in {:.1} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let per_ids = ARMS * model.tokens_per_arm();
    match (cmd, files.as_slice()) {
        ("encode", [input, output]) => {
            let (n, chunks) = load_chunks(Path::new(input), &model)?;
            let t = Instant::now();
            let ids = encode_all(&model, n, &chunks, threads)?;
            let s = t.elapsed().as_secs_f64();
            npy::write_u32(Path::new(output), &[n, per_ids], &ids)?;
            eprintln!(
                "encoded {n} chunks in {:.3} s ({:.0} chunks/s, {threads} threads)",
                s,
                n as f64 / s
            );
        }
        ("decode", [input, output]) => {
            let arr = NpyArray::read(Path::new(input))?;
            if arr.shape.len() != 2 || arr.shape[1] != per_ids {
                return Err(input_err(
                    Path::new(input),
                    format!("ids shape {:?}, expected [N, {per_ids}]", arr.shape),
                ));
            }
            let ids = arr
                .to_u32()
                .ok_or_else(|| input_err(Path::new(input), "ids must be uint32"))?;
            let n = arr.shape[0];
            let t = Instant::now();
            let out = decode_all(&model, n, &ids, threads)?;
            let s = t.elapsed().as_secs_f64();
            npy::write_f32(
                Path::new(output),
                &[n, c.chunk_len, ARMS * c.action_dim],
                &out,
            )?;
            eprintln!(
                "decoded {n} chunks in {:.3} s ({:.0} chunks/s, {threads} threads)",
                s,
                n as f64 / s
            );
        }
        ("latency", [input]) => {
            let arr = NpyArray::read(Path::new(input))?;
            if arr.shape.len() != 2 || arr.shape[1] != per_ids || arr.shape[0] == 0 {
                return Err(input_err(
                    Path::new(input),
                    format!("ids shape {:?}, expected [N > 0, {per_ids}]", arr.shape),
                ));
            }
            let ids = arr
                .to_u32()
                .ok_or_else(|| input_err(Path::new(input), "ids must be uint32"))?;
            let mut ws = model.workspace()?;
            let mut out = vec![0.0f32; c.chunk_len * ARMS * c.action_dim];
            // Warm the weights into cache as a running policy would have them.
            for chunk in ids.chunks_exact(per_ids).take(8) {
                model.decode_chunk(&mut ws, chunk, &mut out)?;
            }
            let mut us: Vec<f64> = Vec::with_capacity(arr.shape[0]);
            for chunk in ids.chunks_exact(per_ids) {
                let t = Instant::now();
                model.decode_chunk(&mut ws, chunk, &mut out)?;
                us.push(t.elapsed().as_secs_f64() * 1e6);
            }
            let s = m2tok_runtime::stats::Summary::of(&us);
            print_line(&format!(
                "{{\"chunks\": {}, \"median_us\": {:.1}, \"p99_us\": {:.1}, \"threads\": 1}}",
                s.n, s.median, s.p99
            ))?;
        }
        ("roundtrip", [input]) => {
            let (n, chunks) = load_chunks(Path::new(input), &model)?;
            let ids = encode_all(&model, n, &chunks, threads)?;
            let deltas = decode_all(&model, n, &ids, threads)?;
            let (t, a) = (c.chunk_len, c.action_dim);
            for arm in 0..ARMS {
                let (mut sum, mut max, mut cnt) = (0.0f64, 0.0f32, 0usize);
                for i in 0..n {
                    for step in 0..t {
                        for j in 0..a {
                            let at =
                                |s: usize| chunks[i * t * ARMS * a + s * ARMS * a + arm * a + j];
                            let want = at(step) - at(0);
                            let e = (deltas[i * t * ARMS * a + step * ARMS * a + arm * a + j]
                                - want)
                                .abs();
                            sum += e as f64;
                            max = max.max(e);
                            cnt += 1;
                        }
                    }
                }
                print_line(&format!(
                    "arm {arm}: mean L1 {:.6}, max {:.6} over {n} chunks",
                    sum / cnt.max(1) as f64,
                    max
                ))?;
            }
        }
        // parse() admits only the commands above with their argument counts.
        _ => {
            return Err(RuntimeError::input(
                "command line",
                format!("{cmd} {files:?}"),
            ));
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    cli::main("m2tok-tokenize", USAGE, parse, run)
}
