//! Layers shared by every model: Linear and LayerNorm, loaded by their Hugging
//! Face names.

use avblip_loader::{LoadError, VarBuilder};
use avblip_tensor::{matmul, ops, Buffer};

/// `y = x · Wᵀ + b` with `W` stored `[out, in]` as in PyTorch.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `[n_out, n_in]`.
    pub weight: Buffer,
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
            weight: vb.get("weight", &[n_out, n_in])?,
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
        matmul::linear(x, m, self.n_in, self.weight.as_slice(), bias, self.n_out, y);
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
        let (weight, bias) = if affine { (Some(vb.get("weight", &[d])?), Some(vb.get("bias", &[d])?)) } else { (None, None) };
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
