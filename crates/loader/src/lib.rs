//! # avblip-loader
//!
//! Loads Hugging Face checkpoints as `save_pretrained` writes them: one
//! `model.safetensors`, or shards listed in `model.safetensors.index.json`,
//! plus `config.json` and `generation_config.json`.
//!
//! Files are memory-mapped. f32 tensors that are 4-byte aligned in the file are
//! handed out as zero-copy views ([`avblip_tensor::Buffer`]); f16/bf16 tensors
//! are converted to f32 once at load.
//!
//! Every error names the file and, where there is one, the tensor, and says
//! what was expected ([`LoadError`]).
//!
//! ## Safety of the memory maps
//! A mapped file must not be modified or truncated while it is mapped (by this
//! or any other process): the engine reads weights straight from the pages.
//! This is the usual contract of `memmap2::Mmap::map`, and the one llama.cpp,
//! candle and rten work under.

mod checkpoint;
mod error;
mod vars;

pub use checkpoint::{Checkpoint, Dtype, SafetensorsFile, TensorInfo};
pub use error::LoadError;
pub use vars::VarBuilder;

use std::path::Path;

/// Reads and parses a JSON file, naming it in any error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|e| LoadError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| LoadError::Json { path: path.to_path_buf(), msg: e.to_string() })
}
