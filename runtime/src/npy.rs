//! Minimal `.npy` (NumPy format 1.0/2.0) reading and writing for little-endian f32 and u32
//! arrays in C order: the dataset and token files the tokenizer CLI exchanges with Python.

use crate::error::{Result, RuntimeError};
use m2tok_weights::WeightsError;
use std::io::Write;
use std::path::Path;

/// Element types handled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NpyType {
    /// `<f4`
    F32,
    /// `<u4`
    U32,
    /// `|u1` (camera frames)
    U8,
}

impl NpyType {
    fn descr(self) -> &'static str {
        match self {
            NpyType::F32 => "<f4",
            NpyType::U32 => "<u4",
            NpyType::U8 => "|u1",
        }
    }
    fn size(self) -> usize {
        match self {
            NpyType::U8 => 1,
            _ => 4,
        }
    }
}

/// A loaded array: its shape and raw little-endian bytes.
#[derive(Clone, Debug)]
pub struct NpyArray {
    /// Element type.
    pub dtype: NpyType,
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    data: Vec<u8>,
}

fn bad(path: &Path, reason: impl Into<String>) -> RuntimeError {
    WeightsError::input(path.display().to_string(), reason).into()
}

impl NpyArray {
    /// Reads and validates a `.npy` file.
    pub fn read(path: &Path) -> Result<NpyArray> {
        let bytes =
            std::fs::read(path).map_err(|e| RuntimeError::Weights(WeightsError::io(path, e)))?;
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return Err(bad(path, "not a .npy file"));
        }
        let (hlen, start) = match bytes[6] {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 if bytes.len() >= 12 => (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            ),
            v => return Err(bad(path, format!("unsupported .npy version {v}"))),
        };
        let header = bytes
            .get(start..start + hlen)
            .ok_or_else(|| bad(path, "truncated header"))?;
        let header = std::str::from_utf8(header).map_err(|_| bad(path, "header is not text"))?;
        let field = |key: &str| -> Option<&str> {
            let at = header.find(&format!("'{key}'"))? + key.len() + 2;
            let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
            Some(rest)
        };
        let descr = field("descr").ok_or_else(|| bad(path, "no descr"))?;
        let dtype = if descr.starts_with("'<f4'") {
            NpyType::F32
        } else if descr.starts_with("'<u4'") {
            NpyType::U32
        } else if descr.starts_with("'|u1'") {
            NpyType::U8
        } else {
            return Err(bad(
                path,
                format!(
                    "dtype {} is not <f4, <u4 or |u1",
                    descr.split(',').next().unwrap_or("")
                ),
            ));
        };
        if field("fortran_order").is_some_and(|f| f.starts_with("True")) {
            return Err(bad(path, "Fortran-order arrays are not supported"));
        }
        let shape_txt = field("shape").ok_or_else(|| bad(path, "no shape"))?;
        let inner = shape_txt
            .strip_prefix('(')
            .and_then(|s| s.split(')').next())
            .ok_or_else(|| bad(path, "bad shape"))?;
        let shape: Vec<usize> = inner
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse::<usize>()
                    .map_err(|_| bad(path, format!("bad dimension {s:?}")))
            })
            .collect::<Result<_>>()?;
        let n = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| bad(path, "size overflows"))?;
        let data = &bytes[start + hlen..];
        if Some(data.len()) != n.checked_mul(dtype.size()) {
            return Err(bad(
                path,
                format!("{} data bytes for {n} elements", data.len()),
            ));
        }
        Ok(NpyArray {
            dtype,
            shape,
            data: data.to_vec(),
        })
    }

    /// The values as f32 (fails unless the file holds `<f4`).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        (self.dtype == NpyType::F32).then(|| {
            self.data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
    }

    /// The bytes of a `|u1` array.
    pub fn as_u8(&self) -> Option<&[u8]> {
        (self.dtype == NpyType::U8).then_some(&self.data[..])
    }

    /// The values as u32 (fails unless the file holds `<u4`).
    pub fn to_u32(&self) -> Option<Vec<u32>> {
        (self.dtype == NpyType::U32).then(|| {
            self.data
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
    }
}

/// Writes `data` (elements as little-endian bytes) with `shape` as a `.npy` file.
fn write<const B: usize>(
    path: &Path,
    dtype: NpyType,
    shape: &[usize],
    data: impl Iterator<Item = [u8; B]>,
) -> Result<()> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let tuple = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {tuple}, }}",
        dtype.descr()
    );
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.div_ceil(64) * 64 - total));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for b in data {
        out.extend_from_slice(&b);
    }
    let io = |e| RuntimeError::Weights(WeightsError::io(path, e));
    let mut f = std::fs::File::create(path).map_err(io)?;
    f.write_all(&out).map_err(io)
}

/// Writes an f32 array.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    write(
        path,
        NpyType::F32,
        shape,
        data.iter().map(|v| v.to_le_bytes()),
    )
}

/// Writes a u8 array.
pub fn write_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<()> {
    write(path, NpyType::U8, shape, data.iter().map(|v| [*v]))
}

/// Writes a u32 array.
pub fn write_u32(path: &Path, shape: &[usize], data: &[u32]) -> Result<()> {
    write(
        path,
        NpyType::U32,
        shape,
        data.iter().map(|v| v.to_le_bytes()),
    )
}
