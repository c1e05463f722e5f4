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
    Shared {
        src: Arc<dyn ByteSource>,
        offset: usize,
        len: usize,
    },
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

/// A run of bytes: a zero-copy view into a shared source (an mmapped file), or
/// an owned, 8-byte-aligned copy.
#[derive(Clone)]
pub struct Bytes {
    src: Arc<dyn ByteSource>,
    offset: usize,
    len: usize,
}

/// Owned bytes stored in `u64` words so the start is 8-byte aligned.
struct AlignedBytes {
    words: Vec<u64>,
    len: usize,
}

impl ByteSource for AlignedBytes {
    fn bytes(&self) -> &[u8] {
        // SAFETY: `words` holds at least `len` initialized bytes; u8 has no
        // alignment or validity requirements.
        unsafe { std::slice::from_raw_parts(self.words.as_ptr().cast::<u8>(), self.len) }
    }
}

impl Bytes {
    /// A view of `len` bytes at `offset` of `src`; `None` when out of bounds.
    pub fn shared(src: Arc<dyn ByteSource>, offset: usize, len: usize) -> Option<Self> {
        (offset.checked_add(len)? <= src.bytes().len()).then_some(Bytes { src, offset, len })
    }

    /// An aligned owned copy of `data`.
    pub fn owned(data: &[u8]) -> Self {
        let mut words = vec![0u64; data.len().div_ceil(8)];
        for (w, c) in words.iter_mut().zip(data.chunks(8)) {
            let mut b = [0u8; 8];
            b[..c.len()].copy_from_slice(c);
            *w = u64::from_ne_bytes(b);
        }
        let len = data.len();
        Bytes { src: Arc::new(AlignedBytes { words, len }), offset: 0, len }
    }

    /// The bytes.
    pub fn as_slice(&self) -> &[u8] {
        &self.src.bytes()[self.offset..self.offset + self.len]
    }

    /// Length in bytes.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl fmt::Debug for Bytes {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Bytes(len={})", self.len)
    }
}
