//! A prefix-scoped view of a checkpoint, so model code names tensors exactly
//! as the Hugging Face state dict does (`vb.pp("layers").pp(3).get("fc1.weight")`).

use avblip_tensor::Buffer;

use crate::{Checkpoint, LoadError};

/// A checkpoint plus a dotted prefix.
#[derive(Clone)]
pub struct VarBuilder<'a> {
    ckpt: &'a Checkpoint,
    prefix: String,
}

impl<'a> VarBuilder<'a> {
    /// The scope `prefix` (`""` for the root, or e.g. `"model.decoder"`).
    pub fn new(ckpt: &'a Checkpoint, prefix: &str) -> Self {
        VarBuilder { ckpt, prefix: prefix.trim_end_matches('.').to_string() }
    }

    /// A sub-scope: `prefix.name`.
    pub fn pp(&self, name: impl std::fmt::Display) -> VarBuilder<'a> {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        VarBuilder { ckpt: self.ckpt, prefix }
    }

    /// Full dotted name of `name` in this scope.
    pub fn name(&self, name: &str) -> String {
        if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) }
    }

    /// The tensor `name` as f32, which must have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Buffer, LoadError> {
        self.ckpt.f32(&self.name(name), shape)
    }

    /// Like [`VarBuilder::get`], but `None` when the tensor is absent.
    pub fn get_opt(&self, name: &str, shape: &[usize]) -> Result<Option<Buffer>, LoadError> {
        let full = self.name(name);
        if self.ckpt.contains(&full) { self.ckpt.f32(&full, shape).map(Some) } else { Ok(None) }
    }

    /// True when `name` exists in this scope.
    pub fn contains(&self, name: &str) -> bool {
        self.ckpt.contains(&self.name(name))
    }

    /// The checkpoint.
    pub fn checkpoint(&self) -> &'a Checkpoint {
        self.ckpt
    }
}
