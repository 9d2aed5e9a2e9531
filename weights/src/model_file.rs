//! A model file opened by memory-mapping: validated once at open, then every tensor is a
//! typed, zero-copy view into the mapping.

use crate::error::{Result, WeightsError};
use crate::gguf::{Gguf, TensorInfo, Value};
use m2tok_kernels::dtype::{BlockQ4_0, BlockQ8_0};
use m2tok_kernels::{DType, Matrix, WeightData};
use memmap2::Mmap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// Bytes a model file is read from: the mapping, or an owned buffer (tests, fuzzing).
enum Backing {
    Map(Mmap),
    Owned(Vec<u8>),
}

impl Backing {
    fn bytes(&self) -> &[u8] {
        match self {
            Backing::Map(m) => m,
            Backing::Owned(v) => v,
        }
    }
}

/// An opened, validated GGUF model file.
///
/// [`ModelFile::open`] maps the file itself, read-only: if another process truncates the
/// file while it is mapped, reads fault (SIGBUS), and a rewrite in place changes the
/// weights under a running model. [`ModelFile::open_sealed_copy`] is immune to both: it
/// copies the file once into a sealed anonymous memory file and maps that.
pub struct ModelFile {
    backing: Backing,
    header: Gguf,
    path: PathBuf,
}

impl std::fmt::Debug for ModelFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelFile")
            .field("path", &self.path)
            .field("tensors", &self.header.tensors.len())
            .finish()
    }
}

/// A typed view of one tensor's data inside the model file.
#[derive(Clone, Copy, Debug)]
pub struct TensorView<'a> {
    info: &'a TensorInfo,
    bytes: &'a [u8],
}

fn cast<'a, T>(info: &TensorInfo, bytes: &'a [u8]) -> Result<&'a [T]> {
    // SAFETY: T is a plain-old-data type (f32, u16 or a repr(C) block of integers) for
    // which every bit pattern is valid; align_to only yields the aligned middle part.
    let (pre, mid, post) = unsafe { bytes.align_to::<T>() };
    if !pre.is_empty() || !post.is_empty() {
        return Err(WeightsError::BadOffset {
            tensor: info.name.clone(),
            reason: "is not aligned for its element type".into(),
        });
    }
    Ok(mid)
}

impl<'a> TensorView<'a> {
    /// Name.
    pub fn name(&self) -> &'a str {
        &self.info.name
    }
    /// Element type.
    pub fn dtype(&self) -> DType {
        self.info.dtype
    }
    /// Shape, outermost first (PyTorch order).
    pub fn shape(&self) -> Vec<usize> {
        self.info.shape()
    }
    /// Raw bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
    /// Number of elements.
    pub fn elems(&self) -> usize {
        self.info.elems()
    }

    fn want(&self, expected: &str) -> WeightsError {
        WeightsError::DTypeMismatch {
            tensor: self.info.name.clone(),
            expected: expected.into(),
            found: self.dtype().name().into(),
        }
    }

    /// The values as f32, if the tensor is stored as F32.
    pub fn as_f32(&self) -> Result<&'a [f32]> {
        if self.dtype() != DType::F32 {
            return Err(self.want("f32"));
        }
        cast(self.info, self.bytes)
    }

    /// The values expanded to f32 in a new vector (any type; for small tensors and tools).
    pub fn to_f32_vec(&self) -> Result<Vec<f32>> {
        let m = self.matrix()?;
        let mut out = vec![0.0; self.elems()];
        for (r, row) in out.chunks_exact_mut(m.cols()).enumerate() {
            m.row_to_f32(r, row);
        }
        Ok(out)
    }

    /// The tensor as a `rows × cols` weight matrix: `rows` is the outermost dimension and
    /// `cols` the product of the others (a conv weight `[out, in, k]` becomes
    /// `[out, in·k]`; a vector of `n` becomes `1 × n`).
    pub fn matrix(&self) -> Result<Matrix<'a>> {
        let shape = self.shape();
        let rows = if shape.len() > 1 { shape[0] } else { 1 };
        let cols = self.elems() / rows;
        let data = match self.dtype() {
            DType::F32 => WeightData::F32(cast(self.info, self.bytes)?),
            DType::F16 => WeightData::F16(cast(self.info, self.bytes)?),
            DType::BF16 => WeightData::Bf16(cast(self.info, self.bytes)?),
            DType::Q8_0 => WeightData::Q8_0(cast::<BlockQ8_0>(self.info, self.bytes)?),
            DType::Q4_0 => WeightData::Q4_0(cast::<BlockQ4_0>(self.info, self.bytes)?),
        };
        Matrix::new(data, rows, cols).map_err(|e| WeightsError::BadShape {
            tensor: self.info.name.clone(),
            reason: e.to_string(),
        })
    }

    /// Fails unless the shape is `expected` (outermost first).
    pub fn expect_shape(&self, expected: &[usize]) -> Result<&Self> {
        let found = self.shape();
        if found != expected {
            return Err(WeightsError::ShapeMismatch {
                tensor: self.info.name.clone(),
                expected: expected.to_vec(),
                found,
            });
        }
        Ok(self)
    }

    /// Index of the first NaN or infinite value, for float and quantized types alike.
    pub fn first_non_finite(&self) -> Result<Option<usize>> {
        let m = self.matrix()?;
        let mut row = vec![0.0f32; m.cols()];
        for r in 0..m.rows() {
            m.row_to_f32(r, &mut row);
            if let Some(c) = row.iter().position(|v| !v.is_finite()) {
                return Ok(Some(r * m.cols() + c));
            }
        }
        Ok(None)
    }
}

impl ModelFile {
    /// Maps and validates the file at `path`. No tensor data is copied.
    pub fn open(path: impl AsRef<Path>) -> Result<ModelFile> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|e| WeightsError::io(path, e))?;
        // SAFETY: the mapping is read-only; see the type's note on concurrent truncation.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| WeightsError::io(path, e))?;
        let header = Gguf::parse(&map)?;
        Ok(ModelFile {
            backing: Backing::Map(map),
            header,
            path: path.to_path_buf(),
        })
    }

    /// Copies the file at `path` into a sealed anonymous memory file (`memfd_create`,
    /// then `F_SEAL_SHRINK | F_SEAL_GROW | F_SEAL_WRITE | F_SEAL_SEAL`), maps that
    /// read-only and validates it. What is served is the bytes that were validated,
    /// whatever later happens to the file on disk: a truncation cannot fault a reader and
    /// a rewrite cannot change the weights. The copy is read with `read(2)`, so a file
    /// shrinking during the copy yields a short image that fails validation, not a fault.
    /// Costs one sequential read of the file and its size in shared memory (the file's
    /// page-cache pages are given back).
    #[cfg(target_os = "linux")]
    pub fn open_sealed_copy(path: impl AsRef<Path>) -> Result<ModelFile> {
        use std::io::{Read, Write};
        use std::os::fd::FromRawFd;
        let path = path.as_ref();
        let io = |e: std::io::Error| WeightsError::io(path, e);
        let mut src = File::open(path).map_err(io)?;
        // SAFETY: the name is a NUL-terminated literal; the flags are valid.
        let fd = unsafe {
            libc::memfd_create(
                c"m2tok-model".as_ptr(),
                libc::MFD_CLOEXEC | libc::MFD_ALLOW_SEALING,
            )
        };
        if fd < 0 {
            return Err(io(std::io::Error::last_os_error()));
        }
        // SAFETY: fd is a fresh descriptor owned from here on.
        let mut dst = unsafe { File::from_raw_fd(fd) };
        let len = src.metadata().map_err(io)?.len();
        dst.set_len(len).map_err(io)?;
        let mut buf = vec![0u8; 1 << 20];
        let mut copied = 0u64;
        loop {
            let n = src.read(&mut buf).map_err(io)?;
            // A file that grew while being copied is cut at its size at open.
            let n = n.min((len - copied) as usize);
            if n == 0 {
                break;
            }
            dst.write_all(&buf[..n]).map_err(io)?;
            copied += n as u64;
        }
        // A file that shrank while being copied leaves zeros past `copied`: cut them off,
        // so the image fails validation rather than reading as zeros.
        dst.set_len(copied).map_err(io)?;
        let seals =
            libc::F_SEAL_SHRINK | libc::F_SEAL_GROW | libc::F_SEAL_WRITE | libc::F_SEAL_SEAL;
        // SAFETY: fcntl on a descriptor we own, with a valid command and argument.
        if unsafe { libc::fcntl(fd, libc::F_ADD_SEALS, seals) } != 0 {
            return Err(io(std::io::Error::last_os_error()));
        }
        {
            use std::os::fd::AsRawFd;
            // The copy is what is served: the file's cached pages are not needed. Advice
            // only; failure changes nothing.
            // SAFETY: fadvise on a descriptor we own.
            unsafe { libc::posix_fadvise(src.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
        }
        // SAFETY: the memory file is sealed against writes and size changes, so the
        // read-only mapping can neither fault nor change under the reader.
        let map = unsafe { Mmap::map(&dst) }.map_err(io)?;
        let header = Gguf::parse(&map)?;
        Ok(ModelFile {
            backing: Backing::Map(map),
            header,
            path: path.to_path_buf(),
        })
    }

    /// Validates a file image held in memory (tests and fuzzing use this).
    pub fn from_bytes(bytes: Vec<u8>) -> Result<ModelFile> {
        let header = Gguf::parse(&bytes)?;
        Ok(ModelFile {
            backing: Backing::Owned(bytes),
            header,
            path: PathBuf::from("<memory>"),
        })
    }

    /// Asks the kernel to keep the mapped pages resident (`mlock`); needs the privilege
    /// or a large enough `RLIMIT_MEMLOCK`.
    pub fn lock_in_memory(&self) -> Result<()> {
        match &self.backing {
            Backing::Map(m) => m.lock().map_err(|e| WeightsError::io(&self.path, e)),
            Backing::Owned(_) => Ok(()),
        }
    }

    /// Where the file was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// Total bytes of the file.
    pub fn len(&self) -> usize {
        self.backing.bytes().len()
    }
    /// Whether the file is empty (never true for a valid file).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The parsed header.
    pub fn header(&self) -> &Gguf {
        &self.header
    }
    /// Metadata in file order.
    pub fn metadata(&self) -> &[(String, Value)] {
        &self.header.metadata
    }
    /// Tensor infos in file order.
    pub fn tensor_infos(&self) -> &[TensorInfo] {
        &self.header.tensors
    }

    /// The view of tensor `name`.
    pub fn tensor(&self, name: &str) -> Result<TensorView<'_>> {
        let info = self
            .header
            .tensor(name)
            .ok_or_else(|| WeightsError::MissingTensor(name.to_string()))?;
        // Parse proved offset + size lies inside the file.
        let bytes = &self.backing.bytes()[info.offset..info.offset + info.size];
        Ok(TensorView { info, bytes })
    }

    /// The value of `key`.
    pub fn get(&self, key: &str) -> Result<&Value> {
        self.header
            .get(key)
            .ok_or_else(|| WeightsError::MissingKey(key.to_string()))
    }
}
