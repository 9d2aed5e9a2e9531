//! GGUF v3 writer. Tensor data is produced one tensor at a time by a callback, so a
//! conversion never holds the whole model in memory, and the file appears under its
//! name only once complete (written beside it, synced, then renamed).

use super::value::Value;
use super::{KEY_ALIGNMENT, MAGIC, VERSION, WRITE_ALIGNMENT};
use crate::error::{Result, WeightsError};
use m2tok_kernels::DType;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

/// A tensor announced to the writer; its bytes come later from the fill callback.
#[derive(Clone, Debug)]
pub struct PendingTensor {
    /// Name.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Shape outermost first (PyTorch order); written innermost first as GGUF wants.
    pub shape: Vec<usize>,
}

impl PendingTensor {
    /// Bytes of data this tensor needs.
    pub fn size(&self) -> Result<usize> {
        let elems = self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let inner = self.shape.last().copied().unwrap_or(0);
        match elems {
            Some(n) if n > 0 && inner % self.dtype.block_elems() == 0 => self
                .dtype
                .bytes_for(n)
                .ok_or_else(|| bad_shape(&self.name, "byte size overflows")),
            _ => Err(bad_shape(
                &self.name,
                "empty, overflowing or not whole blocks",
            )),
        }
    }
}

fn bad_shape(name: &str, reason: &str) -> WeightsError {
    WeightsError::BadShape {
        tensor: name.to_string(),
        reason: reason.to_string(),
    }
}

/// Collects metadata and tensor announcements, then writes a GGUF v3 file.
#[derive(Debug, Default)]
pub struct GgufWriter {
    metadata: Vec<(String, Value)>,
    tensors: Vec<PendingTensor>,
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u64).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn put_value(out: &mut Vec<u8>, v: &Value) {
    match v {
        Value::U8(x) => out.push(*x),
        Value::I8(x) => out.push(*x as u8),
        Value::U16(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::I16(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::U32(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::I32(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::F32(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::Bool(x) => out.push(*x as u8),
        Value::String(s) => put_str(out, s),
        Value::Array(t, items) => {
            out.extend_from_slice(&(*t as u32).to_le_bytes());
            out.extend_from_slice(&(items.len() as u64).to_le_bytes());
            for it in items {
                put_value(out, it);
            }
        }
        Value::U64(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::I64(x) => out.extend_from_slice(&x.to_le_bytes()),
        Value::F64(x) => out.extend_from_slice(&x.to_le_bytes()),
    }
}

impl GgufWriter {
    /// An empty file description; `general.alignment` is set to 64.
    pub fn new() -> Self {
        let mut w = GgufWriter::default();
        w.set(KEY_ALIGNMENT, Value::U32(WRITE_ALIGNMENT as u32));
        w
    }

    /// Sets `key` to `value`, replacing an earlier value.
    pub fn set(&mut self, key: &str, value: Value) {
        if let Some(slot) = self.metadata.iter_mut().find(|(k, _)| k == key) {
            slot.1 = value;
        } else {
            self.metadata.push((key.to_string(), value));
        }
    }

    /// Announces a tensor; data is requested in announcement order by [`GgufWriter::write`].
    pub fn add_tensor(&mut self, t: PendingTensor) -> Result<()> {
        if self.tensors.iter().any(|p| p.name == t.name) {
            return Err(WeightsError::DuplicateTensor(t.name));
        }
        if t.shape.is_empty() || t.shape.len() > super::MAX_DIMS {
            return Err(bad_shape(&t.name, "needs 1 to 4 dimensions"));
        }
        t.size()?;
        self.tensors.push(t);
        Ok(())
    }

    /// Announced tensors, in order.
    pub fn tensors(&self) -> &[PendingTensor] {
        &self.tensors
    }

    /// The header bytes and each tensor's offset relative to the data section.
    fn header(&self) -> Result<(Vec<u8>, Vec<u64>)> {
        let align = WRITE_ALIGNMENT;
        let mut h = Vec::new();
        h.extend_from_slice(&MAGIC.to_le_bytes());
        h.extend_from_slice(&VERSION.to_le_bytes());
        h.extend_from_slice(&(self.tensors.len() as u64).to_le_bytes());
        h.extend_from_slice(&(self.metadata.len() as u64).to_le_bytes());
        for (k, v) in &self.metadata {
            put_str(&mut h, k);
            h.extend_from_slice(&(v.value_type() as u32).to_le_bytes());
            put_value(&mut h, v);
        }
        let mut offsets = Vec::with_capacity(self.tensors.len());
        let mut off = 0u64;
        for t in &self.tensors {
            put_str(&mut h, &t.name);
            h.extend_from_slice(&(t.shape.len() as u32).to_le_bytes());
            for &d in t.shape.iter().rev() {
                h.extend_from_slice(&(d as u64).to_le_bytes());
            }
            h.extend_from_slice(&t.dtype.traits().ggml_code.to_le_bytes());
            h.extend_from_slice(&off.to_le_bytes());
            offsets.push(off);
            off = (off + t.size()? as u64).div_ceil(align) * align;
        }
        let padded = (h.len() as u64).div_ceil(align) * align;
        h.resize(padded as usize, 0);
        Ok((h, offsets))
    }

    /// Writes the file to `path`. `fill(i, tensor)` returns tensor `i`'s bytes (exactly
    /// its size). On any error the partial file is removed and `path` is untouched.
    pub fn write(
        &self,
        path: &Path,
        mut fill: impl FnMut(usize, &PendingTensor) -> Result<Vec<u8>>,
    ) -> Result<()> {
        let tmp = path.with_extension(format!("partial-{}", std::process::id()));
        let result = (|| -> Result<()> {
            let (header, offsets) = self.header()?;
            let file = File::create(&tmp).map_err(|e| WeightsError::io(&tmp, e))?;
            let mut out = BufWriter::with_capacity(1 << 20, file);
            let io = |e| WeightsError::io(&tmp, e);
            out.write_all(&header).map_err(io)?;
            let mut pos = 0u64;
            for (i, t) in self.tensors.iter().enumerate() {
                let pad = offsets[i] - pos;
                out.write_all(&vec![0u8; pad as usize]).map_err(io)?;
                let bytes = fill(i, t)?;
                let want = t.size()?;
                if bytes.len() != want {
                    return Err(WeightsError::BadShape {
                        tensor: t.name.clone(),
                        reason: format!("producer gave {} bytes, expected {want}", bytes.len()),
                    });
                }
                out.write_all(&bytes).map_err(io)?;
                pos = offsets[i] + want as u64;
            }
            let file = out
                .into_inner()
                .map_err(|e| WeightsError::io(&tmp, e.into_error()))?;
            file.sync_all().map_err(io)?;
            Ok(())
        })();
        match result {
            Ok(()) => std::fs::rename(&tmp, path).map_err(|e| WeightsError::io(path, e)),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                Err(e)
            }
        }
    }
}
