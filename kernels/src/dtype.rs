//! Element types of weight tensors, ggml-compatible block layouts, and their scalar
//! conversions (the reference twins of the SIMD loads in `simd/`).

/// Element type of a stored tensor. Quantized types are stored in blocks of
/// [`DType::block_elems`] values along the innermost (contiguous) dimension.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    /// IEEE-754 binary32.
    F32,
    /// IEEE-754 binary16.
    F16,
    /// bfloat16 (upper half of a binary32).
    BF16,
    /// ggml Q8_0: blocks of 32 int8 with one f16 scale.
    Q8_0,
    /// ggml Q4_0: blocks of 32 4-bit values (offset 8) with one f16 scale.
    Q4_0,
}

/// One row of the type table: ggml's type code and block geometry.
#[derive(Clone, Copy, Debug)]
pub struct TypeTraits {
    /// The type this row describes.
    pub dtype: DType,
    /// ggml's `GGML_TYPE_*` code, as stored in GGUF tensor infos.
    pub ggml_code: u32,
    /// Name as printed by `inspect` and accepted by `convert --type`.
    pub name: &'static str,
    /// Values per block (1 for plain float types).
    pub block_elems: usize,
    /// Bytes per block.
    pub block_bytes: usize,
}

/// The type table, one row per supported type.
pub const TYPE_TABLE: [TypeTraits; 5] = [
    TypeTraits {
        dtype: DType::F32,
        ggml_code: 0,
        name: "f32",
        block_elems: 1,
        block_bytes: 4,
    },
    TypeTraits {
        dtype: DType::F16,
        ggml_code: 1,
        name: "f16",
        block_elems: 1,
        block_bytes: 2,
    },
    TypeTraits {
        dtype: DType::Q4_0,
        ggml_code: 2,
        name: "q4_0",
        block_elems: QK,
        block_bytes: 18,
    },
    TypeTraits {
        dtype: DType::Q8_0,
        ggml_code: 8,
        name: "q8_0",
        block_elems: QK,
        block_bytes: 34,
    },
    TypeTraits {
        dtype: DType::BF16,
        ggml_code: 30,
        name: "bf16",
        block_elems: 1,
        block_bytes: 2,
    },
];

impl DType {
    /// This type's row of [`TYPE_TABLE`].
    pub fn traits(self) -> &'static TypeTraits {
        // The table holds every variant; the fallback is never taken.
        TYPE_TABLE
            .iter()
            .find(|t| t.dtype == self)
            .unwrap_or(&TYPE_TABLE[0])
    }
    /// The type with ggml code `code`, if supported.
    pub fn from_ggml_code(code: u32) -> Option<DType> {
        TYPE_TABLE
            .iter()
            .find(|t| t.ggml_code == code)
            .map(|t| t.dtype)
    }
    /// The type named `name` (case-insensitive), if supported.
    pub fn from_name(name: &str) -> Option<DType> {
        TYPE_TABLE
            .iter()
            .find(|t| t.name.eq_ignore_ascii_case(name))
            .map(|t| t.dtype)
    }
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        self.traits().name
    }
    /// Values per block.
    pub fn block_elems(self) -> usize {
        self.traits().block_elems
    }
    /// Bytes per block.
    pub fn block_bytes(self) -> usize {
        self.traits().block_bytes
    }
    /// Bytes needed for `elems` values, or `None` if `elems` is not a whole number of
    /// blocks or the size overflows.
    pub fn bytes_for(self, elems: usize) -> Option<usize> {
        let t = self.traits();
        if !elems.is_multiple_of(t.block_elems) {
            return None;
        }
        (elems / t.block_elems).checked_mul(t.block_bytes)
    }
    /// Whether the type is block-quantized.
    pub fn is_quantized(self) -> bool {
        self.block_elems() > 1
    }
}

/// Values per quantization block for Q8_0 and Q4_0.
pub const QK: usize = 32;

/// A ggml Q8_0 block: value `i` is `f16(d) * qs[i]`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockQ8_0 {
    /// Scale, IEEE binary16 bits.
    pub d: u16,
    /// Quantized values.
    pub qs: [i8; QK],
}

/// A ggml Q4_0 block: value `i < 16` is `f16(d) * ((qs[i] & 15) - 8)`, value `i + 16` is
/// `f16(d) * ((qs[i] >> 4) - 8)`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockQ4_0 {
    /// Scale, IEEE binary16 bits.
    pub d: u16,
    /// Packed nibbles.
    pub qs: [u8; QK / 2],
}

// The byte layouts must match ggml's exactly: files are exchanged with ggml tools.
const _: () = assert!(std::mem::size_of::<BlockQ8_0>() == 34);
const _: () = assert!(std::mem::size_of::<BlockQ4_0>() == 18);
const _: () = assert!(std::mem::align_of::<BlockQ8_0>() == 2);
const _: () = assert!(std::mem::align_of::<BlockQ4_0>() == 2);

/// bfloat16 bits to f32 (exact).
#[inline]
pub fn bf16_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// f32 to bfloat16 bits, round to nearest even; NaN stays a quiet NaN of the same sign.
#[inline]
pub fn f32_to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) as u16) | 0x0040;
    }
    let bias = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(bias) >> 16) as u16
}

/// IEEE binary16 bits to f32 (exact, subnormals included).
#[inline]
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h as u32) & 0x8000) << 16;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: value = m * 2^-24.
            let v = m as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, 0) => sign | 0x7f80_0000,
        (0x1f, m) => sign | 0x7fc0_0000 | (m << 13),
        (e, m) => sign | ((e + 112) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// f32 to IEEE binary16 bits, round to nearest even, overflow to infinity.
#[inline]
pub fn f32_to_f16(x: f32) -> u16 {
    let bits = x.to_bits();
    let sign = ((bits >> 16) & 0x8000) as u16;
    let abs = bits & 0x7fff_ffff;
    if abs > 0x7f80_0000 {
        return sign | 0x7e00 | ((abs >> 13) & 0x3ff) as u16;
    }
    if abs >= 0x477f_f000 {
        // 65520 and above round to infinity (infinity itself included).
        return sign | 0x7c00;
    }
    let exp = (abs >> 23) as i32;
    if exp < 113 {
        // Result is subnormal or zero: value / 2^-24, rounded to nearest even.
        let v = f32::from_bits(abs) * 16_777_216.0;
        let r = v.round_ties_even() as u32;
        return sign | r as u16;
    }
    let man = abs & 0x7f_ffff;
    let mut h = (((exp - 112) as u32) << 10) | (man >> 13);
    let rest = man & 0x1fff;
    if rest > 0x1000 || (rest == 0x1000 && (h & 1) == 1) {
        h += 1;
    }
    if h >= 0x7c00 {
        return sign | 0x7c00;
    }
    sign | h as u16
}

/// Quantizes one row of `x` (length a multiple of 32) into Q8_0 blocks, as ggml does:
/// `d = max|x| / 127`, `q = round(x / d)`.
pub fn quantize_row_q8_0(x: &[f32], out: &mut [BlockQ8_0]) {
    for (chunk, blk) in x.chunks_exact(QK).zip(out.iter_mut()) {
        let amax = chunk.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let d = amax / 127.0;
        let id = if d != 0.0 { 1.0 / d } else { 0.0 };
        blk.d = f32_to_f16(d);
        for (q, v) in blk.qs.iter_mut().zip(chunk) {
            *q = (v * id).round() as i8;
        }
    }
}

/// Quantizes one row of `x` (length a multiple of 32) into Q4_0 blocks, as ggml does: the
/// value of largest magnitude maps to -8, `q = clamp(x / d + 8.5, 0, 15)`.
pub fn quantize_row_q4_0(x: &[f32], out: &mut [BlockQ4_0]) {
    for (chunk, blk) in x.chunks_exact(QK).zip(out.iter_mut()) {
        let mut amax = 0.0f32;
        let mut max = 0.0f32;
        for &v in chunk {
            if v.abs() > amax {
                amax = v.abs();
                max = v;
            }
        }
        let d = max / -8.0;
        let id = if d != 0.0 { 1.0 / d } else { 0.0 };
        blk.d = f32_to_f16(d);
        for j in 0..QK / 2 {
            let q0 = ((chunk[j] * id + 8.5) as i32).clamp(0, 15) as u8;
            let q1 = ((chunk[j + QK / 2] * id + 8.5) as i32).clamp(0, 15) as u8;
            blk.qs[j] = q0 | (q1 << 4);
        }
    }
}

/// Expands Q8_0 blocks to f32 (`out.len() == 32 * blocks.len()`).
pub fn dequantize_row_q8_0(blocks: &[BlockQ8_0], out: &mut [f32]) {
    for (blk, chunk) in blocks.iter().zip(out.chunks_exact_mut(QK)) {
        let d = f16_to_f32(blk.d);
        for (o, &q) in chunk.iter_mut().zip(&blk.qs) {
            *o = d * q as f32;
        }
    }
}

/// Expands Q4_0 blocks to f32 (`out.len() == 32 * blocks.len()`).
pub fn dequantize_row_q4_0(blocks: &[BlockQ4_0], out: &mut [f32]) {
    for (blk, chunk) in blocks.iter().zip(out.chunks_exact_mut(QK)) {
        let d = f16_to_f32(blk.d);
        for j in 0..QK / 2 {
            chunk[j] = d * ((blk.qs[j] & 15) as i32 - 8) as f32;
            chunk[j + QK / 2] = d * ((blk.qs[j] >> 4) as i32 - 8) as f32;
        }
    }
}
