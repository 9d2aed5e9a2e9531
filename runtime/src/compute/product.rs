//! Matrix products on the path [`super::paths::product_path`] picks.

use super::Compute;
use super::paths::{self, Available, ProductPath};
use crate::error::Result;
use m2tok_kernels::matmul::amx::{self, PackedWeights};
use m2tok_kernels::matmul::bf16dot;
use m2tok_kernels::matmul::int8::{self, QuantizedActs};
use m2tok_kernels::{KernelError, Matrix, matmul};

/// Buffers for up to [`int8::MAX_ROWS`] quantized activation rows (decode layout) and,
/// when the many-row path is on, `gemm_rows` rows in the block layout, sized at load.
pub struct Int8Scratch {
    qs: Vec<i8>,
    corr: Vec<i32>,
    scale: Vec<f32>,
    depth: usize,
    gemm_qs: Vec<i8>,
    gemm_d: Vec<f32>,
    /// Rows the many-row buffers hold (0: the many-row path is off).
    pub(super) gemm_rows: usize,
}

impl Int8Scratch {
    /// Room for rows of up to `depth` values: decode-sized products, and many-row ones
    /// of up to `gemm_rows` rows.
    pub fn new(depth: usize, gemm_rows: usize) -> Self {
        let (nq, nl) = int8::acts_len(int8::MAX_ROWS, depth);
        let (gq, gd) = int8::gemm_acts_len(gemm_rows, depth);
        Int8Scratch {
            qs: vec![0; nq],
            corr: vec![0; nl],
            scale: vec![0.0; nl],
            depth,
            gemm_qs: vec![0; gq],
            gemm_d: vec![0.0; gd],
            gemm_rows,
        }
    }
}

impl Compute {
    /// The path a product of `m` rows times `w` takes now (`packed`: `w` has AMX tiles).
    pub fn product_path(&self, w: &Matrix<'_>, packed: bool, m: usize) -> ProductPath {
        let k = w.cols();
        let amx_len = self.amx.as_ref().map_or(0, Vec::len);
        let a = Available {
            amx_fits: amx_len > 0 && amx_len >= amx::scratch_len(m, k, self.threads()),
            amx_packed_fits: amx_len > 0 && amx_len >= amx::packed_scratch_len(m, k),
            bf16_dot_fits: self
                .bf16_dot
                .as_ref()
                .is_some_and(|s| s.len() >= bf16dot::scratch_len(m, k)),
            int8_fits: self.int8.as_ref().is_some_and(|s| k <= s.depth),
            int8_rows_fit: self
                .int8
                .as_ref()
                .is_some_and(|s| k <= s.depth && m <= s.gemm_rows),
            int8_rows_min: int8::ActLayout::for_weights(w).map_or(paths::DECODE_ROWS + 1, |l| {
                paths::int8_rows_min_rows(int8::Int8Kernel::for_isa(self.isa), l)
            }),
            pass_rows: self.pass_rows,
        };
        paths::product_path(m, w, packed, a)
    }

    /// `y[..m · n] = x[..m · k] · wᵀ (+ b)` on the pool, on the path the table picks.
    /// `packed`, when given, is `w` laid out once as AMX tiles (same result, bit for bit,
    /// as expanding `w`). Shapes are checked before anything is sliced.
    pub fn product(
        &mut self,
        w: &Matrix<'_>,
        packed: Option<&PackedWeights>,
        x: &[f32],
        m: usize,
        b: Option<&[f32]>,
        y: &mut [f32],
    ) -> Result<()> {
        let (n, k) = (w.rows(), w.cols());
        let short = |what, got, expected| KernelError::Len {
            kernel: "product",
            what,
            got,
            expected,
        };
        let x = x.get(..m * k).ok_or(short("x", x.len(), m * k))?;
        let y_len = y.len();
        let y = y.get_mut(..m * n).ok_or(short("y", y_len, m * n))?;
        if let Some(p) = packed
            && (p.rows(), p.cols()) != (n, k)
        {
            return Err(KernelError::Shape {
                kernel: "product",
                reason: "packed weights of another shape",
            }
            .into());
        }
        let path = self.product_path(w, packed.is_some(), m);
        // A path that computes every row alone needs no groups: a verify pass on it reads
        // the weights once.
        let exact_groups = self.rows_exact && !path.rows_independent();
        if (exact_groups || matches!(path, ProductPath::Int8Groups(_))) && m > paths::DECODE_ROWS {
            for r0 in (0..m).step_by(paths::DECODE_ROWS) {
                let g = (m - r0).min(paths::DECODE_ROWS);
                let (xg, yg) = (&x[r0 * k..(r0 + g) * k], &mut y[r0 * n..(r0 + g) * n]);
                self.product(w, packed, xg, g, b, yg)?;
            }
            return Ok(());
        }
        let isa = self.isa;
        let par = m2tok_kernels::Par::Pool(&mut self.pool);
        if let (ProductPath::Bf16Dot, Some(scratch)) = (path, self.bf16_dot.as_mut()) {
            bf16dot::matmul(par, isa, w, x, m, b, y, scratch)?;
            return Ok(());
        }
        match (path, packed, self.amx.as_mut(), self.int8.as_mut()) {
            (ProductPath::AmxPacked, Some(p), Some(scratch), _) => {
                amx::matmul(par, isa, amx::AmxWeights::Packed(p), x, m, b, y, scratch)?
            }
            (ProductPath::AmxBf16, _, Some(scratch), _) => {
                amx::matmul(par, isa, amx::AmxWeights::Expand(w), x, m, b, y, scratch)?
            }
            (ProductPath::Int8(layout), _, _, Some(s)) => {
                let (nq, nl) = int8::acts_len(m, k);
                let mut acts = QuantizedActs {
                    qs: &mut s.qs[..nq],
                    corr: &mut s.corr[..nl],
                    scale: &mut s.scale[..nl],
                };
                int8::quantize(isa, layout, x, m, k, &mut acts)?;
                int8::matmul(par, isa, w, &acts, m, b, y)?
            }
            (ProductPath::Int8Rows, _, _, Some(s)) => {
                let (nq, nd) = int8::gemm_acts_len(m, k);
                let (qs, d) = (&mut s.gemm_qs[..nq], &mut s.gemm_d[..nd]);
                int8::quantize_blocks(isa, x, m, k, qs, d)?;
                int8::gemm(par, isa, w, qs, d, m, b, y)?
            }
            _ => matmul::matmul(par, isa, w, x, m, b, y)?,
        }
        Ok(())
    }

    /// [`Compute::product`] without packed weights.
    pub fn matmul(
        &mut self,
        w: &Matrix<'_>,
        x: &[f32],
        m: usize,
        b: Option<&[f32]>,
        y: &mut [f32],
    ) -> Result<()> {
        self.product(w, None, x, m, b, y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compute::ComputeNeeds;
    use crate::compute::tests::values;
    use m2tok_kernels::dtype::{
        BlockQ4_0, BlockQ8_0, f32_to_bf16, quantize_row_q4_0, quantize_row_q8_0,
    };
    use m2tok_kernels::{Isa, WeightData};

    /// `wf` (rows of `k` values) quantized to Q8_0 and to Q4_0.
    fn int8_weights(wf: &[f32], k: usize) -> (Vec<BlockQ8_0>, Vec<BlockQ4_0>) {
        let mut q8 = vec![BlockQ8_0 { d: 0, qs: [0; 32] }; wf.len() / 32];
        let mut q4 = vec![BlockQ4_0 { d: 0, qs: [0; 16] }; wf.len() / 32];
        for (r, row) in wf.chunks_exact(k).enumerate() {
            quantize_row_q8_0(row, &mut q8[r * k / 32..(r + 1) * k / 32]);
            quantize_row_q4_0(row, &mut q4[r * k / 32..(r + 1) * k / 32]);
        }
        (q8, q4)
    }

    /// Rows exact: a product of `m` rows gives every row the bits of the same row alone
    /// (`m = 1`), for every weight type, int8 activations on and off, AMX on where it
    /// exists, one and two threads, ragged widths — and without it a many-row product is
    /// free to differ (so the test would catch a mode that does nothing).
    #[test]
    fn rows_exact_products_equal_one_row_products() {
        let isa = Isa::detect();
        let mut differ_without = 0;
        for (n, k, seed) in [(37, 64, 1u64), (70, 96, 2), (9, 160, 3)] {
            let wf = values(n * k, seed);
            let (q8, q4) = int8_weights(&wf, k);
            let bf: Vec<u16> = wf.iter().map(|&v| f32_to_bf16(v)).collect();
            let bias = values(n, seed + 10);
            let mats = [
                Matrix::new(WeightData::F32(&wf), n, k).unwrap(),
                Matrix::new(WeightData::Bf16(&bf), n, k).unwrap(),
                Matrix::new(WeightData::Q8_0(&q8), n, k).unwrap(),
                Matrix::new(WeightData::Q4_0(&q4), n, k).unwrap(),
            ];
            for m in [1, 3, 5, 8, 13, 33] {
                let x = values(m * k, seed + 100 + m as u64);
                for (threads, int8_on, amx_on) in [
                    (1, false, false),
                    (2, false, false),
                    (1, true, false),
                    (2, true, false),
                    (2, true, true),
                ] {
                    let mut c = Compute::new(isa, threads).unwrap();
                    let needs = ComputeNeeds {
                        rows: 64,
                        depth: k,
                        attention_amx: 0,
                    };
                    if int8_on && !m2tok_kernels::cpu::require("int8", c.enable_int8(&needs, None))
                    {
                        continue;
                    }
                    if amx_on && !m2tok_kernels::cpu::require("amx", c.enable_amx(&needs)) {
                        continue;
                    }
                    for w in &mats {
                        let mut alone = vec![0.0; m * n];
                        for i in 0..m {
                            c.product(
                                w,
                                None,
                                &x[i * k..(i + 1) * k],
                                1,
                                Some(&bias),
                                &mut alone[i * n..(i + 1) * n],
                            )
                            .unwrap();
                        }
                        c.set_rows_exact(true);
                        let mut all = vec![f32::NAN; m * n];
                        c.product(w, None, &x, m, Some(&bias), &mut all).unwrap();
                        c.set_rows_exact(false);
                        let mut free = vec![f32::NAN; m * n];
                        c.product(w, None, &x, m, Some(&bias), &mut free).unwrap();
                        differ_without += usize::from(free != alone);
                        let same = all
                            .iter()
                            .zip(&alone)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(
                            same,
                            "{:?} {n}×{k}, {m} rows, {threads} threads, int8 {int8_on}, amx {amx_on}: \
                             a row of the exact product differs from the row alone",
                            w.dtype()
                        );
                    }
                }
            }
        }
        // The scalar twins compute every row alone whatever the row count, so only a
        // vector ISA's many-row kernels can differ (and must, or the mode goes untested).
        if isa.kind() != m2tok_kernels::IsaKind::Scalar {
            assert!(
                differ_without > 0,
                "no many-row product differed from its rows alone without the mode: the test shows nothing"
            );
        }
    }

    /// From `DECODE_ROWS + 1` rows every vector int8 kernel takes the many-row kernel
    /// (`paths::int8_rows_min_rows`): with the vector packing it beats decode-kernel
    /// groups from 5 rows on every kernel measured. Before AVX2 packed in vector code, its
    /// products of 5–63 rows went in groups (the many-row kernel was 3–5× slower there).
    /// The many-row result equals the groups' within the int8 products' own tolerance
    /// (they quantize the same blocks; only the summation order differs), for every ISA
    /// this CPU has (AVX2 is checked on an AVX-512 machine too), Q8_0 and Q4_0, one and
    /// two threads.
    #[test]
    fn int8_products_of_five_rows_take_the_many_row_kernel() {
        let (n, k) = (40, 96);
        let wf = values(n * k, 7);
        let (q8, q4) = int8_weights(&wf, k);
        let mats = [
            Matrix::new(WeightData::Q8_0(&q8), n, k).unwrap(),
            Matrix::new(WeightData::Q4_0(&q4), n, k).unwrap(),
        ];
        let mut checked = 0;
        for isa in Isa::all_supported().filter(|i| int8::has_vector_kernel(*i)) {
            for threads in [1, 2] {
                let mut c = Compute::new(isa, threads).unwrap();
                let needs = ComputeNeeds {
                    rows: 200,
                    depth: k,
                    attention_amx: 0,
                };
                if !m2tok_kernels::cpu::require("int8", c.enable_int8(&needs, Some(true))) {
                    continue;
                }
                for w in &mats {
                    for m in [paths::DECODE_ROWS + 1, 13, 63, 64] {
                        assert_eq!(
                            c.product_path(w, false, m),
                            ProductPath::Int8Rows,
                            "{isa:?} {:?} {m} rows",
                            w.dtype()
                        );
                        let x = values(m * k, 100 + m as u64);
                        let mut all = vec![f32::NAN; m * n];
                        c.product(w, None, &x, m, None, &mut all).unwrap();
                        let mut groups = vec![f32::NAN; m * n];
                        for r0 in (0..m).step_by(paths::DECODE_ROWS) {
                            let g = (m - r0).min(paths::DECODE_ROWS);
                            let (xg, yg) =
                                (&x[r0 * k..(r0 + g) * k], &mut groups[r0 * n..(r0 + g) * n]);
                            c.product(w, None, xg, g, None, yg).unwrap();
                        }
                        let scale = groups.iter().fold(0.0f32, |a, v| a.max(v.abs()));
                        for (i, (a, b)) in all.iter().zip(&groups).enumerate() {
                            assert!(
                                (a - b).abs() <= 1e-5 * scale,
                                "{isa:?} {:?} {m} rows: output {i}: {a} vs groups {b}",
                                w.dtype()
                            );
                        }
                        checked += 1;
                    }
                }
            }
        }
        if int8::has_vector_kernel(Isa::detect()) {
            assert!(checked > 0, "no many-row int8 product was checked");
        }
    }
}
