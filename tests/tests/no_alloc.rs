//! The hot-path kernels, the thread pool, the arena and the M²Tok tokenizer allocate
//! nothing once set up:
//! a counting global allocator watches many calls.

use m2tok_kernels::attention::{self, AttnInputs, AttnShape, KvLayout, Visibility};
use m2tok_kernels::codebook::{self, CodebookShape};
use m2tok_kernels::conv::{self, Conv1dShape};
use m2tok_kernels::dtype::{BlockQ8_0, QK, quantize_row_q8_0};
use m2tok_kernels::matmul::{self, amx};
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{Isa, Matrix, WeightData, activation, elementwise, norm, rope, softmax};
use m2tok_runtime::{Arena, ArenaLayout};

#[global_allocator]
static GLOBAL: m2tok_tests::Counting = m2tok_tests::Counting;

#[test]
fn kernels_pool_and_arena_do_not_allocate_per_call() {
    m2tok_tests::assert_counting();
    // Set-up: may allocate.
    let isa = Isa::detect();
    let amx_ok = m2tok_kernels::cpu::require("amx", amx::is_available());
    let (n, k) = (64, 96);
    let wv: Vec<f32> = (0..n * k).map(|i| ((i % 17) as f32 - 8.0) * 0.01).collect();
    let mut q8 = vec![BlockQ8_0 { d: 0, qs: [0; QK] }; n * k / QK];
    for r in 0..n {
        quantize_row_q8_0(
            &wv[r * k..(r + 1) * k],
            &mut q8[r * k / QK..(r + 1) * k / QK],
        );
    }
    let wf = Matrix::f32(&wv, n, k).unwrap();
    let wq = Matrix::new(WeightData::Q8_0(&q8), n, k).unwrap();
    let x: Vec<f32> = (0..8 * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let mut y = vec![0.0; 8 * n];
    let mut amx_scratch = vec![0u16; amx::scratch_len(8, k, 1)];
    let mut pool = ThreadPool::new(2).unwrap();
    let shape = AttnShape {
        n_q: 2,
        n_kv: 20,
        heads: 4,
        kv_heads: 2,
        head_dim: 16,
    };
    let q = vec![0.1f32; 2 * 4 * 16];
    let kc = vec![0.2f32; 20 * 2 * 16];
    let mut ao = vec![0.0; q.len()];
    let mask = vec![true; 20];
    let cshape = CodebookShape {
        batch: 2,
        heads: 4,
        codes: 8,
        dim: 16,
    };
    let mut books = vec![0.3f32; 4 * 8 * 16];
    let mut codes = vec![0u32; 8];
    let conv_shape = Conv1dShape {
        c_in: 8,
        c_out: 12,
        kernel: 3,
        stride: 1,
        padding: 1,
        dilation: 1,
        t_in: 4,
    };
    let cw: Vec<f32> = vec![0.1; 12 * 24];
    let cwm = Matrix::f32(&cw, 12, 24).unwrap();
    let mut conv_scratch = vec![0.0; conv_shape.scratch_len()];
    let mut conv_out = vec![0.0; 4 * 12];
    let mut attn_scratch = vec![0.0; attention::gemm_scratch_len(&shape)];
    let mut code_scratch = vec![0.0; codebook::gemm_scratch_len(&cshape)];
    let mut cos = vec![0.0; 16 * 8];
    let mut sin = vec![0.0; 16 * 8];
    rope::rope_tables(1e6, 16, &mut cos, &mut sin).unwrap();
    let mut layout = ArenaLayout::new();
    let hb = layout.add::<f32>("hidden", 96);
    let lb = layout.add::<f32>("logits", 64);
    let mut arena = Arena::new(layout).unwrap();
    let mut bf = vec![0u16; k];
    // The M²Tok tokenizer on a tiny converted model.
    let tok_dir = m2tok_tests::temp_dir("noalloc-tok");
    let tok_src = tok_dir.join("m.safetensors");
    m2tok_weights::fixtures::write_m2tok(
        &tok_src,
        &m2tok_weights::fixtures::tiny_m2tok_config(),
        5,
    )
    .unwrap();
    let tok_opts = m2tok_weights::convert::ConvertOptions::new(tok_src, tok_dir.join("m.gguf"));
    m2tok_weights::convert::convert(&tok_opts).unwrap();
    let tok_file = m2tok_weights::ModelFile::open(&tok_opts.out).unwrap();
    let tok = m2tok_runtime::M2Tok::load(&tok_file, isa).unwrap();
    let mut tok_ws = tok.workspace().unwrap();
    let chunk: Vec<f32> = (0..112).map(|i| (i % 9) as f32 * 0.05).collect();
    let mut ids = vec![0u32; 32];
    let mut deltas = vec![0.0f32; 112];

    let mut run = || {
        for m in [1usize, 3, 8] {
            matmul::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                &wf,
                &x[..m * k],
                m,
                None,
                &mut y[..m * n],
            )
            .unwrap();
            matmul::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                &wq,
                &x[..m * k],
                m,
                None,
                &mut y[..m * n],
            )
            .unwrap();
            matmul::matmul(
                m2tok_kernels::Par::Pool(&mut pool),
                isa,
                &wq,
                &x[..m * k],
                m,
                None,
                &mut y[..m * n],
            )
            .unwrap();
        }
        if amx_ok {
            amx::matmul(
                m2tok_kernels::Par::Seq,
                isa,
                amx::AmxWeights::Expand(&wq),
                &x,
                8,
                None,
                &mut y,
                &mut amx_scratch,
            )
            .unwrap();
        }
        matmul::row_to_bf16(isa, &wq, 3, &mut bf).unwrap();
        let vis = Visibility::Masked {
            mask: &mask,
            causal_offset: Some(18),
        };
        let inp = AttnInputs {
            q: &q,
            k: &kc,
            v: &kc,
            kv: KvLayout::packed(&shape),
            vis,
            scale: 0.25,
        };
        attention::attention(m2tok_kernels::Par::Seq, isa, &shape, &inp, &mut ao).unwrap();
        attention::attention_gemm(isa, &shape, &inp, &mut ao, &mut attn_scratch).unwrap();
        codebook::l2_normalize_rows(isa, &mut books, 16).unwrap();
        codebook::nearest_codes_gemm(
            isa,
            &cshape,
            &x[..2 * 4 * 16],
            &books,
            &mut codes,
            &mut code_scratch,
        )
        .unwrap();
        codebook::nearest_codes(isa, &cshape, &x[..2 * 4 * 16], &books, &mut codes).unwrap();
        conv::conv1d(
            isa,
            &conv_shape,
            &x[..32],
            &cwm,
            None,
            &mut conv_out,
            &mut conv_scratch,
        )
        .unwrap();
        let [h, l] = arena.get_many_mut([hb, lb]).unwrap();
        h.copy_from_slice(&x[..96]);
        norm::rmsnorm(isa, &x[..96], &x[96..192], 1e-6, h).unwrap();
        rope::rope(isa, &mut h[..32], 16, &cos[8..16], &sin[8..16]).unwrap();
        activation::silu(isa, h);
        activation::gelu_tanh(isa, h);
        activation::gelu_erf(isa, h);
        softmax::softmax(isa, l);
        elementwise::add_inplace(isa, l, &y[..64]).unwrap();
        tok.encode_chunk(&mut tok_ws, &chunk, &mut ids).unwrap();
        tok.decode_chunk(&mut tok_ws, &ids, &mut deltas).unwrap();
    };
    // Warm-up call (first-use initialisation may allocate), then count.
    run();
    let before = m2tok_tests::allocations();
    for _ in 0..200 {
        run();
    }
    let after = m2tok_tests::allocations();
    assert_eq!(
        after - before,
        0,
        "allocations in 200 iterations of the hot path"
    );
}
