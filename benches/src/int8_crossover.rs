//! Where the many-row int8 kernel starts to beat the decode kernel run in row groups: for
//! a product of `m` rows (Q8_0 and Q4_0 weights, Qwen's up projection), the register-tiled
//! `int8::gemm` (weights repacked per panel on every call) against `int8::matmul` on
//! groups of `int8::MAX_ROWS` rows (weights streamed as stored), one thread, same run:
//! where a row-count threshold in the compute layer's paths table would have to sit.
//!
//! Both sides are verified against each other before they are timed (they quantize the
//! activations in different layouts but with the same per-block arithmetic).

use crate::kernel_table::{Store, max_rel_err};
use crate::{Table, fmt_time, time, values};
use m2tok_kernels::matmul::int8::{self, ActLayout, QuantizedActs};
use m2tok_kernels::{DType, Isa, Par};
use std::hint::black_box;
use std::time::Duration;

/// Row counts the table times.
pub const ROWS: [usize; 12] = [5, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 317];

/// How the crossover table is timed.
pub struct CrossoverRun {
    /// Samples per cell (median taken).
    pub samples: usize,
    /// Least time per sample.
    pub sample_time: Duration,
}

/// Runs both paths on every row count of [`ROWS`] for Q8_0 and Q4_0 weights of
/// `n × k`; returns the markdown table and the cells whose two paths disagreed by more
/// than 1e-4 relative (empty when all agree).
pub fn crossover_table(isa: Isa, n: usize, k: usize, run: &CrossoverRun) -> (String, Vec<String>) {
    let vals = values(n * k, 41);
    let (q8, q4) = (
        Store::new(DType::Q8_0, &vals, k),
        Store::new(DType::Q4_0, &vals, k),
    );
    let mats = [("Q8_0", q8.matrix(n, k)), ("Q4_0", q4.matrix(n, k))];
    let mut table = Table::new(&[
        "weights",
        "rows",
        "many-row gemm",
        "groups of 4",
        "gemm ÷ groups",
    ]);
    let mut failures = Vec::new();
    let m_max = ROWS[ROWS.len() - 1];
    let x = values(m_max * k, 42);
    let (mut y_gemm, mut y_groups) = (vec![0.0f32; m_max * n], vec![0.0f32; m_max * n]);
    let (gq, gd) = int8::gemm_acts_len(m_max, k);
    let (mut qs, mut d) = (vec![0i8; gq], vec![0f32; gd]);
    let (nq, nl) = int8::acts_len(int8::MAX_ROWS, k);
    let (mut aq, mut ac, mut asc) = (vec![0i8; nq], vec![0i32; nl], vec![0f32; nl]);
    for (name, w) in &mats {
        let layout = ActLayout::for_weights(w).expect("int8 weights");
        for &m in &ROWS {
            let x = &x[..m * k];
            let (mq, md) = int8::gemm_acts_len(m, k);
            let mut gemm = |y: &mut [f32]| {
                let (qs, d) = (&mut qs[..mq], &mut d[..md]);
                int8::quantize_blocks(isa, x, m, k, qs, d).expect("shape");
                int8::gemm(Par::Seq, isa, w, qs, d, m, None, y).expect("shape");
            };
            let mut groups = |y: &mut [f32]| {
                for r0 in (0..m).step_by(int8::MAX_ROWS) {
                    let g = (m - r0).min(int8::MAX_ROWS);
                    let (nq, nl) = int8::acts_len(g, k);
                    let mut acts = QuantizedActs {
                        qs: &mut aq[..nq],
                        corr: &mut ac[..nl],
                        scale: &mut asc[..nl],
                    };
                    let xg = &x[r0 * k..(r0 + g) * k];
                    int8::quantize(isa, layout, xg, g, k, &mut acts).expect("shape");
                    let yg = &mut y[r0 * n..(r0 + g) * n];
                    int8::matmul(Par::Seq, isa, w, &acts, g, None, yg).expect("shape");
                }
            };
            gemm(&mut y_gemm[..m * n]);
            groups(&mut y_groups[..m * n]);
            let err = max_rel_err(&y_gemm[..m * n], &y_groups[..m * n]);
            if err > 1e-4 {
                failures.push(format!(
                    "{name} {m} rows: gemm and groups differ by {err:.1e}"
                ));
            }
            let tg = time(run.samples, run.sample_time, || {
                gemm(black_box(&mut y_gemm[..m * n]))
            });
            let tr = time(run.samples, run.sample_time, || {
                groups(black_box(&mut y_groups[..m * n]))
            });
            table.row(vec![
                name.to_string(),
                m.to_string(),
                fmt_time(tg.median),
                fmt_time(tr.median),
                format!("{:.2}", tg.median / tr.median),
            ]);
        }
    }
    let text = format!(
        "int8 many-row kernel against row groups ({} kernel, {k}→{n}, one thread; ratio < 1: gemm faster)\n\n{}",
        int8::gemm_kernel(isa).name(),
        table.render()
    );
    (text, failures)
}
