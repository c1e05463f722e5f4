//! Portable scalar kernels: the readable reference every SIMD kernel is
//! tested against, and the fallback on hosts without AVX2.
//!
//! Definitions (for row `r` of `W`, `x` of length `k`):
//! * float schemes: `out[r] = Σ_j w[r][j] · x[j]`
//! * per-channel int: `out[r] = s[r] · Σ_j q[r][j] · x[j]`
//! * group-wise int: `out[r] = Σ_g s[r][g] · (Σ_{j in g} q[r][j] · x[j])`
//!
//! Sums run left to right in f32. The SIMD kernels use the same grouping
//! (per-group partial sums, then the scale; AVX-512 and AVX2 with groups of 32 scale
//! each block's weights first instead) but split each sum over vector
//! lanes, so they agree up to f32 rounding.

use crate::quant::format::{INT4_BLOCK, Rows};
use half::{bf16, f16};

fn h2f(bits: u16) -> f32 {
    f16::from_bits(bits).to_f32()
}

fn b2f(bits: u16) -> f32 {
    bf16::from_bits(bits).to_f32()
}

/// Int4 weight `j` of a packed row (see the layout in `format.rs`).
fn nibble(row: &[u8], j: usize) -> f32 {
    let (b, i) = (j / INT4_BLOCK, j % INT4_BLOCK);
    let byte = row[b * 16 + i % 16];
    let u = if i < 16 { byte & 0xF } else { byte >> 4 };
    (u as i32 - 8) as f32
}

/// `Σ_j w(j) · x[j]` over `j in range`.
fn dot(x: &[f32], range: std::ops::Range<usize>, w: impl Fn(usize) -> f32) -> f32 {
    let mut acc = 0.0f32;
    for j in range {
        acc += w(j) * x[j];
    }
    acc
}

/// `out[r] = W[r] · x` for each row in `w` (no bias). `out.len()` rows.
pub(crate) fn gemv(x: &[f32], k: usize, w: Rows<'_>, out: &mut [f32]) {
    let x = &x[..k];
    for (r, o) in out.iter_mut().enumerate() {
        *o = match w {
            Rows::F32(d) => dot(x, 0..k, |j| d[r * k + j]),
            Rows::F16(d) => dot(x, 0..k, |j| h2f(d[r * k + j])),
            Rows::BF16(d) => dot(x, 0..k, |j| b2f(d[r * k + j])),
            Rows::I8(q, s) => s[r] * dot(x, 0..k, |j| q[r * k + j] as f32),
            Rows::I8G(q, s, g) => {
                let ng = k / g;
                (0..ng).fold(0.0, |acc, gi| {
                    acc + h2f(s[r * ng + gi]) * dot(x, gi * g..(gi + 1) * g, |j| q[r * k + j] as f32)
                })
            }
            Rows::I4(q, s) => {
                let row = &q[r * k / 2..(r + 1) * k / 2];
                s[r] * dot(x, 0..k, |j| nibble(row, j))
            }
            Rows::I4G(q, s, g) => {
                let (ng, row) = (k / g, &q[r * k / 2..(r + 1) * k / 2]);
                (0..ng)
                    .fold(0.0, |acc, gi| acc + h2f(s[r * ng + gi]) * dot(x, gi * g..(gi + 1) * g, |j| nibble(row, j)))
            }
        };
    }
}

/// Dequantizes every row of `w` into `dst` (`rows × k`, row-major):
/// `dst = w` for float schemes, `dst = q · s` for int schemes.
pub(crate) fn dequant(k: usize, w: Rows<'_>, dst: &mut [f32]) {
    if k == 0 {
        return;
    }
    for (r, row) in dst.chunks_exact_mut(k).enumerate() {
        for (j, d) in row.iter_mut().enumerate() {
            *d = match w {
                Rows::F32(v) => v[r * k + j],
                Rows::F16(v) => h2f(v[r * k + j]),
                Rows::BF16(v) => b2f(v[r * k + j]),
                Rows::I8(q, s) => q[r * k + j] as f32 * s[r],
                Rows::I8G(q, s, g) => q[r * k + j] as f32 * h2f(s[r * (k / g) + j / g]),
                Rows::I4(q, s) => nibble(&q[r * k / 2..], j) * s[r],
                Rows::I4G(q, s, g) => nibble(&q[r * k / 2..], j) * h2f(s[r * (k / g) + j / g]),
            };
        }
    }
}

/// Twin of the small-m GEMM (`Kernel::gemm`, AVX2): `out[i][r] = Σ_p x_i[p]
/// · w[r][p]`, summed over `p` in order by fused multiply-adds from zero.
#[cfg(test)]
pub(crate) fn gemm_dot(x: &[f32], k: usize, w: &[f32], out: &mut [&mut [f32]]) {
    for (i, o) in out.iter_mut().enumerate() {
        let xi = &x[i * k..(i + 1) * k];
        for (r, v) in o.iter_mut().enumerate() {
            *v = xi.iter().zip(&w[r * k..(r + 1) * k]).fold(0.0f32, |c, (&a, &b)| a.mul_add(b, c));
        }
    }
}

/// Packs `x[m, k]` as the small-m GEMM's panels (`PanelX`): panel `q`
/// holds rows `16q..16q + 16` as `dst[q·16k + 16p + l] = x[16q + l][p]`,
/// rows past `m` zero.
pub(crate) fn pack_panels(x: &[f32], m: usize, k: usize, dst: &mut [f32]) {
    for (q, panel) in dst.chunks_exact_mut(16 * k).take(m.div_ceil(16)).enumerate() {
        for l in 0..16 {
            let i = 16 * q + l;
            for p in 0..k {
                panel[16 * p + l] = if i < m { x[i * k + p] } else { 0.0 };
            }
        }
    }
}
