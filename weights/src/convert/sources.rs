//! The input checkpoints: safetensors files memory-mapped, tensors looked up by name
//! across them and widened to f32.

use crate::error::{Result, WeightsError};
use m2tok_kernels::dtype::{bf16_to_f32, f16_to_f32};
use memmap2::Mmap;
use safetensors::tensor::{Dtype as StDtype, TensorInfo as StInfo};
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// One opened safetensors file.
struct StFile {
    path: PathBuf,
    map: Mmap,
    data_start: usize,
    infos: BTreeMap<String, StInfo>,
}

/// Every tensor of a set of safetensors files, by name.
pub(super) struct Sources {
    files: Vec<StFile>,
    index: BTreeMap<String, usize>,
    /// Canonical name → name in the sources, for checkpoints saved without a prefix.
    aliases: BTreeMap<String, String>,
}

impl Sources {
    pub(super) fn new() -> Self {
        Sources {
            files: Vec::new(),
            index: BTreeMap::new(),
            aliases: BTreeMap::new(),
        }
    }

    /// A SigLIP tower saved on its own (`SiglipVisionModel.save_pretrained` in recent
    /// transformers) names its tensors `embeddings.*`/`encoder.*`; the full SigLIP
    /// checkpoints say `vision_model.embeddings.*`. Both are accepted.
    pub(super) fn add_vision_path(&mut self, path: &Path) -> Result<()> {
        self.add_path(path)?;
        let bare: Vec<String> = self
            .index
            .keys()
            .filter(|n| {
                ["embeddings.", "encoder.", "post_layernorm."]
                    .iter()
                    .any(|p| n.starts_with(p))
            })
            .cloned()
            .collect();
        for n in bare {
            self.aliases.insert(format!("vision_model.{n}"), n);
        }
        Ok(())
    }

    pub(super) fn resolve<'n>(&'n self, name: &'n str) -> &'n str {
        if self.index.contains_key(name) {
            name
        } else {
            self.aliases.get(name).map_or(name, String::as_str)
        }
    }

    pub(super) fn add_file(&mut self, path: &Path) -> Result<()> {
        let file = File::open(path).map_err(|e| WeightsError::io(path, e))?;
        // SAFETY: read-only mapping of an input file that is not modified during conversion.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| WeightsError::io(path, e))?;
        let (header_len, meta) = safetensors::SafeTensors::read_metadata(&map).map_err(|e| {
            WeightsError::input(
                path.display().to_string(),
                format!("not a valid safetensors file: {e}"),
            )
        })?;
        let data_start = 8 + header_len;
        let i = self.files.len();
        let mut infos = BTreeMap::new();
        for (name, info) in meta.tensors() {
            if self.index.insert(name.clone(), i).is_some() {
                return Err(WeightsError::input(
                    path.display().to_string(),
                    format!("tensor {name:?} appears in two input files"),
                ));
            }
            infos.insert(name, info.clone());
        }
        self.files.push(StFile {
            path: path.to_path_buf(),
            map,
            data_start,
            infos,
        });
        Ok(())
    }

    /// Adds every `*.safetensors` file of a directory (sharded checkpoints), or one file.
    pub(super) fn add_path(&mut self, path: &Path) -> Result<()> {
        if path.is_dir() {
            let mut shards: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| WeightsError::io(path, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .collect();
            shards.sort();
            if shards.is_empty() {
                return Err(WeightsError::input(
                    path.display().to_string(),
                    "no .safetensors files",
                ));
            }
            for s in shards {
                self.add_file(&s)?;
            }
            Ok(())
        } else {
            self.add_file(path)
        }
    }

    pub(super) fn shape(&self, name: &str) -> Option<Vec<usize>> {
        let name = self.resolve(name);
        self.index
            .get(name)
            .map(|&i| self.files[i].infos[name].shape.clone())
    }

    pub(super) fn names(&self) -> impl Iterator<Item = &String> {
        self.index.keys()
    }

    /// The tensor's values as f32; rejects unsupported dtypes and non-finite values.
    pub(super) fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        let name = self.resolve(name);
        let &i = self
            .index
            .get(name)
            .ok_or_else(|| WeightsError::MissingTensor(name.to_string()))?;
        let f = &self.files[i];
        let info = &f.infos[name];
        let src = f.path.display().to_string();
        let (a, b) = info.data_offsets;
        let bytes = f
            .map
            .get(f.data_start + a..f.data_start + b)
            .ok_or_else(|| {
                WeightsError::input(&src, format!("tensor {name:?} lies outside the file"))
            })?;
        let n: usize = info.shape.iter().product();
        let width = match info.dtype {
            StDtype::F32 => 4,
            StDtype::F16 | StDtype::BF16 => 2,
            StDtype::F64 => 8,
            other => {
                return Err(WeightsError::input(
                    &src,
                    format!("tensor {name:?} has unsupported dtype {other:?}"),
                ));
            }
        };
        if bytes.len() != n * width {
            return Err(WeightsError::input(
                &src,
                format!("tensor {name:?} has {} bytes for {n} values", bytes.len()),
            ));
        }
        let vals: Vec<f32> = match info.dtype {
            StDtype::F32 => bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            StDtype::F16 => bytes
                .chunks_exact(2)
                .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            StDtype::BF16 => bytes
                .chunks_exact(2)
                .map(|c| bf16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            _ => bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
        };
        if let Some(p) = vals.iter().position(|v| !v.is_finite()) {
            return Err(WeightsError::NonFinite {
                tensor: name.to_string(),
                index: p,
            });
        }
        Ok(vals)
    }
}
