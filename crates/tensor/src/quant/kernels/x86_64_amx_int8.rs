//! AMX-INT8 tile kernels on the 24-bit fixed-point activations of
//! `fixed.rs`, per-channel int8 weights (`x86_64-i8fx24-amx`):
//!
//! * [`gemv_fixed`], the decode GEMV for 2–16 activation rows (beams); up
//!   to 5 rows share one B tile for all their digits ([`gemv_fused`]);
//! * [`gemm_fixed`], the prefill GEMM for any number of rows, on
//!   activations packed once per call by [`pack_fixed`].
//!
//! Both compute, per output, the exact integer `Σ_j q[r][j] · x_q[i][j]`
//! (three digit sums, `tdpbsud` for the unsigned digits, `tdpbssd` for the
//! signed top one) and scale it once in f64, like the scalar twin
//! `fixed::gemv_i8`. So an output depends on its weight row and its
//! activation row only: bit-identical to the twin, to the VNNI kernel and
//! to the same row decoded alone, for any `m`, batch or thread count.
//!
//! # Roles and tiles
//! As in `x86_64_amx.rs`, the **weights are A** (16 rows × 64 int8, used as
//! stored: no conversion) and the **activation digits are B** (16
//! activation rows per tile, VNNI layout). Per 16 × 16 × 64 block, 3 tile
//! products against the 4 of the bf16 kernel (`x_hi`, `x_lo`, 32 `k` each),
//! which must also convert every weight to bf16 first. The decode GEMV
//! loads A straight from the row-major matrix (stride `k`; each tile is
//! used once); the prefill first copies each `k` chunk of its panel's rows
//! into contiguous tiles ([`pack_a`]), since it reloads every A tile once
//! per 16 activation rows.
//!
//! Tiles: tmm0..2 the digit accumulators C_d, tmm3 and tmm7 the weights
//! (alternating steps: tiles are not renamed, so the next A load need not
//! wait for the last product reading the current one), tmm4..6 the digits
//! B_d. Three C tiles leave no room for a second weight group, so B is
//! reused across the 16-row weight groups from L1: the prefill walks `k`
//! in chunks of [`KC_STEPS`] steps, and per chunk, for each 16-row
//! activation chunk `j` (its B tiles, 3 KB a step, stay in L1) over every
//! weight group `g` of the task's panel (A tiles in L2), reloading C from a
//! per-thread i32 buffer; after the last chunk each C triple is scaled
//! and written out while it is in L1. The order of every addition is fixed
//! by the shape (and integer addition is exact anyway).
//!
//! Measured:
//! * In the model (`avblip bench`, OPT-2.7B random int8, 2 threads,
//!   alternating runs, medians of 5): prefill of 64 tokens 0.56 s against
//!   0.80 s on the bf16 tiles, of 300 tokens 2.28 against 2.52 s. Copying A
//!   (with the next chunk prefetched into L2 during the copy) against
//!   strided loads from the mmapped matrix with software prefetch: 2.56
//!   against 2.92 s at 300 tokens, 0.65 against 0.69 s at 64 (strided tile
//!   loads touch 16 pages each). The finish fused into the last chunk, one
//!   f32 transpose instead of three i32 ones: 2.28 against 2.37 s.
//! * Per shape, cache-warm (2 threads, best of 15 interleaved runs; bf16
//!   tiles in parentheses): 64 × 2560 × 2560 1.14 TFLOP/s (0.72),
//!   300 × 2560 × 2560 1.12 (0.95), 64 × 10240 × 2560 1.37 (0.59). Two A
//!   registers against one: +4–10 %; chunks of 16 or 40 steps instead of
//!   8: −2 to −15 %. 1.1 TFLOP/s is about 52 M tile products a second per
//!   core, one per ~40 cycles at an assumed 2 GHz (this VM exposes no cycle
//!   counters), against a nominal 16.
#![allow(clippy::incompatible_msrv)] // AVX-512 intrinsics: rustc >= 1.89, see x86_64_avx512.rs
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(clippy::undocumented_unsafe_blocks)]

use core::arch::asm;
use core::arch::x86_64::*;

use std::cell::RefCell;

use rayon::prelude::*;

use super::fixed::{DIGITS, FixedX, MAX_K, QMAX, TileDigits};
use super::x86_64_amx::{AmxIsa, Line, TileConfig, Tiles, ZERO_LINE, mask16};
use super::x86_64_avx512::transpose16;
use super::{give_back, take_spare_len};
use crate::quant::format::Rows;

/// Weight rows per A tile, activation rows per B tile.
const GROUP: usize = 16;
/// `k` per tile step (64 int8 = one A tile row).
const STEP_K: usize = 64;
/// Tile lines per step and activation chunk: three digit tiles of 16 rows.
const STEP_LINES: usize = DIGITS * GROUP;
/// Most 16-row activation chunks for which [`gemm_fixed`] loads A straight
/// from the weight matrix; from 3 on it copies A first ([`pack_a`]). With
/// one or two uses per A tile the copy costs more than strided loads
/// (Q-former, 32 queries: `pack_a` was 12 % of its samples).
const DIRECT_MAX_CHUNKS: usize = 2;

/// The bytes of `lines`.
fn line_bytes(lines: &mut [Line]) -> &mut [u8] {
    // SAFETY: `Line` is 64 bytes of plain data (repr(C), align 64, no
    // padding), every bit pattern is valid for u8, and the borrow of
    // `lines` is carried over.
    unsafe { core::slice::from_raw_parts_mut(lines.as_mut_ptr().cast::<u8>(), lines.len() * 64) }
}

/// Tile steps per `k` chunk of [`gemm_fixed`] (512 `k`: 24 KB of B tiles
/// per activation chunk, 8 KB of A rows per weight group).
const KC_STEPS: usize = 8;

/// Activations for [`gemm_fixed`]: each row rounded to 24-bit fixed point
/// exactly as `FixedX::pack` does (same `x_q`, same scale), its three digit
/// planes laid out as AMX B tiles. Chunk `j` (activation rows `16j..16j+16`,
/// zeros beyond `m`), step `c` (`k = 64c..64c+64`), digit `d` is the tile at
/// line `(j · steps + c) · 48 + 16d`; its row `t` holds, at u32 column `i`,
/// digit `d` of row `16j + i` for `k = 64c + 4t .. 64c + 4t + 4`.
pub(crate) struct FixedTiles {
    lines: Vec<Line>,
    /// Per row (padded to whole chunks): `s`, 0 for all-zero rows.
    scale: Vec<f64>,
    m: usize,
    k: usize,
    chunks: usize,
    steps: usize,
}

thread_local! {
    /// The calling thread's digit tiles, reused across calls.
    static TBUF: RefCell<Vec<Vec<Line>>> = const { RefCell::new(Vec::new()) };
    /// Per-thread C accumulators of [`gemm_fixed`] (i32, 16 per line).
    static CBUF: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
    /// Per-thread A tiles of one `k` chunk of [`gemm_fixed`].
    static ABUF: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
}

impl Drop for FixedTiles {
    fn drop(&mut self) {
        give_back(&TBUF, std::mem::take(&mut self.lines));
    }
}

/// Packs `x[m, k]` for [`gemm_fixed`], 16-row chunks in parallel; `None`
/// if the tiles lack AMX-INT8, `k` is 0, not a multiple of 64 or above
/// `MAX_K`, or a value is not finite (the caller then runs the bf16 tiles,
/// which propagate NaN and infinities).
///
/// # Panics
/// If `x.len() != m * k`.
pub(crate) fn pack_fixed(isa: AmxIsa, x: &[f32], m: usize, k: usize) -> Option<FixedTiles> {
    assert_eq!(x.len(), m * k, "amx pack_fixed: x has {} values, shape [{m}, {k}]", x.len());
    if !isa.has_int8() || k == 0 || !k.is_multiple_of(STEP_K) || k > MAX_K {
        return None;
    }
    let (chunks, steps) = (m.div_ceil(GROUP), k / STEP_K);
    let per_chunk = steps * STEP_LINES;
    // Every line is overwritten below (padding rows as zeros).
    let mut lines = take_spare_len(&TBUF, chunks * per_chunk, ZERO_LINE);
    let mut scale = vec![0.0f64; chunks * GROUP];
    let finite = lines.par_chunks_mut(per_chunk).zip(scale.par_chunks_mut(GROUP)).enumerate().all(|(j, (blk, sc))| {
        let rows = GROUP.min(m - j * GROUP);
        // SAFETY: `isa` proves the features; the slice holds `rows <= 16`
        // rows of k values (k % 64 == 0), `blk` steps · 48 lines.
        unsafe { pack_fixed_chunk(isa, &x[j * GROUP * k..(j * GROUP + rows) * k], k, blk, sc) }
    });
    finite.then_some(FixedTiles { lines, scale, m, k, chunks, steps })
}

/// Packs one chunk of at most 16 rows (the others zero) and writes each
/// row's scale; `false` if a value is not finite.
///
/// `x_q = clamp(round_ties_even(f64(x) · (QMAX / max)), ±QMAX)`, the
/// digits its bytes (the top one signed), exactly as `FixedX::pack`.
///
/// # Safety
/// The features of [`AmxIsa`] with AMX-INT8 present; `k % 64 == 0`,
/// `x.len() / k <= 16`, `blk.len() >= (k / 64) · 48`, `sc.len() >= 16`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512bf16,avx2,fma,f16c")]
unsafe fn pack_fixed_chunk(_isa: AmxIsa, x: &[f32], k: usize, blk: &mut [Line], sc: &mut [f64]) -> bool {
    let rows = x.len() / k;
    let steps = k / STEP_K;
    assert!(rows <= GROUP && k.is_multiple_of(STEP_K) && blk.len() >= steps * STEP_LINES && sc.len() >= GROUP);
    let mut inv = [0.0f64; GROUP];
    let inf = _mm512_set1_ps(f32::INFINITY);
    for (i, row) in x.chunks_exact(k).enumerate() {
        let (mut mx, mut bad) = (_mm512_setzero_ps(), 0u16);
        for v in row.chunks_exact(16) {
            // SAFETY: 16 readable f32.
            let a = _mm512_abs_ps(unsafe { _mm512_loadu_ps(v.as_ptr()) });
            // NaN and ±inf fail `|v| < inf`.
            bad |= !_mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, inf);
            mx = _mm512_max_ps(mx, a);
        }
        if bad != 0 {
            return false;
        }
        let max = _mm512_reduce_max_ps(mx);
        if max > 0.0 {
            inv[i] = f64::from(QMAX) / f64::from(max);
            sc[i] = f64::from(max) / f64::from(QMAX);
        }
    }
    let (hi, lo) = (_mm512_set1_epi32(QMAX), _mm512_set1_epi32(-QMAX));
    for c in 0..steps {
        // Per digit, row i's 64 digit bytes (u32 lane t = k 4t..4t+4).
        let mut d = [[_mm512_setzero_si512(); GROUP]; DIGITS];
        for (i, row) in x.chunks_exact(k).enumerate() {
            let vinv = _mm512_set1_pd(inv[i]);
            let mut bytes = [[_mm_setzero_si128(); 4]; DIGITS];
            for (h, v) in row[c * STEP_K..(c + 1) * STEP_K].chunks_exact(16).enumerate() {
                // SAFETY: 16 readable f32.
                let v = unsafe { _mm512_loadu_ps(v.as_ptr()) };
                let q = |p: __m256| {
                    let t = _mm512_mul_pd(_mm512_cvtps_pd(p), vinv);
                    _mm512_cvt_roundpd_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t)
                };
                let v1 = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
                let q = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(q(_mm512_castps512_ps256(v))), q(v1));
                let q = _mm512_max_epi32(_mm512_min_epi32(q, hi), lo);
                bytes[0][h] = _mm512_cvtepi32_epi8(q);
                bytes[1][h] = _mm512_cvtepi32_epi8(_mm512_srai_epi32::<8>(q));
                bytes[2][h] = _mm512_cvtepi32_epi8(_mm512_srai_epi32::<16>(q));
            }
            for (dd, b) in bytes.iter().enumerate() {
                let v = _mm512_castsi128_si512(b[0]);
                let v = _mm512_inserti32x4::<1>(v, b[1]);
                let v = _mm512_inserti32x4::<2>(v, b[2]);
                d[dd][i] = _mm512_inserti32x4::<3>(v, b[3]);
            }
        }
        for (dd, t) in d.iter_mut().enumerate() {
            transpose16(t);
            let tile = &mut blk[c * STEP_LINES + dd * GROUP..][..GROUP];
            for (line, v) in tile.iter_mut().zip(t.iter()) {
                // SAFETY: aligned 64-byte store into one Line.
                unsafe { _mm512_store_si512((line as *mut Line).cast(), *v) };
            }
        }
    }
    true
}

/// `C_d += Σ_steps A · B_d` for one weight group and one activation chunk.
///
/// # Safety
/// Tiles configured as [`Tiles::configure`] on this thread; `a` covers
/// `steps` A tiles, tile `t` at `a + t · ainc`, its 16 rows `sa` bytes
/// apart; `b` `steps · 48` lines, `c` 48 lines.
unsafe fn micro(a: *const i8, sa: usize, ainc: usize, b: *const Line, c: *mut Line, steps: usize, zero: bool) {
    let s = 64usize;
    // SAFETY: the caller configured the tiles and guarantees the ranges;
    // the asm reads A/B/C tiles and writes C tiles only, in those ranges,
    // and touches no register other than its operands, the flags and
    // tmm0..tmm7 (which compiled Rust code never uses).
    unsafe {
        asm!(
            "test {z}, {z}",
            "jz 3f",
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "jmp 4f",
            "3:",
            "tileloadd tmm0, [{c} + {s}]",
            "tileloadd tmm1, [{c} + {s} + 1024]",
            "tileloadd tmm2, [{c} + {s} + 2048]",
            "4:",
            "test {n}, {n}",
            "jz 6f",
            // Two steps per iteration, A alternating between tmm3 and tmm7:
            // tiles are not renamed, so the next step's A load need not
            // wait for the last product that reads the current one.
            "5:",
            "tileloadd tmm3, [{a} + {sa}]",
            "tileloadd tmm4, [{b} + {s}]",
            "tdpbsud tmm0, tmm3, tmm4",
            "tileloadd tmm5, [{b} + {s} + 1024]",
            "tdpbsud tmm1, tmm3, tmm5",
            "tileloadd tmm6, [{b} + {s} + 2048]",
            "tdpbssd tmm2, tmm3, tmm6",
            "add {a}, {ainc}",
            "tileloadd tmm7, [{a} + {sa}]",
            "tileloadd tmm4, [{b} + {s} + 3072]",
            "tdpbsud tmm0, tmm7, tmm4",
            "tileloadd tmm5, [{b} + {s} + 4096]",
            "tdpbsud tmm1, tmm7, tmm5",
            "tileloadd tmm6, [{b} + {s} + 5120]",
            "tdpbssd tmm2, tmm7, tmm6",
            "add {a}, {ainc}",
            "add {b}, 6144",
            "dec {n}",
            "jnz 5b",
            "6:",
            "test {odd}, {odd}",
            "jz 7f",
            "tileloadd tmm3, [{a} + {sa}]",
            "tileloadd tmm4, [{b} + {s}]",
            "tdpbsud tmm0, tmm3, tmm4",
            "tileloadd tmm5, [{b} + {s} + 1024]",
            "tdpbsud tmm1, tmm3, tmm5",
            "tileloadd tmm6, [{b} + {s} + 2048]",
            "tdpbssd tmm2, tmm3, tmm6",
            "7:",
            "tilestored [{c} + {s}], tmm0",
            "tilestored [{c} + {s} + 1024], tmm1",
            "tilestored [{c} + {s} + 2048], tmm2",
            z = in(reg) zero as usize,
            c = in(reg) c,
            s = in(reg) s,
            sa = in(reg) sa,
            ainc = in(reg) ainc,
            a = inout(reg) a => _,
            b = inout(reg) b => _,
            n = inout(reg) steps / 2 => _,
            odd = in(reg) steps % 2,
            options(nostack)
        )
    };
}

/// `out[i][r] = finish(Σ_j q[r][j] · x_q[i][j])` (no bias) for the
/// `n = out[0].len()` rows of per-channel int8 `w` and the `m = out.len()`
/// rows packed in `xt`: the outputs of `fixed::gemv_i8`, bit for bit.
///
/// # Panics
/// If `w` is not per-channel int8, `out` does not have `xt`'s `m` rows of
/// equal length, or `w` holds fewer rows than asked for.
pub(crate) fn gemm_fixed(isa: AmxIsa, xt: &FixedTiles, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I8(q, s) = w else { panic!("gemm_fixed: per-channel int8 weights only") };
    let (m, k) = (xt.m, xt.k);
    assert_eq!(out.len(), m, "gemm_fixed: {} output rows for m = {m}", out.len());
    let n = out.first().map_or(0, |o| o.len());
    assert!(out.iter().all(|o| o.len() == n), "gemm_fixed: output rows differ in length");
    super::check_rows(k, w, n);
    if m == 0 || n == 0 {
        return;
    }
    let groups = n.div_ceil(GROUP);
    let (chunks, steps) = (xt.chunks, xt.steps);
    CBUF.with_borrow_mut(|acc| {
        ABUF.with_borrow_mut(|apack| {
            acc.resize(chunks * groups * STEP_LINES, ZERO_LINE);
            // Up to DIRECT_MAX_CHUNKS activation chunks the A tiles are
            // loaded straight from the matrix (the last, partial group from
            // a zero-padded copy of its rows in `apack`); with more, each
            // chunk of k is copied into contiguous tiles in `apack` first
            // (`pack_a`).
            let (full, direct) = (n / GROUP, chunks <= DIRECT_MAX_CHUNKS);
            if !direct {
                apack.resize(groups * KC_STEPS.min(steps) * GROUP, ZERO_LINE);
            } else if full < groups {
                apack.clear();
                apack.resize(GROUP * k / STEP_K, ZERO_LINE);
                let pad = line_bytes(apack);
                for (r, row) in (full * GROUP..n).enumerate() {
                    for (d, &v) in pad[r * k..(r + 1) * k].iter_mut().zip(&q[row * k..(row + 1) * k]) {
                        *d = v as u8;
                    }
                }
            }
            let tiles = Tiles::configure(isa);
            // The first chunk of every row, into L2 (later chunks are
            // prefetched one chunk ahead).
            prefetch_rows(q.as_ptr(), k, 0..n, 0, KC_STEPS.min(steps) * STEP_K);
            let mut c0 = 0;
            while c0 < steps {
                let nk = KC_STEPS.min(steps - c0);
                let next = (steps - c0 - nk).min(KC_STEPS) * STEP_K;
                if direct {
                    prefetch_rows(q.as_ptr(), k, 0..n, (c0 + nk) * STEP_K, next);
                } else {
                    // SAFETY: the token proves the features; check_rows passed,
                    // 64 (c0 + nk) <= k, apack holds groups · nk · 16 lines.
                    unsafe { pack_a(q, k, n, c0, nk, next, apack) };
                }
                for j in 0..chunks {
                    let b = xt.lines[(j * steps + c0) * STEP_LINES..].as_ptr();
                    for g in 0..groups {
                        // (A, row stride, bytes per step)
                        let (a, sa, ainc) = match (direct, g < full) {
                            (false, _) => (apack[g * nk * GROUP..].as_ptr().cast::<i8>(), STEP_K, GROUP * STEP_K),
                            (true, true) => (q[g * GROUP * k + c0 * STEP_K..].as_ptr(), k, STEP_K),
                            (true, false) => (line_bytes(apack)[c0 * STEP_K..].as_ptr().cast::<i8>(), k, STEP_K),
                        };
                        let c = acc[(j * groups + g) * STEP_LINES..][..STEP_LINES].as_mut_ptr();
                        // SAFETY: tiles configured above on this thread; A:
                        // nk tiles of group g, either contiguous in `apack`
                        // (pack_a) or 16 rows at stride k from column 64 c0,
                        // 64 nk bytes each (64 (c0 + nk) <= k), of `q`
                        // (check_rows gave n >= 16 (g + 1) rows) or of the
                        // 16-row zero-padded copy; B: steps - c0 >= nk steps
                        // of chunk j; C: 48 lines.
                        unsafe { micro(a, sa, ainc, b, c, nk, c0 == 0) };
                        if c0 + nk == steps {
                            // The tile's final sums, while they are in L1.
                            let tile = &acc[(j * groups + g) * STEP_LINES..][..STEP_LINES];
                            // SAFETY: the token proves the features; 16 g < n.
                            unsafe { finish(xt, &s[..n], tile, j, g, out) };
                        }
                    }
                }
                c0 += nk;
            }
            drop(tiles);
        })
    });
}

/// Copies steps `c0 .. c0 + nk` of rows `0..n` of `q` (`[_, k]` int8) into
/// contiguous A tiles, zero rows from `n` to the next multiple of 16:
/// group `g`, step `s`, row `r` at line `(g · nk + s) · 16 + r`. Prefetches
/// each row's next `next` bytes into L2 on the way. Strided tile loads
/// straight from the mmapped matrix touch 16 pages each, and each A tile is
/// loaded once per activation chunk: with 4 KB pages the copy is cheaper
/// (OPT-2.7B int8 prefill of 300 tokens, 5 alternating runs: 2.56 s
/// median against 2.92 s; of 64 tokens 0.65 against 0.69 s).
///
/// # Safety
/// The features present; `check_rows(k, I8, n)` passed; `64 (c0 + nk) <= k`;
/// `apack` holds `ceil(n / 16) · nk · 16` lines.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512bf16,avx2,fma,f16c")]
unsafe fn pack_a(q: &[i8], k: usize, n: usize, c0: usize, nk: usize, next: usize, apack: &mut [Line]) {
    let col = c0 * STEP_K;
    assert!(q.len() >= n * k && col + nk * STEP_K <= k && apack.len() >= n.div_ceil(GROUP) * nk * GROUP);
    for row in 0..n.next_multiple_of(GROUP) {
        let (g, r) = (row / GROUP, row % GROUP);
        if row < n {
            prefetch_rows(q.as_ptr(), k, row..row + 1, col + nk * STEP_K, next);
        }
        for st in 0..nk {
            let v = if row < n {
                // SAFETY: 64 bytes at row · k + col + 64 st, inside row `row` (asserted).
                unsafe { _mm512_loadu_si512(q.as_ptr().add(row * k + col + st * STEP_K).cast()) }
            } else {
                _mm512_setzero_si512()
            };
            let line = &mut apack[(g * nk + st) * GROUP + r];
            // SAFETY: aligned 64-byte store into one Line.
            unsafe { _mm512_store_si512((line as *mut Line).cast(), v) };
        }
    }
}

/// Software prefetch of bytes `col .. col + len` of rows `rows` of the
/// row-major `[_, k]` int8 matrix at `q`, into L1 (`l1`) or L2. A prefetch
/// is a hint that never faults, so the addresses are only formed.
fn prefetch_rows(q: *const i8, k: usize, rows: core::ops::Range<usize>, col: usize, len: usize) {
    for r in rows {
        let p = q.wrapping_add(r * k + col);
        for o in (0..len).step_by(64) {
            let line = p.wrapping_add(o);
            // SAFETY: `prefetcht0/1` (SSE, baseline x86-64) never faults and
            // has no architectural effect.
            unsafe { _mm_prefetch::<_MM_HINT_T1>(line) }
        }
    }
}

/// Writes `out[16j + i][16g + r] = f32((Σ_d C_d[r][i] · 2^8d) · s_i · ws_r)`
/// from the C tiles of activation chunk `j` and weight group `g`: the dot
/// and the scales in f64, in the order of `FixedX::finish`, computed in the
/// tiles' layout (lanes = the 16 activation rows), then one 16 × 16
/// transpose of the f32 results.
///
/// The digit sums go to f64 separately and are added there as
/// `(C₀ + 2⁸ C₁) + 2¹⁶ C₂`: every partial sum is an integer below 2⁴⁸, so
/// exact, and equal to the i64 dot of the twin.
///
/// # Safety
/// The features present; `tile` holds the three C tiles (48 lines);
/// `16 g < ws.len() = out[0].len()`, `16 j < out.len()`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512bf16,avx2,fma,f16c")]
unsafe fn finish(xt: &FixedTiles, ws: &[f32], tile: &[Line], j: usize, g: usize, out: &mut [&mut [f32]]) {
    const ROUND: i32 = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;
    let (rows, n0) = (GROUP.min(xt.m - j * GROUP), g * GROUP);
    let cols = GROUP.min(ws.len() - n0);
    let (b8, b16) = (_mm512_set1_pd(256.0), _mm512_set1_pd(65536.0));
    let sc = &xt.scale[j * GROUP..(j + 1) * GROUP];
    // SAFETY: `sc` holds 16 f64.
    let s = unsafe { [_mm512_loadu_pd(sc.as_ptr()), _mm512_loadu_pd(sc[8..].as_ptr())] };
    let mut y = [_mm512_setzero_si512(); GROUP];
    for (r, yr) in y.iter_mut().enumerate().take(cols) {
        // SAFETY: aligned 64-byte loads of one line each.
        let t = |d: usize| unsafe { _mm512_load_si512((&tile[d * GROUP + r] as *const Line).cast()) };
        let (t0, t1, t2) = (t(0), t(1), t(2));
        let w = _mm512_set1_pd(f64::from(ws[n0 + r]));
        let half = |h: usize| {
            let e = |v: __m512i| {
                _mm512_cvtepi32_pd(if h == 0 { _mm512_castsi512_si256(v) } else { _mm512_extracti64x4_epi64::<1>(v) })
            };
            let dot = _mm512_fmadd_pd(e(t2), b16, _mm512_fmadd_pd(e(t1), b8, e(t0)));
            _mm512_cvt_roundpd_ps::<ROUND>(_mm512_mul_pd(_mm512_mul_pd(dot, s[h]), w))
        };
        *yr = _mm512_castps_si512(_mm512_insertf32x8::<1>(_mm512_castps256_ps512(half(0)), half(1)));
    }
    transpose16(&mut y);
    let mask = mask16(cols);
    for (i, yi) in y.iter().enumerate().take(rows) {
        let o = &mut out[j * GROUP + i][n0..];
        // SAFETY: only the first `cols` lanes are written, inside `o`.
        unsafe { _mm512_mask_storeu_ps(o.as_mut_ptr(), mask, _mm512_castsi512_ps(*yi)) };
    }
}

/// `ldtilecfg` operand of [`gemv_fixed`] for `m` activation rows: tmm0..2
/// the three digit accumulators C_d (16 weight rows × m i32), tmm3 the
/// weights A (16 rows × 64 int8), tmm4..6 the digits B_d (16 rows of
/// `4·m` bytes).
fn fixed_config(m: usize) -> TileConfig {
    let n = (4 * m) as u16;
    TileConfig {
        palette: 1,
        start_row: 0,
        _reserved: [0; 14],
        colsb: [n, n, n, 64, n, n, n, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    }
}

/// Weight rows per tile group of [`gemv_fixed`].
const FIXED_TILE_ROWS: usize = 16;

/// Fixed-point int8 decode GEMV on AMX-INT8 tiles (`fixed.rs`): for each
/// group of 16 weight rows, `C_d += A · B_d` over `k / 64` steps, A the 16
/// rows' 64 int8 weights loaded straight from the row-major matrix (stride
/// `k`), B_d digit `d` of the `m` activation rows in VNNI layout (tile row
/// `t` holds, for each activation row, the digits of `k = 4t..4t+4`);
/// `tdpbsud` (signed weights × unsigned digits) for digits 0 and 1,
/// `tdpbssd` for the signed top digit; up to `FUSED_MAX_M` rows go to
/// [`gemv_fused`] instead. The integer sums are the VNNI
/// kernel's, so the outputs are bit-identical to it; one activation row
/// (greedy decode), rows that do not fill a group, and `k % 64 != 0` go to
/// that kernel. Each step prefetches 256 bytes (4 steps) ahead in each of
/// the 16 rows into L1: the A load is where the loop waits (44 % of its
/// samples).
///
/// Measured (avblip bench, OPT-2.7B int8, 2 threads, alternating runs,
/// medians): with 2 KB of prefetch against the f32 GEMV of 090f3d8, 5 beams
/// 4.54 vs 4.10 tok/s and greedy on tiles 5.52 vs 5.91 (so m = 1 stays on
/// VNNI; with no prefetch greedy on tiles was 4.80 vs 6.12); 256 bytes
/// against 2 KB, 5 beams 6.04 vs 5.38 (1 KB and 512 B in between; into L2
/// instead of L1, and one group ahead, were no faster).
///
/// # Panics
/// If the tiles lack AMX-INT8, `w` is not per-channel int8, or the shapes
/// do not match (as `x86_64_avx512::gemv_fixed`).
pub(super) fn gemv_fixed(isa: AmxIsa, xp: &FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    assert!(isa.has_int8(), "gemv_fixed: no AMX-INT8 / VNNI");
    let Rows::I8(q, s) = w else { panic!("gemv_fixed: per-channel int8 weights only") };
    let (m, k) = (out.len(), xp.k());
    assert_eq!(m, xp.m(), "gemv_fixed: {m} output rows for {} activation rows", xp.m());
    let n = out.first().map_or(0, |o| o.len());
    assert!(out.iter().all(|o| o.len() == n), "gemv_fixed: output rows differ in length");
    super::check_rows(k, w, n);
    // The asm loop runs `k / 64 >= 1` steps (`dec; jnz`): k = 0 never reaches it.
    let b = match xp.tile_digits() {
        Some(TileDigits::Fused(b)) if m >= 2 && k >= 64 => return gemv_fused(isa, xp, b, q, s, out),

        Some(TileDigits::Planes(b)) if (2..=16).contains(&m) && k >= 64 => b,
        _ => return super::x86_64_avx512::gemv_fixed(isa.avx512(), xp, w, out),
    };
    let groups = n / FIXED_TILE_ROWS;
    let steps = k / 64;
    let mut c = [0i32; 3 * FIXED_TILE_ROWS * 16];
    if groups > 0 {
        // A's 64 bytes = 4 · B's 16 rows; B and C are 4m bytes wide.
        let tiles = Tiles::configure_with(isa, &fixed_config(m));
        let (sb, inc) = (4 * m, 64 * m);
        for g in 0..groups {
            let a = q[g * FIXED_TILE_ROWS * k..].as_ptr();
            let (b0, b1, b2) = (b[0].as_ptr(), b[1].as_ptr(), b[2].as_ptr());
            let cp = c.as_mut_ptr();
            // SAFETY: tiles configured above on this thread. A reads 16 rows
            // of 64 bytes at stride k from row 16g on, steps times (64·steps
            // = k, check_rows gave n >= 16(g+1) rows); each B_d plane holds
            // steps · 16 rows of 4m bytes (`tile_digits`); C is 3 · 16 · m
            // i32 (<= the 768 of `c`). The asm touches only its operands,
            // the flags and tmm0..tmm7, which compiled Rust code never uses.
            unsafe {
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "2:",
                    "mov {p}, {a}",
                    ".rept 16",
                    "prefetcht0 [{p} + 256]",
                    "add {p}, {sa}",
                    ".endr",
                    "tileloadd tmm3, [{a} + {sa}]",
                    "tileloadd tmm4, [{b0} + {sb}]",
                    "tdpbsud tmm0, tmm3, tmm4",
                    "tileloadd tmm5, [{b1} + {sb}]",
                    "tdpbsud tmm1, tmm3, tmm5",
                    "tileloadd tmm6, [{b2} + {sb}]",
                    "tdpbssd tmm2, tmm3, tmm6",
                    "add {a}, 64",
                    "add {b0}, {inc}",
                    "add {b1}, {inc}",
                    "add {b2}, {inc}",
                    "dec {n}",
                    "jnz 2b",
                    "tilestored [{c} + {sb}], tmm0",
                    "add {c}, {inc}",
                    "tilestored [{c} + {sb}], tmm1",
                    "add {c}, {inc}",
                    "tilestored [{c} + {sb}], tmm2",
                    a = inout(reg) a => _,
                    b0 = inout(reg) b0 => _,
                    b1 = inout(reg) b1 => _,
                    b2 = inout(reg) b2 => _,
                    c = inout(reg) cp => _,
                    n = inout(reg) steps => _,
                    p = out(reg) _,
                    sa = in(reg) k,
                    sb = in(reg) sb,
                    inc = in(reg) inc,
                    options(nostack)
                )
            };
            // C_d[r][i] at d · 16m + r · m + i.
            for r in 0..FIXED_TILE_ROWS {
                let row = g * FIXED_TILE_ROWS + r;
                for (i, o) in out.iter_mut().enumerate() {
                    let t = |d: usize| i64::from(c[d * 16 * m + r * m + i]);
                    let dot = t(0) + (t(1) << 8) + (t(2) << 16);
                    o[row] = xp.finish(i, dot, s[row]);
                }
            }
        }
        drop(tiles);
    }
    vnni_tail(isa, xp, q, s, groups * FIXED_TILE_ROWS, out);
}

/// The weight rows from `r0` on (fewer than a tile group) on the VNNI kernel.
fn vnni_tail(isa: AmxIsa, xp: &FixedX, q: &[i8], s: &[f32], r0: usize, out: &mut [&mut [f32]]) {
    let (n, k) = (out[0].len(), xp.k());
    if r0 < n {
        let mut rest: Vec<&mut [f32]> = out.iter_mut().map(|o| &mut o[r0..]).collect();
        let tail = Rows::I8(&q[r0 * k..n * k], &s[r0..n]);
        super::x86_64_avx512::gemv_fixed(isa.avx512(), xp, tail, &mut rest);
    }
}

/// `ldtilecfg` operand of [`gemv_fused`]: tmm0 the accumulator (16 weight
/// rows × 16 i32 columns), tmm3 the weights A (16 rows × 64 int8), tmm6
/// the fused digits B (16 rows × 64 bytes).
fn fused_config() -> TileConfig {
    TileConfig {
        palette: 1,
        start_row: 0,
        _reserved: [0; 14],
        colsb: [64, 0, 0, 64, 0, 0, 64, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 0, 0, 16, 0, 0, 16, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    }
}

/// [`gemv_fixed`] for `2..=FUSED_MAX_M` activation rows (beams) on fused
/// digit tiles ([`TileDigits::Fused`]): one `tdpbsud` per 16 × 64 weights
/// and one B load give all `3m` digit sums, and column `3m` gives
/// `128 · Σ q`, which turns the top digit's `Σ q · (d₂ + 128)` into
/// `Σ q · d₂`. The per-digit tiles take three products and three B loads
/// per step, each using only `m` of the 16 columns. Same integers, so the
/// same bits as the twin (tested).
///
/// Measured (an interleaved A/B in one process, GEMV over ~1 GB of distinct
/// int8 matrices, 5 activation rows, 2 threads, medians of 7 rounds, two
/// runs): 2560 × 2560 13.4–16.1 GB/s against 12.3–14.7 with per-digit tiles,
/// 10240 × 2560 17.3–18.1 against 15.5–16.5, 2560 × 10240 19.4–20.8 against
/// 17.8–20.4. In the same harness, tiles of 8 or 4 weight rows (fewer rows
/// in flight), two accumulators for even and odd steps, and prefetch
/// distances of 128 or 512 bytes were slower or no faster. In separate
/// runs (less reliable here), three groups (48 rows) per step, a sequential
/// L2 prefetch of the next group, and copying each group to a buffer first
/// were slower.
fn gemv_fused(isa: AmxIsa, xp: &FixedX, b: &[u32], q: &[i8], s: &[f32], out: &mut [&mut [f32]]) {
    let (m, k) = (out.len(), xp.k());
    let n = out[0].len();
    let (steps, groups) = (k / STEP_K, n / GROUP);
    assert!(m <= super::fixed::FUSED_MAX_M && k.is_multiple_of(STEP_K) && b.len() == 4 * k, "gemv_fused: layout");
    let mut c = [0i32; GROUP * 16];
    if groups > 0 {
        let tiles = Tiles::configure_with(isa, &fused_config());
        for g in 0..groups {
            let a = q[g * GROUP * k..].as_ptr();
            // SAFETY: tiles configured above on this thread. A reads 16 rows
            // of 64 bytes at stride k from row 16g on, `steps` times (64 ·
            // steps = k; check_rows gave n >= 16(g+1) rows); B holds `steps`
            // tiles of 16 rows × 64 bytes (`b.len() == 4k` u32, asserted), read in
            // order; C is 16 rows of 64 bytes (= `c`). `steps >= 1` (the
            // caller sends k >= 64). Prefetches past the matrix do not fault.
            // The asm touches only its operands, the flags and tmm0..tmm7,
            // which compiled Rust code never uses.
            unsafe {
                asm!(
                    "tilezero tmm0",
                    "2:",
                    "mov {p}, {a}",
                    ".rept 16",
                    "prefetcht0 [{p} + 256]",
                    "add {p}, {sa}",
                    ".endr",
                    "tileloadd tmm6, [{b} + {s64}]",
                    "tileloadd tmm3, [{a} + {sa}]",
                    "tdpbsud tmm0, tmm3, tmm6",
                    "add {a}, 64",
                    "add {b}, 1024",
                    "dec {n}",
                    "jnz 2b",
                    "tilestored [{c} + {s64}], tmm0",
                    a = inout(reg) a => _,
                    b = inout(reg) b.as_ptr() => _,
                    n = inout(reg) steps => _,
                    c = in(reg) c.as_mut_ptr(),
                    p = out(reg) _,
                    sa = in(reg) k,
                    s64 = in(reg) 64usize,
                    options(nostack)
                )
            };
            // Column j of weight row r: c[16r + j].
            for r in 0..GROUP {
                let row = g * GROUP + r;
                let t = |j: usize| i64::from(c[16 * r + j]);
                let offset = t(3 * m);
                for (i, o) in out.iter_mut().enumerate() {
                    let dot = t(i) + (t(m + i) << 8) + ((t(2 * m + i) - offset) << 16);
                    o[row] = xp.finish(i, dot, s[row]);
                }
            }
        }
        drop(tiles);
    }
    vnni_tail(isa, xp, q, s, groups * GROUP, out);
}
