//! Weight schemes, their packed byte layouts, quantization, and the
//! zero-copy [`QMatrix`] view.
//!
//! A weight is a PyTorch `Linear` matrix `W[n, k]` (`[out, in]`, row-major).
//! Every scheme keeps that row-major order, so rows `r0..r1` of the packed
//! data are one contiguous byte range: a thread that owns output channels
//! `r0..r1` streams exactly its own bytes, front to back.
//!
//! # Packed layouts
//!
//! All multi-byte values are little-endian, as in safetensors.
//!
//! | scheme | `data` (safetensors dtype, shape) | `scales` (dtype, shape) |
//! |---|---|---|
//! | `f32` | `F32 [n, k]` | none |
//! | `f16` | `F16 [n, k]` | none |
//! | `bf16` | `BF16 [n, k]` | none |
//! | `int8` (per output channel) | `I8 [n, k]` | `F32 [n]` |
//! | `int8-g{G}` | `I8 [n, k]` | `F16 [n, k/G]` |
//! | `int4` (per output channel) | `U8 [n, k/2]` | `F32 [n]` |
//! | `int4-g{G}` | `U8 [n, k/2]` | `F16 [n, k/G]` |
//!
//! * **Symmetric**, no zero point: `w ≈ s · q`. Per-channel scales are f32
//!   (negligible size: one per row). Group scales are f16, which halves
//!   their bandwidth (int4 g32: 0.5625 instead of 0.625 bytes per weight);
//!   the quantizer rounds the scale to f16 *first* and quantizes with the
//!   rounded value, so `s · q` is exactly what the kernels compute.
//!   int8: `s = absmax / 127`, `q = round(w / s)` in `[-127, 127]`.
//!   int4 (ggml `Q4_0` rule): `s = wmax / -8` where `wmax` is the weight of
//!   largest magnitude *with its sign*, so it maps exactly to `-8` and all
//!   16 levels are used; `q = round(w / s)` clamped to `[-8, 7]` (`s` may be
//!   negative). An all-zero group has `s = 0`.
//! * **int4 nibble order.** Each row is cut into blocks of 32 weights
//!   (16 bytes). In block `b`, byte `j` (0..16) holds weight `32b + j` in its
//!   low nibble and weight `32b + 16 + j` in its high nibble, each stored as
//!   `q + 8` (0..15). This is ggml's `Q4_0` order: one 16-byte load and a
//!   zero-extension give two vectors of 16 weights without shuffles.
//! * **Group constraints** (checked at quantize time and when building a
//!   view): `int8-g{G}` needs `G % 16 == 0` and `k % G == 0`; `int4` needs
//!   `k % 32 == 0`, and `int4-g{G}` needs `G % 32 == 0` and `k % G == 0`.
//!   Per-channel int8 and the float schemes accept any `k`.
//!
//! In Python (numpy), the int4 packing of one row `q` (int8 in -8..7) is
//! `u = (q + 8).astype(uint8).reshape(-1, 2, 16); row = u[:, 0, :] | (u[:, 1, :] << 4)`.
//!
//! # Metadata
//! [`QuantScheme::name`] is the string to store in the safetensors
//! `__metadata__` (for example under `"quant.scheme"`), and
//! [`QuantScheme::parse`] reads it back.

use std::borrow::Cow;
use std::fmt;

use half::{bf16, f16};

/// Block of int4 weights sharing one 16-byte load: 32 weights, 16 bytes.
pub const INT4_BLOCK: usize = 32;
/// Int8 group sizes must be a multiple of this (one 16-lane vector).
pub const INT8_GROUP_MULTIPLE: usize = 16;

/// A weight storage scheme, chosen per model at conversion time.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum QuantScheme {
    /// Plain f32.
    F32,
    /// IEEE half precision storage, f32 compute.
    F16,
    /// bfloat16 storage, f32 compute.
    BF16,
    /// Symmetric int8 weights, f32 activations.
    Int8 {
        /// Weights per scale along `k`; 0 = one scale per output channel.
        group: usize,
    },
    /// Symmetric int4 weights (two per byte), f32 activations.
    Int4 {
        /// Weights per scale along `k`; 0 = one scale per output channel.
        group: usize,
    },
}

/// Errors from quantizing or viewing packed weights.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum QuantError {
    /// The scheme string in the metadata is not one we know.
    #[error("unknown quantization scheme {0:?} (expected f32, f16, bf16, int8, int8-gG, int4, int4-gG)")]
    UnknownScheme(String),
    /// The group size is not allowed for this scheme, or does not divide `k`.
    #[error("{scheme}: group size {group} invalid for k = {k}: {why}")]
    BadGroup {
        /// Scheme name.
        scheme: String,
        /// The group size.
        group: usize,
        /// Reduction length.
        k: usize,
        /// What rule was broken.
        why: &'static str,
    },
    /// A buffer does not have the length the shape requires.
    #[error("{scheme} [{n}, {k}]: {what} has {got} bytes, expected {expected}")]
    BadLength {
        /// Scheme name.
        scheme: String,
        /// Output channels.
        n: usize,
        /// Reduction length.
        k: usize,
        /// `"data"`, `"scales"` or `"f32 input"`.
        what: &'static str,
        /// Actual length in bytes (elements for the f32 input).
        got: usize,
        /// Required length.
        expected: usize,
    },
    /// The forced kernel (`AVBLIP_KERNEL`) is unknown or not supported here.
    #[error("AVBLIP_KERNEL={0:?}: {1}")]
    BadKernel(String, String),
}

impl QuantScheme {
    /// The metadata string: `f32`, `f16`, `bf16`, `int8`, `int8-g64`, `int4`,
    /// `int4-g32`, ...
    pub fn name(&self) -> String {
        match *self {
            QuantScheme::F32 => "f32".into(),
            QuantScheme::F16 => "f16".into(),
            QuantScheme::BF16 => "bf16".into(),
            QuantScheme::Int8 { group: 0 } => "int8".into(),
            QuantScheme::Int8 { group } => format!("int8-g{group}"),
            QuantScheme::Int4 { group: 0 } => "int4".into(),
            QuantScheme::Int4 { group } => format!("int4-g{group}"),
        }
    }

    /// Parses [`QuantScheme::name`]'s output (case-insensitive).
    pub fn parse(s: &str) -> Result<Self, QuantError> {
        let lower = s.trim().to_ascii_lowercase();
        let bad = || QuantError::UnknownScheme(s.to_string());
        let group = |rest: &str| -> Result<usize, QuantError> {
            match rest {
                "" => Ok(0),
                r => {
                    let g: usize = r.strip_prefix("-g").ok_or_else(bad)?.parse().map_err(|_| bad())?;
                    if g == 0 { Err(bad()) } else { Ok(g) }
                }
            }
        };
        match lower.as_str() {
            "f32" => Ok(QuantScheme::F32),
            "f16" => Ok(QuantScheme::F16),
            "bf16" => Ok(QuantScheme::BF16),
            _ => {
                if let Some(rest) = lower.strip_prefix("int8") {
                    Ok(QuantScheme::Int8 { group: group(rest)? })
                } else if let Some(rest) = lower.strip_prefix("int4") {
                    Ok(QuantScheme::Int4 { group: group(rest)? })
                } else {
                    Err(bad())
                }
            }
        }
    }

    /// Checks that this scheme can store a matrix with reduction length `k`.
    pub fn validate(&self, k: usize) -> Result<(), QuantError> {
        let err = |group, why| Err(QuantError::BadGroup { scheme: self.name(), group, k, why });
        match *self {
            QuantScheme::F32 | QuantScheme::F16 | QuantScheme::BF16 => Ok(()),
            QuantScheme::Int8 { group: 0 } => Ok(()),
            QuantScheme::Int8 { group } => {
                if group % INT8_GROUP_MULTIPLE != 0 {
                    err(group, "int8 group must be a multiple of 16")
                } else if !k.is_multiple_of(group) {
                    err(group, "k must be a multiple of the group")
                } else {
                    Ok(())
                }
            }
            QuantScheme::Int4 { group } => {
                if group % INT4_BLOCK != 0 {
                    err(group, "int4 group must be a multiple of 32")
                } else if !k.is_multiple_of(INT4_BLOCK) {
                    err(group, "int4 needs k to be a multiple of 32")
                } else if group != 0 && !k.is_multiple_of(group) {
                    err(group, "k must be a multiple of the group")
                } else {
                    Ok(())
                }
            }
        }
    }

    /// Bytes of `data` for an `[n, k]` matrix.
    pub fn data_bytes(&self, n: usize, k: usize) -> usize {
        match self {
            QuantScheme::F32 => n * k * 4,
            QuantScheme::F16 | QuantScheme::BF16 => n * k * 2,
            QuantScheme::Int8 { .. } => n * k,
            QuantScheme::Int4 { .. } => n * k / 2,
        }
    }

    /// Bytes of `scales` for an `[n, k]` matrix (0 for float schemes).
    pub fn scale_bytes(&self, n: usize, k: usize) -> usize {
        match *self {
            QuantScheme::F32 | QuantScheme::F16 | QuantScheme::BF16 => 0,
            QuantScheme::Int8 { group: 0 } | QuantScheme::Int4 { group: 0 } => n * 4,
            QuantScheme::Int8 { group } | QuantScheme::Int4 { group } => n * (k / group) * 2,
        }
    }

    /// Safetensors dtype string of `data`: `F32`, `F16`, `BF16`, `I8` or `U8`.
    pub fn data_dtype(&self) -> &'static str {
        match self {
            QuantScheme::F32 => "F32",
            QuantScheme::F16 => "F16",
            QuantScheme::BF16 => "BF16",
            QuantScheme::Int8 { .. } => "I8",
            QuantScheme::Int4 { .. } => "U8",
        }
    }

    /// Safetensors dtype string of `scales` (`None` for float schemes).
    pub fn scale_dtype(&self) -> Option<&'static str> {
        match *self {
            QuantScheme::F32 | QuantScheme::F16 | QuantScheme::BF16 => None,
            QuantScheme::Int8 { group: 0 } | QuantScheme::Int4 { group: 0 } => Some("F32"),
            QuantScheme::Int8 { .. } | QuantScheme::Int4 { .. } => Some("F16"),
        }
    }
}

impl fmt::Display for QuantScheme {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// Typed weight storage: borrowed from the file when aligned, else a copy.
#[derive(Clone, Debug)]
pub(crate) enum Data<'a> {
    F32(Cow<'a, [f32]>),
    /// f16 bit patterns.
    F16(Cow<'a, [u16]>),
    /// bf16 bit patterns.
    BF16(Cow<'a, [u16]>),
    I8(Cow<'a, [i8]>),
    /// Packed nibbles, see the module docs.
    I4(Cow<'a, [u8]>),
}

/// Typed scale storage.
#[derive(Clone, Debug)]
pub(crate) enum Scales<'a> {
    None,
    /// One f32 per output channel.
    PerRow(Cow<'a, [f32]>),
    /// f16 bit patterns, `[n, k / group]`.
    Group(Cow<'a, [u16]>),
}

/// Rows `r0..r1` of a [`QMatrix`] as typed slices: what a kernel sees.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Rows<'s> {
    F32(&'s [f32]),
    F16(&'s [u16]),
    BF16(&'s [u16]),
    /// int8, per-channel f32 scales.
    I8(&'s [i8], &'s [f32]),
    /// int8, f16 group scales; group size.
    I8G(&'s [i8], &'s [u16], usize),
    /// int4, per-channel f32 scales.
    I4(&'s [u8], &'s [f32]),
    /// int4, f16 group scales; group size.
    I4G(&'s [u8], &'s [u16], usize),
}

impl<'s> Rows<'s> {
    /// Rows `r0..r1` of these rows of length `k`.
    ///
    /// # Panics
    /// If the slices do not hold rows `r0..r1`.
    pub(crate) fn sub(self, k: usize, r0: usize, r1: usize) -> Rows<'s> {
        let ng = |g: usize| k.checked_div(g).unwrap_or(0);
        match self {
            Rows::F32(d) => Rows::F32(&d[r0 * k..r1 * k]),
            Rows::F16(d) => Rows::F16(&d[r0 * k..r1 * k]),
            Rows::BF16(d) => Rows::BF16(&d[r0 * k..r1 * k]),
            Rows::I8(q, s) => Rows::I8(&q[r0 * k..r1 * k], &s[r0..r1]),
            Rows::I8G(q, s, g) => Rows::I8G(&q[r0 * k..r1 * k], &s[r0 * ng(g)..r1 * ng(g)], g),
            Rows::I4(q, s) => Rows::I4(&q[r0 * k / 2..r1 * k / 2], &s[r0..r1]),
            Rows::I4G(q, s, g) => Rows::I4G(&q[r0 * k / 2..r1 * k / 2], &s[r0 * ng(g)..r1 * ng(g)], g),
        }
    }
}

/// A packed weight matrix `W[n, k]`, borrowing its bytes (typically from an
/// mmapped safetensors file) when it can.
///
/// [`QMatrix::from_bytes`] reinterprets the bytes in place if they are
/// suitably aligned for their element type (4 bytes for f32, 2 for f16/bf16)
/// and the host is little-endian; otherwise it copies them into an owned,
/// aligned buffer. [`QMatrix::is_borrowed`] tells which happened, so memory
/// budgets can count copies.
#[derive(Clone, Debug)]
pub struct QMatrix<'a> {
    scheme: QuantScheme,
    n: usize,
    k: usize,
    data: Data<'a>,
    scales: Scales<'a>,
}

/// Reinterprets little-endian bytes as `T`, without copying when aligned.
fn cast_or_copy<'a, T: bytemuck::Pod>(bytes: &'a [u8], from_le: fn(&[u8]) -> T) -> Cow<'a, [T]> {
    if cfg!(target_endian = "little")
        && let Ok(s) = bytemuck::try_cast_slice::<u8, T>(bytes)
    {
        return Cow::Borrowed(s);
    }
    let size = size_of::<T>();
    Cow::Owned(bytes.chunks_exact(size).map(from_le).collect())
}

fn f32_le(b: &[u8]) -> f32 {
    f32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

fn u16_le(b: &[u8]) -> u16 {
    u16::from_le_bytes([b[0], b[1]])
}

impl<'a> QMatrix<'a> {
    /// A view over packed bytes laid out as in the module docs.
    ///
    /// `scales` must be empty for the float schemes. No copy is made when
    /// the bytes are aligned for their element type (see the type docs).
    pub fn from_bytes(
        scheme: QuantScheme,
        n: usize,
        k: usize,
        data: &'a [u8],
        scales: &'a [u8],
    ) -> Result<Self, QuantError> {
        scheme.validate(k)?;
        let check = |what, got: usize, expected: usize| {
            if got == expected {
                Ok(())
            } else {
                Err(QuantError::BadLength { scheme: scheme.name(), n, k, what, got, expected })
            }
        };
        check("data", data.len(), scheme.data_bytes(n, k))?;
        check("scales", scales.len(), scheme.scale_bytes(n, k))?;
        let data = match scheme {
            QuantScheme::F32 => Data::F32(cast_or_copy(data, f32_le)),
            QuantScheme::F16 => Data::F16(cast_or_copy(data, u16_le)),
            QuantScheme::BF16 => Data::BF16(cast_or_copy(data, u16_le)),
            QuantScheme::Int8 { .. } => Data::I8(Cow::Borrowed(bytemuck::cast_slice(data))),
            QuantScheme::Int4 { .. } => Data::I4(Cow::Borrowed(data)),
        };
        let scales = match scheme {
            QuantScheme::F32 | QuantScheme::F16 | QuantScheme::BF16 => Scales::None,
            QuantScheme::Int8 { group: 0 } | QuantScheme::Int4 { group: 0 } => {
                Scales::PerRow(cast_or_copy(scales, f32_le))
            }
            QuantScheme::Int8 { .. } | QuantScheme::Int4 { .. } => Scales::Group(cast_or_copy(scales, u16_le)),
        };
        Ok(QMatrix { scheme, n, k, data, scales })
    }

    /// A zero-copy f32 view over `w[n, k]`.
    ///
    /// # Panics
    /// If `w.len() != n * k`.
    pub fn from_f32(w: &'a [f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "QMatrix::from_f32: {} values for [{n}, {k}]", w.len());
        QMatrix { scheme: QuantScheme::F32, n, k, data: Data::F32(Cow::Borrowed(w)), scales: Scales::None }
    }

    /// Quantizes `w[n, k]` (row-major, PyTorch `[out, in]`) into an owned
    /// matrix. Fails if `scheme` cannot store reduction length `k`.
    pub fn quantize(w: &[f32], n: usize, k: usize, scheme: QuantScheme) -> Result<QMatrix<'static>, QuantError> {
        scheme.validate(k)?;
        if w.len() != n * k {
            return Err(QuantError::BadLength {
                scheme: scheme.name(),
                n,
                k,
                what: "f32 input",
                got: w.len(),
                expected: n * k,
            });
        }
        let (data, scales) = match scheme {
            QuantScheme::F32 => (Data::F32(Cow::Owned(w.to_vec())), Scales::None),
            QuantScheme::F16 => {
                let bits = w.iter().map(|&v| f16::from_f32(v).to_bits()).collect();
                (Data::F16(Cow::Owned(bits)), Scales::None)
            }
            QuantScheme::BF16 => {
                let bits = w.iter().map(|&v| bf16::from_f32(v).to_bits()).collect();
                (Data::BF16(Cow::Owned(bits)), Scales::None)
            }
            QuantScheme::Int8 { group } => {
                let mut q = vec![0i8; n * k];
                let (s_row, s_grp) = quantize_rows(
                    w,
                    k,
                    group,
                    127.0,
                    |row, dst: &mut [i8], s| {
                        let inv = if s == 0.0 { 0.0 } else { 1.0 / s };
                        for (d, &v) in dst.iter_mut().zip(row) {
                            *d = (v * inv).round().clamp(-127.0, 127.0) as i8;
                        }
                    },
                    &mut q,
                    1,
                );
                (Data::I8(Cow::Owned(q)), make_scales(group, n, s_row, s_grp))
            }
            QuantScheme::Int4 { group } => {
                let mut q = vec![0u8; n * k / 2];
                let (s_row, s_grp) = quantize_rows(
                    w,
                    k,
                    group,
                    8.0,
                    |row, dst: &mut [u8], s| {
                        let inv = if s == 0.0 { 0.0 } else { 1.0 / s };
                        let nib = |v: f32| ((v * inv).round().clamp(-8.0, 7.0) as i32 + 8) as u8;
                        for (blk, d) in row.chunks_exact(INT4_BLOCK).zip(dst.chunks_exact_mut(INT4_BLOCK / 2)) {
                            for j in 0..16 {
                                d[j] = nib(blk[j]) | (nib(blk[j + 16]) << 4);
                            }
                        }
                    },
                    &mut q,
                    2,
                );
                (Data::I4(Cow::Owned(q)), make_scales(group, n, s_row, s_grp))
            }
        };
        Ok(QMatrix { scheme, n, k, data, scales })
    }

    /// The storage scheme.
    pub fn scheme(&self) -> QuantScheme {
        self.scheme
    }

    /// Output channels (rows).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Reduction length (columns).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Total bytes a kernel streams to read the whole matrix (data + scales).
    pub fn weight_bytes(&self) -> usize {
        self.scheme.data_bytes(self.n, self.k) + self.scheme.scale_bytes(self.n, self.k)
    }

    /// True if both data and scales borrow the input bytes (no copy was made).
    pub fn is_borrowed(&self) -> bool {
        let d = match &self.data {
            Data::F32(c) => matches!(c, Cow::Borrowed(_)),
            Data::F16(c) | Data::BF16(c) => matches!(c, Cow::Borrowed(_)),
            Data::I8(c) => matches!(c, Cow::Borrowed(_)),
            Data::I4(c) => matches!(c, Cow::Borrowed(_)),
        };
        let s = match &self.scales {
            Scales::None => true,
            Scales::PerRow(c) => matches!(c, Cow::Borrowed(_)),
            Scales::Group(c) => matches!(c, Cow::Borrowed(_)),
        };
        d && s
    }

    /// The packed `data` bytes, little-endian (what to write to safetensors).
    pub fn data_bytes(&self) -> Vec<u8> {
        match &self.data {
            Data::F32(c) => c.iter().flat_map(|v| v.to_le_bytes()).collect(),
            Data::F16(c) | Data::BF16(c) => c.iter().flat_map(|v| v.to_le_bytes()).collect(),
            Data::I8(c) => c.iter().map(|&v| v as u8).collect(),
            Data::I4(c) => c.to_vec(),
        }
    }

    /// The `scales` bytes, little-endian (empty for float schemes).
    pub fn scale_bytes(&self) -> Vec<u8> {
        match &self.scales {
            Scales::None => Vec::new(),
            Scales::PerRow(c) => c.iter().flat_map(|v| v.to_le_bytes()).collect(),
            Scales::Group(c) => c.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// Rows `r0..r1` as typed slices for the kernels.
    pub(crate) fn rows(&self, r0: usize, r1: usize) -> Rows<'_> {
        let all = match (&self.data, &self.scales, self.scheme) {
            (Data::F32(d), _, _) => Rows::F32(d),
            (Data::F16(d), _, _) => Rows::F16(d),
            (Data::BF16(d), _, _) => Rows::BF16(d),
            (Data::I8(d), Scales::PerRow(s), _) => Rows::I8(d, s),
            (Data::I8(d), Scales::Group(s), QuantScheme::Int8 { group }) => Rows::I8G(d, s, group),
            (Data::I4(d), Scales::PerRow(s), _) => Rows::I4(d, s),
            (Data::I4(d), Scales::Group(s), QuantScheme::Int4 { group }) => Rows::I4G(d, s, group),
            _ => unreachable!("QMatrix: data and scales disagree with the scheme"),
        };
        all.sub(self.k, r0, r1)
    }

    /// Dequantizes row `r` into `dst[..k]` (the scalar reference).
    ///
    /// # Panics
    /// If `r >= n` or `dst.len() != k`.
    pub fn dequantize_row(&self, r: usize, dst: &mut [f32]) {
        assert!(r < self.n, "dequantize_row: row {r} of {}", self.n);
        assert_eq!(dst.len(), self.k, "dequantize_row: dst has {} values, k = {}", dst.len(), self.k);
        super::kernels::scalar::dequant(self.k, self.rows(r, r + 1), dst);
    }

    /// The whole matrix as f32 `[n, k]` (for tests and references).
    pub fn to_f32(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.n * self.k];
        if self.k > 0 {
            for (r, row) in out.chunks_exact_mut(self.k).enumerate() {
                self.dequantize_row(r, row);
            }
        }
        out
    }
}

/// Computes scales for every (row, group), rounding group scales to f16,
/// and calls `pack(w_group, dst_group, scale)` for each group.
/// `qmax` = 127 (int8, symmetric `absmax / 127`) or 8 (int4, `wmax / -8`);
/// `per_byte` = weights per output byte (1 for int8, 2 for int4).
fn quantize_rows<T>(
    w: &[f32],
    k: usize,
    group: usize,
    qmax: f32,
    pack: impl Fn(&[f32], &mut [T], f32),
    q: &mut [T],
    per_byte: usize,
) -> (Vec<f32>, Vec<u16>) {
    let g = if group == 0 { k } else { group };
    let mut s_row = Vec::new();
    let mut s_grp = Vec::new();
    if k == 0 {
        return (s_row, s_grp); // `make_scales` sizes the per-row scales
    }
    for (row, qrow) in w.chunks_exact(k).zip(q.chunks_exact_mut(k / per_byte)) {
        for (wg, qg) in row.chunks_exact(g).zip(qrow.chunks_exact_mut(g / per_byte)) {
            // The weight of largest magnitude, with its sign.
            let wmax = wg.iter().fold(0.0f32, |a, &v| if v.abs() > a.abs() { v } else { a });
            let s = if qmax == 127.0 { wmax.abs() / 127.0 } else { wmax / -8.0 };
            let s = if group == 0 {
                s_row.push(s);
                s
            } else {
                let h = f16::from_f32(s);
                s_grp.push(h.to_bits());
                h.to_f32()
            };
            pack(wg, qg, s);
        }
    }
    (s_row, s_grp)
}

/// Wraps the scales; per-row scales of a `k = 0` matrix are `n` zeros.
fn make_scales(group: usize, n: usize, mut s_row: Vec<f32>, s_grp: Vec<u16>) -> Scales<'static> {
    if group == 0 {
        s_row.resize(n, 0.0);
        Scales::PerRow(Cow::Owned(s_row))
    } else {
        Scales::Group(Cow::Owned(s_grp))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scheme_names_round_trip() {
        for s in [
            QuantScheme::F32,
            QuantScheme::F16,
            QuantScheme::BF16,
            QuantScheme::Int8 { group: 0 },
            QuantScheme::Int8 { group: 64 },
            QuantScheme::Int4 { group: 0 },
            QuantScheme::Int4 { group: 32 },
        ] {
            assert_eq!(QuantScheme::parse(&s.name()), Ok(s));
        }
        assert_eq!(QuantScheme::parse("INT4-G128"), Ok(QuantScheme::Int4 { group: 128 }));
        for bad in ["int8-g0", "int4-32", "q4_0", "", "int8-gx"] {
            assert!(matches!(QuantScheme::parse(bad), Err(QuantError::UnknownScheme(_))), "{bad}");
        }
    }

    #[test]
    fn bad_groups_are_errors() {
        let w = vec![0.0; 2 * 48];
        assert!(QMatrix::quantize(&w, 2, 48, QuantScheme::Int8 { group: 32 }).is_err());
        assert!(QMatrix::quantize(&w, 2, 48, QuantScheme::Int8 { group: 24 }).is_err());
        assert!(QMatrix::quantize(&w, 2, 48, QuantScheme::Int8 { group: 16 }).is_ok());
        assert!(QMatrix::quantize(&w, 2, 48, QuantScheme::Int4 { group: 0 }).is_err());
        let w = vec![0.0; 2 * 96];
        assert!(QMatrix::quantize(&w, 2, 96, QuantScheme::Int4 { group: 64 }).is_err());
        assert!(QMatrix::quantize(&w, 2, 96, QuantScheme::Int4 { group: 32 }).is_ok());
        assert!(QMatrix::quantize(&w, 2, 96, QuantScheme::Int4 { group: 0 }).is_ok());
        assert!(matches!(QMatrix::quantize(&w, 3, 96, QuantScheme::F16), Err(QuantError::BadLength { .. })));
    }

    #[test]
    fn int4_nibble_order() {
        // Exact multiples of s = 0.5 (the first weight, -4 = 0.5 · -8, sets s).
        let q: Vec<i32> = (0..32).map(|j| (j * 7 % 16) - 8).collect();
        let w: Vec<f32> = q.iter().map(|&v| v as f32 * 0.5).collect();
        let m = QMatrix::quantize(&w, 1, 32, QuantScheme::Int4 { group: 0 }).unwrap();
        let bytes = m.data_bytes();
        for j in 0..16 {
            assert_eq!(bytes[j] & 0xF, (q[j] + 8) as u8);
            assert_eq!(bytes[j] >> 4, (q[j + 16] + 8) as u8);
        }
        assert_eq!(m.to_f32(), w);
    }

    #[test]
    fn from_bytes_round_trip_and_misalignment() {
        let (n, k) = (3, 64);
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 17.0).collect();
        for scheme in [
            QuantScheme::F32,
            QuantScheme::F16,
            QuantScheme::BF16,
            QuantScheme::Int8 { group: 0 },
            QuantScheme::Int8 { group: 32 },
            QuantScheme::Int4 { group: 0 },
            QuantScheme::Int4 { group: 32 },
        ] {
            let owned = QMatrix::quantize(&w, n, k, scheme).unwrap();
            let (d, s) = (owned.data_bytes(), owned.scale_bytes());
            let reference = owned.to_f32();
            // Copy into a u32-aligned buffer, then view at offset 0 (aligned)
            // and offset 1 (misaligned for every multi-byte type).
            for off in [0usize, 1] {
                let mut buf = vec![0u32; (d.len() + s.len()) / 4 + 4];
                let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut buf);
                bytes[off..off + d.len()].copy_from_slice(&d);
                let s_off = (off + d.len()).next_multiple_of(4) + off;
                bytes[s_off..s_off + s.len()].copy_from_slice(&s);
                let bytes: &[u8] = bytes;
                let v = QMatrix::from_bytes(scheme, n, k, &bytes[off..off + d.len()], &bytes[s_off..s_off + s.len()])
                    .unwrap();
                assert_eq!(v.to_f32(), reference, "{scheme} offset {off}");
                // Aligned: zero-copy. Offset 1: the f32/f16 parts are copied.
                assert_eq!(v.is_borrowed(), off == 0, "{scheme} offset {off}");
            }
        }
    }
}
