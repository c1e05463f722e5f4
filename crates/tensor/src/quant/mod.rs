//! Quantized weight formats and their matmul kernels, with runtime ISA
//! dispatch.
//!
//! * [`QuantScheme`]: `f32`, `f16`, `bf16`, `int8` (per-channel or
//!   group-wise scales) and `int4` (group-wise or per-channel), all
//!   weight-only with f32 activations. Packed layouts are documented in
//!   [`format`](mod@format) and are what the converter stores in the
//!   safetensors file, so loading is a zero-copy view.
//! * [`QMatrix`]: a view over packed bytes (borrowed from an mmap when
//!   aligned, copied otherwise), or an owned matrix from [`QMatrix::quantize`].
//! * [`matmul_q`]: `out = x · Wᵀ + b`, GEMV for decode (`m <= GEMV_MAX_M`,
//!   several matrices on one `x` in one pass with [`matmul_q_shared`]),
//!   dequantized panels + faer for prefill (AMX tiles for int8 / int4 when
//!   the CPU has them); parallel over output channels
//!   only, so results do not depend on the thread count.
//! * [`Kernel`] / [`KernelKind`]: `scalar`, `avx2`, `avx512`, `amx`, chosen once
//!   ([`selected_kernel`]), forced with `AVBLIP_KERNEL`.
//!
//! ```
//! use avblip_tensor::quant::{matmul_q, QMatrix, QuantScheme};
//! let (n, k) = (3, 64);
//! let w: Vec<f32> = (0..n * k).map(|i| (i % 7) as f32 - 3.0).collect();
//! let q = QMatrix::quantize(&w, n, k, QuantScheme::Int8 { group: 32 }).unwrap();
//! let x = vec![1.0f32; k];
//! let mut y = vec![0.0f32; n];
//! matmul_q(&x, &q, None, &mut y, 1);
//! let exact: f32 = w[..k].iter().sum();
//! assert!((y[0] - exact).abs() < 1e-3 * exact.abs().max(1.0));
//! ```

pub mod format;
pub mod kernels;
mod matmul;

pub use format::{QMatrix, QuantError, QuantScheme};
pub use kernels::{Kernel, KernelKind, available_kernels, choose_kernel, selected_kernel};
pub use matmul::{
    GEMM_PANEL, GEMV_MAX_M, QProduct, TILE_PANEL, matmul_q, matmul_q_shared, matmul_q_shared_with, matmul_q_with,
};
