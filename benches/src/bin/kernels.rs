//! Kernel benchmark table: every kernel on the real model shapes, scalar twin vs each
//! SIMD path, verified against the twin before it is timed, with this machine's
//! ceilings (read and copy bandwidth, register-only FMA peak, a large F32 product)
//! measured in the same run.
//!
//! `cargo run --release -p m2tok-benches --bin kernels [-- --quick] [--out FILE]`

use m2tok_benches::{Table, Timing, fmt_time, time, values};
use m2tok_kernels::attention::{self, AttnShape, KvLayout, Visibility};
use m2tok_kernels::codebook::{self, CodebookShape};
use m2tok_kernels::conv::{self, Conv1dShape};
use m2tok_kernels::dtype::{
    BlockQ4_0, BlockQ8_0, QK, f32_to_bf16, quantize_row_q4_0, quantize_row_q8_0,
};
use m2tok_kernels::matmul::{self, amx};
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{
    DType, Isa, IsaKind, Matrix, WeightData, activation, elementwise, norm, rope, softmax,
};
use std::hint::black_box;
use std::time::Duration;

struct Ctx {
    quick: bool,
    read_bw: f64,
    peak: f64,
    isas: Vec<Isa>,
    table: Table,
}

impl Ctx {
    fn samples(&self) -> usize {
        if self.quick { 3 } else { 11 }
    }
    fn sample_time(&self) -> Duration {
        Duration::from_millis(if self.quick { 20 } else { 60 })
    }
    fn t(&self, f: impl FnMut()) -> Timing {
        time(self.samples(), self.sample_time(), f)
    }
    /// One scalar run is enough for slow references.
    fn t_slow(&self, f: impl FnMut()) -> Timing {
        time(if self.quick { 1 } else { 3 }, Duration::ZERO, f)
    }
}

/// Owned storage of a weight matrix in one type.
enum Store {
    F32(Vec<f32>),
    U16(Vec<u16>, DType),
    Q8(Vec<BlockQ8_0>),
    Q4(Vec<BlockQ4_0>),
}

impl Store {
    fn new(dtype: DType, vals: &[f32], cols: usize) -> Store {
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
    fn matrix(&self, rows: usize, cols: usize) -> Matrix<'_> {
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

fn max_rel_err(got: &[f32], want: &[f32]) -> f64 {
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
    let best = simd.iter().min_by(|a, b| a.1.median.total_cmp(&b.1.median));
    let (bt, err) = best.map_or((scalar.median, 0.0), |(_, t, e)| (t.median, *e));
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

/// Decode-sized products: one token through a weight that is not in any cache (a pool of
/// copies larger than the LLC is cycled), as in a real decode step.
fn matvec_cold(ctx: &mut Ctx, dtype: DType, n: usize, k: usize, label: &str) {
    let vals = values(n * k, 3);
    let x = values(k, 4);
    let one = Store::new(dtype, &vals, k);
    let w = one.matrix(n, k);
    let mut want = vec![0.0; n];
    let scalar = ctx.t_slow(|| matmul::scalar::matmul(&w, &x, 1, None, &mut want));
    let pool_bytes: usize = if ctx.quick { 600 << 20 } else { 1200 << 20 };
    let copies = (pool_bytes / w.bytes()).max(2);
    let pool_w: Vec<Store> = (0..copies).map(|_| Store::new(dtype, &vals, k)).collect();
    let mut y = vec![0.0; n];
    let mut simd = Vec::new();
    let mut hot = Vec::new();
    for &isa in &ctx.isas {
        matmul::matvec(isa, &w, &x, None, &mut y).expect("shapes");
        let err = max_rel_err(&y, &want);
        let mut i = 0;
        let t = ctx.t(|| {
            let m = pool_w[i % copies].matrix(n, k);
            i += 1;
            matmul::matvec(isa, &m, black_box(&x), None, &mut y).expect("shapes");
            black_box(&y);
        });
        let th = ctx.t(|| {
            matmul::matvec(isa, &w, black_box(&x), None, &mut y).expect("shapes");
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
        matmul::matmul_par(&mut pool, best, &m, black_box(&x), 1, None, &mut y).expect("shapes");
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
        matmul::matmul(isa, &w, &x, m, None, &mut y).expect("shapes");
        let err = max_rel_err(&y, &want);
        let t = ctx.t(|| {
            matmul::matmul(isa, &w, black_box(&x), m, None, &mut y).expect("shapes");
            black_box(&y);
        });
        simd.push((isa, t, err));
    }
    let flops = 2.0 * (m * n * k) as f64;
    let mut note = "packed f32 FMA".to_string();
    if amx::is_available() {
        let mut scratch = vec![0u16; amx::scratch_len(m, k)];
        let isa = Isa::detect();
        amx::matmul_bf16(isa, &w, &x, m, None, &mut y, &mut scratch).expect("shapes");
        let err = max_rel_err(&y, &want);
        let t = ctx.t(|| {
            amx::matmul_bf16(isa, &w, black_box(&x), m, None, &mut y, &mut scratch)
                .expect("shapes");
            black_box(&y);
        });
        note = format!(
            "AMX bf16: {} = {} GFLOP/s, err {err:.1e} (bf16 operands)",
            fmt_time(t.median),
            gfs(flops, t.median)
        );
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

/// Times one in-place/out-of-place kernel on every ISA against its twin.
#[allow(clippy::too_many_arguments)]
fn simple(
    ctx: &mut Ctx,
    kernel: &str,
    shape: &str,
    flops: f64,
    bytes: f64,
    mut twin: impl FnMut() -> Vec<f32>,
    mut fast: impl FnMut(Isa) -> Vec<f32>,
    note: &str,
) {
    let mut want = Vec::new();
    let scalar = ctx.t(|| want = twin());
    let mut simd = Vec::new();
    for isa in ctx.isas.clone() {
        let got = fast(isa);
        let err = max_rel_err(&got, &want);
        let t = ctx.t(|| {
            black_box(fast(isa));
        });
        simd.push((isa, t, err));
    }
    row(ctx, kernel, shape, flops, bytes, scalar, &simd, note);
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let out = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1).cloned());
    // `--only WORD` runs only the sections whose name contains WORD (for quick checks).
    let only = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1).cloned());
    let want = |section: &str| only.as_deref().is_none_or(|o| section.contains(o));
    let isas: Vec<Isa> = Isa::all_supported().filter(|&i| i != Isa::SCALAR).collect();
    let best = Isa::best();

    eprintln!("measuring ceilings ...");
    let bw_bytes = if quick { 512 << 20 } else { 2 << 30 };
    let read_bw1 = m2tok_benches::read_bandwidth(bw_bytes, 1);
    let read_bw2 = m2tok_benches::read_bandwidth(bw_bytes, 2);
    // The floor is the machine's: the better of one and two threads.
    let read_bw = read_bw1.max(read_bw2);
    let copy_bw = m2tok_benches::copy_bandwidth(bw_bytes / 2);
    let peak = m2tok_benches::peak_flops(best);
    let mut ctx = Ctx {
        quick,
        read_bw,
        peak,
        isas,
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
    let g = ctx.t(|| matmul::matmul(best, &gmat, &gx, gm, None, &mut gy).expect("shapes"));
    let gemm_flops = 2.0 * (gm * gn * gk) as f64 / g.median;

    if want("matvec") {
        eprintln!("decode products ...");
        for dtype in [DType::F32, DType::BF16, DType::Q8_0, DType::Q4_0] {
            matvec_cold(&mut ctx, dtype, 4864, 896, "Qwen up");
            matvec_cold(&mut ctx, dtype, 896, 4864, "Qwen down");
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
    }
    if want("conv attention codebook") {
        eprintln!("conv, attention, codebook ...");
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
            simple(
                &mut ctx,
                "conv1d f32",
                &format!(
                    "{label} {}→{} k{} s{} T{}",
                    shape.c_in, shape.c_out, shape.kernel, shape.stride, shape.t_in
                ),
                flops,
                (wv.len() * 4) as f64,
                || {
                    let mut y = vec![0.0; t_out * shape.c_out];
                    conv::scalar::conv1d(&shape, &x, &w, Some(&b), &mut y);
                    y
                },
                |isa| {
                    let mut y = vec![0.0; t_out * shape.c_out];
                    conv::conv1d(isa, &shape, &x, &w, Some(&b), &mut y, &mut scratch)
                        .expect("shapes");
                    y
                },
                "im2col + matmul",
            );
        }

        let attn_cases: [(&str, AttnShape, u8); 4] = [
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
        for (label, shape, mode) in attn_cases {
            let q = values(shape.n_q * shape.heads * shape.head_dim, 14);
            let k = values(shape.n_kv * shape.kv_heads * shape.head_dim, 15);
            let v = values(shape.n_kv * shape.kv_heads * shape.head_dim, 16);
            let layout = KvLayout::packed(&shape);
            let mask: Vec<bool> = (0..shape.n_kv)
                .map(|j| !(2..42).contains(&j) || j < 12)
                .collect();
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
            let pairs = match mode {
                2 => shape.n_q * (shape.n_q + 1) / 2,
                _ => shape.n_q * shape.n_kv,
            };
            let flops = 4.0 * (pairs * shape.heads * shape.head_dim) as f64;
            simple(
                &mut ctx,
                "attention",
                &format!(
                    "{label} ({}q/{}kv heads × {})",
                    shape.heads, shape.kv_heads, shape.head_dim
                ),
                flops,
                ((k.len() + v.len()) * 4) as f64,
                || {
                    let mut o = vec![0.0; q.len()];
                    attention::scalar::attention(&shape, &q, &k, &v, &layout, &vis, scale, &mut o);
                    o
                },
                |isa| {
                    let mut o = vec![0.0; q.len()];
                    attention::attention(isa, &shape, &q, &k, &v, &layout, &vis, scale, &mut o)
                        .expect("shapes");
                    o
                },
                "online softmax",
            );
        }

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
            simple(
                &mut ctx,
                "nearest codes",
                &format!("{batch} latents × 8 heads × 256 codes × 256"),
                2.0 * (batch * 8 * 256 * 256) as f64,
                (books.len() * 4) as f64,
                || {
                    let mut o = vec![0u32; batch * 8];
                    codebook::scalar::nearest_codes(&shape, &x, &books, &mut o);
                    o.iter().map(|&v| v as f32).collect()
                },
                |isa| {
                    let mut o = vec![0u32; batch * 8];
                    codebook::nearest_codes(isa, &shape, &x, &books, &mut o).expect("shapes");
                    o.iter().map(|&v| v as f32).collect()
                },
                "err = index mismatch",
            );
        }
    }
    if want("pointwise") {
        eprintln!("pointwise ...");
        let (rows, d) = (317, 896);
        let x = values(rows * d, 19);
        let w = values(d, 20);
        simple(
            &mut ctx,
            "rmsnorm",
            "317 × 896",
            3.0 * (rows * d) as f64,
            (rows * d * 8) as f64,
            || {
                let mut o = vec![0.0; rows * d];
                norm::scalar::rmsnorm(&x, &w, 1e-6, &mut o);
                o
            },
            |isa| {
                let mut o = vec![0.0; rows * d];
                norm::rmsnorm(isa, &x, &w, 1e-6, &mut o).expect("shapes");
                o
            },
            "",
        );
        let xl = values(256 * 1152, 22);
        let wl = values(1152, 23);
        let bl = values(1152, 24);
        simple(
            &mut ctx,
            "layernorm",
            "256 × 1152",
            6.0 * (256 * 1152) as f64,
            (256 * 1152 * 8) as f64,
            || {
                let mut o = vec![0.0; xl.len()];
                norm::scalar::layernorm(&xl, &wl, &bl, 1e-6, &mut o);
                o
            },
            |isa| {
                let mut o = vec![0.0; xl.len()];
                norm::layernorm(isa, &xl, &wl, &bl, 1e-6, &mut o).expect("shapes");
                o
            },
            "",
        );
        let mut cos = vec![0.0; 317 * 32];
        let mut sin = vec![0.0; 317 * 32];
        rope::rope_tables(1e6, 64, &mut cos, &mut sin).expect("shape");
        let xr = values(317 * 14 * 64, 25);
        simple(
            &mut ctx,
            "rope",
            "317 pos × 14 heads × 64",
            6.0 * (317 * 14 * 32) as f64,
            (xr.len() * 8) as f64,
            || {
                let mut o = xr.clone();
                for (p, r) in o.chunks_exact_mut(14 * 64).enumerate() {
                    rope::scalar::rope(
                        r,
                        64,
                        &cos[p * 32..(p + 1) * 32],
                        &sin[p * 32..(p + 1) * 32],
                    );
                }
                o
            },
            |isa| {
                let mut o = xr.clone();
                for (p, r) in o.chunks_exact_mut(14 * 64).enumerate() {
                    rope::rope(
                        isa,
                        r,
                        64,
                        &cos[p * 32..(p + 1) * 32],
                        &sin[p * 32..(p + 1) * 32],
                    )
                    .expect("shapes");
                }
                o
            },
            "",
        );
        let xa = values(317 * 4864, 26);
        let ua = values(317 * 4864, 27);
        simple(
            &mut ctx,
            "swiglu",
            "317 × 4864",
            0.0,
            (xa.len() * 12) as f64,
            || {
                let mut o = vec![0.0; xa.len()];
                activation::scalar::swiglu(&xa, &ua, &mut o);
                o
            },
            |isa| {
                let mut o = vec![0.0; xa.len()];
                activation::swiglu(isa, &xa, &ua, &mut o).expect("shapes");
                o
            },
            "silu(gate)·up",
        );
        let xg = values(256 * 4304, 28);
        simple(
            &mut ctx,
            "gelu tanh",
            "256 × 4304",
            0.0,
            (xg.len() * 8) as f64,
            || {
                let mut o = xg.clone();
                activation::scalar::gelu_tanh(&mut o);
                o
            },
            |isa| {
                let mut o = xg.clone();
                activation::gelu_tanh(isa, &mut o);
                o
            },
            "",
        );
        simple(
            &mut ctx,
            "gelu erf",
            "1 × 1024 (projector)",
            0.0,
            8192.0,
            || {
                let mut o = xg[..1024].to_vec();
                activation::scalar::gelu_erf(&mut o);
                o
            },
            |isa| {
                let mut o = xg[..1024].to_vec();
                activation::gelu_erf(isa, &mut o);
                o
            },
            "",
        );
        let xs: Vec<f32> = values(151_936, 29).iter().map(|v| v * 12.0).collect();
        simple(
            &mut ctx,
            "softmax",
            "151936 (full vocab)",
            0.0,
            (xs.len() * 8) as f64,
            || {
                let mut o = xs.clone();
                softmax::scalar::softmax(&mut o);
                o
            },
            |isa| {
                let mut o = xs.clone();
                softmax::softmax(isa, &mut o);
                o
            },
            "",
        );
        let xc = values(317 * 896, 30);
        simple(
            &mut ctx,
            "f32→bf16",
            "317 × 896",
            0.0,
            (xc.len() * 6) as f64,
            || {
                let mut o = vec![0u16; xc.len()];
                elementwise::scalar::f32_to_bf16_slice(&xc, &mut o);
                o.iter().map(|&v| v as f32).collect()
            },
            |isa| {
                let mut o = vec![0u16; xc.len()];
                elementwise::to_bf16(isa, &xc, &mut o).expect("shapes");
                o.iter().map(|&v| v as f32).collect()
            },
            "bit-exact",
        );
        simple(
            &mut ctx,
            "residual add",
            "317 × 896",
            (xc.len()) as f64,
            (xc.len() * 12) as f64,
            || {
                let mut o = xc.clone();
                elementwise::scalar::add_inplace(&mut o, &x);
                o
            },
            |isa| {
                let mut o = xc.clone();
                elementwise::add_inplace(isa, &mut o, &x).expect("shapes");
                o
            },
            "",
        );
    }
    let amx_line = if amx::is_available() {
        "available (probe passed in a child process)"
    } else {
        "not usable here"
    };
    let mut report = String::new();
    report += &format!(
        "Machine ceilings (same run): read bandwidth {:.1} GB/s (1 thread {:.1}, 2 threads {:.1}), copy bandwidth {:.1} GB/s, FMA peak ({}) {:.1} GFLOP/s, \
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
    println!("{report}");
    if let Some(path) = out
        && let Err(e) = std::fs::write(&path, &report)
    {
        eprintln!("kernels: cannot write {path}: {e}");
        std::process::exit(1);
    }
}
