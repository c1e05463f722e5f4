//! # avblip-tensor
//!
//! The CPU kernels of avblip, each next to a short scalar *reference twin*
//! (`*_ref`) that reads like the math it implements and that the tests compare
//! the fast path against:
//!
//! | module | kernels |
//! |---|---|
//! | [`matmul`] | `x · Wᵀ (+ b)` for PyTorch `[out, in]` weights, through faer |
//! | [`ops`] | LayerNorm, exact-erf GELU, ReLU, softmax, log-softmax |
//! | [`attention`] | fused multi-head attention with online softmax over a K/V cache |
//! | [`quant`] | quantized weight formats (int8, int4, f16, bf16) and their kernels |
//!
//! Storage ([`Buffer`]) is either owned or a zero-copy view into a shared byte
//! source (an mmapped safetensors file).
//!
//! ## Threads and determinism
//! Kernels use whatever rayon pool they run in ([`ThreadPool::install`]). Work
//! is split into pieces whose boundaries do not depend on the number of
//! threads, and no reduction is ever split across threads, so outputs are
//! bitwise identical at 1 and 2 threads.
//!
//! ```
//! use avblip_tensor::{matmul::linear, ThreadPool};
//! let pool = ThreadPool::new(1).unwrap();
//! // x: [m=1, k=2], w: [n=3, k=2] (PyTorch Linear layout), b: [3]
//! let (x, w, b) = ([1.0f32, 2.0], [1.0f32, 0.0, 0.0, 1.0, 1.0, 1.0], [0.5f32, 0.5, 0.5]);
//! let mut y = [0.0f32; 3];
//! pool.install(|| linear(&x, 1, 2, &w, Some(&b), 3, &mut y));
//! assert_eq!(y, [1.5, 2.5, 3.5]);
//! ```
#![deny(unsafe_op_in_unsafe_fn)]

pub mod attention;
pub mod matmul;
pub mod ops;
mod pool;
pub mod quant;
mod storage;

pub use pool::{ThreadPool, busy_workers, default_num_threads, physical_cores};
pub use storage::{Buffer, ByteSource, Bytes};
