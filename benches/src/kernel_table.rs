//! Kernel benchmark table: every kernel on the real model shapes, scalar twin vs each
//! SIMD path, verified against the twin before it is timed, with this machine's
//! ceilings (read and copy bandwidth, register-only FMA peak, a large F32 product)
//! measured in the same run.
//!
//! `cargo run --release -p m2tok-benches --bin kernels [-- --quick | --verify] [--out FILE]`
//!
//! A row whose SIMD error against its twin exceeds its bound fails the run (exit code 1)
//! after the table is printed. `--verify` checks every row once with meaningless timings
//! (CI runs it).

use crate::{Table, Timing, fmt_time, time, values};
use m2tok_kernels::attention::{self, AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::codebook::{self, CodebookShape};
use m2tok_kernels::conv::{self, Conv1dShape};
use m2tok_kernels::dtype::{
    BlockQ4_0, BlockQ8_0, QK, f32_to_bf16, quantize_row_q4_0, quantize_row_q8_0,
};
use m2tok_kernels::matmul::{self, amx, bf16dot};
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{
    DType, Isa, IsaKind, Matrix, WeightData, activation, elementwise, norm, rope, softmax,
};
use m2tok_weights::cli::{self, Arg, Command, Parser, UsageError};
use std::hint::black_box;
use std::time::Duration;

/// The largest relative error a SIMD kernel may show against its scalar twin: both
/// accumulate in f32 and differ only in summation order, which over these shapes (≤ 152k
/// terms) measured ≤ 2e-6; 1e-5 leaves a 5× margin, and a real fault (a wrong scale, a
/// dropped tail, a swapped lane) is ≥ 1e-3. Exact kernels (codebook search, conversions,
/// residual add) measured 0 and stay far below it.
const TWIN_BOUND: f64 = 1e-5;
/// AMX multiplies bf16-rounded operands (≤ 2^-8 relative each) against the f32 product:
/// measured ~4e-3, bounded at 3e-2.
const AMX_BOUND: f64 = 3e-2;

struct Ctx {
    quick: bool,
    /// `--verify`: every row checked once against its twin, timings meaningless (CI).
    verify: bool,
    read_bw: f64,
    peak: f64,
    isas: Vec<Isa>,
    table: Table,
    /// Rows whose verification failed: the run exits non-zero after printing the table.
    failures: Vec<String>,
}

impl Ctx {
    /// Records a failure unless `err ≤ bound` (NaN fails).
    fn verify(&mut self, what: &str, err: f64, bound: f64) {
        if err.is_nan() || err > bound {
            self.failures
                .push(format!("{what}: max rel err {err:.2e} exceeds {bound:.0e}"));
        }
    }
}

impl Ctx {
    fn samples(&self) -> usize {
        if self.verify {
            1
        } else if self.quick {
            3
        } else {
            11
        }
    }
    fn sample_time(&self) -> Duration {
        Duration::from_millis(if self.verify {
            0
        } else if self.quick {
            20
        } else {
            60
        })
    }
    fn t(&self, f: impl FnMut()) -> Timing {
        time(self.samples(), self.sample_time(), f)
    }
    /// One scalar run is enough for slow references.
    fn t_slow(&self, mut f: impl FnMut()) -> Timing {
        if self.verify {
            // One call: `--verify` needs the twin's output, not its time (the timing
            // helper's warm-up would triple the slowest part of CI's run).
            let t = std::time::Instant::now();
            f();
            let s = t.elapsed().as_secs_f64();
            return Timing {
                median: s,
                p10: s,
                p90: s,
            };
        }
        time(if self.quick { 1 } else { 3 }, Duration::ZERO, f)
    }
}

/// Owned storage of a weight matrix in one type.
pub(crate) enum Store {
    F32(Vec<f32>),
    U16(Vec<u16>, DType),
    Q8(Vec<BlockQ8_0>),
    Q4(Vec<BlockQ4_0>),
}

impl Store {
    /// `vals` (rows of `cols` values) stored as `dtype`.
    pub(crate) fn new(dtype: DType, vals: &[f32], cols: usize) -> Store {
        match dtype {
            DType::F32 => Store::F32(vals.to_vec()),
            DType::BF16 => Store::U16(vals.iter().map(|&v| f32_to_bf16(v)).collect(), dtype),
            DType::F16 => Store::U16(
                vals.iter()
                    .map(|&v| m2tok_kernels::dtype::f32_to_f16(v))
                    .collect(),
                dtype,
            ),
            DType::Q8_0 => {
                let mut b = vec![BlockQ8_0 { d: 0, qs: [0; QK] }; vals.len() / QK];
                for (r, row) in vals.chunks_exact(cols).enumerate() {
                    quantize_row_q8_0(row, &mut b[r * cols / QK..(r + 1) * cols / QK]);
                }
                Store::Q8(b)
            }
            DType::Q4_0 => {
                let mut b = vec![
                    BlockQ4_0 {
                        d: 0,
                        qs: [0; QK / 2]
                    };
                    vals.len() / QK
                ];
                for (r, row) in vals.chunks_exact(cols).enumerate() {
                    quantize_row_q4_0(row, &mut b[r * cols / QK..(r + 1) * cols / QK]);
                }
                Store::Q4(b)
            }
        }
    }
    /// The stored matrix as `rows × cols`.
    pub(crate) fn matrix(&self, rows: usize, cols: usize) -> Matrix<'_> {
        let d = match self {
            Store::F32(v) => WeightData::F32(v),
            Store::U16(v, DType::BF16) => WeightData::Bf16(v),
            Store::U16(v, _) => WeightData::F16(v),
            Store::Q8(v) => WeightData::Q8_0(v),
            Store::Q4(v) => WeightData::Q4_0(v),
        };
        Matrix::new(d, rows, cols).expect("bench shapes are valid")
    }
}

/// Largest absolute difference over the largest magnitude of `want`.
pub(crate) fn max_rel_err(got: &[f32], want: &[f32]) -> f64 {
    let scale = want
        .iter()
        .fold(0.0f64, |m, &v| m.max(v.abs() as f64))
        .max(1e-30);
    got.iter()
        .zip(want)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(0.0, f64::max)
        / scale
}

fn gfs(flops: f64, t: f64) -> String {
    format!("{:.1}", flops / t / 1e9)
}

/// Adds a row for a kernel timed on every ISA, verified against the scalar output.
#[allow(clippy::too_many_arguments)]
fn row(
    ctx: &mut Ctx,
    kernel: &str,
    shape: &str,
    flops: f64,
    bytes: f64,
    scalar: Timing,
    simd: &[(Isa, Timing, f64)],
    note: &str,
) {
    let mut cells = vec![
        kernel.to_string(),
        shape.to_string(),
        fmt_time(scalar.median),
    ];
    let get = |k: IsaKind| simd.iter().find(|(i, _, _)| i.kind() == k);
    for k in [IsaKind::Avx2, IsaKind::Avx512] {
        cells.push(get(k).map_or("-".into(), |(_, t, _)| fmt_time(t.median)));
    }
    for (isa, _, e) in simd {
        ctx.verify(
            &format!("{kernel} {shape} ({})", isa.name()),
            *e,
            TWIN_BOUND,
        );
    }
    let best = simd.iter().min_by(|a, b| a.1.median.total_cmp(&b.1.median));
    // The row shows the worst ISA's error: every one was verified above.
    let err = simd.iter().map(|s| s.2).fold(0.0, f64::max);
    let bt = best.map_or(scalar.median, |(_, t, _)| t.median);
    cells.push(format!("{:.1}×", scalar.median / bt));
    cells.push(if flops > 0.0 {
        gfs(flops, bt)
    } else {
        "-".into()
    });
    cells.push(if bytes > 0.0 {
        format!("{:.1}", bytes / bt / 1e9)
    } else {
        "-".into()
    });
    // Ratio to the binding ceiling: bandwidth floor for streaming kernels, FMA peak else.
    let floor = (bytes / ctx.read_bw).max(flops / ctx.peak);
    cells.push(format!("{:.2}", bt / floor));
    cells.push(format!("{err:.1e}"));
    cells.push(note.to_string());
    ctx.table.row(cells);
}

/// Decode-sized products with int8-quantized activations (Q8_0/Q4_0 weights), each vector
/// family's best int8 kernel, cold as [`matvec_cold`]; verified against the int8 scalar
/// twin, and the note gives the kernels, the activation quantization's own time, the
/// fastest kernel hot and on 2 threads, and the distance to f32 activations.
fn matvec_int8_cold(ctx: &mut Ctx, dtype: DType, n: usize, k: usize, label: &str) {
    use m2tok_kernels::matmul::int8::{self, ActLayout, Int8Kernel, QuantizedActs, acts_len};
    let vals = values(n * k, 3);
    let x = values(k, 4);
    let one = Store::new(dtype, &vals, k);
    let w = one.matrix(n, k);
    let Some(layout) = ActLayout::for_weights(&w) else {
        return;
    };
    let (nq, nl) = acts_len(1, k);
    let (mut qs, mut corr, mut scale) = (vec![0i8; nq], vec![0i32; nl], vec![0f32; nl]);
    let tq = ctx.t(|| {
        let mut a = QuantizedActs {
            qs: &mut qs,
            corr: &mut corr,
            scale: &mut scale,
        };
        int8::quantize(Isa::detect(), layout, black_box(&x), 1, k, &mut a).expect("shapes");
    });
    let acts = QuantizedActs {
        qs: &mut qs,
        corr: &mut corr,
        scale: &mut scale,
    };
    let mut want = vec![0.0; n];
    let scalar =
        ctx.t_slow(|| int8::scalar::matmul(&w, &acts, 1, None, &mut want).expect("shapes"));
    let mut f32_acts = vec![0.0; n];
    matmul::matmul(
        m2tok_kernels::Par::Seq,
        Isa::best(),
        &w,
        &x,
        1,
        None,
        &mut f32_acts,
    )
    .expect("shapes");
    let vs_f32 = max_rel_err(&want, &f32_acts);
    let pool_w = cold_copies(ctx, dtype, &vals, k, w.bytes());
    let copies = pool_w.len();
    let mut y = vec![0.0; n];
    let mut simd = Vec::new();
    let mut kernels = Vec::new();
    for isa in [IsaKind::Avx2, IsaKind::Avx512, IsaKind::Neon]
        .into_iter()
        .filter_map(Isa::new)
    {
        int8::matmul(m2tok_kernels::Par::Seq, isa, &w, &acts, 1, None, &mut y).expect("shapes");
        let err = max_rel_err(&y, &want);
        let mut i = 0;
        let t = ctx.t(|| {
            let m = pool_w[i % copies].matrix(n, k);
            i += 1;
            int8::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                &m,
                black_box(&acts),
                1,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        kernels.push(Int8Kernel::for_isa(isa).name());
        simd.push((isa, t, err));
    }
    let mut note = format!("int8 activations; vs f32 activations {vs_f32:.1e}");
    if let Some(&(best, ..)) = simd.iter().min_by(|a, b| a.1.median.total_cmp(&b.1.median)) {
        let th = ctx.t(|| {
            int8::matmul(
                m2tok_kernels::Par::Seq,
                best,
                &w,
                black_box(&acts),
                1,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        let mut pool = ThreadPool::new(2).expect("spawn a worker thread");
        let mut i = 0;
        let t2 = ctx.t(|| {
            let m = pool_w[i % copies].matrix(n, k);
            i += 1;
            int8::matmul(
                m2tok_kernels::Par::Pool(&mut pool),
                best,
                &m,
                black_box(&acts),
                1,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        let floor = w.bytes() as f64 / ctx.read_bw;
        note = format!(
            "int8 activations ({}), cold; quantize x {}; {} hot {}; 2 threads cold {} = {:.2}× floor; vs f32 activations {vs_f32:.1e}",
            kernels.join(", "),
            fmt_time(tq.median),
            Int8Kernel::for_isa(best).name(),
            fmt_time(th.median),
            fmt_time(t2.median),
            t2.median / floor
        );
    }
    row(
        ctx,
        &format!("matvec {} × int8", dtype.name()),
        &format!("{label} 1×{k}→{n}"),
        2.0 * (n * k) as f64,
        w.bytes() as f64,
        scalar,
        &simd,
        &note,
    );
}

/// Copies of one weight whose total is larger than the LLC, cycled by the cold timings
/// so every timed call reads its weight from DRAM.
fn cold_copies(ctx: &Ctx, dtype: DType, vals: &[f32], k: usize, bytes: usize) -> Vec<Store> {
    let pool_bytes: usize = if ctx.verify {
        0
    } else if ctx.quick {
        600 << 20
    } else {
        1200 << 20
    };
    let copies = (pool_bytes / bytes.max(1)).max(2);
    (0..copies).map(|_| Store::new(dtype, vals, k)).collect()
}

/// Decode-sized products: one token through a weight that is not in any cache (a pool of
/// copies larger than the LLC is cycled), as in a real decode step.
fn matvec_cold(ctx: &mut Ctx, dtype: DType, n: usize, k: usize, label: &str) {
    let vals = values(n * k, 3);
    let x = values(k, 4);
    let one = Store::new(dtype, &vals, k);
    let w = one.matrix(n, k);
    let mut want = vec![0.0; n];
    let scalar = ctx.t_slow(|| matmul::scalar::matmul(&w, &x, 1, None, &mut want));
    let pool_w = cold_copies(ctx, dtype, &vals, k, w.bytes());
    let copies = pool_w.len();
    let mut y = vec![0.0; n];
    let mut simd = Vec::new();
    let mut hot = Vec::new();
    for &isa in &ctx.isas {
        matmul::matvec(m2tok_kernels::Par::Seq, isa, &w, &x, None, &mut y).expect("shapes");
        let err = max_rel_err(&y, &want);
        let mut i = 0;
        let t = ctx.t(|| {
            let m = pool_w[i % copies].matrix(n, k);
            i += 1;
            matmul::matvec(
                m2tok_kernels::Par::Seq,
                isa,
                &m,
                black_box(&x),
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        let th = ctx.t(|| {
            matmul::matvec(
                m2tok_kernels::Par::Seq,
                isa,
                &w,
                black_box(&x),
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        simd.push((isa, t, err));
        hot.push(th);
    }
    let hot_best = hot.iter().map(|t| t.median).fold(f64::INFINITY, f64::min);
    // Two threads on the one physical core: same compute, more loads in flight.
    let best = Isa::best();
    let mut pool = ThreadPool::new(2).expect("spawn a worker thread");
    let mut i = 0;
    let t2 = ctx.t(|| {
        let m = pool_w[i % copies].matrix(n, k);
        i += 1;
        matmul::matmul(
            m2tok_kernels::Par::Pool(&mut pool),
            best,
            &m,
            black_box(&x),
            1,
            None,
            &mut y,
        )
        .expect("shapes");
        black_box(&y);
    });
    let floor = w.bytes() as f64 / ctx.read_bw;
    let note = format!(
        "cold (weights from DRAM); hot {}; 2 threads cold {} = {:.2}× floor",
        fmt_time(hot_best),
        fmt_time(t2.median),
        t2.median / floor
    );
    row(
        ctx,
        &format!("matvec {}", dtype.name()),
        &format!("{label} 1×{k}→{n}"),
        2.0 * (n * k) as f64,
        w.bytes() as f64,
        scalar,
        &simd,
        &note,
    );
}

/// `y = x · wᵀ` through AMX, for timing (the result stays observable).
fn amx_product(
    par: m2tok_kernels::Par<'_>,
    isa: Isa,
    w: amx::AmxWeights<'_>,
    x: &[f32],
    m: usize,
    y: &mut [f32],
    scratch: &mut [u16],
) {
    amx::matmul(par, isa, w, black_box(x), m, None, y, scratch).expect("shapes");
    black_box(&*y);
}

/// Many-row products with int8 activations (Q8_0/Q4_0 weights), each vector family's
/// int8 kernel against the int8 twin; the note gives the kernels, the quantization's own
/// time, the ratio to the f32 packed kernel of the same family (same run), the fastest
/// on 2 threads, whether the paths table uses it ([`int8::gemm_pays`]) and the distance
/// to f32 activations.
fn matmul_int8_prefill(ctx: &mut Ctx, dtype: DType, m: usize, n: usize, k: usize, label: &str) {
    use m2tok_kernels::matmul::int8;
    let vals = values(n * k, 5);
    let x = values(m * k, 6);
    let st = Store::new(dtype, &vals, k);
    let w = st.matrix(n, k);
    let (nq, nd) = int8::gemm_acts_len(m, k);
    let (mut qs, mut d) = (vec![0i8; nq], vec![0f32; nd]);
    let tq = ctx.t(|| {
        int8::quantize_blocks(Isa::detect(), black_box(&x), m, k, &mut qs, &mut d).expect("shapes")
    });
    let mut want = vec![0.0; m * n];
    let scalar = ctx.t_slow(|| int8::scalar_gemm(&w, &qs, &d, m, None, &mut want).expect("shapes"));
    let mut f32_acts = vec![0.0; m * n];
    matmul::matmul(
        m2tok_kernels::Par::Seq,
        Isa::best(),
        &w,
        &x,
        m,
        None,
        &mut f32_acts,
    )
    .expect("shapes");
    let vs_f32 = max_rel_err(&want, &f32_acts);
    let mut y = vec![0.0; m * n];
    let mut simd = Vec::new();
    let mut parts = Vec::new();
    for &isa in &ctx.isas {
        int8::gemm(m2tok_kernels::Par::Seq, isa, &w, &qs, &d, m, None, &mut y).expect("shapes");
        let err = max_rel_err(&y, &want);
        let t = ctx.t(|| {
            int8::gemm(
                m2tok_kernels::Par::Seq,
                isa,
                &w,
                black_box(&qs),
                &d,
                m,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        let tf = ctx.t(|| {
            matmul::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                &w,
                black_box(&x),
                m,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        parts.push(format!(
            "{} {:.2}× f32 FMA{}",
            int8::gemm_kernel(isa).name(),
            tf.median / t.median,
            if int8::gemm_pays(isa) {
                " (used)"
            } else {
                " (not used)"
            }
        ));
        simd.push((isa, t, err));
    }
    let mut note = format!(
        "int8 activations: {}; quantize x {}; vs f32 activations {vs_f32:.1e}",
        parts.join(", "),
        fmt_time(tq.median)
    );
    if let Some(&(best, ..)) = simd.iter().min_by(|a, b| a.1.median.total_cmp(&b.1.median)) {
        let mut pool = ThreadPool::new(2).expect("threads");
        let t2 = ctx.t(|| {
            int8::gemm(
                (&mut pool).into(),
                best,
                &w,
                black_box(&qs),
                &d,
                m,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        note.push_str(&format!("; 2 threads {}", fmt_time(t2.median)));
    }
    row(
        ctx,
        &format!("matmul {} × int8", dtype.name()),
        &format!("{label} {m}×{k}→{n}"),
        2.0 * (m * n * k) as f64,
        w.bytes() as f64,
        scalar,
        &simd,
        &note,
    );
}

fn matmul_prefill(ctx: &mut Ctx, dtype: DType, m: usize, n: usize, k: usize, label: &str) {
    let vals = values(n * k, 5);
    let x = values(m * k, 6);
    let st = Store::new(dtype, &vals, k);
    let w = st.matrix(n, k);
    let mut want = vec![0.0; m * n];
    let scalar = ctx.t_slow(|| matmul::scalar::matmul(&w, &x, m, None, &mut want));
    let mut y = vec![0.0; m * n];
    let mut simd = Vec::new();
    for &isa in &ctx.isas {
        matmul::matmul(m2tok_kernels::Par::Seq, isa, &w, &x, m, None, &mut y).expect("shapes");
        let err = max_rel_err(&y, &want);
        let t = ctx.t(|| {
            matmul::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                &w,
                black_box(&x),
                m,
                None,
                &mut y,
            )
            .expect("shapes");
            black_box(&y);
        });
        simd.push((isa, t, err));
    }
    let flops = 2.0 * (m * n * k) as f64;
    let mut note = "packed f32 FMA".to_string();
    if amx::is_available() {
        let isa = Isa::detect();
        // One AMX product of this shape into `y` (the five calls differ only in threads,
        // weights and buffers).
        let run = |par: m2tok_kernels::Par<'_>,
                   w: amx::AmxWeights<'_>,
                   y: &mut [f32],
                   s: &mut [u16]| { amx_product(par, isa, w, &x, m, y, s) };
        let seq = || m2tok_kernels::Par::Seq;
        let mut scratch = vec![0u16; amx::scratch_len(m, k, 1)];
        run(seq(), amx::AmxWeights::Expand(&w), &mut y, &mut scratch);
        let err = max_rel_err(&y, &want);
        let t = ctx.t(|| run(seq(), amx::AmxWeights::Expand(&w), &mut y, &mut scratch));
        let mut pool = ThreadPool::new(2).expect("threads");
        let mut scratch2 = vec![0u16; amx::scratch_len(m, k, 2)];
        let t2 = ctx.t(|| {
            run(
                (&mut pool).into(),
                amx::AmxWeights::Expand(&w),
                &mut y,
                &mut scratch2,
            )
        });
        // Weights packed once at load: the same tiles without the per-call expansion.
        let packed = amx::PackedWeights::pack(seq(), isa, &w).expect("AMX available");
        let mut scratch3 = vec![0u16; amx::packed_scratch_len(m, k)];
        let mut yp = vec![0.0; m * n];
        run(
            (&mut pool).into(),
            amx::AmxWeights::Packed(&packed),
            &mut yp,
            &mut scratch3,
        );
        assert!(
            yp.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()),
            "packed AMX product differs from the per-call one"
        );
        let tp = ctx.t(|| {
            run(
                (&mut pool).into(),
                amx::AmxWeights::Packed(&packed),
                &mut yp,
                &mut scratch3,
            )
        });
        ctx.verify(
            &format!("{label} {m}×{k}→{n} {dtype:?} (AMX)"),
            err,
            AMX_BOUND,
        );
        note = format!(
            "AMX bf16: {} = {} GFLOP/s (2 threads {} = {}; weights packed at load, 2 threads {} = {}), err {err:.1e} (bf16 operands)",
            fmt_time(t.median),
            gfs(flops, t.median),
            fmt_time(t2.median),
            gfs(flops, t2.median),
            fmt_time(tp.median),
            gfs(flops, tp.median)
        );
    }
    let isa = Isa::detect();
    if dtype == DType::BF16 && bf16dot::is_available(isa) {
        let mut scratch = vec![0u16; bf16dot::scratch_len(m, k)];
        let mut twin = vec![0.0; m * n];
        bf16dot::scalar_matmul(&w, &x, m, None, &mut twin).expect("shapes");
        let seq = || m2tok_kernels::Par::Seq;
        bf16dot::matmul(seq(), isa, &w, &x, m, None, &mut y, &mut scratch).expect("shapes");
        ctx.verify(
            &format!("{label} {m}×{k}→{n} vdpbf16ps against its twin"),
            max_rel_err(&y, &twin),
            1e-5,
        );
        let err = max_rel_err(&y, &want);
        ctx.verify(&format!("{label} {m}×{k}→{n} vdpbf16ps"), err, AMX_BOUND);
        let t = ctx.t(|| {
            bf16dot::matmul(seq(), isa, &w, black_box(&x), m, None, &mut y, &mut scratch)
                .expect("shapes");
            black_box(&y);
        });
        let mut pool = ThreadPool::new(2).expect("threads");
        let t2 = ctx.t(|| {
            bf16dot::matmul(
                (&mut pool).into(),
                isa,
                &w,
                &x,
                m,
                None,
                &mut y,
                &mut scratch,
            )
            .expect("shapes")
        });
        note.push_str(&format!(
            "; vdpbf16ps: {} = {} GFLOP/s (2 threads {} = {}), err {err:.1e} (bf16 activations)",
            fmt_time(t.median),
            gfs(flops, t.median),
            fmt_time(t2.median),
            gfs(flops, t2.median),
        ));
    }
    row(
        ctx,
        &format!("matmul {}", dtype.name()),
        &format!("{label} {m}×{k}→{n}"),
        flops,
        w.bytes() as f64,
        scalar,
        &simd,
        &note,
    );
}

/// Times one kernel on every ISA against its twin. `fast(isa, buf)` writes its result
/// into `buf`, which starts as `init` for the checked call and is then reused as it is by
/// the timed calls (in-place kernels keep transforming it), so timing allocates nothing.
#[allow(clippy::too_many_arguments)]
fn simple(
    ctx: &mut Ctx,
    kernel: &str,
    shape: &str,
    flops: f64,
    bytes: f64,
    init: Vec<f32>,
    mut twin: impl FnMut(&mut [f32]),
    mut fast: impl FnMut(Isa, &mut [f32]),
    note: &str,
) {
    let mut want = init.clone();
    twin(&mut want);
    let mut tb = init.clone();
    let scalar = ctx.t(|| twin(black_box(&mut tb)));
    let mut simd = Vec::new();
    for isa in ctx.isas.clone() {
        let mut got = init.clone();
        fast(isa, &mut got);
        let err = max_rel_err(&got, &want);
        let t = ctx.t(|| fast(isa, black_box(&mut got)));
        simd.push((isa, t, err));
    }
    row(ctx, kernel, shape, flops, bytes, scalar, &simd, note);
}

fn conv_rows(ctx: &mut Ctx) {
    for (label, shape) in [
        (
            "M²Tok resnet conv",
            Conv1dShape {
                c_in: 512,
                c_out: 1536,
                kernel: 3,
                stride: 1,
                padding: 1,
                dilation: 1,
                t_in: 4,
            },
        ),
        (
            "M²Tok down conv",
            Conv1dShape {
                c_in: 512,
                c_out: 512,
                kernel: 4,
                stride: 2,
                padding: 1,
                dilation: 1,
                t_in: 8,
            },
        ),
    ] {
        let t_out = shape.t_out().expect("valid");
        let wv = values(shape.c_out * shape.c_in * shape.kernel, 11);
        let x = values(shape.t_in * shape.c_in, 12);
        let b = values(shape.c_out, 13);
        let w = Matrix::f32(&wv, shape.c_out, shape.c_in * shape.kernel).expect("shape");
        let mut scratch = vec![0.0; shape.scratch_len()];
        let flops = 2.0 * (t_out * shape.c_out * shape.c_in * shape.kernel) as f64;
        let label = format!(
            "{label} {}→{} k{} s{} T{}",
            shape.c_in, shape.c_out, shape.kernel, shape.stride, shape.t_in
        );
        simple(
            ctx,
            "conv1d f32",
            &label,
            flops,
            (wv.len() * 4) as f64,
            vec![0.0; t_out * shape.c_out],
            |y| conv::scalar::conv1d(&shape, &x, &w, Some(&b), y),
            |isa, y| conv::conv1d(isa, &shape, &x, &w, Some(&b), y, &mut scratch).expect("shapes"),
            "im2col + matmul",
        );
    }
}

fn attention_rows(ctx: &mut Ctx) {
    let cases: [(&str, AttnShape, u8); 4] = [
        (
            "Qwen decode, 358-token cache",
            AttnShape {
                n_q: 1,
                n_kv: 358,
                heads: 14,
                kv_heads: 2,
                head_dim: 64,
            },
            1,
        ),
        (
            "Qwen prefill, causal + pad mask",
            AttnShape {
                n_q: 317,
                n_kv: 317,
                heads: 14,
                kv_heads: 2,
                head_dim: 64,
            },
            2,
        ),
        (
            "SigLIP, bidirectional",
            AttnShape {
                n_q: 256,
                n_kv: 256,
                heads: 16,
                kv_heads: 16,
                head_dim: 72,
            },
            0,
        ),
        (
            "M²Tok, bidirectional",
            AttnShape {
                n_q: 2,
                n_kv: 2,
                heads: 8,
                kv_heads: 8,
                head_dim: 256,
            },
            0,
        ),
    ];
    for (label, shape, mode) in cases {
        let q = values(shape.n_q * shape.heads * shape.head_dim, 14);
        let k = values(shape.n_kv * shape.kv_heads * shape.head_dim, 15);
        let v = values(shape.n_kv * shape.kv_heads * shape.head_dim, 16);
        let layout = KvLayout::packed(&shape);
        // The prompt's 40 text positions after <s><sot>, of which the last 30 are pads.
        let mask: Vec<bool> = (0..shape.n_kv).map(|j| !(12..42).contains(&j)).collect();
        let vis = match mode {
            0 => Visibility::All,
            1 => Visibility::Causal {
                offset: shape.n_kv - 1,
            },
            _ => Visibility::Masked {
                mask: &mask,
                causal_offset: Some(0),
            },
        };
        let scale = 1.0 / (shape.head_dim as f32).sqrt();
        let pairs = if mode == 2 {
            shape.n_q * (shape.n_q + 1) / 2
        } else {
            shape.n_q * shape.n_kv
        };
        let flops = 4.0 * (pairs * shape.heads * shape.head_dim) as f64;
        let bytes = ((k.len() + v.len()) * 4) as f64;
        let name = format!(
            "{label} ({}q/{}kv heads × {})",
            shape.heads, shape.kv_heads, shape.head_dim
        );
        let twin = |o: &mut [f32]| {
            attention::scalar::attention(
                &shape,
                &AttnInputs {
                    q: &q,
                    k: &k,
                    v: &v,
                    kv: layout,
                    vis,
                    scale,
                },
                o,
            )
        };
        simple(
            ctx,
            "attention online",
            &name,
            flops,
            bytes,
            vec![0.0; q.len()],
            twin,
            |isa, o| {
                attention::attention(
                    m2tok_kernels::Par::Seq,
                    isa,
                    &shape,
                    &AttnInputs {
                        q: &q,
                        k: &k,
                        v: &v,
                        kv: layout,
                        vis,
                        scale,
                    },
                    o,
                )
                .expect("shapes")
            },
            "running max, no scratch",
        );
        let mut scratch = vec![0.0; attention::gemm_scratch_len(&shape)];
        simple(
            ctx,
            "attention gemm",
            &name,
            flops,
            bytes,
            vec![0.0; q.len()],
            twin,
            |isa, o| {
                attention::attention_gemm(
                    isa,
                    &shape,
                    &AttnInputs {
                        q: &q,
                        k: &k,
                        v: &v,
                        kv: layout,
                        vis,
                        scale,
                    },
                    o,
                    &mut scratch,
                )
                .expect("shapes")
            },
            "Q·Kᵀ, row softmax, P·V per KV head",
        );
    }
}

fn codebook_rows(ctx: &mut Ctx, best: Isa) {
    let as_f32 = |c: &[u32], o: &mut [f32]| o.iter_mut().zip(c).for_each(|(o, &c)| *o = c as f32);
    for batch in [2usize, 256] {
        let shape = CodebookShape {
            batch,
            heads: 8,
            codes: 256,
            dim: 256,
        };
        let mut books = values(8 * 256 * 256, 17);
        codebook::l2_normalize_rows(best, &mut books, 256).expect("shape");
        let x = values(batch * 8 * 256, 18);
        let mut codes = vec![0u32; batch * 8];
        let mut scratch = vec![0.0; codebook::gemm_scratch_len(&shape)];
        let name = format!("{batch} latents × 8 heads × 256 codes × 256");
        let flops = 2.0 * (batch * 8 * 256 * 256) as f64;
        let bytes = (books.len() * 4) as f64;
        let mut twin_codes = vec![0u32; batch * 8];
        let mut twin = |o: &mut [f32]| {
            codebook::scalar::nearest_codes(&shape, &x, &books, &mut twin_codes);
            as_f32(&twin_codes, o);
        };
        simple(
            ctx,
            "nearest codes",
            &name,
            flops,
            bytes,
            vec![0.0; batch * 8],
            &mut twin,
            |isa, o| {
                codebook::nearest_codes(isa, &shape, &x, &books, &mut codes).expect("shapes");
                as_f32(&codes, o);
            },
            "dot per code; err = index mismatch",
        );
        simple(
            ctx,
            "nearest codes gemm",
            &name,
            flops,
            bytes,
            vec![0.0; batch * 8],
            &mut twin,
            |isa, o| {
                codebook::nearest_codes_gemm(isa, &shape, &x, &books, &mut codes, &mut scratch)
                    .expect("shapes");
                as_f32(&codes, o);
            },
            "U·Zᵀ per head; err = index mismatch",
        );
    }
}

fn pointwise_rows(ctx: &mut Ctx) {
    let (rows, d) = (317, 896);
    let x = values(rows * d, 19);
    let w = values(d, 20);
    let zeros = vec![0.0; rows * d];
    simple(
        ctx,
        "rmsnorm",
        "317 × 896",
        3.0 * (rows * d) as f64,
        (rows * d * 8) as f64,
        zeros.clone(),
        |o| norm::scalar::rmsnorm(&x, &w, 1e-6, o),
        |isa, o| norm::rmsnorm(isa, &x, &w, 1e-6, o).expect("shapes"),
        "",
    );
    let xl = values(256 * 1152, 22);
    let wl = values(1152, 23);
    let bl = values(1152, 24);
    simple(
        ctx,
        "layernorm",
        "256 × 1152",
        6.0 * (256 * 1152) as f64,
        (256 * 1152 * 8) as f64,
        vec![0.0; xl.len()],
        |o| norm::scalar::layernorm(&xl, &wl, &bl, 1e-6, o),
        |isa, o| norm::layernorm(isa, &xl, &wl, &bl, 1e-6, o).expect("shapes"),
        "",
    );
    let mut cos = vec![0.0; 317 * 32];
    let mut sin = vec![0.0; 317 * 32];
    rope::rope_tables(1e6, 64, &mut cos, &mut sin).expect("shape");
    let xr = values(317 * 14 * 64, 25);
    simple(
        ctx,
        "rope",
        "317 pos × 14 heads × 64",
        6.0 * (317 * 14 * 32) as f64,
        (xr.len() * 8) as f64,
        xr.clone(),
        |o| {
            o.chunks_exact_mut(14 * 64).enumerate().for_each(|(p, r)| {
                rope::scalar::rope(
                    r,
                    64,
                    &cos[p * 32..(p + 1) * 32],
                    &sin[p * 32..(p + 1) * 32],
                )
            })
        },
        |isa, o| {
            o.chunks_exact_mut(14 * 64).enumerate().for_each(|(p, r)| {
                rope::rope(
                    isa,
                    r,
                    64,
                    &cos[p * 32..(p + 1) * 32],
                    &sin[p * 32..(p + 1) * 32],
                )
                .expect("shapes")
            })
        },
        "in place",
    );
    let xa = values(317 * 4864, 26);
    let ua = values(317 * 4864, 27);
    simple(
        ctx,
        "swiglu",
        "317 × 4864",
        0.0,
        (xa.len() * 12) as f64,
        vec![0.0; xa.len()],
        |o| activation::scalar::swiglu(&xa, &ua, o),
        |isa, o| activation::swiglu(isa, &xa, &ua, o).expect("shapes"),
        "silu(gate)·up",
    );
    let xg = values(256 * 4304, 28);
    // Applied again and again, GELU and SiLU drive values into subnormals, which are slow
    // in hardware and never seen in a model: these rows restore the input first.
    let note = "time includes restoring the input";
    simple(
        ctx,
        "gelu tanh",
        "256 × 4304",
        0.0,
        (xg.len() * 12) as f64,
        xg.clone(),
        |o| {
            o.copy_from_slice(&xg);
            activation::scalar::gelu_tanh(o)
        },
        |isa, o| {
            o.copy_from_slice(&xg);
            activation::gelu_tanh(isa, o)
        },
        note,
    );
    let xe = &xg[..1024];
    simple(
        ctx,
        "gelu erf",
        "1 × 1024 (projector)",
        0.0,
        12.0 * 1024.0,
        xe.to_vec(),
        |o| {
            o.copy_from_slice(xe);
            activation::scalar::gelu_erf(o)
        },
        |isa, o| {
            o.copy_from_slice(xe);
            activation::gelu_erf(isa, o)
        },
        note,
    );
    simple(
        ctx,
        "silu",
        "317 × 4864",
        0.0,
        (xa.len() * 12) as f64,
        xa.clone(),
        |o| {
            o.copy_from_slice(&xa);
            activation::scalar::silu(o)
        },
        |isa, o| {
            o.copy_from_slice(&xa);
            activation::silu(isa, o)
        },
        note,
    );
    let xs: Vec<f32> = values(151_936, 29).iter().map(|v| v * 12.0).collect();
    simple(
        ctx,
        "softmax",
        "151936 (full vocab)",
        0.0,
        (xs.len() * 8) as f64,
        xs,
        softmax::scalar::softmax,
        softmax::softmax,
        "in place",
    );
    let xc = values(317 * 896, 30);
    let mut bits = vec![0u16; xc.len()];
    let mut twin_bits = vec![0u16; xc.len()];
    simple(
        ctx,
        "f32→bf16",
        "317 × 896",
        0.0,
        (xc.len() * 6) as f64,
        vec![0.0; xc.len()],
        |o| {
            elementwise::scalar::f32_to_bf16_slice(&xc, &mut twin_bits);
            o.iter_mut()
                .zip(&twin_bits)
                .for_each(|(o, &b)| *o = b as f32)
        },
        |isa, o| {
            elementwise::to_bf16(isa, &xc, &mut bits).expect("shapes");
            o[0] = bits[0] as f32;
            o[1..]
                .iter_mut()
                .zip(&bits[1..])
                .for_each(|(o, &b)| *o = b as f32)
        },
        "bit-exact; includes widening the bits for the check",
    );
    simple(
        ctx,
        "residual add",
        "317 × 896",
        xc.len() as f64,
        (xc.len() * 12) as f64,
        xc.clone(),
        |o| elementwise::scalar::add_inplace(o, &x),
        |isa, o| elementwise::add_inplace(isa, o, &x).expect("shapes"),
        "in place",
    );
}

/// The usage text (`--help`).
pub const USAGE: &str = "usage: kernels [--quick | --verify] [--only WORD] [--out FILE.md]
  --quick    fewer repetitions and smaller ceilings (a minute)
  --verify   check every row against its scalar twin once; timings meaningless (CI)
  --only W   only the sections whose name contains W (matvec, matmul, attention, crossover, ...)
  --out F    also write the table to F
exit code 1 when a row's error is over its bound
  kernels --help";

/// The kernel table's options.
pub struct Options {
    verify: bool,
    quick: bool,
    out: Option<String>,
    only: Option<String>,
}

fn parse(p: &mut Parser) -> Result<Command<Options>, UsageError> {
    let mut o = Options {
        verify: false,
        quick: false,
        out: None,
        only: None,
    };
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            Arg::Long("verify") => o.verify = true,
            Arg::Long("quick") => o.quick = true,
            Arg::Long("out") => o.out = Some(cli::string(p, "--out")?),
            Arg::Long("only") => o.only = Some(cli::string(p, "--only")?),
            other => return Err(other.unexpected().into()),
        }
    }
    o.quick |= o.verify;
    Ok(Command::Run(o))
}

/// The program: parses the process's arguments (see [`USAGE`]) and prints the table.
pub fn main() -> std::process::ExitCode {
    main_with_args(std::env::args_os().skip(1))
}

/// [`main`] on the given arguments (the `cargo bench` targets pass their own).
pub fn main_with_args(
    args: impl IntoIterator<Item = impl Into<std::ffi::OsString>>,
) -> std::process::ExitCode {
    cli::main_with_args(args, "kernels", USAGE, parse, |o| {
        run(o);
        Ok::<(), String>(())
    })
}

/// Runs the table; exits with 1 when a row is over its bound.
fn run(o: Options) {
    let Options {
        verify,
        quick,
        out,
        only,
    } = o;
    let want = |section: &str| only.as_deref().is_none_or(|o| section.contains(o));
    let isas: Vec<Isa> = Isa::all_supported().filter(|&i| i != Isa::SCALAR).collect();
    let best = Isa::best();

    eprintln!("measuring ceilings ...");
    let bw_bytes = if verify {
        64 << 20
    } else if quick {
        512 << 20
    } else {
        2 << 30
    };
    let read_bw1 = crate::read_bandwidth(bw_bytes, 1);
    let read_bw2 = crate::read_bandwidth(bw_bytes, 2);
    // The floor is the machine's: the better of one and two threads.
    let read_bw = read_bw1.max(read_bw2);
    let copy_bw = crate::copy_bandwidth(bw_bytes / 2);
    let peak = crate::peak_flops(best);
    let mut ctx = Ctx {
        quick,
        verify,
        read_bw,
        peak,
        isas,
        failures: Vec::new(),
        table: Table::new(&[
            "kernel",
            "shape",
            "scalar",
            "avx2",
            "avx512",
            "speed-up",
            "GFLOP/s",
            "GB/s",
            "× ceiling",
            "max rel err",
            "note",
        ]),
    };

    // A large F32 product: the achievable-FLOP/s ceiling for the packed kernel.
    let (gm, gn, gk) = (512, 2048, 2048);
    let gw = values(gn * gk, 9);
    let gx = values(gm * gk, 10);
    let gmat = Matrix::f32(&gw, gn, gk).expect("shape");
    let mut gy = vec![0.0; gm * gn];
    let g = ctx.t(|| {
        matmul::matmul(m2tok_kernels::Par::Seq, best, &gmat, &gx, gm, None, &mut gy)
            .expect("shapes")
    });
    let gemm_flops = 2.0 * (gm * gn * gk) as f64 / g.median;

    if want("matvec") {
        eprintln!("decode products ...");
        for dtype in [DType::F32, DType::BF16, DType::Q8_0, DType::Q4_0] {
            matvec_cold(&mut ctx, dtype, 4864, 896, "Qwen up");
            matvec_cold(&mut ctx, dtype, 896, 4864, "Qwen down");
        }
        for dtype in [DType::Q8_0, DType::Q4_0] {
            matvec_int8_cold(&mut ctx, dtype, 4864, 896, "Qwen up");
            matvec_int8_cold(&mut ctx, dtype, 896, 4864, "Qwen down");
        }
        matvec_cold(&mut ctx, DType::Q8_0, 256, 896, "one head's action logits");
        if !quick {
            matvec_cold(&mut ctx, DType::Q8_0, 151_936, 896, "Qwen full lm_head");
        }
    }
    if want("matmul") {
        eprintln!("prefill products ...");
        for dtype in [DType::F32, DType::BF16, DType::Q8_0] {
            matmul_prefill(&mut ctx, dtype, 317, 4864, 896, "Qwen up, prompt");
        }
        matmul_prefill(&mut ctx, DType::BF16, 256, 4304, 1152, "SigLIP fc1");
        matmul_prefill(&mut ctx, DType::F32, 2, 2048, 2048, "M²Tok attn");
        matmul_int8_prefill(&mut ctx, DType::Q8_0, 317, 4864, 896, "Qwen up, prompt");
        matmul_int8_prefill(&mut ctx, DType::Q4_0, 317, 4864, 896, "Qwen up, prompt");
        matmul_int8_prefill(&mut ctx, DType::Q8_0, 256, 4304, 1152, "SigLIP fc1");
    }
    if want("conv attention codebook") {
        eprintln!("conv, attention, codebook ...");
        conv_rows(&mut ctx);
        attention_rows(&mut ctx);
        codebook_rows(&mut ctx, best);
    }
    if want("pointwise") {
        eprintln!("pointwise ...");
        pointwise_rows(&mut ctx);
    }
    let mut crossover = String::new();
    if want("crossover") {
        eprintln!("int8 many-row crossover ...");
        let run = crate::int8_crossover::CrossoverRun {
            samples: ctx.samples(),
            sample_time: ctx.sample_time(),
        };
        // The crossover is a property of one profile's kernel, so it follows `M2TOK_ISA`
        // (the rows above compare every instruction set side by side instead).
        // Where the CPU has VNNI, the AVX-512 BW kernel (Skylake-class CPUs) is measured
        // too, on the same core: the token may claim less than the CPU has.
        let isa = Isa::detect();
        let mut profiles = vec![isa];
        if isa.has(m2tok_kernels::Cap::Vnni512) {
            profiles.push(isa.without(m2tok_kernels::Cap::Vnni512));
        }
        let mut texts = Vec::new();
        for p in profiles {
            let (text, failures) = crate::int8_crossover::crossover_table(p, 4864, 896, &run);
            texts.push(text);
            ctx.failures.extend(failures);
        }
        crossover = texts.join("\n\n");
    }
    let amx_line = if amx::is_available() {
        "available (probe passed in a child process)"
    } else {
        "not usable here"
    };
    let (vnni_peak, bf16_peak) = crate::peak_dot_ops(Isa::detect());
    let dot_line = |name: &str, unit: &str, v: Option<f64>| match v {
        Some(v) => format!(", {name} peak {:.0} {unit}", v / 1e9),
        None => String::new(),
    };
    let maddubs = crate::peak_maddubs_ops(Isa::detect());
    // Under an override (`M2TOK_ISA=avx2`) the profile's own FMA peak is its floor.
    let det = Isa::detect();
    let profile_fma = (det.kind() != best.kind()).then(|| crate::peak_flops(det));
    let dots = dot_line(
        &format!("FMA ({}, the profile in use)", det.kind().name()),
        "GFLOP/s",
        profile_fma,
    ) + &dot_line("vpdpbusd", "GOP/s", vnni_peak)
        + &dot_line(
            "AVX-VNNI vpdpbusd (256-bit)",
            "GOP/s",
            crate::peak_avx_vnni_ops(det),
        )
        + &dot_line("vdpbf16ps", "GFLOP/s", bf16_peak)
        + &dot_line("int8 sign form (Q8_0, AVX2)", "GOP/s", maddubs.map(|m| m.0))
        + &dot_line(
            "int8 16-bit form (Q4_0, AVX2)",
            "GOP/s",
            maddubs.map(|m| m.1),
        );
    let mut report = String::new();
    report += &format!(
        "Machine ceilings (same run): read bandwidth {:.1} GB/s (1 thread {:.1}, 2 threads {:.1}), copy bandwidth {:.1} GB/s, FMA peak ({}) {:.1} GFLOP/s{dots}, \
         F32 product {gm}×{gk}→{gn} {:.1} GFLOP/s ({:.0}% of peak); AMX-BF16 {amx_line}. Kernel columns: one thread.\n\n",
        read_bw / 1e9,
        read_bw1 / 1e9,
        read_bw2 / 1e9,
        copy_bw / 1e9,
        best.name(),
        peak / 1e9,
        gemm_flops / 1e9,
        100.0 * gemm_flops / peak
    );
    report += "Times are medians. `× ceiling` = best SIMD time ÷ max(bytes ÷ read bandwidth, flops ÷ FMA peak): 1.00 is the floor.\n\n";
    report += &ctx.table.render();
    if !crossover.is_empty() {
        report += "\n";
        report += &crossover;
    }
    if let Err(e) = m2tok_weights::cli::print_line(&report) {
        eprintln!("kernels: <stdout>: {e}");
        std::process::exit(1);
    }
    if let Some(path) = out
        && let Err(e) = std::fs::write(&path, &report)
    {
        eprintln!("kernels: cannot write {path}: {e}");
        std::process::exit(1);
    }
    if !ctx.failures.is_empty() {
        for f in &ctx.failures {
            eprintln!("kernels: FAILED: {f}");
        }
        std::process::exit(1);
    }
    eprintln!("kernels: every row verified against its scalar twin");
}
