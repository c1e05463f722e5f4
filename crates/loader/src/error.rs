//! Loader errors: each names the file (and tensor) and what was expected.

use std::path::{Path, PathBuf};

/// What can go wrong while loading a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A file or directory could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A directory has none of the files we look for.
    #[error("{}: {what}", path.display())]
    NotFound {
        /// The directory or file.
        path: PathBuf,
        /// What was looked for.
        what: String,
    },
    /// A JSON file (config, index) does not parse or lacks a field.
    #[error("{}: invalid JSON: {msg}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// serde's message.
        msg: String,
    },
    /// A safetensors file is truncated, corrupt, or has an over-large header.
    #[error("{}: {msg}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A tensor the model needs is not in the checkpoint.
    #[error("tensor `{name}` not found in {}{hint}", path.display())]
    MissingTensor {
        /// Full dotted name.
        name: String,
        /// The checkpoint directory or file.
        path: PathBuf,
        /// A nearby name, if any (", did you mean ...?").
        hint: String,
    },
    /// A tensor has the wrong shape.
    #[error("tensor `{name}` in {} has shape {found:?}, expected {expected:?}", path.display())]
    Shape {
        /// Full dotted name.
        name: String,
        /// The file holding it.
        path: PathBuf,
        /// The shape the model config implies.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// A tensor has a dtype we cannot use.
    #[error("tensor `{name}` in {} has dtype {dtype}, expected one of {expected}", path.display())]
    Dtype {
        /// Full dotted name.
        name: String,
        /// The file holding it.
        path: PathBuf,
        /// The dtype in the file.
        dtype: String,
        /// What would have worked.
        expected: String,
    },
    /// A config value is missing, unsupported or inconsistent.
    #[error("{}: {msg}", path.display())]
    Config {
        /// The config file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
}

impl LoadError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        LoadError::Io { path: path.to_path_buf(), source }
    }

    /// A config error about `path`.
    pub fn config(path: &Path, msg: impl Into<String>) -> Self {
        LoadError::Config { path: path.to_path_buf(), msg: msg.into() }
    }
}
