//! Products give the same bits on 1 to 8 threads (robot computers have 4–16 cores; this
//! host has one, so only equality is checked here, not scaling): each thread owns whole
//! output columns and computes them as one thread would, for the f32 kernels (streaming
//! and packed), the int8 decode kernel and the int8 many-row kernel, on ragged shapes.

mod common;

use common::{Rng, make, view};
use m2tok_kernels::dtype::QK;
use m2tok_kernels::matmul::{self, int8};
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{DType, Isa, Par};

/// `f(par)` on 1 to 8 threads, each result bit-equal to the one-thread result.
fn same_on_every_thread_count(what: &str, mut f: impl FnMut(Par<'_>) -> Vec<f32>) {
    let one = f(Par::Seq);
    for t in 2..=8 {
        let mut pool = ThreadPool::new(t).expect("threads");
        let got = f(Par::Pool(&mut pool));
        assert!(
            got.iter()
                .zip(&one)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{what}: {t} threads differ from one"
        );
    }
}

#[test]
fn products_are_equal_on_one_to_eight_threads() {
    let isa = Isa::detect();
    let mut rng = Rng::new(5);
    let (n, k) = (203, 7 * QK);
    let wv = rng.values(n * k);
    let bias = rng.values(n);
    for dtype in [DType::F32, DType::Q8_0, DType::Q4_0] {
        let ws = make(dtype, &wv, n, k);
        let w = view(&ws, dtype, n, k);
        for m in [1, 3, 37] {
            let x = rng.values(m * k);
            same_on_every_thread_count(&format!("f32 activations, {dtype:?}, {m} rows"), |par| {
                let mut y = vec![0.0; m * n];
                matmul::matmul(par, isa, &w, &x, m, Some(&bias), &mut y).unwrap();
                y
            });
            if dtype == DType::F32 {
                continue;
            }
            let (nq, nd) = int8::gemm_acts_len(m, k);
            let (mut qs, mut d) = (vec![0i8; nq], vec![0f32; nd]);
            int8::quantize_blocks(isa, &x, m, k, &mut qs, &mut d).unwrap();
            same_on_every_thread_count(&format!("int8 many rows, {dtype:?}, {m} rows"), |par| {
                let mut y = vec![0.0; m * n];
                int8::gemm(par, isa, &w, &qs, &d, m, Some(&bias), &mut y).unwrap();
                y
            });
            if m > int8::MAX_ROWS {
                continue;
            }
            let layout = int8::ActLayout::for_weights(&w).unwrap();
            let (nq, nl) = int8::acts_len(m, k);
            let (mut q, mut c, mut s) = (vec![0i8; nq], vec![0i32; nl], vec![0f32; nl]);
            let mut acts = int8::QuantizedActs {
                qs: &mut q,
                corr: &mut c,
                scale: &mut s,
            };
            int8::quantize(isa, layout, &x, m, k, &mut acts).unwrap();
            same_on_every_thread_count(&format!("int8 decode, {dtype:?}, {m} rows"), |par| {
                let mut y = vec![0.0; m * n];
                int8::matmul(par, isa, &w, &acts, m, Some(&bias), &mut y).unwrap();
                y
            });
        }
    }
}

/// Attention splits KV heads between threads: 1 to 8 threads over 6 KV heads (some
/// threads idle), the same bits.
#[test]
fn attention_is_equal_on_one_to_eight_threads() {
    use m2tok_kernels::attention::{self, AttnInputs, AttnShape, KvLayout, Visibility};
    let shape = AttnShape {
        n_q: 3,
        n_kv: 29,
        heads: 12,
        kv_heads: 6,
        head_dim: 24,
    };
    let mut rng = Rng::new(9);
    let q = rng.values(shape.n_q * shape.heads * shape.head_dim);
    let k = rng.values(shape.n_kv * shape.kv_heads * shape.head_dim);
    let v = rng.values(shape.n_kv * shape.kv_heads * shape.head_dim);
    let inp = AttnInputs {
        q: &q,
        k: &k,
        v: &v,
        kv: KvLayout::packed(&shape),
        vis: Visibility::Causal { offset: 26 },
        scale: 0.2,
    };
    same_on_every_thread_count("attention", |par| {
        let mut out = vec![0.0; q.len()];
        attention::attention(par, Isa::detect(), &shape, &inp, &mut out).unwrap();
        out
    });
}
