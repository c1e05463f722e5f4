//! Layers shared by every model: Linear and LayerNorm, loaded by their Hugging
//! Face names.

use avblip_loader::{LoadError, VarBuilder};
use avblip_tensor::quant::{self, QMatrix, QuantScheme};
use avblip_tensor::{Buffer, Bytes, matmul, ops};

/// `__metadata__` key prefix marking a packed (quantized) weight: `quant:{name}` = scheme.
pub const QUANT_KEY: &str = "quant:";
/// Suffix of the scales tensor of a packed weight `{name}` → `{name}_scales`.
pub const SCALES_SUFFIX: &str = "_scales";

/// How a weight matrix is stored.
#[derive(Clone, Debug)]
pub enum Weight {
    /// Plain f32 `[n, k]`, multiplied by [`matmul::linear`].
    F32(Buffer),
    /// A packed [`QuantScheme`] (f16, bf16, int8, int4), multiplied by the
    /// dispatched `quant` kernels; zero-copy from the mapped file.
    Packed {
        /// The scheme.
        scheme: QuantScheme,
        /// Packed data (`scheme.data_bytes(n, k)` bytes).
        data: Bytes,
        /// Scales (`scheme.scale_bytes(n, k)` bytes; empty for f16/bf16).
        scales: Bytes,
    },
}

impl Weight {
    /// Loads `{vb}.{name}` `[n, k]`, packed when the file marks it so.
    pub fn load(vb: &VarBuilder<'_>, name: &str, n: usize, k: usize) -> Result<Self, LoadError> {
        let full = vb.name(name);
        let ck = vb.checkpoint();
        let Some(scheme) = ck.tensor_metadata(&full, &format!("{QUANT_KEY}{full}")) else {
            return Ok(Weight::F32(vb.get(name, &[n, k])?));
        };
        let path = ck.locate(&full).map(|(f, _)| f.path().to_path_buf()).unwrap_or_default();
        let bad =
            |msg: String| LoadError::Corrupt { path: path.clone(), msg: format!("packed weight `{full}`: {msg}") };
        let scheme = QuantScheme::parse(scheme).map_err(|e| bad(e.to_string()))?;
        let (data, _, _) = ck.raw(&full)?;
        let scales =
            if scheme.scale_bytes(n, k) > 0 { ck.raw(&format!("{full}{SCALES_SUFFIX}"))?.0 } else { Bytes::owned(&[]) };
        // Validate once (lengths, group rules); keep an aligned copy if the file's bytes are not.
        let view =
            QMatrix::from_bytes(scheme, n, k, data.as_slice(), scales.as_slice()).map_err(|e| bad(e.to_string()))?;
        let (data, scales) = if view.is_borrowed() {
            (data, scales)
        } else {
            (Bytes::owned(data.as_slice()), Bytes::owned(scales.as_slice()))
        };
        Ok(Weight::Packed { scheme, data, scales })
    }

    /// The packed view (`Packed` only).
    fn view(&self, n: usize, k: usize) -> Option<QMatrix<'_>> {
        match self {
            Weight::F32(_) => None,
            Weight::Packed { scheme, data, scales } => {
                Some(QMatrix::from_bytes(*scheme, n, k, data.as_slice(), scales.as_slice()).expect("validated at load"))
            }
        }
    }

    /// Bytes read per use (what a decode step streams from memory).
    pub fn bytes(&self) -> usize {
        match self {
            Weight::F32(b) => b.len() * 4,
            Weight::Packed { data, scales, .. } => data.len() + scales.len(),
        }
    }

    /// The scheme name (`f32` for plain weights).
    pub fn scheme(&self) -> QuantScheme {
        match self {
            Weight::F32(_) => QuantScheme::F32,
            Weight::Packed { scheme, .. } => *scheme,
        }
    }

    /// Row `r` of the `[n, k]` matrix as f32 (embedding lookup).
    pub fn row(&self, r: usize, n: usize, k: usize, dst: &mut [f32]) {
        match self {
            Weight::F32(b) => dst.copy_from_slice(&b.as_slice()[r * k..(r + 1) * k]),
            Weight::Packed { .. } => self.view(n, k).expect("packed").dequantize_row(r, dst),
        }
    }

    /// `y[m, n] = x[m, k] · Wᵀ (+ bias)`.
    pub fn matmul(&self, x: &[f32], m: usize, k: usize, bias: Option<&[f32]>, n: usize, y: &mut [f32]) {
        match self {
            Weight::F32(w) => matmul::linear(x, m, k, w.as_slice(), bias, n, y),
            Weight::Packed { .. } => {
                quant::matmul_q(&x[..m * k], &self.view(n, k).expect("packed"), bias, &mut y[..m * n], m)
            }
        }
    }
}

/// `y = x · Wᵀ + b` with `W` stored `[out, in]` as in PyTorch.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `[n_out, n_in]`.
    pub weight: Weight,
    /// `[n_out]`.
    pub bias: Option<Buffer>,
    /// Output features.
    pub n_out: usize,
    /// Input features.
    pub n_in: usize,
}

impl Linear {
    /// Loads `{prefix}.weight` `[n_out, n_in]` and, if `bias`, `{prefix}.bias` `[n_out]`.
    pub fn load(vb: &VarBuilder<'_>, n_in: usize, n_out: usize, bias: bool) -> Result<Self, LoadError> {
        Ok(Linear {
            weight: Weight::load(vb, "weight", n_out, n_in)?,
            bias: if bias { Some(vb.get("bias", &[n_out])?) } else { None },
            n_out,
            n_in,
        })
    }

    /// `x`: `[m, n_in]` → `[m, n_out]`.
    pub fn forward(&self, x: &[f32], m: usize) -> Vec<f32> {
        let mut y = vec![0.0; m * self.n_out];
        self.forward_into(x, m, &mut y);
        y
    }

    /// Like [`Linear::forward`], writing into `y` (`[m, n_out]`).
    pub fn forward_into(&self, x: &[f32], m: usize, y: &mut [f32]) {
        let bias = self.bias.as_ref().map(Buffer::as_slice);
        self.weight.matmul(x, m, self.n_in, bias, self.n_out, y);
    }

    /// `ys[j][m, n_j] = x · W_jᵀ + b_j` for layers that read the same `x`
    /// (q, k and v): packed weights go through [`quant::matmul_q_shared`]
    /// (one pass for decode), f32 ones too where [`matmul::linear`] would
    /// run them on the quant kernels, else one by one. The same outputs as
    /// [`Linear::forward_into`] on each.
    ///
    /// # Panics
    /// If `layers` and `ys` differ in length, or as [`Linear::forward_into`].
    pub fn forward_shared(layers: &[&Linear], x: &[f32], m: usize, ys: &mut [&mut [f32]]) {
        assert_eq!(layers.len(), ys.len(), "forward_shared: {} layers, {} outputs", layers.len(), ys.len());
        // f32 weights share the pass where `linear` would run them on the
        // quant kernels anyway (the same bits).
        let views: Option<Vec<QMatrix<'_>>> = layers
            .iter()
            .map(|l| match &l.weight {
                Weight::F32(w) if matmul::linear_on_quant_kernel(m, l.n_in) => {
                    Some(QMatrix::from_f32(w.as_slice(), l.n_out, l.n_in))
                }
                w => w.view(l.n_out, l.n_in),
            })
            .collect();
        let Some(views) = views else {
            for (l, y) in layers.iter().zip(ys.iter_mut()) {
                l.forward_into(x, m, y);
            }
            return;
        };
        let k = layers.first().map_or(0, |l| l.n_in);
        let mut products: Vec<quant::QProduct<'_, '_>> = views
            .iter()
            .zip(layers)
            .zip(ys.iter_mut())
            .map(|((w, l), y)| quant::QProduct {
                w,
                bias: l.bias.as_ref().map(Buffer::as_slice),
                out: &mut y[..m * l.n_out],
            })
            .collect();
        quant::matmul_q_shared(&x[..m * k], m, &mut products);
    }
}

/// `torch.nn.LayerNorm(d, eps)`, optionally without affine parameters.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// `[d]`.
    pub weight: Option<Buffer>,
    /// `[d]`.
    pub bias: Option<Buffer>,
    /// Width.
    pub d: usize,
    /// Epsilon.
    pub eps: f32,
}

impl LayerNorm {
    /// Loads `{prefix}.weight` and `{prefix}.bias` (`affine`), or none.
    pub fn load(vb: &VarBuilder<'_>, d: usize, eps: f32, affine: bool) -> Result<Self, LoadError> {
        let (weight, bias) =
            if affine { (Some(vb.get("weight", &[d])?), Some(vb.get("bias", &[d])?)) } else { (None, None) };
        Ok(LayerNorm { weight, bias, d, eps })
    }

    /// Normalizes every row of `x` in place.
    pub fn forward(&self, x: &mut [f32]) {
        ops::layer_norm(
            x,
            self.d,
            self.weight.as_ref().map(Buffer::as_slice),
            self.bias.as_ref().map(Buffer::as_slice),
            self.eps,
        );
    }
}
