//! Shared helpers of the kernel tests: deterministic random data and tolerances.
#![allow(dead_code)]

use m2tok_kernels::Isa;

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
