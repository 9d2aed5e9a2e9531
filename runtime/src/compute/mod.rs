//! The one compute layer every model stage runs on: the thread pool, the instruction-set
//! token with its capabilities, and the scratch of the fast paths, all sized at load.
//!
//! Which kernel runs a given product or attention is decided in one place, [`paths`]
//! (a table in its doc and one function per operation); [`Compute::product`] and
//! [`Compute::attention`] only carry that choice out. Threads are an explicit argument
//! ([`Par`]) of every kernel, handed down from here.

mod attention;
pub mod paths;
mod pointwise;
mod product;

pub use paths::{AttentionPath, ProductPath};
pub use pointwise::ZipKernel;
pub use product::Int8Scratch;

use crate::error::{Result, RuntimeError};
use m2tok_kernels::attention::AttnShape;
use m2tok_kernels::matmul::amx;
use m2tok_kernels::pool::ThreadPool;
use m2tok_kernels::{Cap, Isa, Par};

/// What the fast paths must hold room for, stated by the model at load (faer's scratch
/// query): the largest product and the largest attention a step runs.
#[derive(Clone, Copy, Debug, Default)]
pub struct ComputeNeeds {
    /// Most rows of any product (prefill positions, image tokens, codebook entries).
    pub rows: usize,
    /// Deepest product (values per input row).
    pub depth: usize,
    /// AMX scratch (u16) one thread's attention products need
    /// ([`Compute::attention_amx_len`] of the largest attention).
    pub attention_amx: usize,
}

/// Where a stage runs: the ISA token, the pool, and the fast paths' scratch.
pub struct Compute {
    isa: Isa,
    pool: ThreadPool,
    /// AMX BF16 scratch when the AMX path is on.
    amx: Option<Vec<u16>>,
    /// Rounded activations of the AVX-512 BF16 path when it is on.
    bf16_dot: Option<Vec<u16>>,
    /// Activation buffers of the int8 path when it is on.
    int8: Option<Int8Scratch>,
    /// Every row of a product and every query of an attention on the decode paths
    /// ([`Compute::set_rows_exact`]).
    rows_exact: bool,
    /// Rows of the pass whose kernel choice the products follow
    /// ([`Compute::set_pass_rows`]); `None`: each product's own row count.
    pass_rows: Option<usize>,
}

impl Compute {
    /// `threads` threads (the caller's included) under `isa`, no fast path switched on.
    pub fn new(isa: Isa, threads: usize) -> Result<Self> {
        let pool = ThreadPool::new(threads.max(1))
            .map_err(|e| RuntimeError::Threads { threads, source: e })?;
        Ok(Compute {
            isa,
            pool,
            amx: None,
            bf16_dot: None,
            int8: None,
            rows_exact: false,
            pass_rows: None,
        })
    }

    /// Products choose between the int8 row-group and many-row kernels
    /// ([`paths::int8_rows_min_rows`]) by `rows` instead of their own row count, until
    /// set back to `None`. The two kernels sum blocks in different orders, so a choice by
    /// the call's rows would give a position other bits when fewer positions run (the
    /// prefill after a reused instruction prefix): the prefill sets its full length here,
    /// so a partial prefill takes the kernel the full one takes, and the text-prefix
    /// cache stays exact.
    pub fn set_pass_rows(&mut self, rows: Option<usize>) {
        self.pass_rows = rows;
    }

    /// With `on`, a product of more than [`paths::DECODE_ROWS`] rows runs as groups of
    /// that many rows on the path a decode pass of that size takes, and attention runs
    /// query by query: each row then gets exactly the arithmetic of a one-token pass (the
    /// decode kernels are row-deterministic for 1 ..= `DECODE_ROWS` rows). What a
    /// speculative verify pass needs to be bit-identical to plain decoding; costs one
    /// weight read per group instead of one per pass. Products on the AVX-512 BF16 path
    /// stay whole: it gives every row the same bits at any row count.
    pub fn set_rows_exact(&mut self, on: bool) {
        self.rows_exact = on;
    }

    /// Whether [`Compute::set_rows_exact`] is on.
    pub fn rows_exact(&self) -> bool {
        self.rows_exact
    }

    /// Switches the AMX BF16 path on for products of at least
    /// [`paths::AMX_MIN_ROWS`] rows, if `isa` carries [`Cap::Amx`]; returns whether it is
    /// on. Those products then round their inputs to bfloat16.
    pub fn enable_amx(&mut self, needs: &ComputeNeeds) -> bool {
        if !self.isa.has(Cap::Amx) {
            return false;
        }
        let t = self.pool.threads();
        let len = amx::scratch_len(needs.rows, needs.depth, t).max(t * needs.attention_amx);
        self.amx = Some(vec![0u16; len]);
        true
    }

    /// Switches the AVX-512 BF16 path on for products of BF16 weights (vision,
    /// projector, M²Tok, a BF16 LM's prefill and decode), if `isa` carries [`Cap::Bf16`];
    /// returns whether it is on. Those products then round their inputs to bfloat16, as
    /// AMX does (AMX, where on, still takes products of its size). The path computes
    /// every row alone, so [`Compute::set_rows_exact`] keeps its products whole.
    pub fn enable_bf16_dot(&mut self, needs: &ComputeNeeds) -> bool {
        use m2tok_kernels::matmul::bf16dot;
        if !bf16dot::is_available(self.isa) {
            return false;
        }
        self.bf16_dot = Some(vec![0u16; bf16dot::scratch_len(needs.rows, needs.depth)]);
        true
    }

    /// Whether products of BF16 weights run on AVX-512 BF16.
    pub fn bf16_dot_on(&self) -> bool {
        self.bf16_dot.is_some()
    }

    /// Switches the int8-activation path on for decode-sized products (at most
    /// [`m2tok_kernels::matmul::int8::MAX_ROWS`] rows) of Q8_0/Q4_0 weights, if `isa`
    /// has a vector kernel for it, and for many-row products too where `many_rows` says
    /// so (`None`: where the int8 kernel beats the f32 one,
    /// [`m2tok_kernels::matmul::int8::gemm_pays`]). Returns whether decode products are
    /// on int8.
    pub fn enable_int8(&mut self, needs: &ComputeNeeds, many_rows: Option<bool>) -> bool {
        use m2tok_kernels::matmul::int8;
        if !int8::has_vector_kernel(self.isa) {
            return false;
        }
        let gemm = many_rows.unwrap_or_else(|| int8::gemm_pays(self.isa));
        let gemm_rows = if gemm { needs.rows } else { 0 };
        self.int8 = Some(Int8Scratch::new(needs.depth, gemm_rows));
        true
    }

    /// The instruction-set token every kernel gets.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Threads of the pool, the caller's included.
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }

    /// All the pool's threads, for a kernel call.
    pub fn par(&mut self) -> Par<'_> {
        Par::Pool(&mut self.pool)
    }

    /// Whether products of prefill size go through AMX.
    pub fn amx_on(&self) -> bool {
        self.amx.is_some()
    }

    /// Whether decode-sized quantized products run on int8 activations.
    pub fn int8_on(&self) -> bool {
        self.int8.is_some()
    }

    /// Whether many-row quantized products (prefill, vision) run on int8 activations.
    pub fn int8_many_rows_on(&self) -> bool {
        self.int8.as_ref().is_some_and(|s| s.gemm_rows > 0)
    }

    /// AMX scratch (u16) each thread of [`Compute::attention`] needs for its products.
    pub fn attention_amx_len(shape: &AttnShape) -> usize {
        let group = shape.heads / shape.kv_heads.max(1);
        amx::scratch_len(shape.n_q * group, shape.n_kv.max(shape.head_dim), 1)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    /// Deterministic values in [-1, 1).
    pub(crate) fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }
}
