//! Validating GGUF parser over a byte slice (the mmap, or a buffer in tests and fuzzing).
//!
//! Every count is bounded by the bytes left before anything is allocated for it, every
//! offset and size is computed with checked arithmetic, and every failure is an error
//! naming the structure, key or tensor.

use super::value::{Value, ValueType};
use super::{
    DEFAULT_ALIGNMENT, KEY_ALIGNMENT, MAGIC, MAX_ARRAY_DEPTH, MAX_DIMS, MAX_KEY_LEN, VERSION,
};
use crate::error::{Result, WeightsError};
use m2tok_kernels::DType;
use std::collections::HashMap;

/// One tensor's entry in the file.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorInfo {
    /// Name (checkpoint path such as `model.layers.0.mlp.up_proj.weight`).
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Dimensions in GGUF order: innermost (contiguous) first.
    pub dims: Vec<usize>,
    /// Absolute byte offset of the data in the file.
    pub offset: usize,
    /// Bytes of data.
    pub size: usize,
}

impl TensorInfo {
    /// Shape outermost first (PyTorch order): `[out, in]` for a linear weight.
    pub fn shape(&self) -> Vec<usize> {
        self.dims.iter().rev().copied().collect()
    }
    /// Number of elements.
    pub fn elems(&self) -> usize {
        self.dims.iter().product()
    }
}

/// A parsed GGUF header: metadata, tensor infos and where the data section begins.
#[derive(Clone, Debug)]
pub struct Gguf {
    /// Metadata in file order.
    pub metadata: Vec<(String, Value)>,
    /// Tensor infos in file order, offsets absolute.
    pub tensors: Vec<TensorInfo>,
    /// Alignment of the data section and of every tensor.
    pub alignment: usize,
    /// Absolute offset of the data section.
    pub data_offset: usize,
    key_index: HashMap<String, usize>,
    tensor_index: HashMap<String, usize>,
}

struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn remaining(&self) -> u64 {
        (self.buf.len() - self.pos) as u64
    }
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        let end = end.ok_or(WeightsError::Truncated {
            what,
            offset: self.pos,
        })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N]> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u16(&mut self, what: &'static str) -> Result<u16> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &'static str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    /// A length-prefixed string, its length bounded by `limit` and by the bytes left.
    fn string(&mut self, what: &'static str, limit: u64) -> Result<String> {
        let at = self.pos;
        let len = self.u64(what)?;
        if len > limit.min(self.remaining()) {
            return Err(if len > limit {
                WeightsError::TooLarge {
                    what: format!("{what} length at byte {at}"),
                    value: len,
                    limit,
                }
            } else {
                WeightsError::Truncated {
                    what,
                    offset: self.pos,
                }
            });
        }
        let bytes = self.take(len as usize, what)?;
        String::from_utf8(bytes.to_vec())
            .map_err(|_| WeightsError::InvalidUtf8 { what, offset: at })
    }
}

fn bad_value(key: &str, detail: impl Into<String>) -> WeightsError {
    WeightsError::BadValue {
        key: key.to_string(),
        detail: detail.into(),
    }
}

fn read_value(c: &mut Cursor<'_>, key: &str, ty: ValueType, depth: usize) -> Result<Value> {
    const W: &str = "metadata value";
    Ok(match ty {
        ValueType::U8 => Value::U8(c.u8(W)?),
        ValueType::I8 => Value::I8(c.u8(W)? as i8),
        ValueType::U16 => Value::U16(c.u16(W)?),
        ValueType::I16 => Value::I16(c.u16(W)? as i16),
        ValueType::U32 => Value::U32(c.u32(W)?),
        ValueType::I32 => Value::I32(c.u32(W)? as i32),
        ValueType::F32 => Value::F32(f32::from_bits(c.u32(W)?)),
        ValueType::U64 => Value::U64(c.u64(W)?),
        ValueType::I64 => Value::I64(c.u64(W)? as i64),
        ValueType::F64 => Value::F64(f64::from_bits(c.u64(W)?)),
        ValueType::Bool => match c.u8(W)? {
            0 => Value::Bool(false),
            1 => Value::Bool(true),
            b => return Err(bad_value(key, format!("bool byte {b}"))),
        },
        ValueType::String => Value::String(c.string("metadata string", u64::MAX)?),
        ValueType::Array => {
            if depth >= MAX_ARRAY_DEPTH {
                return Err(bad_value(
                    key,
                    format!("arrays nested deeper than {MAX_ARRAY_DEPTH}"),
                ));
            }
            let code = c.u32("array type")?;
            let elem = ValueType::from_code(code)
                .ok_or_else(|| bad_value(key, format!("array element type {code}")))?;
            let len = c.u64("array length")?;
            let limit = c.remaining() / elem.min_size();
            if len > limit {
                return Err(WeightsError::TooLarge {
                    what: format!("array length of {key:?}"),
                    value: len,
                    limit,
                });
            }
            let mut items = Vec::with_capacity(len as usize);
            for _ in 0..len {
                items.push(read_value(c, key, elem, depth + 1)?);
            }
            Value::Array(elem, items)
        }
    })
}

impl Gguf {
    /// Parses and validates the header of a GGUF v3 file held in `buf` (the whole file).
    pub fn parse(buf: &[u8]) -> Result<Gguf> {
        let mut c = Cursor { buf, pos: 0 };
        let magic = c.u32("magic")?;
        if magic != MAGIC {
            return Err(WeightsError::BadMagic(magic));
        }
        let version = c.u32("version")?;
        if version != VERSION {
            return Err(WeightsError::UnsupportedVersion(version));
        }
        let n_tensors = c.u64("tensor count")?;
        let n_kv = c.u64("metadata count")?;
        // Each tensor info takes at least 28 bytes, each key/value at least 13.
        let limit = c.remaining() / 28;
        if n_tensors > limit {
            return Err(WeightsError::TooLarge {
                what: "tensor count".into(),
                value: n_tensors,
                limit,
            });
        }
        let limit = c.remaining() / 13;
        if n_kv > limit {
            return Err(WeightsError::TooLarge {
                what: "metadata count".into(),
                value: n_kv,
                limit,
            });
        }

        let mut metadata = Vec::with_capacity(n_kv as usize);
        let mut key_index = HashMap::with_capacity(n_kv as usize);
        for _ in 0..n_kv {
            let key = c.string("metadata key", MAX_KEY_LEN)?;
            let code = c.u32("value type")?;
            let ty = ValueType::from_code(code)
                .ok_or_else(|| bad_value(&key, format!("type code {code}")))?;
            let value = read_value(&mut c, &key, ty, 0)?;
            if key_index.insert(key.clone(), metadata.len()).is_some() {
                return Err(WeightsError::DuplicateKey(key));
            }
            metadata.push((key, value));
        }

        let alignment = match key_index.get(KEY_ALIGNMENT).map(|&i| &metadata[i].1) {
            None => DEFAULT_ALIGNMENT,
            Some(Value::U32(a)) if a.is_power_of_two() && *a >= 8 => *a as u64,
            Some(v) => {
                return Err(WeightsError::WrongKey {
                    key: KEY_ALIGNMENT.into(),
                    expected: "u32 power of two >= 8".into(),
                    found: v.summary(),
                });
            }
        } as usize;

        let mut tensors = Vec::with_capacity(n_tensors as usize);
        let mut tensor_index = HashMap::with_capacity(n_tensors as usize);
        let mut rel_offsets = Vec::with_capacity(n_tensors as usize);
        for _ in 0..n_tensors {
            let name = c.string("tensor name", MAX_KEY_LEN)?;
            let n_dims = c.u32("tensor dimension count")? as usize;
            if n_dims == 0 || n_dims > MAX_DIMS {
                return Err(WeightsError::BadShape {
                    tensor: name,
                    reason: format!("{n_dims} dimensions"),
                });
            }
            let mut dims = Vec::with_capacity(n_dims);
            for _ in 0..n_dims {
                let d = c.u64("tensor dimension")?;
                if d == 0 || d > u32::MAX as u64 {
                    return Err(WeightsError::BadShape {
                        tensor: name,
                        reason: format!("dimension {d}"),
                    });
                }
                dims.push(d as usize);
            }
            let code = c.u32("tensor type")?;
            let dtype =
                DType::from_ggml_code(code).ok_or_else(|| WeightsError::UnsupportedType {
                    tensor: name.clone(),
                    code,
                })?;
            let rel = c.u64("tensor offset")?;
            let elems = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
            let elems = elems.ok_or_else(|| WeightsError::BadShape {
                tensor: name.clone(),
                reason: "element count overflows".into(),
            })?;
            if dims[0] % dtype.block_elems() != 0 {
                return Err(WeightsError::BadShape {
                    tensor: name,
                    reason: format!(
                        "innermost dimension {} is not a multiple of the {} block size {}",
                        dims[0],
                        dtype.name(),
                        dtype.block_elems()
                    ),
                });
            }
            let size = dtype
                .bytes_for(elems)
                .ok_or_else(|| WeightsError::BadShape {
                    tensor: name.clone(),
                    reason: "byte size overflows".into(),
                })?;
            if tensor_index.insert(name.clone(), tensors.len()).is_some() {
                return Err(WeightsError::DuplicateTensor(name));
            }
            rel_offsets.push(rel);
            tensors.push(TensorInfo {
                name,
                dtype,
                dims,
                offset: 0,
                size,
            });
        }

        let data_offset = c
            .pos
            .div_ceil(alignment)
            .checked_mul(alignment)
            .filter(|&d| d <= buf.len() || tensors.is_empty());
        let data_offset = data_offset.ok_or(WeightsError::Truncated {
            what: "data section",
            offset: c.pos,
        })?;
        let data_len = buf.len().saturating_sub(data_offset) as u64;
        for (t, &rel) in tensors.iter_mut().zip(&rel_offsets) {
            if rel % alignment as u64 != 0 {
                return Err(WeightsError::BadOffset {
                    tensor: t.name.clone(),
                    reason: format!("offset {rel} is not a multiple of {alignment}"),
                });
            }
            let end = rel.checked_add(t.size as u64);
            if end.is_none_or(|e| e > data_len) {
                return Err(WeightsError::BadOffset {
                    tensor: t.name.clone(),
                    reason: format!(
                        "[{rel}, {rel} + {}) lies outside the {data_len}-byte data section",
                        t.size
                    ),
                });
            }
            t.offset = data_offset + rel as usize;
        }
        let mut order: Vec<usize> = (0..tensors.len()).collect();
        order.sort_by_key(|&i| tensors[i].offset);
        for w in order.windows(2) {
            let (a, b) = (&tensors[w[0]], &tensors[w[1]]);
            if a.offset + a.size > b.offset {
                return Err(WeightsError::Overlap {
                    a: a.name.clone(),
                    b: b.name.clone(),
                });
            }
        }
        Ok(Gguf {
            metadata,
            tensors,
            alignment,
            data_offset,
            key_index,
            tensor_index,
        })
    }

    /// The value of `key`, if present.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.key_index.get(key).map(|&i| &self.metadata[i].1)
    }

    /// The info of tensor `name`, if present.
    pub fn tensor(&self, name: &str) -> Option<&TensorInfo> {
        self.tensor_index.get(name).map(|&i| &self.tensors[i])
    }
}
