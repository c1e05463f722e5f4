//! f32 storage: owned, or borrowed zero-copy from a shared byte source.

use std::fmt;
use std::sync::Arc;

/// Bytes that stay valid and unchanged for as long as the value lives: an
/// mmapped file (see the loader's safety note), or a `Vec<u8>`.
pub trait ByteSource: Send + Sync {
    /// The bytes.
    fn bytes(&self) -> &[u8];
}

impl<T: std::ops::Deref<Target = [u8]> + Send + Sync> ByteSource for T {
    fn bytes(&self) -> &[u8] {
        self
    }
}

/// A contiguous run of f32 values.
#[derive(Clone)]
pub struct Buffer {
    repr: Repr,
}

#[derive(Clone)]
enum Repr {
    Owned(Arc<Vec<f32>>),
    /// `len` f32 values at byte `offset` of `src`; checked 4-byte aligned and
    /// in bounds at construction.
    Shared { src: Arc<dyn ByteSource>, offset: usize, len: usize },
}

impl Buffer {
    /// Takes ownership of `data`.
    pub fn owned(data: Vec<f32>) -> Self {
        Buffer { repr: Repr::Owned(Arc::new(data)) }
    }

    /// A zero-copy view of `len` little-endian f32 values at byte `offset` of
    /// `src`. Returns `None` when the range is out of bounds, the address is
    /// not 4-byte aligned, or the host is big-endian: the caller then copies.
    pub fn shared(src: Arc<dyn ByteSource>, offset: usize, len: usize) -> Option<Self> {
        let bytes = src.bytes();
        let end = offset.checked_add(len.checked_mul(4)?)?;
        if end > bytes.len() || cfg!(target_endian = "big") {
            return None;
        }
        let ptr = bytes[offset..].as_ptr();
        if ptr.align_offset(std::mem::align_of::<f32>()) != 0 {
            return None;
        }
        Some(Buffer { repr: Repr::Shared { src, offset, len } })
    }

    /// The values.
    pub fn as_slice(&self) -> &[f32] {
        match &self.repr {
            Repr::Owned(v) => v,
            Repr::Shared { src, offset, len } => {
                let bytes = &src.bytes()[*offset..*offset + *len * 4];
                // SAFETY: `shared` checked that this range is in bounds and
                // 4-byte aligned; every bit pattern is a valid f32; the source
                // is immutable and lives as long as `self` (it is in the Arc).
                unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast::<f32>(), *len) }
            }
        }
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        self.as_slice().len()
    }

    /// True when there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// True when the values are borrowed from a byte source (no copy was made).
    pub fn is_zero_copy(&self) -> bool {
        matches!(self.repr, Repr::Shared { .. })
    }
}

impl fmt::Debug for Buffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Buffer(len={}, zero_copy={})", self.len(), self.is_zero_copy())
    }
}
