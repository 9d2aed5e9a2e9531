//! Which kernel runs each operation: the whole policy of the compute layer, in one file.
//!
//! | operation | condition (first that holds) | path |
//! |---|---|---|
//! | product, `m` rows | `m ≥ AMX_MIN_ROWS`, AMX on, weights packed at load | [`ProductPath::AmxPacked`] |
//! | | `m ≥ AMX_MIN_ROWS`, AMX on | [`ProductPath::AmxBf16`] (weights expanded per call) |
//! | | BF16 weights, AVX-512 BF16 on (any row count: every row is computed alone, so the path is row-exact) | [`ProductPath::Bf16Dot`] |
//! | | `m ≤ int8::MAX_ROWS`, int8 on, Q8_0/Q4_0 weights | [`ProductPath::Int8`] |
//! | | int8 on for many rows, `m` (or the pass's rows, [`super::Compute::set_pass_rows`]) below the kernel's [`int8_rows_min_rows`], Q8_0/Q4_0 weights | [`ProductPath::Int8Groups`] |
//! | | int8 on for many rows (by default where `int8::gemm_pays`: every vector kernel but plain NEON's), Q8_0/Q4_0 weights | [`ProductPath::Int8Rows`] |
//! | | otherwise | [`ProductPath::F32`] (streaming for ≤ 4 rows, packed-panel above) |
//! | product, rows exact (speculative verify) | `m > DECODE_ROWS`, not on `Bf16Dot` | groups of `DECODE_ROWS` rows, each on the row above that a pass of its size takes |
//! | attention, `n_q` queries | `n_q ≥ GEMM_ATTENTION_MIN_QUERIES` | [`AttentionPath::Gemm`] (KV heads split over threads; its products through AMX when on) |
//! | | otherwise, or rows exact | [`AttentionPath::PerQuery`] (KV heads split over threads) |
//!
//! "AMX on", "AVX-512 BF16 on" and "int8 on" are load-time choices
//! ([`super::Compute::enable_amx`], [`super::Compute::enable_bf16_dot`],
//! [`super::Compute::enable_int8`]) that need the capability in the [`m2tok_kernels::Isa`]
//! token, so `M2TOK_ISA` and `M2TOK_AMX` reach every path. A fast path whose scratch is
//! too small for a call (a shape the load-time sizing did not foresee) falls through to
//! the next row, never to an error.

use m2tok_kernels::Matrix;
use m2tok_kernels::matmul::int8::{self, ActLayout, Int8Kernel};

/// Rows of the largest product on the decode kernels (the int8 one and the f32
/// streaming one), which give every row the same arithmetic whatever the row count.
pub const DECODE_ROWS: usize = int8::MAX_ROWS;
const _: () = assert!(int8::MAX_ROWS == m2tok_kernels::matmul::STREAM_MAX_ROWS);
const _: () = assert!(DECODE_ROWS < AMX_MIN_ROWS);

/// Input rows from which a product goes through AMX when it is on.
pub const AMX_MIN_ROWS: usize = 32;

/// Queries from which attention runs as matrix products.
pub const GEMM_ATTENTION_MIN_QUERIES: usize = 8;

/// Rows from which a product of `layout` weights takes the many-row int8 kernel rather
/// than the decode kernel in groups of [`DECODE_ROWS`] rows, per int8 kernel. The
/// many-row kernel repacks each weight panel on every call, which few rows amortise only
/// where the packing is vector code. Measured with `kernels --only crossover` (Qwen up
/// 896→4864, one thread, benches/results/int8_crossover.md; the many-row time against the
/// groups' at 5 rows):
/// - AVX-512 VNNI and AVX-512 BW (panels by one load per column and a register
///   transpose), an AMD EPYC Zen 4 core (BW: the same core with VNNI left out of the
///   token): VNNI Q8_0 0.56, VNNI Q4_0 0.57–0.61, BW Q8_0 0.87–0.96, BW Q4_0 0.56–0.63
///   (48 and 24 rows on a Xeon with the scalar packing);
/// - AVX2, the same vector packing on 8-column panels (`int8/avx2.rs`), an AMD EPYC Zen 3
///   core (AVX2 only): Q8_0 0.77, Q4_0 0.60 (64 and 32 rows before, when the scalar
///   packing cost 3 ms per call at any row count: 4.8× the groups' time at 5 rows).
///
/// - AVX-VNNI, an AMD EPYC Zen 5 core (`M2TOK_ISA=avx2`): Q8_0 0.70, Q4_0 0.66.
///
/// The NEON kernels (dot product, i8mm) are not measured on a CPU that has them and keep
/// the many-row kernel from 5 rows, as every measured one does now. The
/// table stays a function of the kernel: a kernel whose packing does not pay for few
/// rows gets its row here, and [`product_path`] sends fewer rows to decode groups.
pub fn int8_rows_min_rows(kernel: Int8Kernel, layout: ActLayout) -> usize {
    let _ = (kernel, layout);
    DECODE_ROWS + 1
}

/// The kernel a matrix product runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProductPath {
    /// AMX BF16 tiles on weights laid out as tiles at load.
    AmxPacked,
    /// AMX BF16 tiles, weights expanded to bfloat16 per call.
    AmxBf16,
    /// AVX-512 BF16 `vdpbf16ps` on BF16 weights as stored, activations rounded to
    /// bfloat16 per call (`m2tok_kernels::matmul::bf16dot`).
    Bf16Dot,
    /// Activations quantized to int8 per 32-value block, integer dot products.
    Int8(ActLayout),
    /// Groups of [`DECODE_ROWS`] rows, each on [`ProductPath::Int8`]: fewer rows than
    /// the many-row kernel needs to pay for its packing.
    Int8Groups(ActLayout),
    /// The same for many rows: a register-tiled int8 kernel on weight panels.
    Int8Rows,
    /// f32 activations, f32 accumulation, weights of any type widened on the fly.
    F32,
}

impl ProductPath {
    /// Whether the path computes every row alone, so that a product of many rows gives
    /// each row the bits of a one-row product on the same path: such products need no
    /// splitting into decode-sized groups for [`super::Compute::set_rows_exact`].
    pub fn rows_independent(self) -> bool {
        matches!(self, ProductPath::Bf16Dot)
    }
}

/// What the choice depends on besides the shapes: what is on, and which scratch fits.
#[derive(Clone, Copy, Debug)]
pub struct Available {
    /// AMX is on and its scratch holds this product (per-call expansion).
    pub amx_fits: bool,
    /// AMX is on and its scratch holds this product's packed activations.
    pub amx_packed_fits: bool,
    /// AVX-512 BF16 is on and its scratch holds this product's rounded activations.
    pub bf16_dot_fits: bool,
    /// int8 is on and its scratch holds rows of this depth.
    pub int8_fits: bool,
    /// int8 is on for many rows and its scratch holds this many rows of this depth.
    pub int8_rows_fit: bool,
    /// Rows from which the many-row int8 kernel is taken for these weights
    /// ([`int8_rows_min_rows`]).
    pub int8_rows_min: usize,
    /// Rows of the pass the product belongs to, which the int8 kernel choice follows
    /// instead of `m` when given ([`super::Compute::set_pass_rows`]).
    pub pass_rows: Option<usize>,
}

/// The product path for `m` rows times `w` (`packed`: `w` was laid out as AMX tiles).
pub fn product_path(m: usize, w: &Matrix<'_>, packed: bool, a: Available) -> ProductPath {
    if m >= AMX_MIN_ROWS && packed && a.amx_packed_fits {
        return ProductPath::AmxPacked;
    }
    if m >= AMX_MIN_ROWS && a.amx_fits {
        return ProductPath::AmxBf16;
    }
    // Every row of this kernel is computed alone, whatever the row count: a decode pass,
    // a verify pass of k rows and a partial prefill give each row the same bits, so it
    // takes products of every size (decode is bandwidth-bound either way).
    if a.bf16_dot_fits && matches!(w.data(), m2tok_kernels::WeightData::Bf16(_)) {
        return ProductPath::Bf16Dot;
    }
    if m <= int8::MAX_ROWS
        && a.int8_fits
        && let Some(layout) = ActLayout::for_weights(w)
    {
        return ProductPath::Int8(layout);
    }
    if m > int8::MAX_ROWS
        && a.int8_rows_fit
        && let Some(layout) = ActLayout::for_weights(w)
    {
        if a.pass_rows.unwrap_or(m) < a.int8_rows_min && a.int8_fits {
            return ProductPath::Int8Groups(layout);
        }
        return ProductPath::Int8Rows;
    }
    ProductPath::F32
}

/// The way attention is computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionPath {
    /// Two matrix products per KV head (`Q·Kᵀ`, then `P·V`), heads split over threads.
    Gemm,
    /// Query by query, KV heads split over threads.
    PerQuery,
}

/// The attention path for `n_q` queries (`rows_exact`: query by query whatever `n_q`).
pub fn attention_path(n_q: usize, rows_exact: bool) -> AttentionPath {
    if n_q >= GEMM_ATTENTION_MIN_QUERIES && !rows_exact {
        AttentionPath::Gemm
    } else {
        AttentionPath::PerQuery
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table, row by row, including the fall-through when a scratch is too small.
    #[test]
    fn the_table_picks_each_path_where_it_says() {
        let block = m2tok_kernels::dtype::BlockQ8_0 { d: 0, qs: [0; 32] };
        let (w8, w32) = ([block; 2], vec![0.0f32; 64]);
        let q8 = Matrix::new(m2tok_kernels::WeightData::Q8_0(&w8), 1, 64).unwrap();
        let f32m = Matrix::f32(&w32, 1, 64).unwrap();
        let all = Available {
            amx_fits: true,
            amx_packed_fits: true,
            bf16_dot_fits: false,
            int8_fits: true,
            int8_rows_fit: false,
            int8_rows_min: DECODE_ROWS + 1,
            pass_rows: None,
        };
        let none = Available {
            amx_fits: false,
            amx_packed_fits: false,
            bf16_dot_fits: false,
            int8_fits: false,
            int8_rows_fit: false,
            int8_rows_min: DECODE_ROWS + 1,
            pass_rows: None,
        };
        assert_eq!(product_path(32, &q8, true, all), ProductPath::AmxPacked);
        assert_eq!(product_path(32, &q8, false, all), ProductPath::AmxBf16);
        let no_packed_room = Available {
            amx_packed_fits: false,
            ..all
        };
        assert_eq!(
            product_path(32, &q8, true, no_packed_room),
            ProductPath::AmxBf16
        );
        assert_eq!(product_path(31, &q8, true, all), ProductPath::F32);
        assert_eq!(
            product_path(4, &q8, true, all),
            ProductPath::Int8(ActLayout::Q8_0)
        );
        assert_eq!(product_path(5, &q8, true, all), ProductPath::F32);
        let rows = Available {
            int8_rows_fit: true,
            ..all
        };
        assert_eq!(product_path(5, &q8, false, rows), ProductPath::Int8Rows);
        assert_eq!(product_path(64, &q8, true, rows), ProductPath::AmxPacked);
        let rows_no_amx = Available {
            amx_fits: false,
            amx_packed_fits: false,
            ..rows
        };
        assert_eq!(
            product_path(64, &q8, true, rows_no_amx),
            ProductPath::Int8Rows
        );
        assert_eq!(
            product_path(64, &f32m, false, rows_no_amx),
            ProductPath::F32
        );
        // Below a kernel's crossover (a kernel that crossed at 64 rows, as AVX2 did with
        // its scalar packing), many rows go in decode-kernel groups.
        const LATE: usize = 64;
        let late_rows = Available {
            int8_rows_min: LATE,
            ..rows_no_amx
        };
        assert_eq!(
            product_path(5, &q8, false, late_rows),
            ProductPath::Int8Groups(ActLayout::Q8_0)
        );
        assert_eq!(
            product_path(LATE - 1, &q8, false, late_rows),
            ProductPath::Int8Groups(ActLayout::Q8_0)
        );
        assert_eq!(
            product_path(LATE, &q8, false, late_rows),
            ProductPath::Int8Rows
        );
        assert_eq!(product_path(5, &f32m, false, late_rows), ProductPath::F32);
        // A partial pass follows its whole pass's choice, either way.
        let in_long_pass = Available {
            pass_rows: Some(LATE),
            ..late_rows
        };
        assert_eq!(
            product_path(5, &q8, false, in_long_pass),
            ProductPath::Int8Rows
        );
        let in_short_pass = Available {
            pass_rows: Some(LATE - 1),
            ..late_rows
        };
        assert_eq!(
            product_path(LATE, &q8, false, in_short_pass),
            ProductPath::Int8Groups(ActLayout::Q8_0)
        );
        // AVX-512, measured on Zen 4 with the vector packing: the many-row kernel from 5
        // rows for both kernels and weight types (before: BW from 48 / 24 rows, and with
        // the scalar packing VNNI took 5 rows at 5× the groups' time).
        // AVX2 on Zen 3 with the vector packing: from 5 rows too (before: 64 / 32).
        for kernel in [
            Int8Kernel::Avx512Bw,
            Int8Kernel::Avx512Vnni,
            Int8Kernel::Avx2,
        ] {
            for layout in [ActLayout::Q8_0, ActLayout::Q4_0] {
                assert_eq!(int8_rows_min_rows(kernel, layout), DECODE_ROWS + 1);
            }
        }
        // AVX-512 BF16: BF16 weights at every row count, after AMX, never for other
        // weight types.
        let wb = [0u16; 64];
        let bf = Matrix::new(m2tok_kernels::WeightData::Bf16(&wb), 1, 64).unwrap();
        let bf16_on = Available {
            bf16_dot_fits: true,
            ..rows_no_amx
        };
        assert_eq!(
            product_path(DECODE_ROWS + 1, &bf, false, bf16_on),
            ProductPath::Bf16Dot
        );
        assert_eq!(product_path(256, &bf, false, bf16_on), ProductPath::Bf16Dot);
        assert_eq!(product_path(1, &bf, false, bf16_on), ProductPath::Bf16Dot);
        assert_eq!(
            product_path(DECODE_ROWS, &bf, false, bf16_on),
            ProductPath::Bf16Dot
        );
        assert_eq!(product_path(64, &q8, false, bf16_on), ProductPath::Int8Rows);
        assert_eq!(product_path(64, &f32m, false, bf16_on), ProductPath::F32);
        let bf16_and_amx = Available {
            bf16_dot_fits: true,
            ..all
        };
        assert_eq!(
            product_path(32, &bf, false, bf16_and_amx),
            ProductPath::AmxBf16
        );
        assert_eq!(
            product_path(31, &bf, false, bf16_and_amx),
            ProductPath::Bf16Dot
        );
        assert_eq!(product_path(64, &bf, false, rows_no_amx), ProductPath::F32);
        assert_eq!(product_path(1, &f32m, false, all), ProductPath::F32);
        assert_eq!(product_path(1, &q8, false, none), ProductPath::F32);
        assert_eq!(product_path(64, &q8, true, none), ProductPath::F32);
        assert_eq!(attention_path(8, false), AttentionPath::Gemm);
        assert_eq!(attention_path(8, true), AttentionPath::PerQuery);
        assert_eq!(attention_path(3, false), AttentionPath::PerQuery);
    }
}
