//! `y = x · Wᵀ + b` with PyTorch `[out, in]` weights, through faer.
//!
//! This file is the only place that talks to faer, so faer's API churn
//! (0.20 → 0.21 swapped alpha/beta) touches nothing else.
//!
//! On hosts whose quant kernel has a small-m GEMM (AVX2 without AVX-512),
//! products of 9 to 512 rows (and up to 2²¹ activations) go there instead
//! ([`linear_on_quant_kernel`]).
//!
//! Determinism: the output columns are cut into blocks of [`COL_BLOCK`]
//! (a constant, not a function of the thread count); each block is one
//! sequential faer product. Rayon only decides which thread runs a block, so
//! every output element is computed by the same instructions whatever the
//! number of threads.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Output columns per task. Large enough that re-reading `x` per block is
/// cheap (1/COL_BLOCK of the flops), small enough to feed two cores on
/// Q-former-sized layers (768 columns → 6 blocks).
pub const COL_BLOCK: usize = 128;

/// `y[m, n] = x[m, k] · w[n, k]ᵀ (+ bias[n])`, all row-major.
///
/// # Panics
/// If a slice is shorter than its stated shape.
pub fn linear(x: &[f32], m: usize, k: usize, w: &[f32], bias: Option<&[f32]>, n: usize, y: &mut [f32]) {
    assert!(x.len() >= m * k, "linear: x has {} values, shape [{m}, {k}]", x.len());
    assert!(w.len() >= n * k, "linear: w has {} values, shape [{n}, {k}]", w.len());
    assert!(y.len() >= m * n, "linear: y has {} values, shape [{m}, {n}]", y.len());
    if let Some(b) = bias {
        assert!(b.len() >= n, "linear: bias has {} values, expected {n}", b.len());
    }
    let y = &mut y[..m * n];
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        for row in y.chunks_exact_mut(n) {
            match bias {
                Some(b) => row.copy_from_slice(&b[..n]),
                None => row.fill(0.0),
            }
        }
        return;
    }
    if linear_on_quant_kernel(m, k) {
        let w = crate::quant::QMatrix::from_f32(&w[..n * k], n, k);
        return crate::quant::matmul_q(&x[..m * k], &w, bias.map(|b| &b[..n]), y, m);
    }
    let x = MatRef::from_row_major_slice(&x[..m * k], m, k);
    // Cut y into column blocks: disjoint mutable views, one task each.
    let mut blocks = Vec::with_capacity(n.div_ceil(COL_BLOCK));
    let mut rest = MatMut::from_row_major_slice_mut(y, m, n);
    let mut j0 = 0;
    while j0 < n {
        let nb = COL_BLOCK.min(n - j0);
        let (head, tail) = rest.split_at_col_mut(nb);
        blocks.push((j0, head));
        rest = tail;
        j0 += nb;
    }
    let run = |(j0, mut dst): (usize, MatMut<'_, f32>)| {
        let nb = dst.ncols();
        let wb = MatRef::from_row_major_slice(&w[j0 * k..(j0 + nb) * k], nb, k);
        matmul(dst.as_mut(), Accum::Replace, x, wb.transpose(), 1.0f32, Par::Seq);
        if let Some(b) = bias {
            for i in 0..m {
                for (j, v) in dst.as_mut().row_mut(i).iter_mut().enumerate() {
                    *v += b[j0 + j];
                }
            }
        }
    };
    if blocks.len() == 1 || rayon::current_num_threads() == 1 {
        blocks.into_iter().for_each(run);
    } else {
        blocks.into_par_iter().for_each(run);
    }
}

/// Whether [`linear`] hands `m` rows of `k` to the quant kernels' small-m
/// GEMM (hosts with AVX2 but not AVX-512: the Q-former's 32 queries and 100
/// frames, prompts; see `quant::kernels::x86_64_avx2::gemm`) instead of faer. Then
/// [`crate::quant::matmul_q`] on [`crate::quant::QMatrix::from_f32`] gives
/// the same bits, and several products on one `x` can share one pass
/// ([`crate::quant::matmul_q_shared`]).
pub fn linear_on_quant_kernel(m: usize, k: usize) -> bool {
    crate::quant::selected_kernel().is_ok_and(|kernel| kernel.small_gemm(m, k))
}

/// Reference twin of [`linear`]: the textbook triple loop, accumulating in f64.
pub fn linear_ref(x: &[f32], m: usize, k: usize, w: &[f32], bias: Option<&[f32]>, n: usize, y: &mut [f32]) {
    for i in 0..m {
        for j in 0..n {
            let mut acc = bias.map_or(0.0, |b| b[j] as f64);
            for p in 0..k {
                acc += x[i * k + p] as f64 * w[j * k + p] as f64;
            }
            y[i * n + j] = acc as f32;
        }
    }
}

/// `c[m, n] = a[m, k] · b[k, n]`, all row-major (used by tests and small
/// non-weight products).
pub fn matmul_nn(a: &[f32], m: usize, k: usize, b: &[f32], n: usize, c: &mut [f32]) {
    if m == 0 || n == 0 {
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(&mut c[..m * n], m, n);
    if k == 0 {
        c[..m * n].fill(0.0);
        return;
    }
    let a = MatRef::from_row_major_slice(&a[..m * k], m, k);
    let b = MatRef::from_row_major_slice(&b[..k * n], k, n);
    matmul(dst, Accum::Replace, a, b, 1.0f32, Par::Seq);
}

/// A row-major `[rows, cols]` view with row stride `ld` into `s` (e.g. one
/// head's columns of a `[rows, heads·d]` buffer), checked to lie inside `s`.
#[derive(Clone, Copy, Debug)]
pub struct Strided<'a> {
    s: &'a [f32],
    rows: usize,
    cols: usize,
    ld: usize,
}

impl<'a> Strided<'a> {
    /// # Panics
    /// If `cols > ld` (rows > 1) or the last row ends past `s`.
    pub fn new(s: &'a [f32], rows: usize, cols: usize, ld: usize) -> Self {
        assert!(rows <= 1 || cols <= ld, "strided view: {cols} columns with row stride {ld}");
        assert!(
            rows == 0 || (rows - 1) * ld + cols <= s.len(),
            "strided view [{rows}, {cols}] (stride {ld}) past {}",
            s.len()
        );
        Strided { s, rows, cols, ld }
    }

    fn mat(&self) -> MatRef<'a, f32> {
        if self.rows == 0 || self.cols == 0 {
            return MatRef::from_row_major_slice(&[], self.rows, self.cols);
        }
        // SAFETY: `new` checked that every element (i, j), i < rows, j < cols,
        // at offset i·ld + j lies inside `s`, which is borrowed for 'a.
        unsafe { MatRef::from_raw_parts(self.s.as_ptr(), self.rows, self.cols, self.ld as isize, 1) }
    }
}

/// `c = a · bᵀ` (`a` `[m, k]`, `b` `[n, k]`; `c` `[m, n]` row-major with
/// row stride `ldc`), sequential: attention scores `Q_h · K_hᵀ` of one head.
///
/// # Panics
/// If the inner widths differ or `c` does not hold `[m, n]` at stride `ldc`.
pub fn matmul_abt(a: Strided<'_>, b: Strided<'_>, c: &mut [f32], ldc: usize) {
    assert_eq!(a.cols, b.cols, "matmul_abt: inner widths differ");
    product(a.mat(), b.mat().transpose(), c, ldc, false);
}

/// `c (+)= a · b` (`a` `[m, k]`, `b` `[k, n]`; `c` `[m, n]` row-major with
/// row stride `ldc`, added to when `accumulate`), sequential: `P · V_h`.
///
/// # Panics
/// If the inner widths differ or `c` does not hold `[m, n]` at stride `ldc`.
pub fn matmul_ab(a: Strided<'_>, b: Strided<'_>, c: &mut [f32], ldc: usize, accumulate: bool) {
    assert_eq!(a.cols, b.rows, "matmul_ab: inner widths differ");
    product(a.mat(), b.mat(), c, ldc, accumulate);
}

fn product(a: MatRef<'_, f32>, b: MatRef<'_, f32>, c: &mut [f32], ldc: usize, accumulate: bool) {
    let (m, n) = (a.nrows(), b.ncols());
    if m == 0 || n == 0 {
        return;
    }
    assert!(n <= ldc && (m - 1) * ldc + n <= c.len(), "product: c does not hold [{m}, {n}] at stride {ldc}");
    // SAFETY: every element (i, j), i < m, j < n, at offset i·ldc + j lies
    // inside `c` (asserted), which is borrowed mutably for the call.
    let dst = unsafe { MatMut::from_raw_parts_mut(c.as_mut_ptr(), m, n, ldc as isize, 1) };
    let accum = if accumulate { Accum::Add } else { Accum::Replace };
    matmul(dst, accum, a, b, 1.0f32, Par::Seq);
}
