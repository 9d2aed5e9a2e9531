//! A linear layer on the kernels, and the compute context every VLA stage runs with:
//! instruction set, thread pool, and the optional AMX path for prefill-sized products.

use crate::error::Result;
use m2tok_kernels::KernelError;
use m2tok_kernels::attention::{self, AttnInputs, AttnShape};
use m2tok_kernels::matmul::amx::PackedWeights;
use m2tok_kernels::matmul::int8::{self, ActLayout, QuantizedActs};
use m2tok_kernels::matmul::{self, amx};
use m2tok_kernels::pool::{SendPtr, ThreadPool};
use m2tok_kernels::{Isa, Matrix};
use m2tok_weights::ModelFile;

/// Where a stage runs: the ISA token, the pool (threads are explicit), and AMX.
pub struct Compute {
    /// Instruction set of the SIMD kernels.
    pub isa: Isa,
    /// Threads that share every product.
    pub pool: ThreadPool,
    /// AMX BF16 scratch when the AMX path is on (products of at least
    /// [`Compute::AMX_MIN_ROWS`] rows then round activations and weights to bfloat16).
    pub amx: Option<Vec<u16>>,
    /// Activation buffers of the int8 path when it is on (products of at most 4 rows with
    /// Q8_0/Q4_0 weights then quantize their inputs to int8 per 32-value block).
    pub int8: Option<Int8Scratch>,
}

/// Buffers for up to [`int8::MAX_ROWS`] quantized activation rows, sized at load.
pub struct Int8Scratch {
    qs: Vec<i8>,
    corr: Vec<i32>,
    scale: Vec<f32>,
    depth: usize,
}

impl Int8Scratch {
    /// Room for rows of up to `depth` values.
    pub fn new(depth: usize) -> Self {
        let (nq, nl) = int8::acts_len(int8::MAX_ROWS, depth);
        Int8Scratch {
            qs: vec![0; nq],
            corr: vec![0; nl],
            scale: vec![0.0; nl],
            depth,
        }
    }
}

impl Compute {
    /// Input rows from which a product goes through AMX when it is enabled.
    pub const AMX_MIN_ROWS: usize = 32;

    /// `y = x · wᵀ (+ b)` for `m` rows of `x`.
    pub fn matmul(
        &mut self,
        w: &Matrix<'_>,
        x: &[f32],
        m: usize,
        b: Option<&[f32]>,
        y: &mut [f32],
    ) -> Result<()> {
        Ok(self.product(w, None, x, m, b, y)?)
    }

    /// [`Compute::matmul`] with the kernels' error type (what attention's hook needs).
    /// `packed`, when given, is `w` laid out once as AMX tiles: prefill-sized products
    /// then read it instead of expanding `w` (same result, bit for bit).
    fn product(
        &mut self,
        w: &Matrix<'_>,
        packed: Option<&PackedWeights>,
        x: &[f32],
        m: usize,
        b: Option<&[f32]>,
        y: &mut [f32],
    ) -> std::result::Result<(), KernelError> {
        let (n, k) = (w.rows(), w.cols());
        let (x, y) = (&x[..m * k], &mut y[..m * n]);
        if m >= Self::AMX_MIN_ROWS
            && let Some(p) = packed
            && let Some(scratch) = self.amx.as_mut()
            && scratch.len() >= amx::packed_scratch_len(m, k)
        {
            return amx::matmul_packed_par(&mut self.pool, self.isa, p, x, m, b, y, scratch);
        }
        if m >= Self::AMX_MIN_ROWS
            && let Some(scratch) = self.amx.as_mut()
            && scratch.len() >= amx::scratch_len_par(m, k, self.pool.threads())
        {
            return amx::matmul_bf16_par(&mut self.pool, self.isa, w, x, m, b, y, scratch);
        }
        if m <= int8::MAX_ROWS
            && let Some(s) = self.int8.as_mut()
            && k <= s.depth
            && let Some(layout) = ActLayout::for_weights(w)
        {
            let (nq, nl) = int8::acts_len(m, k);
            let mut acts = QuantizedActs {
                qs: &mut s.qs[..nq],
                corr: &mut s.corr[..nl],
                scale: &mut s.scale[..nl],
            };
            int8::quantize(layout, x, m, k, &mut acts)?;
            return int8::matmul_par(&mut self.pool, self.isa, w, &acts, m, b, y);
        }
        matmul::matmul_par(&mut self.pool, self.isa, w, x, m, b, y)
    }

    /// Values from which a pointwise pass is split between the pool's threads (below, the
    /// wake-up costs more than it saves).
    pub const PAR_MIN_LEN: usize = 1 << 15;

    /// `f(x[part], y[part])` on contiguous parts of `x` and `y` (equal lengths), one per
    /// pool thread; parts start at multiples of 64 values.
    pub fn par_zip(&mut self, x: &mut [f32], y: &[f32], f: ZipKernel) -> Result<()> {
        let t = self.pool.threads();
        if t == 1 || x.len() < Self::PAR_MIN_LEN || y.len() != x.len() {
            return Ok(f(self.isa, x, y)?);
        }
        let (isa, n, xp) = (self.isa, x.len(), SendPtr(x.as_mut_ptr()));
        let failed = std::sync::atomic::AtomicBool::new(false);
        let job = |i: usize| {
            let r = m2tok_kernels::pool::split_range(n, t, 64, i);
            if r.is_empty() {
                return;
            }
            // SAFETY: the parts of different threads are disjoint and inside x.
            let xs = unsafe { std::slice::from_raw_parts_mut(xp.get().add(r.start), r.len()) };
            if f(isa, xs, &y[r]).is_err() {
                failed.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        };
        self.pool.run(&job).map_err(|_| KernelError::Shape {
            kernel: "par_zip",
            reason: "a pool thread panicked",
        })?;
        if failed.load(std::sync::atomic::Ordering::Relaxed) {
            return Ok(f(self.isa, x, y)?); // reports the kernel's own error
        }
        Ok(())
    }

    /// `f(x[part])` in place on contiguous parts of `x`, one per pool thread.
    pub fn par_map(&mut self, x: &mut [f32], f: fn(Isa, &mut [f32])) -> Result<()> {
        let t = self.pool.threads();
        if t == 1 || x.len() < Self::PAR_MIN_LEN {
            f(self.isa, x);
            return Ok(());
        }
        let (isa, n, xp) = (self.isa, x.len(), SendPtr(x.as_mut_ptr()));
        let job = |i: usize| {
            let r = m2tok_kernels::pool::split_range(n, t, 64, i);
            if r.is_empty() {
                return;
            }
            // SAFETY: the parts of different threads are disjoint and inside x.
            let xs = unsafe { std::slice::from_raw_parts_mut(xp.get().add(r.start), r.len()) };
            f(isa, xs);
        };
        Ok(self.pool.run(&job).map_err(|_| KernelError::Shape {
            kernel: "par_map",
            reason: "a pool thread panicked",
        })?)
    }

    /// Attention scratch (f32) that [`Compute::attention`] needs on `threads` threads: per
    /// thread, the per-head buffers and the output columns of its share of the KV heads.
    pub fn attention_scratch_len(shape: &AttnShape, threads: usize) -> usize {
        let t = threads.max(1);
        t * Self::attention_part_len(shape, t)
    }

    fn attention_part_len(shape: &AttnShape, threads: usize) -> usize {
        let group = shape.heads / shape.kv_heads.max(1);
        let heads_each = shape.kv_heads.div_ceil(threads);
        attention::gemm_scratch_len(shape) + shape.n_q * heads_each * group * shape.head_dim
    }

    /// AMX scratch (u16) each thread of [`Compute::attention`] needs for its products.
    pub fn attention_amx_len(shape: &AttnShape) -> usize {
        let group = shape.heads / shape.kv_heads.max(1);
        amx::scratch_len(shape.n_q * group, shape.n_kv.max(shape.head_dim))
    }

    /// Attention through matrix products ([`attention::attention_gemm_heads`]): the pool's
    /// threads split the KV heads, and each head's two products go through AMX when it is
    /// on (scores and probabilities then round to bfloat16, like every AMX product).
    /// `scratch` must hold [`Compute::attention_scratch_len`] for the pool's threads.
    pub fn attention(
        &mut self,
        shape: &AttnShape,
        inp: &AttnInputs<'_>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<()> {
        let isa = self.isa;
        let t = self.pool.threads().min(shape.kv_heads).max(1);
        let part = Self::attention_part_len(shape, t);
        let need = t * part;
        if scratch.len() < need {
            return Err(KernelError::Len {
                kernel: "attention",
                what: "scratch",
                got: scratch.len(),
                expected: need,
            }
            .into());
        }
        let amx_each = Self::attention_amx_len(shape);
        let amx = match self.amx.as_mut() {
            Some(a) if a.len() >= t * amx_each => Some(SendPtr(a.as_mut_ptr())),
            _ => None,
        };
        let scr = SendPtr(scratch.as_mut_ptr());
        let failed = std::sync::atomic::AtomicBool::new(false);
        let job = |i: usize| {
            if i >= t {
                return;
            }
            let heads = m2tok_kernels::pool::split_range(shape.kv_heads, t, 1, i);
            if heads.is_empty() {
                return;
            }
            // SAFETY: thread i uses only part i of the scratch buffers, which hold t parts.
            let (mine, amx_mine) = unsafe {
                (
                    std::slice::from_raw_parts_mut(scr.get().add(i * part), part),
                    amx.map(|a| {
                        std::slice::from_raw_parts_mut(a.get().add(i * amx_each), amx_each)
                    }),
                )
            };
            let (work, compact) = mine.split_at_mut(attention::gemm_scratch_len(shape));
            let mut amx_mine = amx_mine;
            let mut product = |w: &Matrix<'_>, x: &[f32], m: usize, y: &mut [f32]| match amx_mine
                .as_deref_mut()
            {
                Some(a) if m >= Self::AMX_MIN_ROWS => amx::matmul_bf16(isa, w, x, m, None, y, a),
                _ => matmul::matmul(isa, w, x, m, None, y),
            };
            let group = shape.heads / shape.kv_heads;
            let width = heads.len() * group * shape.head_dim;
            let r = attention::attention_gemm_heads(
                isa,
                shape,
                inp,
                heads,
                &mut compact[..shape.n_q * width],
                work,
                &mut product,
            );
            if r.is_err() {
                failed.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        };
        self.pool.run(&job).map_err(|_| KernelError::Shape {
            kernel: "attention",
            reason: "a pool thread panicked",
        })?;
        if failed.into_inner() {
            return Err(KernelError::Shape {
                kernel: "attention",
                reason: "shapes or scratch do not fit the attention",
            }
            .into());
        }
        // Each thread's output columns are one contiguous run per query row.
        let group = shape.heads / shape.kv_heads;
        let row = shape.heads * shape.head_dim;
        let out = &mut out[..shape.n_q * row];
        for i in 0..t {
            let heads = m2tok_kernels::pool::split_range(shape.kv_heads, t, 1, i);
            let width = heads.len() * group * shape.head_dim;
            let at = heads.start * group * shape.head_dim;
            let compact =
                &scratch[i * part + attention::gemm_scratch_len(shape)..][..shape.n_q * width];
            for (q, src) in compact
                .chunks_exact(width.max(1))
                .enumerate()
                .take(shape.n_q)
            {
                out[q * row + at..q * row + at + width].copy_from_slice(src);
            }
        }
        Ok(())
    }
}

/// A binary pointwise kernel in place (`x = f(x, y)`), as [`Compute::par_zip`] runs it.
pub type ZipKernel = fn(Isa, &mut [f32], &[f32]) -> std::result::Result<(), KernelError>;

/// `y = x · Wᵀ + b`, weights borrowed from the model file (any stored type).
pub struct Linear<'a> {
    /// `[out, in]`.
    pub w: Matrix<'a>,
    /// `[out]`, if the layer has a bias.
    pub b: Option<&'a [f32]>,
    /// `w` as AMX BF16 tiles, once [`Linear::pack_for_amx`] has run (~2 bytes per weight).
    pub packed: Option<PackedWeights>,
}

impl<'a> Linear<'a> {
    /// Loads `prefix.weight` (`[out, in]`) and, with `bias`, `prefix.bias` (`[out]`).
    pub fn load(
        f: &'a ModelFile,
        prefix: &str,
        out: usize,
        inp: usize,
        bias: bool,
    ) -> Result<Self> {
        let t = f.tensor(&format!("{prefix}.weight"))?;
        t.expect_shape(&[out, inp])?;
        let b = if bias {
            Some(vector(f, &format!("{prefix}.bias"), out)?)
        } else {
            None
        };
        Ok(Linear {
            w: t.matrix()?,
            b,
            packed: None,
        })
    }

    /// Output width.
    pub fn out(&self) -> usize {
        self.w.rows()
    }

    /// Lays the weights out once as AMX tiles, so prefill-sized products (at least
    /// [`Compute::AMX_MIN_ROWS`] rows) skip expanding them on every call. Returns the
    /// bytes this adds. Needs AMX.
    pub fn pack_for_amx(&mut self, pool: &mut ThreadPool, isa: Isa) -> Result<usize> {
        let p = PackedWeights::pack_par(pool, isa, &self.w)?;
        let bytes = p.bytes();
        self.packed = Some(p);
        Ok(bytes)
    }

    /// `y[..m · out] = x[..m · in] · Wᵀ + b`.
    pub fn forward(&self, c: &mut Compute, x: &[f32], m: usize, y: &mut [f32]) -> Result<()> {
        Ok(c.product(&self.w, self.packed.as_ref(), x, m, self.b, y)?)
    }
}

/// A 1-D f32 tensor of `len` values (norm weights, biases).
pub fn vector<'a>(f: &'a ModelFile, name: &str, len: usize) -> Result<&'a [f32]> {
    let t = f.tensor(name)?;
    t.expect_shape(&[len])?;
    Ok(t.as_f32()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use m2tok_kernels::attention::{KvLayout, Visibility};

    fn values(n: usize, seed: u64) -> Vec<f32> {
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

    /// The threaded attention (KV heads split over the pool, outputs merged) against the
    /// one-thread kernel: bit-equal without AMX, close with it.
    #[test]
    fn pointwise_passes_on_the_pool_equal_one_thread() {
        use m2tok_kernels::activation;
        let isa = Isa::detect();
        let mut c = Compute {
            isa,
            pool: ThreadPool::new(2).unwrap(),
            amx: None,
            int8: None,
        };
        // Above and below the split threshold, with a ragged tail.
        for n in [Compute::PAR_MIN_LEN * 3 + 77, 1000] {
            let (g, u) = (values(n, 4), values(n, 5));
            let mut want = g.clone();
            activation::swiglu_inplace(isa, &mut want, &u).unwrap();
            let mut got = g.clone();
            c.par_zip(&mut got, &u, activation::swiglu_inplace).unwrap();
            assert_eq!(got, want);
            let mut want = g.clone();
            activation::gelu_tanh(isa, &mut want);
            let mut got = g.clone();
            c.par_map(&mut got, activation::gelu_tanh).unwrap();
            assert_eq!(got, want);
        }
        // A length mismatch is the kernel's error, not a panic.
        let mut short = vec![0.0; Compute::PAR_MIN_LEN * 2];
        let long = vec![0.0; Compute::PAR_MIN_LEN * 2 + 1];
        assert!(
            c.par_zip(&mut short, &long, activation::swiglu_inplace)
                .is_err()
        );
    }

    #[test]
    fn threaded_attention_matches_the_kernel() {
        let isa = Isa::detect();
        for (n_q, n_kv, heads, kv_heads, d, causal) in [
            (37, 37, 6, 3, 24, true),
            (40, 45, 14, 2, 64, true),
            (33, 33, 5, 5, 72, false),
        ] {
            let shape = AttnShape {
                n_q,
                n_kv,
                heads,
                kv_heads,
                head_dim: d,
            };
            let q = values(n_q * heads * d, 1);
            let k = values(n_kv * kv_heads * d, 2);
            let v = values(n_kv * kv_heads * d, 3);
            let mask: Vec<bool> = (0..n_kv).map(|j| j % 7 != 3).collect();
            let vis = if causal {
                Visibility::Masked {
                    mask: &mask,
                    causal_offset: Some(n_kv - n_q),
                }
            } else {
                Visibility::All
            };
            let inp = AttnInputs {
                q: &q,
                k: &k,
                v: &v,
                kv: KvLayout::packed(&shape),
                vis,
                scale: 1.0 / (d as f32).sqrt(),
            };
            let mut want = vec![0.0; n_q * heads * d];
            let mut s1 = vec![0.0; attention::gemm_scratch_len(&shape)];
            attention::attention_gemm(isa, &shape, &inp, &mut want, &mut s1).unwrap();
            for amx_on in [false, true] {
                if amx_on && !amx::is_available() {
                    continue;
                }
                let mut c = Compute {
                    isa,
                    pool: ThreadPool::new(2).unwrap(),
                    amx: amx_on.then(|| vec![0u16; 2 * Compute::attention_amx_len(&shape)]),
                    int8: None,
                };
                let mut got = vec![f32::NAN; n_q * heads * d];
                let mut s2 = vec![0.0; Compute::attention_scratch_len(&shape, 2)];
                c.attention(&shape, &inp, &mut got, &mut s2).unwrap();
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                if amx_on {
                    assert!(worst < 3e-2, "{shape:?} AMX: max abs error {worst}");
                } else {
                    assert_eq!(worst, 0.0, "{shape:?}: threaded result differs");
                    assert!(got.iter().all(|x| x.is_finite()));
                }
            }
        }
    }
}
