//! Shared helpers of the kernel tests: deterministic random data and tolerances.
#![allow(dead_code)]

use m2tok_kernels::dtype::{
    BlockQ4_0, BlockQ8_0, QK, f32_to_bf16, f32_to_f16, quantize_row_q4_0, quantize_row_q8_0,
};
use m2tok_kernels::matmul::{Matrix, WeightData};
use m2tok_kernels::{DType, Isa};

/// xorshift64* generator: tests draw shapes from proptest and values from this.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
    /// Mostly in [-2, 2], one value in 16 up to ±20: never only zeros.
    pub fn values(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| {
                if self.next_u64().is_multiple_of(16) {
                    self.uniform(-20.0, 20.0)
                } else {
                    self.uniform(-2.0, 2.0)
                }
            })
            .collect()
    }
}

/// Every non-scalar ISA this CPU supports (the ones to compare against the twin).
pub fn simd_isas() -> Vec<Isa> {
    Isa::all_supported().filter(|i| *i != Isa::SCALAR).collect()
}

/// Asserts `|a - b| <= atol + rtol·|b|` element-wise, naming the first offender.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], rtol: f32, atol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = (g - w).abs() <= atol + rtol * w.abs() || (g.is_nan() && w.is_nan());
        assert!(ok, "{what}: element {i}: got {g}, want {w}");
    }
}

/// Weights of any stored type, owned, for [`view`].
pub struct Owned {
    /// F32 values.
    pub f32s: Vec<f32>,
    /// BF16 or F16 bits.
    pub u16s: Vec<u16>,
    /// Q8_0 blocks.
    pub q8: Vec<BlockQ8_0>,
    /// Q4_0 blocks.
    pub q4: Vec<BlockQ4_0>,
}

/// `vals` (`rows × cols`, row-major) stored as `dtype` (quantized row by row).
pub fn make(dtype: DType, vals: &[f32], rows: usize, cols: usize) -> Owned {
    let mut o = Owned {
        f32s: vec![],
        u16s: vec![],
        q8: vec![],
        q4: vec![],
    };
    match dtype {
        DType::F32 => o.f32s = vals.to_vec(),
        DType::BF16 => o.u16s = vals.iter().map(|&v| f32_to_bf16(v)).collect(),
        DType::F16 => o.u16s = vals.iter().map(|&v| f32_to_f16(v)).collect(),
        DType::Q8_0 => {
            o.q8 = vec![BlockQ8_0 { d: 0, qs: [0; QK] }; rows * cols / QK];
            for r in 0..rows {
                quantize_row_q8_0(
                    &vals[r * cols..(r + 1) * cols],
                    &mut o.q8[r * cols / QK..(r + 1) * cols / QK],
                );
            }
        }
        DType::Q4_0 => {
            o.q4 = vec![
                BlockQ4_0 {
                    d: 0,
                    qs: [0; QK / 2]
                };
                rows * cols / QK
            ];
            for r in 0..rows {
                quantize_row_q4_0(
                    &vals[r * cols..(r + 1) * cols],
                    &mut o.q4[r * cols / QK..(r + 1) * cols / QK],
                );
            }
        }
    }
    o
}

/// The matrix view of weights made by [`make`].
pub fn view(o: &Owned, dtype: DType, rows: usize, cols: usize) -> Matrix<'_> {
    let data = match dtype {
        DType::F32 => WeightData::F32(&o.f32s),
        DType::BF16 => WeightData::Bf16(&o.u16s),
        DType::F16 => WeightData::F16(&o.u16s),
        DType::Q8_0 => WeightData::Q8_0(&o.q8),
        DType::Q4_0 => WeightData::Q4_0(&o.q4),
    };
    Matrix::new(data, rows, cols).expect("valid test matrix")
}
