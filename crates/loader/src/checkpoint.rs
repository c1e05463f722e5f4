//! Memory-mapped safetensors files and sharded checkpoints.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use avblip_tensor::{Buffer, ByteSource, Bytes};
use half::{bf16, f16};
use memmap2::{Mmap, MmapOptions};

use crate::LoadError;

pub use safetensors::Dtype;

/// The largest header we accept (the safetensors crate's own limit).
const MAX_HEADER: u64 = 100_000_000;

/// Where one tensor lives in its file.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    /// Element type.
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// Byte range inside the file (absolute).
    pub start: usize,
    /// End of the byte range (exclusive, absolute).
    pub end: usize,
}

/// One mapped `.safetensors` file.
pub struct SafetensorsFile {
    path: PathBuf,
    map: Arc<Mmap>,
    tensors: HashMap<String, TensorInfo>,
    metadata: BTreeMap<String, String>,
}

impl SafetensorsFile {
    /// Maps and validates `path` (header size, JSON, offsets, file length).
    pub fn open(path: &Path) -> Result<Self, LoadError> {
        let file = File::open(path).map_err(|e| LoadError::io(path, e))?;
        // SAFETY: see the crate docs: the file must not change while mapped.
        // `populate` (MAP_POPULATE on Linux, as llama.cpp maps models) builds the
        // page tables up front: one sequential kernel pass instead of one page
        // fault per 4 KiB page during the first forward.
        let map = unsafe { MmapOptions::new().populate().map(&file) }.map_err(|e| LoadError::io(path, e))?;
        let corrupt = |msg: String| LoadError::Corrupt { path: path.to_path_buf(), msg };
        let len = map.len() as u64;
        if len < 8 {
            return Err(corrupt(format!(
                "truncated: {len} bytes, a safetensors file starts with an 8-byte header length"
            )));
        }
        let n = u64::from_le_bytes(map[..8].try_into().expect("8 bytes"));
        if n > MAX_HEADER {
            return Err(corrupt(format!(
                "header length {n} bytes is over the {MAX_HEADER}-byte limit (not a safetensors file, or corrupt)"
            )));
        }
        if 8 + n > len {
            return Err(corrupt(format!(
                "truncated: header says {n} bytes of JSON but the file has only {} after the length",
                len - 8
            )));
        }
        let (_, meta) = safetensors::SafeTensors::read_metadata(&map).map_err(|e| {
            use safetensors::SafeTensorError as E;
            match e {
                E::MetadataIncompleteBuffer => {
                    let need = data_end_declared(&map[8..8 + n as usize]).map_or(String::new(), |d| format!(" {d} bytes of tensor data, but"));
                    corrupt(format!(
                        "truncated or corrupt: the header declares{need} the file has {} bytes after the {n}-byte header",
                        len - 8 - n
                    ))
                }
                E::InvalidHeader(_) | E::InvalidHeaderDeserialization(_) => corrupt(format!("corrupt header (not valid safetensors JSON): {e}")),
                other => corrupt(format!("invalid safetensors file: {other}")),
            }
        })?;
        let base = 8 + n as usize;
        let mut tensors = HashMap::new();
        for (name, info) in meta.tensors() {
            let (s, e) = info.data_offsets;
            tensors.insert(
                name,
                TensorInfo { dtype: info.dtype, shape: info.shape.clone(), start: base + s, end: base + e },
            );
        }
        let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
        Ok(SafetensorsFile { path: path.to_path_buf(), map: Arc::new(map), tensors, metadata })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `__metadata__` block.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Tensor names in this file.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// Where `name` lives, if present.
    pub fn info(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.get(name)
    }

    /// The raw bytes of `name`.
    pub fn bytes(&self, name: &str) -> Option<&[u8]> {
        self.tensors.get(name).map(|t| &self.map[t.start..t.end])
    }

    /// `name` as f32 values (zero-copy for aligned f32, converted for f16/bf16).
    pub fn f32(&self, name: &str) -> Option<Result<Buffer, LoadError>> {
        let info = self.tensors.get(name)?;
        let bytes = &self.map[info.start..info.end];
        Some(match info.dtype {
            Dtype::F32 => {
                let n = bytes.len() / 4;
                let src: Arc<dyn ByteSource> = self.map.clone();
                Ok(Buffer::shared(src, info.start, n).unwrap_or_else(|| {
                    Buffer::owned(
                        bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect(),
                    )
                }))
            }
            Dtype::F16 => {
                Ok(Buffer::owned(bytes.chunks_exact(2).map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32()).collect()))
            }
            Dtype::BF16 => {
                Ok(Buffer::owned(bytes.chunks_exact(2).map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()))
            }
            other => Err(LoadError::Dtype {
                name: name.to_string(),
                path: self.path.clone(),
                dtype: format!("{other:?}"),
                expected: "F32, F16, BF16".into(),
            }),
        })
    }

    /// `name` as i64 values (I64 or I32 in the file).
    pub fn i64(&self, name: &str) -> Option<Result<Vec<i64>, LoadError>> {
        let info = self.tensors.get(name)?;
        let bytes = &self.map[info.start..info.end];
        Some(match info.dtype {
            Dtype::I64 => Ok(bytes.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8"))).collect()),
            Dtype::I32 => {
                Ok(bytes.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().expect("4")) as i64).collect())
            }
            other => Err(LoadError::Dtype {
                name: name.to_string(),
                path: self.path.clone(),
                dtype: format!("{other:?}"),
                expected: "I64, I32".into(),
            }),
        })
    }
}

/// The end of the data section the header declares (for error messages).
fn data_end_declared(header: &[u8]) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_slice(header).ok()?;
    v.as_object()?
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .filter_map(|(_, t)| t.get("data_offsets")?.get(1)?.as_u64())
        .max()
}

/// A checkpoint: one safetensors file, or the shards of an index.
pub struct Checkpoint {
    root: PathBuf,
    files: Vec<SafetensorsFile>,
    /// tensor name → index into `files`.
    owner: HashMap<String, usize>,
}

impl Checkpoint {
    /// Opens a `save_pretrained` directory (`model.safetensors`, or
    /// `model.safetensors.index.json` and its shards), or a single
    /// `.safetensors` file.
    pub fn open(path: &Path) -> Result<Self, LoadError> {
        if path.is_file() {
            return Self::from_files(path, vec![SafetensorsFile::open(path)?]);
        }
        if !path.is_dir() {
            return Err(LoadError::NotFound { path: path.to_path_buf(), what: "no such file or directory".into() });
        }
        let single = path.join("model.safetensors");
        let index = path.join("model.safetensors.index.json");
        if index.is_file() {
            #[derive(serde::Deserialize)]
            struct Index {
                weight_map: BTreeMap<String, String>,
            }
            let idx: Index = crate::read_json(&index)?;
            let mut shards: Vec<&String> = idx.weight_map.values().collect();
            shards.sort();
            shards.dedup();
            let mut files = Vec::new();
            for s in shards {
                let p = path.join(s);
                if !p.is_file() {
                    return Err(LoadError::NotFound {
                        path: index.clone(),
                        what: format!("lists shard `{s}`, which is not in {}", path.display()),
                    });
                }
                files.push(SafetensorsFile::open(&p)?);
            }
            let ck = Self::from_files(path, files)?;
            for (name, shard) in &idx.weight_map {
                let holder = ck
                    .owner
                    .get(name)
                    .map(|&i| ck.files[i].path.file_name().unwrap_or_default().to_string_lossy().to_string());
                if holder.as_deref() != Some(shard.as_str()) {
                    return Err(LoadError::Corrupt {
                        path: index.clone(),
                        msg: format!("says tensor `{name}` is in `{shard}`, but it is not there"),
                    });
                }
            }
            return Ok(ck);
        }
        if single.is_file() {
            return Self::from_files(path, vec![SafetensorsFile::open(&single)?]);
        }
        let bin = path.join("pytorch_model.bin");
        let what = if bin.exists() || path.join("pytorch_model.bin.index.json").exists() {
            "only PyTorch pickle weights (pytorch_model.bin) found; convert them to safetensors first \
             (weights-tools, or transformers' save_pretrained(safe_serialization=True))"
                .to_string()
        } else {
            "no model.safetensors or model.safetensors.index.json in this directory".to_string()
        };
        Err(LoadError::NotFound { path: path.to_path_buf(), what })
    }

    fn from_files(root: &Path, files: Vec<SafetensorsFile>) -> Result<Self, LoadError> {
        let mut owner = HashMap::new();
        for (i, f) in files.iter().enumerate() {
            for name in f.names() {
                if let Some(prev) = owner.insert(name.to_string(), i) {
                    return Err(LoadError::Corrupt {
                        path: f.path.clone(),
                        msg: format!("tensor `{name}` is also in {}", files[prev].path.display()),
                    });
                }
            }
        }
        Ok(Checkpoint { root: root.to_path_buf(), files, owner })
    }

    /// The directory or file this was opened from.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The mapped files.
    pub fn files(&self) -> &[SafetensorsFile] {
        &self.files
    }

    /// All tensor names.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.owner.keys().map(String::as_str)
    }

    /// True when `name` is present.
    pub fn contains(&self, name: &str) -> bool {
        self.owner.contains_key(name)
    }

    /// The file holding `name` and its info.
    pub fn locate(&self, name: &str) -> Option<(&SafetensorsFile, &TensorInfo)> {
        let f = &self.files[*self.owner.get(name)?];
        Some((f, f.info(name)?))
    }

    /// `name` as f32, checking its shape.
    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<Buffer, LoadError> {
        let (file, info) = self.locate(name).ok_or_else(|| self.missing(name))?;
        if info.shape != shape {
            return Err(LoadError::Shape {
                name: name.to_string(),
                path: file.path.clone(),
                expected: shape.to_vec(),
                found: info.shape.clone(),
            });
        }
        file.f32(name).expect("located")
    }

    /// `name` as i64 values with its shape.
    pub fn i64(&self, name: &str) -> Result<(Vec<i64>, Vec<usize>), LoadError> {
        let (file, info) = self.locate(name).ok_or_else(|| self.missing(name))?;
        Ok((file.i64(name).expect("located")?, info.shape.clone()))
    }

    /// The raw bytes of `name` (zero-copy), its dtype and shape.
    pub fn raw(&self, name: &str) -> Result<(Bytes, Dtype, Vec<usize>), LoadError> {
        let (file, info) = self.locate(name).ok_or_else(|| self.missing(name))?;
        let src: Arc<dyn ByteSource> = file.map.clone();
        let bytes = Bytes::shared(src, info.start, info.end - info.start).expect("validated offsets");
        Ok((bytes, info.dtype, info.shape.clone()))
    }

    /// The value of `__metadata__` key `key` in the file holding `name`.
    pub fn tensor_metadata(&self, name: &str, key: &str) -> Option<&str> {
        let (file, _) = self.locate(name)?;
        file.metadata.get(key).map(String::as_str)
    }

    /// `name` as f32 values with its shape, whatever the shape.
    pub fn f32_any(&self, name: &str) -> Result<(Buffer, Vec<usize>), LoadError> {
        let (file, info) = self.locate(name).ok_or_else(|| self.missing(name))?;
        Ok((file.f32(name).expect("located")?, info.shape.clone()))
    }

    /// The error for a tensor that is not here, with the closest name as a hint.
    pub fn missing(&self, name: &str) -> LoadError {
        let suffix = name.rsplit('.').take(2).collect::<Vec<_>>();
        let hint = self
            .names()
            .filter(|n| n.ends_with(&format!("{}.{}", suffix.get(1).unwrap_or(&""), suffix[0])))
            .min_by_key(|n| n.len())
            .map(|n| format!(" (a tensor named `{n}` exists: wrong prefix?)"))
            .unwrap_or_default();
        LoadError::MissingTensor { name: name.to_string(), path: self.root.clone(), hint }
    }
}
