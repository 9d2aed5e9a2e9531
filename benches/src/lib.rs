//! Shared pieces of the bench programs: robust timing (median of samples), this
//! machine's ceilings measured in the same run, deterministic data, and a table printer.

pub mod int8_crossover;
pub mod kernel_table;
pub mod latency;
pub mod model_flags;
pub mod spec_cost;
pub mod spec_step;

/// The fixed observation the VLA bench programs time (a 640×480 frame of hashed bytes,
/// smooth joints, 12 text ids), so their tables describe the same input.
pub struct BenchObservation {
    frame: Vec<u8>,
    qpos: Vec<f32>,
    text: Vec<u32>,
}

impl BenchObservation {
    /// Builds it.
    pub fn new() -> Self {
        BenchObservation {
            frame: (0..640 * 480 * 3)
                .map(|i| ((i * 2654435761usize) >> 13) as u8)
                .collect(),
            qpos: (0..14).map(|i| (i as f32 * 0.37).sin()).collect(),
            text: (0..12).map(|i| (7 * i) % 200).collect(),
        }
    }

    /// The policy's view of it.
    pub fn get(&self) -> m2tok_runtime::vla::Observation<'_> {
        m2tok_runtime::vla::Observation {
            frame: &self.frame,
            qpos: &self.qpos,
            text: &self.text,
        }
    }
}

impl Default for BenchObservation {
    fn default() -> Self {
        Self::new()
    }
}

/// The usage error of a bench program given no `--model`.
pub fn require_models<T>(models: &[T]) -> Result<(), m2tok_weights::cli::UsageError> {
    if models.is_empty() {
        return Err(m2tok_weights::cli::UsageError(
            "give at least one --model NAME=FILE.gguf".into(),
        ));
    }
    Ok(())
}

use std::hint::black_box;
use std::time::{Duration, Instant};

/// Median and spread of one timed operation.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    /// Median seconds per call.
    pub median: f64,
    /// 10th percentile seconds per call.
    pub p10: f64,
    /// 90th percentile seconds per call.
    pub p90: f64,
}

/// Times `f`: warms up, then takes `samples` samples of enough calls to fill about
/// `sample_time`, and reports per-call percentiles over the samples.
pub fn time(samples: usize, sample_time: Duration, mut f: impl FnMut()) -> Timing {
    let t0 = Instant::now();
    f();
    let once = t0.elapsed().max(Duration::from_nanos(50));
    let reps =
        ((sample_time.as_secs_f64() / once.as_secs_f64()).ceil() as usize).clamp(1, 1_000_000);
    for _ in 0..reps.min(3) {
        f();
    }
    let per_call: Vec<f64> = (0..samples.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                f();
            }
            t.elapsed().as_secs_f64() / reps as f64
        })
        .collect();
    let s = m2tok_runtime::stats::Summary::of(&per_call);
    Timing {
        median: s.median,
        p10: s.p10,
        p90: s.p90,
    }
}

/// Deterministic values in [-1, 1).
pub fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Read bandwidth (bytes/s) with `threads` threads: each sums its part of a buffer much
/// larger than the last-level cache.
pub fn read_bandwidth(bytes: usize, threads: usize) -> f64 {
    let isa = m2tok_kernels::Isa::detect();
    let buf = values(bytes / 4, 1);
    let mut pool = m2tok_kernels::pool::ThreadPool::new(threads).expect("spawn threads");
    let t = time(5, Duration::from_millis(300), || {
        let job = |i: usize| {
            let r = m2tok_kernels::pool::split_range(buf.len(), threads, 16, i);
            black_box(m2tok_kernels::elementwise::sum(isa, black_box(&buf[r])));
        };
        pool.run(&job).expect("no panics");
    });
    buf.len() as f64 * 4.0 / t.median
}

/// Copy bandwidth (bytes read + written per second) with `copy_from_slice`.
pub fn copy_bandwidth(bytes: usize) -> f64 {
    let src = values(bytes / 4, 2);
    let mut dst = vec![0.0f32; src.len()];
    let t = time(5, Duration::from_millis(300), || {
        dst.copy_from_slice(black_box(&src));
        black_box(&dst);
    });
    2.0 * src.len() as f64 * 4.0 / t.median
}

/// Peak f32 FLOP/s of one core for `isa`: register-only FMA chains, no memory traffic.
pub fn peak_flops(isa: m2tok_kernels::Isa) -> f64 {
    use m2tok_kernels::probe;
    let iters = 1 << 18;
    let t = time(7, Duration::from_millis(100), || {
        black_box(probe::fma_peak(isa, black_box(iters)));
    });
    (iters * probe::FMA_CHAINS * probe::lanes(isa) * 2) as f64 / t.median
}

/// Peak int8 operations per second of one core's `vpdpbusd` (register-only chains), and
/// peak FLOP/s of its `vdpbf16ps`; `None` for what `isa` does not have.
pub fn peak_dot_ops(isa: m2tok_kernels::Isa) -> (Option<f64>, Option<f64>) {
    use m2tok_kernels::probe;
    let iters = 1 << 18;
    // Operations per second of `run(iters)`, if `run(1)` says the instruction exists
    // (its result goes through `black_box`, so the chains are kept).
    let rate = |ops_per_instr: usize, run: &dyn Fn(usize) -> Option<f64>| {
        run(1).map(|_| {
            let t = time(7, Duration::from_millis(100), || {
                black_box(run(black_box(iters)));
            });
            (iters * probe::FMA_CHAINS * ops_per_instr) as f64 / t.median
        })
    };
    (
        rate(probe::DOT_OPS_PER_INSTR[0], &|i| {
            probe::vnni_peak(isa, i).map(f64::from)
        }),
        rate(probe::DOT_OPS_PER_INSTR[1], &|i| {
            probe::bf16_peak(isa, i).map(f64::from)
        }),
    )
}

/// Peak int8 operations per second of one core's AVX-VNNI `vpdpbusd` on 256-bit vectors
/// (register-only chains); `None` where `isa` does not have it.
pub fn peak_avx_vnni_ops(isa: m2tok_kernels::Isa) -> Option<f64> {
    use m2tok_kernels::probe;
    probe::avx_vnni_peak(isa, 1)?;
    let iters = 1 << 18;
    let t = time(7, Duration::from_millis(100), || {
        black_box(probe::avx_vnni_peak(isa, black_box(iters)));
    });
    Some((iters * probe::FMA_CHAINS * probe::DOT_OPS_PER_INSTR[0] / 2) as f64 / t.median)
}

/// Peak int8 operations per second of one core's AVX2 many-row steps (the Q8_0 sign
/// form, the Q4_0 16-bit form: [`m2tok_kernels::probe::maddubs_peak`]); `None` unless
/// `isa` is an AVX2 token.
pub fn peak_maddubs_ops(isa: m2tok_kernels::Isa) -> Option<(f64, f64)> {
    use m2tok_kernels::probe;
    probe::maddubs_peak(isa, 1, false)?;
    let iters = 1 << 18;
    let rate = |q4: bool| {
        let t = time(7, Duration::from_millis(100), || {
            black_box(probe::maddubs_peak(isa, black_box(iters), q4));
        });
        (iters * probe::FMA_CHAINS * probe::MADDUBS_OPS_PER_STEP) as f64 / t.median
    };
    Some((rate(false), rate(true)))
}

/// FLOP/s of the AMX BF16 product on weights packed at load, on `threads` threads, with
/// operands in cache (a SigLIP-sized 256×1152→1152 product repeated): the rate the
/// tile loads allow, a ceiling for prefill-sized products. `None` without AMX.
pub fn amx_ceiling(threads: usize) -> Option<f64> {
    use m2tok_kernels::matmul::{Matrix, amx};
    if !amx::is_available() {
        return None;
    }
    let (m, n, k) = (256, 1152, 1152);
    let isa = m2tok_kernels::Isa::detect();
    let w: Vec<f32> = (0..n * k)
        .map(|i| ((i * 7919) % 997) as f32 / 997.0 - 0.5)
        .collect();
    let x: Vec<f32> = (0..m * k)
        .map(|i| ((i * 104_729) % 991) as f32 / 991.0 - 0.5)
        .collect();
    let mut pool = m2tok_kernels::pool::ThreadPool::new(threads).ok()?;
    let packed =
        amx::PackedWeights::pack(m2tok_kernels::Par::Seq, isa, &Matrix::f32(&w, n, k).ok()?)
            .ok()?;
    let mut scratch = vec![0u16; amx::packed_scratch_len(m, k)];
    let mut y = vec![0.0; m * n];
    let t = time(9, Duration::from_millis(200), || {
        amx::matmul(
            m2tok_kernels::Par::Pool(&mut pool),
            isa,
            amx::AmxWeights::Packed(&packed),
            black_box(&x),
            m,
            None,
            &mut y,
            &mut scratch,
        )
        .expect("shapes");
        black_box(&y);
    });
    Some(2.0 * (m * n * k) as f64 / t.median)
}

/// A text table printed in Markdown form.
#[derive(Default)]
pub struct Table {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    /// A table with these column names.
    pub fn new(cols: &[&str]) -> Self {
        Table {
            header: cols.iter().map(|s| s.to_string()).collect(),
            rows: Vec::new(),
        }
    }
    /// Appends a row.
    pub fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }
    /// Markdown text of the table.
    pub fn render(&self) -> String {
        let mut w: Vec<usize> = self.header.iter().map(|h| h.len()).collect();
        for r in &self.rows {
            for (i, c) in r.iter().enumerate() {
                if i < w.len() {
                    w[i] = w[i].max(c.len());
                }
            }
        }
        let line = |cells: &[String]| -> String {
            let parts: Vec<String> = cells
                .iter()
                .enumerate()
                .map(|(i, c)| format!("{:<width$}", c, width = w[i]))
                .collect();
            format!("| {} |\n", parts.join(" | "))
        };
        let mut s = line(&self.header);
        s += &format!(
            "|{}|\n",
            w.iter()
                .map(|&n| "-".repeat(n + 2))
                .collect::<Vec<_>>()
                .join("|")
        );
        for r in &self.rows {
            s += &line(r);
        }
        s
    }
}

/// Formats seconds with a unit that keeps three significant digits.
pub fn fmt_time(s: f64) -> String {
    if s >= 1.0 {
        format!("{s:.2} s")
    } else if s >= 1e-3 {
        format!("{:.3} ms", s * 1e3)
    } else {
        format!("{:.2} µs", s * 1e6)
    }
}
