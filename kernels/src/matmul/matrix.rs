//! A borrowed weight matrix in any stored element type.

use crate::dtype::{BlockQ4_0, BlockQ8_0, DType, QK, bf16_to_f32, f16_to_f32};
use crate::error::{KernelError, check, check_len};

/// The elements of a row-major weight matrix, borrowed (typically from the model mmap).
#[derive(Clone, Copy, Debug)]
pub enum WeightData<'a> {
    /// f32 values.
    F32(&'a [f32]),
    /// binary16 bits.
    F16(&'a [u16]),
    /// bfloat16 bits.
    Bf16(&'a [u16]),
    /// Q8_0 blocks, `cols / 32` per row.
    Q8_0(&'a [BlockQ8_0]),
    /// Q4_0 blocks, `cols / 32` per row.
    Q4_0(&'a [BlockQ4_0]),
}

impl WeightData<'_> {
    /// The element type.
    pub fn dtype(&self) -> DType {
        match self {
            WeightData::F32(_) => DType::F32,
            WeightData::F16(_) => DType::F16,
            WeightData::Bf16(_) => DType::BF16,
            WeightData::Q8_0(_) => DType::Q8_0,
            WeightData::Q4_0(_) => DType::Q4_0,
        }
    }
    fn units(&self) -> usize {
        match self {
            WeightData::F32(d) => d.len(),
            WeightData::F16(d) | WeightData::Bf16(d) => d.len(),
            WeightData::Q8_0(d) => d.len(),
            WeightData::Q4_0(d) => d.len(),
        }
    }
}

/// A `rows × cols` row-major weight matrix (PyTorch `Linear.weight` layout `[out, in]`):
/// `y = W x` maps `cols` inputs to `rows` outputs.
#[derive(Clone, Copy, Debug)]
pub struct Matrix<'a> {
    data: WeightData<'a>,
    rows: usize,
    cols: usize,
}

impl<'a> Matrix<'a> {
    /// Wraps `data` as `rows × cols`, checking that the length matches and that quantized
    /// rows are whole blocks.
    pub fn new(data: WeightData<'a>, rows: usize, cols: usize) -> Result<Self, KernelError> {
        const K: &str = "matrix";
        check(K, rows > 0 && cols > 0, "rows and cols must be positive")?;
        let units_per_row = if data.dtype().is_quantized() {
            check(
                K,
                cols.is_multiple_of(QK),
                "quantized rows must be a multiple of 32 columns",
            )?;
            cols / QK
        } else {
            cols
        };
        let expected = rows.checked_mul(units_per_row).ok_or(KernelError::Shape {
            kernel: K,
            reason: "size overflows",
        })?;
        check_len(K, "data", data.units(), expected)?;
        Ok(Matrix { data, rows, cols })
    }

    /// An f32 matrix.
    pub fn f32(data: &'a [f32], rows: usize, cols: usize) -> Result<Self, KernelError> {
        Matrix::new(WeightData::F32(data), rows, cols)
    }

    /// Output dimension.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Input dimension.
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// Element type.
    pub fn dtype(&self) -> DType {
        self.data.dtype()
    }
    /// The borrowed elements.
    pub fn data(&self) -> WeightData<'a> {
        self.data
    }
    /// Bytes the elements occupy (what one pass over the matrix reads).
    pub fn bytes(&self) -> usize {
        self.data
            .dtype()
            .bytes_for(self.rows * self.cols)
            .unwrap_or(usize::MAX)
    }

    /// Rows `start .. start + count` as a matrix of their own (no copy): used to compute
    /// only the logits a decoding step can choose from.
    pub fn row_range(&self, start: usize, count: usize) -> Result<Matrix<'a>, KernelError> {
        check(
            "matrix.row_range",
            count > 0 && start.checked_add(count).is_some_and(|e| e <= self.rows),
            "row range outside the matrix",
        )?;
        let per = if self.dtype().is_quantized() {
            self.cols / QK
        } else {
            self.cols
        };
        let (a, b) = (start * per, (start + count) * per);
        let data = match self.data {
            WeightData::F32(d) => WeightData::F32(&d[a..b]),
            WeightData::F16(d) => WeightData::F16(&d[a..b]),
            WeightData::Bf16(d) => WeightData::Bf16(&d[a..b]),
            WeightData::Q8_0(d) => WeightData::Q8_0(&d[a..b]),
            WeightData::Q4_0(d) => WeightData::Q4_0(&d[a..b]),
        };
        Ok(Matrix {
            data,
            rows: count,
            cols: self.cols,
        })
    }

    /// Element `(r, c)` as f32 (scalar, for reference code and tests).
    #[inline]
    pub fn get(&self, r: usize, c: usize) -> f32 {
        let i = r * self.cols + c;
        match self.data {
            WeightData::F32(d) => d[i],
            WeightData::F16(d) => f16_to_f32(d[i]),
            WeightData::Bf16(d) => bf16_to_f32(d[i]),
            WeightData::Q8_0(d) => {
                let b = &d[i / QK];
                f16_to_f32(b.d) * b.qs[i % QK] as f32
            }
            WeightData::Q4_0(d) => {
                let b = &d[i / QK];
                let j = i % QK;
                let q = if j < QK / 2 {
                    b.qs[j] & 15
                } else {
                    b.qs[j - QK / 2] >> 4
                };
                f16_to_f32(b.d) * (q as i32 - 8) as f32
            }
        }
    }

    /// Row `r` expanded to f32 into `out` (`out.len() == cols`).
    pub fn row_to_f32(&self, r: usize, out: &mut [f32]) {
        for (c, o) in out.iter_mut().enumerate().take(self.cols) {
            *o = self.get(r, c);
        }
    }
}
