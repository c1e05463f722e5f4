//! Quantized weight formats and kernels (int8, int4, f16). See issue 4.
