//! `out = x · Wᵀ + b` for any [`QMatrix`], split over output channels.
//!
//! * **Decode / small m** (`m <= GEMV_MAX_M`): the kernel's GEMV streams
//!   each weight row once per task and dots it with every row of `x`
//!   (a task's rows stay in L2 across the `m` passes). Per-channel int8 on
//!   AVX-512 VNNI packs `x` once per call as 24-bit fixed point and runs
//!   integer dot products (`kernels/fixed.rs`). [`matmul_q_shared`] runs
//!   several matrices on the same `x` (q, k, v) as one packing and one
//!   parallel pass.
//! * **Prompts on VNNI** (per-channel int8, `m <= 512`, `k % 64 ==
//!   0`, no tiles): the digits of all rows packed densely into 16-lane
//!   groups, every task summing all groups over its column block
//!   ([`gemv_dense_products`]): the decode GEMV's exact integers, so each
//!   row is bit-identical to that row decoded alone. Q-former layers (32
//!   queries, 100 frames) and prompts up to 512 tokens.
//! * **Prompts on AVX2 without AVX-512** (9 to 512 rows, up to 2²¹
//!   activations, every scheme): `x` packed once per call as 16-row panels, every task
//!   running [`SMALL_GEMM_PANEL`] output channels as tiles of 6 weight rows
//!   broadcast against the panels ([`small_gemm_products`],
//!   `kernels/x86_64_avx2.rs`): no weight is transposed or packed, and f32
//!   weights are read in place. The Q-former's products, and OPT prompts
//!   (`fc2`, `k = 10240`, up to 204 rows). Per-channel int8 packs `x` as
//!   16-bit fixed-point pair panels instead (`x86_64-i8fx16-avx2-panel`, up
//!   to 2²² activations: `fc2` up to 409 rows), exact integer sums.
//! * **Prefill** (`m > GEMV_MAX_M`): each task dequantizes a panel of
//!   [`GEMM_PANEL`] weight rows to f32 (no copy for f32 weights) and calls
//!   faer's sequential GEMM for its `m × GEMM_PANEL` output block.
//! * **Prefill on tiles** (the `amx` kernel, int8 / int4 weights): the
//!   activations are packed once per call (bf16 hi + lo halves, or for
//!   per-channel int8 with AMX-INT8 the 24-bit fixed-point digits of the
//!   decode GEMV), and each task runs the AMX tile GEMM on a panel of
//!   [`TILE_PANEL`] weight rows (see `kernels/x86_64_amx.rs` and
//!   `kernels/x86_64_amx_int8.rs` for the blocking and the error bounds).
//!
//! # Determinism
//! Work is cut into column blocks whose size is a function of the shape
//! only, never of the thread count, and every block computes its outputs
//! over the full `k` itself. Rayon only chooses which thread runs which
//! block, so results are bitwise identical for 1, 2 or any number of
//! threads (tested).

use faer::linalg::matmul::matmul;
use faer::prelude::ReborrowMut;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::cell::RefCell;

use super::format::{QMatrix, QuantScheme, Rows};
use super::kernels::{Kernel, PanelX, selected_kernel};

/// Largest `m` that goes through the GEMV kernel rather than dequant + GEMM.
pub const GEMV_MAX_M: usize = 8;
/// Output channels per prefill task (one f32 weight panel of `GEMM_PANEL × k`).
pub const GEMM_PANEL: usize = 128;
/// Output channels per tile-prefill task (AMX kernel, int8 / int4). Every
/// task streams all packed activations (`4 · m · k` bytes) once, so wider
/// panels than [`GEMM_PANEL`] cut that traffic; 10 tasks at `n = 2560`.
pub const TILE_PANEL: usize = 256;
/// Output channels per tile-prefill task for `n` outputs: [`TILE_PANEL`],
/// or half of it when that would leave fewer than 6 tasks (Q-former layers,
/// `n = 768`: 3 tasks keep one of two cores idle a third of the time, 6 do
/// not). A function of the shape only, so results do not depend on threads.
fn tile_panel(n: usize) -> usize {
    if n.div_ceil(TILE_PANEL) < 6 { TILE_PANEL / 2 } else { TILE_PANEL }
}
/// Target weight bytes streamed per decode task: large enough to amortize
/// rayon's per-task cost (~µs), small enough to balance two cores.
const GEMV_TASK_BYTES: usize = 256 << 10;
/// At least this many decode tasks when the matrix is small.
const GEMV_MIN_TASKS: usize = 16;

/// `out[m, n] = x[m, k] · W[n, k]ᵀ (+ bias[n])` with the process-wide kernel
/// ([`selected_kernel`]), parallel over output channels in the current
/// rayon pool.
///
/// # Panics
/// If `x.len() != m * k`, `out.len() != m * n`, `bias.len() != n`, or the
/// kernel forced by `AVBLIP_KERNEL` is unknown or unsupported here.
pub fn matmul_q(x: &[f32], w: &QMatrix<'_>, bias: Option<&[f32]>, out: &mut [f32], m: usize) {
    let kernel = selected_kernel().unwrap_or_else(|e| panic!("{e}"));
    matmul_q_with(kernel, x, w, bias, out, m)
}

/// [`matmul_q`] with an explicit kernel (for tests and benchmarks).
///
/// # Panics
/// If `x.len() != m * k`, `out.len() != m * n` or `bias.len() != n`.
pub fn matmul_q_with(kernel: Kernel, x: &[f32], w: &QMatrix<'_>, bias: Option<&[f32]>, out: &mut [f32], m: usize) {
    let (n, k) = (w.n(), w.k());
    check_shapes(x, w, bias, out, m);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        for row in out.chunks_exact_mut(n) {
            match bias {
                Some(b) => row.copy_from_slice(b),
                None => row.fill(0.0),
            }
        }
        return;
    }
    if m <= GEMV_MAX_M {
        return gemv_products(kernel, x, m, k, &mut [QProduct { w, bias, out }]);
    }
    if dense(kernel, w.scheme(), m, k)
        && gemv_dense_products(kernel, x, m, k, &mut [QProduct { w, bias, out: &mut *out }])
    {
        return;
    }
    if kernel.small_gemm_q(w.scheme(), m, k) {
        return small_gemm_products(kernel, x, m, &mut [QProduct { w, bias, out }]);
    }
    let xt = kernel.pack_tile_x(w.scheme(), x, m, k);
    let out_mat = MatMut::from_row_major_slice_mut(out, m, n);
    if let Some(xt) = xt {
        let panel = tile_panel(n);
        out_mat.par_col_chunks_mut(panel).enumerate().for_each(|(c, o)| {
            let (r0, nr) = (c * panel, o.ncols());
            let mut rows: Vec<&mut [f32]> =
                o.row_iter_mut().map(|r| r.try_as_row_major_mut().expect("row-major").as_slice_mut()).collect();
            kernel.tile_gemm(&xt, w.rows(r0, r0 + nr), &mut rows);
            for o_i in rows {
                add_bias(o_i, bias, r0);
            }
        });
    } else {
        let x = MatRef::from_row_major_slice(x, m, k);
        out_mat.par_col_chunks_mut(GEMM_PANEL).enumerate().for_each(|(c, mut o)| {
            let (r0, nr) = (c * GEMM_PANEL, o.ncols());
            let wr = w.rows(r0, r0 + nr);
            with_panel(kernel, k, wr, nr, |panel| {
                // o[m, nr] = x[m, k] · panel[nr, k]ᵀ
                let p = MatRef::from_row_major_slice(panel, nr, k);
                matmul(o.rb_mut(), Accum::Replace, x, p.transpose(), 1.0f32, Par::Seq);
            });
            if bias.is_some() {
                for i in 0..m {
                    let o_i = o.rb_mut().row_mut(i).try_as_row_major_mut().expect("row-major").as_slice_mut();
                    add_bias(o_i, bias, r0);
                }
            }
        });
    }
}

/// One product of [`matmul_q_shared`]: `out[m, n] = x · wᵀ (+ bias[n])`.
pub struct QProduct<'a, 'w> {
    /// The weights `[n, k]`.
    pub w: &'a QMatrix<'w>,
    /// Added to every output row.
    pub bias: Option<&'a [f32]>,
    /// `[m, n]`, row-major.
    pub out: &'a mut [f32],
}

/// [`matmul_q`] for several matrices that multiply the same `x` (an
/// attention block's q, k and v projections): with one kernel selection
/// and, when every matrix has the same scheme, for decode (`m <=
/// GEMV_MAX_M`), for the dense fused digits of prompts on VNNI
/// (`gemv_dense_products`) and for the small-m GEMM of AVX2
/// (`small_gemm_products`), one packing of `x` and one parallel pass over all of
/// their column blocks, so the two cores wait for each other once instead
/// of once per matrix. Each block is the one [`matmul_q`] would run (its
/// size depends on its own matrix only), so the outputs are bit for bit
/// those of separate [`matmul_q`] calls. Otherwise the products run one by
/// one.
///
/// # Panics
/// If the matrices differ in `k`, or as [`matmul_q`] for any product.
pub fn matmul_q_shared(x: &[f32], m: usize, products: &mut [QProduct<'_, '_>]) {
    let kernel = selected_kernel().unwrap_or_else(|e| panic!("{e}"));
    matmul_q_shared_with(kernel, x, m, products)
}

/// [`matmul_q_shared`] with an explicit kernel (for tests and benchmarks).
///
/// # Panics
/// As [`matmul_q_shared`].
pub fn matmul_q_shared_with(kernel: Kernel, x: &[f32], m: usize, products: &mut [QProduct<'_, '_>]) {
    let Some(first) = products.first() else { return };
    let (k, scheme) = (first.w.k(), first.w.scheme());
    for p in products.iter() {
        assert_eq!(p.w.k(), k, "matmul_q_shared: matrices with k = {k} and {}", p.w.k());
    }
    let same = m > 0 && k > 0 && products.iter().all(|p| p.w.scheme() == scheme);
    if same && (m <= GEMV_MAX_M || dense(kernel, scheme, m, k) || kernel.small_gemm_q(scheme, m, k)) {
        for p in products.iter() {
            check_shapes(x, p.w, p.bias, p.out, m);
        }
        if m <= GEMV_MAX_M {
            return gemv_products(kernel, x, m, k, products);
        }
        if kernel.small_gemm_q(scheme, m, k) {
            return small_gemm_products(kernel, x, m, products);
        }
        if gemv_dense_products(kernel, x, m, k, products) {
            return;
        }
    }
    for p in products {
        matmul_q_with(kernel, x, p.w, p.bias, p.out, m);
    }
}

/// The shape checks of [`matmul_q`].
fn check_shapes(x: &[f32], w: &QMatrix<'_>, bias: Option<&[f32]>, out: &[f32], m: usize) {
    let (n, k) = (w.n(), w.k());
    assert_eq!(x.len(), m * k, "matmul_q: x has {} values, shape [{m}, {k}]", x.len());
    assert_eq!(out.len(), m * n, "matmul_q: out has {} values, shape [{m}, {n}]", out.len());
    if let Some(b) = bias {
        assert_eq!(b.len(), n, "matmul_q: bias has {} values, n = {n}", b.len());
    }
}

/// The decode GEMV of every product (all with `x`'s `k > 0` and one
/// scheme; shapes checked, `1 <= m <= GEMV_MAX_M`): `x` packed once, then
/// one parallel pass over the column blocks of all products.
fn gemv_products(kernel: Kernel, x: &[f32], m: usize, k: usize, products: &mut [QProduct<'_, '_>]) {
    let xp = kernel.pack_gemv_x(products[0].w.scheme(), x, m, k);
    product_pass(products, m, gemv_task_rows, |w, block| match &xp {
        Some(xp) => kernel.gemv_fixed(xp, w, block),
        None => kernel.gemv(x, k, w, block),
    });
}

/// Largest `m` above [`GEMV_MAX_M`] that runs on dense fused digits
/// ([`gemv_dense_products`]) where the kernel has them. Above it, dequant +
/// faer: the packing (about 10 bytes per activation: `x_q`, the digit
/// planes and the fused digits; 54 MB at 512 × 10240) is built before the
/// parallel pass, and faer's f32 GEMM amortizes its dequant over long
/// prompts. (The measurements below are of the 5-row chunks that preceded
/// the dense groups, which are faster still.)
///
/// Measured against dequant + faer, OPT-2.7B shape, 2 threads, alternating
/// `avblip bench` runs in the same window (prefill seconds):
/// * AMD EPYC family 26 (Zen 5): the int8 Q-former (criterion `qformer`, 32
///   queries, 100 frames) 42.8 against 66.7 ms; 64 tokens 1.15 / 1.55
///   against 1.56 / 1.74; 300 tokens 5.0 / 5.1 against 4.9 / 4.9.
/// * AMD EPYC family 25 (Zen 4, `vpdpbusd zmm` and FMA one per cycle):
///   64 tokens 2.29 / 2.16 / 2.83 against 2.94 / 3.19 / 3.03; 200 tokens
///   8.50 / 8.77 against 10.36 / 9.17; 300 tokens 10.99 / 10.24 against
///   12.8 / 11.06; 500 tokens 19.64 / 19.37 against 22.89 / 20.94. There
///   the fused kernel runs at about 90 % of one `vpdpbusd` per cycle (perf:
///   69 % of the samples of a 300-token prefill, 6.7 s of instructions at
///   that rate, in 10.2–11.0 s).
///
/// So 512 covers one clip's prefill (the 64 query tokens plus up to about
/// 400 of text) and the 300-token benchmark; on Zen 5 that costs 2–4 % at
/// 300 tokens, within that machine's noise, and gains 10–20 % on Zen 4.
pub(crate) const FUSED_GEMM_MAX_M: usize = 512;

/// Whether [`matmul_q_with`] runs `m > GEMV_MAX_M` rows of `k` as
/// [`gemv_dense_products`] (per-channel int8 on VNNI without AMX tiles, up
/// to [`FUSED_GEMM_MAX_M`] rows, `k % 64 == 0`), values permitting.
fn dense(kernel: Kernel, scheme: QuantScheme, m: usize, k: usize) -> bool {
    m <= FUSED_GEMM_MAX_M && kernel.fused_gemv(scheme, k)
}

/// `out = x · Wᵀ + b` of every product (all with `x`'s `k`, one scheme,
/// shapes checked) for `m > GEMV_MAX_M` rows on dense fused digits: `x`
/// packed once ([`Kernel::pack_dense_x`]), then one parallel pass over the
/// column blocks of all products, every task summing all digit groups on
/// its block (`x86_64_avx512::gemv_dense`). Each output is the row's
/// decode result, bit for bit. `false` (nothing written) if `x` cannot be
/// packed: a value is not finite, or `k` is beyond the fixed point's
/// `MAX_K`.
///
/// Against the 5-row chunks of fused digits it replaced (each its own
/// packing and GEMV, one of 16 lanes spent on a constant per chunk, and the
/// Q-former's 32 = 6 · 5 + 2 rows leaving a 2-row tail on digit planes):
/// Zen 4, throttled to ~2.2 GHz, 2 threads, the two alternating in one
/// process (a temporary harness), ratio of medians of 15 in two runs:
/// 32 × 768 × 768 1.11 / 1.15, 32 × 3072 × 768 1.18 / 1.17, 32 × 768 × 3072
/// 1.08 / 1.08, 100 × 768 × 1024 1.14 / 1.13, 64 × 2560² 1.06 / 1.07,
/// 64 × 10240 × 2560 1.06 / 1.09, 300 × 2560² 1.07 / 1.03, 300 × 2560 ×
/// 10240 1.02 / 1.05 (n × k after m).
fn gemv_dense_products(kernel: Kernel, x: &[f32], m: usize, k: usize, products: &mut [QProduct<'_, '_>]) -> bool {
    let Some(xp) = kernel.pack_dense_x(products[0].w.scheme(), x, m, k) else { return false };
    product_pass(products, m, gemv_task_rows, |w, block| kernel.gemv_fixed(&xp, w, block));
    true
}

/// Output channels per task of [`small_gemm_products`]: 16 tiles of 6 rows,
/// so the Q-former's n = 768 and 3072 are whole tiles (8 tasks at 768); 64
/// left a 4-row tile per task. 48, 64, 96 and 128 measured within the
/// host's noise of each other.
const SMALL_GEMM_PANEL: usize = 96;

/// `out = x · Wᵀ + b` of every product (all with `x`'s `k > 0`, shapes
/// checked) on the kernel's small-m GEMM ([`Kernel::gemm`]): one parallel
/// pass over the column blocks of all products, [`SMALL_GEMM_PANEL`]
/// channels each.
fn small_gemm_products(kernel: Kernel, x: &[f32], m: usize, products: &mut [QProduct<'_, '_>]) {
    let (scheme, k) = (products[0].w.scheme(), products[0].w.k());
    if let Some(xp) = kernel.pack_gemm_fixed(scheme, x, m, k) {
        return product_pass(products, m, |_, _| SMALL_GEMM_PANEL, |w, block| kernel.gemm_fixed(&xp, w, block));
    }
    let xp = PanelX::pack(&kernel, x, m, k);
    product_pass(products, m, |_, _| SMALL_GEMM_PANEL, |w, block| kernel.gemm(&xp, w, block));
}

/// One parallel pass over the column blocks of every product
/// ([`product_tasks`], `task_rows(w, m)` channels each): `f(rows, block)`
/// writes a block's outputs (no bias) for its weight rows, then the block's
/// bias is added.
fn product_pass(
    products: &mut [QProduct<'_, '_>],
    m: usize,
    task_rows: impl Fn(&QMatrix<'_>, usize) -> usize,
    f: impl Fn(Rows<'_>, &mut [&mut [f32]]) + Sync,
) {
    let (specs, tasks) = product_tasks(products, m, task_rows);
    tasks.into_par_iter().for_each(|(j, r0, mut block)| {
        let (w, bias) = specs[j];
        let nr = block[0].len();
        f(w.rows(r0, r0 + nr), &mut block);
        for o_i in block {
            add_bias(o_i, bias, r0);
        }
    });
}

/// A product's weights and bias.
type Spec<'a, 'w> = (&'a QMatrix<'w>, Option<&'a [f32]>);
/// One column block of a product: (product, first channel, the block's
/// slice of every output row).
type Task<'s> = (usize, usize, Vec<&'s mut [f32]>);

/// The [`Spec`] of every product, and the column blocks of all of them as
/// tasks of [`gemv_task_rows`]`(w, task_m)` channels each.
fn product_tasks<'s, 'a, 'w>(
    products: &'s mut [QProduct<'a, 'w>],
    task_m: usize,
    task_rows: impl Fn(&QMatrix<'_>, usize) -> usize,
) -> (Vec<Spec<'a, 'w>>, Vec<Task<'s>>) {
    let specs = products.iter().map(|p| (p.w, p.bias)).collect();
    let mut tasks = Vec::new();
    for (j, p) in products.iter_mut().enumerate() {
        let n = p.w.n();
        if n == 0 {
            continue;
        }
        let blocks = column_blocks(&mut *p.out, n, task_rows(p.w, task_m));
        tasks.extend(blocks.into_iter().map(|(r0, block)| (j, r0, block)));
    }
    (specs, tasks)
}

/// The column blocks of `out` (rows of `n`) for tasks of `rows` output
/// channels: per block its first channel and, for every output row, the
/// block's slice of it.
fn column_blocks(out: &mut [f32], n: usize, rows: usize) -> Vec<(usize, Vec<&mut [f32]>)> {
    let mut per_row: Vec<_> = out.chunks_exact_mut(n).map(|r| r.chunks_mut(rows)).collect();
    (0..n.div_ceil(rows))
        .map(|c| (c * rows, per_row.iter_mut().map(|r| r.next().expect("one chunk per block")).collect()))
        .collect()
}

/// Output channels per decode task for `m` activation rows: a function of
/// the shape only. A multiple of 16 from two rows on (the AMX fixed-point
/// kernel's row group: rows left over in a task run on VNNI at several times
/// the cost per row; 5 beams +8 %), else of 4 (one row: the smaller tasks
/// balance two cores better, 16 measured 6 % slower). No kernel's results
/// depend on it.
fn gemv_task_rows(w: &QMatrix<'_>, m: usize) -> usize {
    let n = w.n();
    let row_bytes = (w.weight_bytes() / n.max(1)).max(1);
    let by_bytes = GEMV_TASK_BYTES / row_bytes;
    let by_count = n.div_ceil(GEMV_MIN_TASKS);
    let unit = if m > 1 { 16 } else { 4 };
    by_bytes.min(by_count).next_multiple_of(unit).max(unit)
}

fn add_bias(o: &mut [f32], bias: Option<&[f32]>, r0: usize) {
    if let Some(b) = bias {
        let nr = o.len();
        for (v, &b) in o.iter_mut().zip(&b[r0..r0 + nr]) {
            *v += b;
        }
    }
}

thread_local! {
    /// Per-thread f32 panel, reused across calls (no page faults per task).
    static PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Calls `f` with the `nr × k` f32 rows of `w`: borrowed for f32 weights,
/// else dequantized into the thread's panel buffer.
fn with_panel(kernel: Kernel, k: usize, w: Rows<'_>, nr: usize, f: impl FnOnce(&[f32])) {
    if let Rows::F32(d) = w {
        return f(&d[..nr * k]);
    }
    PANEL.with_borrow_mut(|buf| {
        buf.resize(nr * k, 0.0);
        kernel.dequant(k, w, &mut buf[..nr * k]);
        f(&buf[..nr * k]);
    });
}
