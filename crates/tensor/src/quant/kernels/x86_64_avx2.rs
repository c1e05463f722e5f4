//! AVX2 + FMA + F16C kernels (8 f32 lanes): `x86_64-*-avx2`.
//!
//! Same structure as the AVX-512 file: weights widened to f32 in registers,
//! four rows per activation load, the same per-row operations for `R = 4`
//! and `R = 1`; for int4 and int8, up to five activation rows (beams) share
//! each unpacked weight vector, again with each row's operations unchanged
//! (int8 beams run long rows in column passes, [`beams_i8`]; int4-g32
//! scales each block before its dot products, [`i4g32_rows`]).
//! Tails (`k % 8`) go through a zero-padded stack buffer, as AVX2 has no
//! byte-granular masked loads.
//!
//! Prompts and the Q-former (9 to 512 activation rows, up to 2²¹
//! activations) run a GEMM of their own ([`gemm`]): activations packed once
//! as 16-row panels, weights broadcast from their rows, 6 × 16 outputs per
//! tile. Per-channel int8 runs the same tiles on 16-bit fixed point
//! ([`gemm_fixed`]: pair panels, `vpmaddwd`, exact integer sums).
//!
//! One activation row of per-channel int8 (decode) runs on the 24-bit fixed
//! point of `fixed.rs` instead, as two 12-bit words per value multiplied by
//! `vpmaddwd` ([`gemv_fixed`]); one row of int4-g32 on 16-bit fixed point,
//! one word per value ([`gemv_fixed_i4`]): exact integer sums, so the
//! twins' bits.
//!
//! Every function with `#[target_feature]` is reached only through
//! [`Avx2Isa`], whose constructor checks those features.
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(clippy::undocumented_unsafe_blocks)]

use core::arch::x86_64::*;

use super::PanelX;
use super::fixed::{FixedI4, FixedX};
use crate::quant::format::Rows;

/// Proof that the CPU supports AVX2, FMA and F16C.
#[derive(Clone, Copy, Debug)]
pub struct Avx2Isa {
    _private: (),
}

impl Avx2Isa {
    /// Detects the features at run time. The list must match the
    /// `#[target_feature]` attributes below.
    pub fn new() -> Option<Self> {
        let ok =
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && is_x86_feature_detected!("f16c");
        ok.then_some(Avx2Isa { _private: () })
    }
}

/// Rows per block: four weight streams share each activation load.
const R: usize = 4;

/// Loads 8 weights of one format as f32 lanes.
trait Load8 {
    type Elem: Copy + Default;
    /// Weights `p[0..8]`.
    ///
    /// # Safety
    /// `p..p+8` readable; AVX2, FMA and F16C present.
    unsafe fn load(p: *const Self::Elem) -> __m256;
}

/// Copies `len < N` elements into a zero-padded buffer of `N`.
///
/// # Safety
/// `p..p+len` readable.
#[inline]
unsafe fn pad<T: Copy + Default, const N: usize>(p: *const T, len: usize) -> [T; N] {
    let mut buf = [T::default(); N];
    // SAFETY: the caller guarantees `len` readable elements; len < N.
    unsafe { core::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), len) };
    buf
}

struct F32s;
struct F16s;
struct BF16s;
struct I8s;

impl Load8 for F32s {
    type Elem = f32;
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const f32) -> __m256 {
        // SAFETY: the caller guarantees 8 readable f32.
        unsafe { _mm256_loadu_ps(p) }
    }
}

impl Load8 for F16s {
    type Elem = u16;
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const u16) -> __m256 {
        // SAFETY: the caller guarantees 8 readable u16 (16 bytes).
        _mm256_cvtph_ps(unsafe { _mm_loadu_si128(p.cast()) })
    }
}

impl Load8 for BF16s {
    type Elem = u16;
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const u16) -> __m256 {
        // SAFETY: the caller guarantees 8 readable u16 (16 bytes).
        let v = unsafe { _mm_loadu_si128(p.cast()) };
        // bf16 → f32 is a 16-bit left shift of the bit pattern.
        _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(v)))
    }
}

impl Load8 for I8s {
    type Elem = i8;
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const i8) -> __m256 {
        // SAFETY: the caller guarantees 8 readable bytes.
        let v = unsafe { _mm_loadl_epi64(p.cast()) };
        _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(v))
    }
}

/// Horizontal sum of 8 lanes (fixed order).
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
fn hsum(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_movehdup_ps(s));
    _mm_cvtss_f32(s)
}

/// One f16 scale, broadcast to 8 lanes.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
fn splat_f16(bits: u16) -> __m256 {
    _mm256_cvtph_ps(_mm_set1_epi16(bits as i16))
}

/// Unpacks one int4 block: 16 bytes → weights 0..8, 8..16, 16..24, 24..32.
///
/// # Safety
/// `p..p+16` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn load_i4_block(p: *const u8) -> [__m256; 4] {
    // SAFETY: the caller guarantees 16 readable bytes.
    let v = unsafe { _mm_loadu_si128(p.cast()) };
    let b0 = _mm256_cvtepu8_epi32(v); // bytes 0..8
    let b1 = _mm256_cvtepu8_epi32(_mm_srli_si128::<8>(v)); // bytes 8..16
    let (m, eight) = (_mm256_set1_epi32(0xF), _mm256_set1_epi32(8));
    let f = |b: __m256i| _mm256_cvtepi32_ps(_mm256_sub_epi32(b, eight));
    [
        f(_mm256_and_si256(b0, m)),
        f(_mm256_and_si256(b1, m)),
        f(_mm256_srli_epi32::<4>(b0)),
        f(_mm256_srli_epi32::<4>(b1)),
    ]
}

/// Accumulators of [`dot_rows`]: `[activation row][weight row]`.
type Acc<const RR: usize, const MX: usize> = [[__m256; RR]; MX];

/// One 16-wide step at `j` for every (activation row, weight row) pair:
/// `a0 += w[j..j+8] · x[j..j+8]`, `a1 += w[j+8..j+16] · x[j+8..j+16]`.
///
/// # Safety
/// `j + 16 <= k`; each `x[i]..x[i]+k` and `w..w+RR*k` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn step16<L: Load8, const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const L::Elem,
    j: usize,
    a0: &mut Acc<RR, MX>,
    a1: &mut Acc<RR, MX>,
) {
    for r in 0..RR {
        // SAFETY: weights j..j+16 of row r, inside it (the contract).
        let (w0, w1) = unsafe {
            let p = w.add(r * k + j);
            (L::load(p), L::load(p.add(8)))
        };
        for i in 0..MX {
            // SAFETY: x[i][j..j+16], inside it (the contract).
            let (x0, x1) = unsafe { (_mm256_loadu_ps(x[i].add(j)), _mm256_loadu_ps(x[i].add(j + 8))) };
            a0[i][r] = _mm256_fmadd_ps(w0, x0, a0[i][r]);
            a1[i][r] = _mm256_fmadd_ps(w1, x1, a1[i][r]);
        }
    }
}

/// `Σ_j w[r][j] · x_i[j]` for `RR` consecutive rows of stride `k` and `MX`
/// activation rows: each weight vector is widened once and used `MX` times.
/// Every (activation row, weight row) pair sees the same operations whatever
/// `RR` and `MX` are. Returns `[i][r]`.
///
/// # Safety
/// Each `x[i]..x[i]+k` and `w..w+RR*k` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows<L: Load8, const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const L::Elem,
) -> [[f32; RR]; MX] {
    let mut a = (zero_acc(), zero_acc());
    // SAFETY: the caller's contract, for the whole row.
    unsafe { dot_rows_range::<L, RR, MX>(x, k, w, (0, k), &mut a) };
    finish_acc(&a)
}

/// Zeroed accumulators of [`dot_rows`].
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
fn zero_acc<const RR: usize, const MX: usize>() -> Acc<RR, MX> {
    [[_mm256_setzero_ps(); RR]; MX]
}

/// [`dot_rows`]'s (and [`i4g32_rows`]') result from its two accumulators.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
fn finish_acc<const RR: usize, const MX: usize>((a0, a1): &(Acc<RR, MX>, Acc<RR, MX>)) -> [[f32; RR]; MX] {
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = hsum(_mm256_add_ps(a0[i][r], a1[i][r]));
        }
    }
    out
}

/// [`dot_rows`]'s steps over columns `j0..j1` (`j0 % 16 == 0`; `j1 % 16
/// == 0` or `j1 = k`, which also runs the 8-wide step and the tail), added
/// to `a`: running `0..k` in such pieces is the same operations as one call.
///
/// # Safety
/// As [`dot_rows`]; `j0 <= j1 <= k`.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_range<L: Load8, const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const L::Elem,
    (j0, j1): (usize, usize),
    (a0, a1): &mut (Acc<RR, MX>, Acc<RR, MX>),
) {
    let mut j = j0;
    // SAFETY (all loads below): `j + 16 <= j1 <= k`, `j + 8 <= k`, or the
    // tail of `k - j < 8` elements copied through `pad`.
    while j + 16 <= j1 {
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { step16::<L, RR, MX>(x, k, w, j, a0, a1) };
        j += 16;
    }
    if j1 < k {
        return;
    }
    if j + 8 <= k {
        for r in 0..RR {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let w0 = unsafe { L::load(w.add(r * k + j)) };
            for i in 0..MX {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                a0[i][r] = _mm256_fmadd_ps(w0, unsafe { _mm256_loadu_ps(x[i].add(j)) }, a0[i][r]);
            }
        }
        j += 8;
    }
    if j < k {
        let len = k - j;
        for r in 0..RR {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let wb = unsafe { pad::<_, 8>(w.add(r * k + j), len) };
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let wt = unsafe { L::load(wb.as_ptr()) };
            for i in 0..MX {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                let xb = unsafe { pad::<_, 8>(x[i].add(j), len) };
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                a1[i][r] = _mm256_fmadd_ps(wt, unsafe { _mm256_loadu_ps(xb.as_ptr()) }, a1[i][r]);
            }
        }
    }
}

/// Columns per pass of the int8 beams ([`beams_i8`]): `MX_MAX` activation
/// rows of 1024 f32 (20 KB) stay in L1 across the task's weight rows.
const BEAM_CHUNK: usize = 1024;

/// Per-channel int8 for `MX > 1` activation rows and rows of `k >
/// BEAM_CHUNK`: [`rows_block`]'s results for weight rows `r0..r0 + nr`
/// (`nr % RR == 0`), with the columns in passes of [`BEAM_CHUNK`] over all
/// of these rows, each row's accumulators kept between passes. At `k =
/// 2560` five rows of `x` (50 KB) do not fit L1, and reading them again
/// for every weight row held the beams to about 23 G multiply-adds/s per
/// core, against 35 at `k = 640` (one thread, weights in L3). With the
/// passes 2560² ran at 35; with the next rows' prefetch as well, 2
/// threads, weights from DRAM: 2560² 51–55 against 34–37 without it,
/// 10240 × 2560 53–55 against 34–35, 2560 × 10240 42–44 against 36–37.
/// The same operations per row as [`rows_block`], so the same bits.
///
/// # Safety
/// As [`rows_block`] for rows `r0..r0 + nr`.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn beams_i8<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    (q, s): (&[i8], &[f32]),
    (r0, nr): (usize, usize),
    outs: &mut [&mut [f32]],
) {
    let nb = nr / RR;
    let mut acc = vec![(zero_acc::<RR, MX>(), zero_acc::<RR, MX>()); nb];
    let mut j0 = 0;
    while j0 < k {
        let j1 = (j0 + BEAM_CHUNK).min(k);
        for (b, a) in acc.iter_mut().enumerate() {
            // The next row block's columns of this pass (after the last
            // block, the first block's of the next pass), into L1: the
            // hardware prefetchers do not follow 1 KB runs `k` bytes apart.
            let (row, col) = if b + 1 < nb { (r0 + (b + 1) * RR, j0) } else { (r0, j1) };
            for r in row..row + RR {
                let run = q.as_ptr().wrapping_add(r * k + col);
                for l in (0..BEAM_CHUNK.min(k - col)).step_by(64) {
                    // A prefetch never faults; the address is only a hint.
                    _mm_prefetch::<_MM_HINT_T0>(run.wrapping_add(l).cast());
                }
            }
            // SAFETY: rows r0 + b·RR..+RR inside `q` (the contract), columns j0..j1.
            unsafe { dot_rows_range::<I8s, RR, MX>(x, k, q.as_ptr().add((r0 + b * RR) * k), (j0, j1), a) };
        }
        j0 = j1;
    }
    for (b, a) in acc.iter().enumerate() {
        let v = finish_acc(a);
        for (o, vi) in outs.iter_mut().zip(v) {
            for (r, v) in vi.into_iter().enumerate() {
                o[r0 + b * RR + r] = v * s[r0 + b * RR + r];
            }
        }
    }
}

/// Group-wise int8, `g % 16 == 0`, `MX` activation rows (as [`dot_rows`]).
///
/// # Safety
/// Each `x[i]..x[i]+k`, `w..w+RR*k`, `s..s+RR*(k/g)` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_i8g<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    g: usize,
    w: *const i8,
    s: *const u16,
) -> [[f32; RR]; MX] {
    let ng = k / g;
    let mut tot = [[_mm256_setzero_ps(); RR]; MX];
    for gi in 0..ng {
        let mut a0 = [[_mm256_setzero_ps(); RR]; MX];
        let mut a1 = [[_mm256_setzero_ps(); RR]; MX];
        let mut j = gi * g;
        while j < (gi + 1) * g {
            // SAFETY: j + 16 <= (gi + 1) * g <= k: inside every row and x[i].
            unsafe { step16::<I8s, RR, MX>(x, k, w, j, &mut a0, &mut a1) };
            j += 16;
        }
        for r in 0..RR {
            // SAFETY: r * ng + gi < RR * ng.
            let sv = splat_f16(unsafe { *s.add(r * ng + gi) });
            for i in 0..MX {
                tot[i][r] = _mm256_fmadd_ps(_mm256_add_ps(a0[i][r], a1[i][r]), sv, tot[i][r]);
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = hsum(tot[i][r]);
        }
    }
    out
}

/// Int4 over blocks `b0..b1` of `RR` rows and `MX` activation rows
/// (unscaled partial sums, 2 accumulators each).
///
/// # Safety
/// Blocks `b0..b1` inside every `x[i]` (`32·b1 <= k`) and inside each row
/// of `w` (stride `k/2` bytes); features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn i4_blocks<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const u8,
    b0: usize,
    b1: usize,
) -> [[__m256; RR]; MX] {
    let mut a0 = [[_mm256_setzero_ps(); RR]; MX];
    let mut a1 = [[_mm256_setzero_ps(); RR]; MX];
    for b in b0..b1 {
        for r in 0..RR {
            // SAFETY: block b of row r, as the caller guarantees.
            let q = unsafe { load_i4_block(w.add(r * k / 2 + 16 * b)) };
            // SAFETY: block b of every x[i], as the caller guarantees.
            unsafe { block_fmas::<RR, MX>(x, b, r, q, &mut a0, &mut a1) };
        }
    }
    let mut out = [[_mm256_setzero_ps(); RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = _mm256_add_ps(a0[i][r], a1[i][r]);
        }
    }
    out
}

/// Weight row `r`'s unpacked block `q` (32 weights) against block `b` of
/// every activation row: `a0 += q₀·x₀ + q₂·x₂`, `a1 += q₁·x₁ + q₃·x₃`.
///
/// # Safety
/// Block `b` of every `x[i]` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn block_fmas<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    b: usize,
    r: usize,
    q: [__m256; 4],
    a0: &mut Acc<RR, MX>,
    a1: &mut Acc<RR, MX>,
) {
    for i in 0..MX {
        // SAFETY: block b of x[i], as the caller guarantees.
        let xv = unsafe { [0, 8, 16, 24].map(|o| _mm256_loadu_ps(x[i].add(32 * b + o))) };
        a0[i][r] = _mm256_fmadd_ps(q[0], xv[0], a0[i][r]);
        a1[i][r] = _mm256_fmadd_ps(q[1], xv[1], a1[i][r]);
        a0[i][r] = _mm256_fmadd_ps(q[2], xv[2], a0[i][r]);
        a1[i][r] = _mm256_fmadd_ps(q[3], xv[3], a1[i][r]);
    }
}

/// Most activation rows per pass over a block of int4 weight rows (5 beams
/// in one pass).
const MX_MAX: usize = 5;

/// `out[i][r] = W[r] · x[i*k..(i+1)*k]` for every row `r` in `w` and every
/// activation row `i < out.len()`: for int4, up to [`MX_MAX`] activation
/// rows share each unpacked weight vector. A row's result does not depend
/// on how many rows run together.
///
/// # Panics
/// If `x` is shorter than `out.len()` rows, the output rows differ in
/// length, or `w` holds fewer rows than they ask for.
pub(super) fn gemv(isa: Avx2Isa, x: &[f32], k: usize, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let m = out.len();
    if m == 0 {
        return;
    }
    let n = out[0].len();
    assert!(out.iter().all(|o| o.len() == n), "gemv: output rows differ in length");
    assert!(x.len() >= m * k, "gemv: x has {} values for {m} rows of {k}", x.len());
    super::check_rows(k, w, n);
    // Int4 shares its unpacking (10 operations per 32 weights) across the
    // activation rows: Zen 4 with the AVX2 kernel forced, 5 rows, int4-g32
    // 4.0–4.5 GiB/s against 2.3–2.6 one row at a time. Int8 shares its
    // widening too: on Zen 2 (which has no AVX-512), 5 × 10240 × 2560 from
    // DRAM 7.7 against 5.9 GB/s, 5 × 2560² 6.7–8.9 against 6.5 (alternating,
    // two rounds); on Zen 4 with AVX2 forced it measured no faster (6.0–6.4
    // against 5.9–6.8 GiB/s at 5 × 10240 × 2560). f16 runs one activation
    // row at a time, over the task's block from L2: sharing was slower on
    // Zen 4 (7.2–14.6 against 13.1–16.7 GiB/s at 5 × 2560²).
    let mx = if matches!(w, Rows::I4(..) | Rows::I4G(..) | Rows::I8(..)) { MX_MAX } else { 1 };
    for (c, outs) in out.chunks_mut(mx).enumerate() {
        let x = &x[c * mx * k..];
        match outs.len() {
            1 => gemv_mx::<1>(isa, x, k, w, outs),
            2 => gemv_mx::<2>(isa, x, k, w, outs),
            3 => gemv_mx::<3>(isa, x, k, w, outs),
            4 => gemv_mx::<4>(isa, x, k, w, outs),
            _ => gemv_mx::<MX_MAX>(isa, x, k, w, outs),
        }
    }
}

/// [`gemv`] for exactly `MX` activation rows (`outs.len() == MX`, shapes
/// checked), in blocks of weight rows sized to the 16 vector registers:
/// [`R`] for one activation row, 2 for two, else 1.
fn gemv_mx<const MX: usize>(_isa: Avx2Isa, x: &[f32], k: usize, w: Rows<'_>, outs: &mut [&mut [f32]]) {
    let n = outs[0].len();
    let xp: [*const f32; MX] = core::array::from_fn(|i| x[i * k..(i + 1) * k].as_ptr());
    let rb = match MX {
        1 => R,
        2 => 2,
        _ => 1,
    };
    let mut r0 = 0;
    if let Rows::I8(q, s) = w
        && MX > 1
        && k > BEAM_CHUNK
    {
        r0 = n / rb * rb;
        // SAFETY: `_isa` proves the target features; the caller's
        // `check_rows` bounds rows 0..r0 <= n, and every xp[i] has k values.
        unsafe {
            if rb == 2 {
                beams_i8::<2, MX>(xp, k, (q, s), (0, r0), outs)
            } else {
                beams_i8::<1, MX>(xp, k, (q, s), (0, r0), outs)
            }
        }
    }
    while r0 < n {
        // SAFETY: `_isa` proves the target features; the caller's
        // `check_rows` bounds rows r0..r0 + RR <= n, and every xp[i] has k
        // values.
        r0 += unsafe {
            if rb == R && r0 + R <= n {
                rows_block::<R, MX>(xp, k, w, r0, outs)
            } else if rb == 2 && r0 + 2 <= n {
                rows_block::<2, MX>(xp, k, w, r0, outs)
            } else {
                rows_block::<1, MX>(xp, k, w, r0, outs)
            }
        };
    }
}

/// `outs[i][r0..r0 + RR]` for weight rows `r0..r0 + RR` of `w` and the
/// `MX` activation rows `x`; returns `RR`.
///
/// # Safety
/// Rows `r0..r0 + RR` inside `w` (`check_rows` passed), each `x[i]..+k`
/// readable, every `outs[i]` at least `r0 + RR` long; features present.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn rows_block<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: Rows<'_>,
    r0: usize,
    outs: &mut [&mut [f32]],
) -> usize {
    // SAFETY: every kernel call reads inside rows r0..r0 + RR and the x
    // rows, as the function's contract guarantees.
    let v: [[f32; RR]; MX] = unsafe {
        match w {
            Rows::F32(d) => dot_rows::<F32s, RR, MX>(x, k, d.as_ptr().add(r0 * k)),
            Rows::F16(d) => dot_rows::<F16s, RR, MX>(x, k, d.as_ptr().add(r0 * k)),
            Rows::BF16(d) => dot_rows::<BF16s, RR, MX>(x, k, d.as_ptr().add(r0 * k)),
            Rows::I8(q, s) => {
                let mut v = dot_rows::<I8s, RR, MX>(x, k, q.as_ptr().add(r0 * k));
                for vi in &mut v {
                    for (r, o) in vi.iter_mut().enumerate() {
                        *o *= s[r0 + r];
                    }
                }
                v
            }
            Rows::I8G(q, s, g) => dot_rows_i8g::<RR, MX>(x, k, g, q.as_ptr().add(r0 * k), s.as_ptr().add(r0 * (k / g))),
            Rows::I4(q, s) => {
                let a = i4_blocks::<RR, MX>(x, k, q.as_ptr().add(r0 * k / 2), 0, k / 32);
                let mut v = [[0.0f32; RR]; MX];
                for (vi, ai) in v.iter_mut().zip(&a) {
                    for (r, o) in vi.iter_mut().enumerate() {
                        *o = hsum(ai[r]) * s[r0 + r];
                    }
                }
                v
            }
            Rows::I4G(q, s, 32) => {
                i4g32_rows::<RR, MX>(x, k, q.as_ptr().add(r0 * k / 2), s.as_ptr().add(r0 * (k / 32)))
            }
            Rows::I4G(q, s, g) => {
                i4_group_rows::<RR, MX>(x, k, g, q.as_ptr().add(r0 * k / 2), s.as_ptr().add(r0 * (k / g)))
            }
        }
    };
    for (o, vi) in outs.iter_mut().zip(v) {
        o[r0..r0 + RR].copy_from_slice(&vi);
    }
    RR
}

/// Group-wise int4 for `RR` rows and `MX` activation rows:
/// `Σ_g s[r][g] · (lanes of group g)`.
///
/// # Safety
/// Each `x[i]..x[i]+k`, `w..w+RR*k/2`, `s..s+RR*(k/g)` readable; `g % 32 == 0`;
/// features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn i4_group_rows<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    g: usize,
    w: *const u8,
    s: *const u16,
) -> [[f32; RR]; MX] {
    let ng = k / g;
    let mut tot = [[_mm256_setzero_ps(); RR]; MX];
    for gi in 0..ng {
        // SAFETY: blocks of group gi lie inside every x[i] and every row.
        let a = unsafe { i4_blocks::<RR, MX>(x, k, w, gi * g / 32, (gi + 1) * g / 32) };
        for r in 0..RR {
            // SAFETY: r * ng + gi < RR * ng.
            let sv = splat_f16(unsafe { *s.add(r * ng + gi) });
            for i in 0..MX {
                tot[i][r] = _mm256_fmadd_ps(a[i][r], sv, tot[i][r]);
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = hsum(tot[i][r]);
        }
    }
    out
}

/// Int4 with group 32 for `RR` rows and `MX` activation rows: each block's
/// unpacked weights are multiplied by its scale first (the dequantized
/// weights, bit for bit), then summed against `x` as in [`i4_blocks`].
/// [`i4_group_rows`] (a sum per group, then its scale: 3 accumulators per
/// pair) spilled for 5 beams; this is 22–24 against 16–18 G
/// multiply-adds/s per core for 5 beams (one thread, 2560² and 640 × 10240),
/// 40–43 against 31–34 on two threads from DRAM. Larger groups keep
/// [`i4_group_rows`], one multiply per group rather than per block (one row
/// of group 128 the scale-first way read 6.3–6.9 GB/s against 7.3–8.4, in
/// one alternating pair of runs).
///
/// # Safety
/// Each `x[i]..x[i]+k`, `w..w+RR*k/2`, `s..s+RR*(k/32)` readable; features
/// present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn i4g32_rows<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const u8,
    s: *const u16,
) -> [[f32; RR]; MX] {
    let ng = k / 32;
    let mut a0 = [[_mm256_setzero_ps(); RR]; MX];
    let mut a1 = [[_mm256_setzero_ps(); RR]; MX];
    for b in 0..k / 32 {
        for r in 0..RR {
            // SAFETY: block b of row r and its group's scale, as the caller guarantees.
            let (q, sv) = unsafe { (load_i4_block(w.add(r * k / 2 + 16 * b)), splat_f16(*s.add(r * ng + b))) };
            let q =
                [_mm256_mul_ps(q[0], sv), _mm256_mul_ps(q[1], sv), _mm256_mul_ps(q[2], sv), _mm256_mul_ps(q[3], sv)];
            // SAFETY: block b of every x[i], as the caller guarantees.
            unsafe { block_fmas::<RR, MX>(x, b, r, q, &mut a0, &mut a1) };
        }
    }
    finish_acc(&(a0, a1))
}

/// `dst[0..len] = L(w[0..len]) · scale` (`scale = None`: no multiply).
///
/// # Safety
/// `w..w+len` readable, `dst..dst+len` writable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn dequant_run<L: Load8>(w: *const L::Elem, len: usize, scale: Option<__m256>, dst: *mut f32) {
    let mut j = 0;
    let mul = |v| {
        if let Some(s) = scale { _mm256_mul_ps(v, s) } else { v }
    };
    // SAFETY (loads and stores): j + 8 <= len, or the padded tail.
    while j + 8 <= len {
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        let v = mul(unsafe { L::load(w.add(j)) });
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { _mm256_storeu_ps(dst.add(j), v) };
        j += 8;
    }
    if j < len {
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        let wb = unsafe { pad::<_, 8>(w.add(j), len - j) };
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        let v = mul(unsafe { L::load(wb.as_ptr()) });
        let mut out = [0.0f32; 8];
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { core::ptr::copy_nonoverlapping(out.as_ptr(), dst.add(j), len - j) };
    }
}

/// Dequantizes rows, bit-identical to the scalar twin.
///
/// # Safety
/// `check_rows(k, w, dst.len() / k)` passed; `k > 0`; features present.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn dequant_impl(k: usize, w: Rows<'_>, dst: &mut [f32]) {
    let n = dst.len() / k;
    for r in 0..n {
        let d = dst[r * k..(r + 1) * k].as_mut_ptr();
        // SAFETY (every arm): `check_rows` gave each row `r < n` its `k`
        // weights (k/2 bytes for int4) and scales; `d` has `k` slots.
        match w {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            Rows::F32(v) => unsafe { dequant_run::<F32s>(v.as_ptr().add(r * k), k, None, d) },
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            Rows::F16(v) => unsafe { dequant_run::<F16s>(v.as_ptr().add(r * k), k, None, d) },
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            Rows::BF16(v) => unsafe { dequant_run::<BF16s>(v.as_ptr().add(r * k), k, None, d) },
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            Rows::I8(q, s) => unsafe { dequant_run::<I8s>(q.as_ptr().add(r * k), k, Some(_mm256_set1_ps(s[r])), d) },
            Rows::I8G(q, s, g) => {
                for gi in 0..k / g {
                    let sv = splat_f16(s[r * (k / g) + gi]);
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    unsafe { dequant_run::<I8s>(q.as_ptr().add(r * k + gi * g), g, Some(sv), d.add(gi * g)) }
                }
            }
            Rows::I4(q, _) | Rows::I4G(q, _, _) => {
                for b in 0..k / 32 {
                    let sv = match w {
                        Rows::I4G(_, s, g) => splat_f16(s[r * (k / g) + 32 * b / g]),
                        Rows::I4(_, s) => _mm256_set1_ps(s[r]),
                        _ => unreachable!(),
                    };
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    unsafe {
                        let q4 = load_i4_block(q.as_ptr().add(r * k / 2 + 16 * b));
                        for (i, v) in q4.into_iter().enumerate() {
                            _mm256_storeu_ps(d.add(32 * b + 8 * i), _mm256_mul_ps(v, sv));
                        }
                    }
                }
            }
        }
    }
}

/// Dequantizes `dst.len() / k` rows of `w` into `dst`.
///
/// # Panics
/// If `w` holds fewer rows than `dst` asks for.
pub(super) fn dequant(_isa: Avx2Isa, k: usize, w: Rows<'_>, dst: &mut [f32]) {
    if k == 0 {
        return;
    }
    assert!(dst.len().is_multiple_of(k));
    super::check_rows(k, w, dst.len() / k);
    // SAFETY: `_isa` proves the target features; `check_rows` passed.
    unsafe { dequant_impl(k, w, dst) }
}

/// Weight rows per tile of [`gemm`]: 6 rows × 2 vectors of 8 activation
/// rows = 12 accumulators (FMA latency 5 × 2 per cycle needs at least 10);
/// with the 2 activation vectors and one broadcast weight, 15 of the 16
/// `ymm` registers.
const GW: usize = 6;

/// The accumulators of one [`gemm`] tile: `[weight row][half]`, lane `l`
/// of half `h` is activation row `8h + l` of the panel.
type GemmAcc<const NW: usize> = [[__m256; 2]; NW];

/// `Σ_p w_j[p] · x_i[p]` for `NW` weight rows and the 16 activation rows
/// of one panel (`xt[p][16]`): each sum runs over `p` in order by fused
/// multiply-adds, one lane per activation row, so every output depends only
/// on its two rows. Every second step prefetches a line of `pf` (the next
/// tile's weights, up to `32k` bytes) into L1: the Q-former (criterion
/// `qformer`, three alternating rounds) 58.6–65.7 against 62.4–69.7 ms f32.
///
/// # Safety
/// `xt..+16k` and each `w[j]..+k` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn gemm_tile<const NW: usize>(xt: *const f32, w: [*const f32; NW], k: usize, pf: &[u8]) -> GemmAcc<NW> {
    let mut acc = [[_mm256_setzero_ps(); 2]; NW];
    let mut step = |p: usize| {
        // SAFETY: p < k: inside the panel and every weight row.
        unsafe {
            let (x0, x1) = (_mm256_loadu_ps(xt.add(16 * p)), _mm256_loadu_ps(xt.add(16 * p + 8)));
            for j in 0..NW {
                let b = _mm256_broadcast_ss(&*w[j].add(p));
                acc[j][0] = _mm256_fmadd_ps(b, x0, acc[j][0]);
                acc[j][1] = _mm256_fmadd_ps(b, x1, acc[j][1]);
            }
        }
    };
    let mut p = 0;
    while p + 2 <= k {
        step(p);
        step(p + 1);
        if 32 * p < pf.len() {
            _mm_prefetch::<_MM_HINT_T0>(pf.as_ptr().wrapping_add(32 * p).cast());
        }
        p += 2;
    }
    if p < k {
        step(p);
    }
    acc
}

/// [`gemm_tile`] for weight rows `j0..j0 + NW` (the rows of `w`) and
/// panel `q`, written to the output rows that exist.
///
/// # Safety
/// Features present.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn gemm_tile_into<const NW: usize>(
    xp: &PanelX,
    q: usize,
    w: &[f32],
    pf: &[u8],
    j0: usize,
    out: &mut [&mut [f32]],
) {
    let k = xp.k;
    let mut wp = [core::ptr::null(); NW];
    for (j, p) in wp.iter_mut().enumerate() {
        *p = w[j * k..(j + 1) * k].as_ptr();
    }
    // SAFETY: the panel holds 16k values (`PanelX::panel`), each weight
    // row k; the caller's features.
    let acc = unsafe { gemm_tile::<NW>(xp.panel(q).as_ptr(), wp, k, pf) };
    let rows = (xp.m - 16 * q).min(16);
    for (j, a) in acc.iter().enumerate() {
        let mut v = [0.0f32; 16];
        // SAFETY: 16 writable floats.
        unsafe {
            _mm256_storeu_ps(v.as_mut_ptr(), a[0]);
            _mm256_storeu_ps(v.as_mut_ptr().add(8), a[1]);
        }
        for (l, &v) in v[..rows].iter().enumerate() {
            out[16 * q + l][j0 + j] = v;
        }
    }
}

/// Transposes the 8 × 8 block `r[i][j]` to `c[j][i]`.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
    let t: [__m256; 8] = [
        _mm256_unpacklo_ps(r[0], r[1]),
        _mm256_unpackhi_ps(r[0], r[1]),
        _mm256_unpacklo_ps(r[2], r[3]),
        _mm256_unpackhi_ps(r[2], r[3]),
        _mm256_unpacklo_ps(r[4], r[5]),
        _mm256_unpackhi_ps(r[4], r[5]),
        _mm256_unpacklo_ps(r[6], r[7]),
        _mm256_unpackhi_ps(r[6], r[7]),
    ];
    let u: [__m256; 8] = [
        _mm256_shuffle_ps::<0x44>(t[0], t[2]),
        _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
        _mm256_shuffle_ps::<0x44>(t[1], t[3]),
        _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
        _mm256_shuffle_ps::<0x44>(t[4], t[6]),
        _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
        _mm256_shuffle_ps::<0x44>(t[5], t[7]),
        _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
    ];
    [
        _mm256_permute2f128_ps::<0x20>(u[0], u[4]),
        _mm256_permute2f128_ps::<0x20>(u[1], u[5]),
        _mm256_permute2f128_ps::<0x20>(u[2], u[6]),
        _mm256_permute2f128_ps::<0x20>(u[3], u[7]),
        _mm256_permute2f128_ps::<0x31>(u[0], u[4]),
        _mm256_permute2f128_ps::<0x31>(u[1], u[5]),
        _mm256_permute2f128_ps::<0x31>(u[2], u[6]),
        _mm256_permute2f128_ps::<0x31>(u[3], u[7]),
    ]
}

/// Half `h` of panel `q` ([`scalar::pack_panels`](super::scalar::pack_panels)'s
/// layout) for 8 full rows, `k` values each: 8 × 8 transposes, the `k % 8`
/// tail copied.
///
/// # Safety
/// Rows `16q + 8h..+8` of `x` exist (`x.len() >= (16q + 8h + 8) · k`),
/// `panel` holds `16k` values; features present.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn pack_half(x: &[f32], k: usize, r0: usize, h: usize, panel: &mut [f32]) {
    let mut p = 0;
    while p + 8 <= k {
        let mut r = [_mm256_setzero_ps(); 8];
        for (l, v) in r.iter_mut().enumerate() {
            // SAFETY: row r0 + l exists and p + 8 <= k.
            *v = unsafe { _mm256_loadu_ps(x.as_ptr().add((r0 + l) * k + p)) };
        }
        for (j, c) in transpose8(r).into_iter().enumerate() {
            // SAFETY: 16(p + j) + 8h + 8 <= 16k.
            unsafe { _mm256_storeu_ps(panel.as_mut_ptr().add(16 * (p + j) + 8 * h), c) };
        }
        p += 8;
    }
    for p in p..k {
        for l in 0..8 {
            panel[16 * p + 8 * h + l] = x[(r0 + l) * k + p];
        }
    }
}

/// [`scalar::pack_panels`](super::scalar::pack_panels) with 8 × 8
/// transposes for every 8 full rows: the same values.
///
/// # Panics
/// If `x` has fewer than `m · k` values or `dst` fewer than the panels.
pub(super) fn pack_panels(_isa: Avx2Isa, x: &[f32], m: usize, k: usize, dst: &mut [f32]) {
    assert!(x.len() >= m * k && dst.len() >= m.div_ceil(16) * 16 * k, "pack_panels: shapes");
    for (q, panel) in dst.chunks_exact_mut(16 * k).take(m.div_ceil(16)).enumerate() {
        for h in 0..2 {
            let r0 = 16 * q + 8 * h;
            if r0 + 8 <= m {
                // SAFETY: rows r0..r0 + 8 < m exist; the panel has 16k values;
                // `_isa` proves the features.
                unsafe { pack_half(x, k, r0, h, panel) };
            } else {
                for l in 0..8 {
                    for p in 0..k {
                        panel[16 * p + 8 * h + l] = if r0 + l < m { x[(r0 + l) * k + p] } else { 0.0 };
                    }
                }
            }
        }
    }
}

/// The stored bytes of weight rows `j..j + GW` (fewer at the end), which
/// [`gemm`] prefetches while it runs the tile before them.
fn next_tile_bytes<'w>(w: Rows<'w>, k: usize, j: usize, n: usize) -> &'w [u8] {
    let j1 = (j + GW).min(n);
    if j >= j1 {
        return &[];
    }
    let (p, len): (*const u8, usize) = match w.sub(k, j, j1) {
        Rows::F32(d) => (d.as_ptr().cast(), 4 * d.len()),
        Rows::F16(d) | Rows::BF16(d) => (d.as_ptr().cast(), 2 * d.len()),
        Rows::I8(q, _) | Rows::I8G(q, _, _) => (q.as_ptr().cast(), q.len()),
        Rows::I4(q, _) | Rows::I4G(q, _, _) => (q.as_ptr(), q.len()),
    };
    // SAFETY: the bytes of a slice of `w` (borrowed for 'w), as bytes.
    unsafe { core::slice::from_raw_parts(p, len) }
}

thread_local! {
    /// Per-thread buffer of [`gemm`]'s weight tile.
    static GEMM_W: core::cell::RefCell<Vec<Vec<f32>>> = const { core::cell::RefCell::new(Vec::new()) };
}

/// `out[i][r] = W[r] · x_i` (no bias) for the activations packed in `xp`
/// (the Q-former's 32 queries and 100 frames, prompts): tiles of [`GW`]
/// weight rows × 16 activation rows, each weight broadcast from its row
/// (f32 in place, other formats dequantized [`GW`] rows at a time) against
/// a 16-lane panel row of activations, so the weights are never transposed
/// or packed. Bit for bit the twin `scalar::gemm_dot`. `k = 0` writes
/// nothing (`matmul_q` handles it).
///
/// # Panics
/// If `out` does not have `xp`'s rows, they differ in length, or `w`
/// holds fewer rows than they ask for.
pub(super) fn gemm(isa: Avx2Isa, xp: &PanelX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let (m, k) = (xp.m, xp.k);
    assert_eq!(out.len(), m, "gemm: {} output rows for {m} activation rows", out.len());
    if m == 0 || k == 0 {
        return;
    }
    let n = out[0].len();
    assert!(out.iter().all(|o| o.len() == n), "gemm: output rows differ in length");
    super::check_rows(k, w, n);
    // f32 rows are read where they lie; other formats are dequantized a
    // tile at a time. (Copying f32 rows that are a multiple of 4 KB apart,
    // k = 1024 or 3072, to a padded stride was slower: 36 against 43
    // GMAC/s, one thread, 32 × 768 × 3072.)
    let mut buf = if let Rows::F32(_) = w { Vec::new() } else { super::take_spare_len(&GEMM_W, GW * k, 0.0) };
    let mut j0 = 0;
    while j0 < n {
        let nw = GW.min(n - j0);
        let wt = match w {
            Rows::F32(d) => &d[j0 * k..(j0 + nw) * k],
            _ => {
                dequant(isa, k, w.sub(k, j0, j0 + nw), &mut buf[..nw * k]);
                &buf[..nw * k]
            }
        };
        let pf = next_tile_bytes(w, k, j0 + nw, n);
        for q in 0..m.div_ceil(16) {
            // SAFETY: `_isa` proves the features; `wt` holds nw rows of k.
            unsafe {
                match nw {
                    6 => gemm_tile_into::<6>(xp, q, wt, pf, j0, out),
                    5 => gemm_tile_into::<5>(xp, q, wt, pf, j0, out),
                    4 => gemm_tile_into::<4>(xp, q, wt, pf, j0, out),
                    3 => gemm_tile_into::<3>(xp, q, wt, pf, j0, out),
                    2 => gemm_tile_into::<2>(xp, q, wt, pf, j0, out),
                    _ => gemm_tile_into::<1>(xp, q, wt, pf, j0, out),
                }
            }
        }
        j0 += nw;
    }
    super::give_back(&GEMM_W, buf);
}

/// Weight rows per tile of [`gemm_fixed`]: 6 rows × 2 vectors of 8
/// activation rows = 12 i32 accumulators, with the 2 activation vectors, the
/// broadcast weight pair and one product, the 16 `ymm` registers.
const FGW: usize = 6;

/// `Σ_p q_j[p] · x_q[i][p]` (exact, as f64) for `NW` int8 weight rows
/// widened to i16 (`w[j]`, `2 · pairs` words each, zero past `k`) and the
/// 16 activation rows of one pair panel (`xt`, [`FixedX::pack_pair_panels`]):
/// per step `t`, each weight pair `q_j[2t..2t + 2]` broadcast as one i32
/// against the two vectors of 8 rows' words `2t, 2t + 1`, one `vpmaddwd`
/// and one `vpaddd` each. The i32 lanes go to f64 every
/// [`PAIR_CHUNK`](super::fixed::PAIR_CHUNK) steps, below overflow. Every
/// fourth step prefetches a line of `pf` (the next tile's int8 weights)
/// into L1, as [`gemm_tile`] does.
///
/// # Safety
/// `xt..+32 · pairs` and each `w[j]..+2 · pairs` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn gemm_fixed_tile<const NW: usize>(
    xt: *const i16,
    w: [*const i16; NW],
    pairs: usize,
    pf: &[u8],
) -> [[f64; 16]; NW] {
    let mut tot = [[0.0f64; 16]; NW];
    let mut t0 = 0;
    while t0 < pairs {
        let t1 = (t0 + super::fixed::PAIR_CHUNK).min(pairs);
        let mut acc = [[_mm256_setzero_si256(); 2]; NW];
        let mut step = |t: usize| {
            // SAFETY: t < pairs: inside the panel and every weight row.
            unsafe {
                let x0 = _mm256_loadu_si256(xt.add(32 * t).cast());
                let x1 = _mm256_loadu_si256(xt.add(32 * t + 16).cast());
                for j in 0..NW {
                    let b = _mm256_set1_epi32(w[j].add(2 * t).cast::<i32>().read_unaligned());
                    acc[j][0] = _mm256_add_epi32(acc[j][0], _mm256_madd_epi16(b, x0));
                    acc[j][1] = _mm256_add_epi32(acc[j][1], _mm256_madd_epi16(b, x1));
                }
            }
        };
        // One step per iteration: unrolled four times, the loop spilled
        // its 12 accumulators to the stack (one thread, 64 × 2560², four
        // alternating rounds: 59–61 against 50–54 G multiply-adds/s best).
        for t in t0..t1 {
            step(t);
            if t % 4 == 0 && 16 * t < pf.len() {
                _mm_prefetch::<_MM_HINT_T0>(pf.as_ptr().wrapping_add(16 * t).cast());
            }
        }
        for (tj, aj) in tot.iter_mut().zip(&acc) {
            for (h, &a) in aj.iter().enumerate() {
                let mut v = [0i32; 8];
                // SAFETY: 8 writable i32.
                unsafe { _mm256_storeu_si256(v.as_mut_ptr().cast(), a) };
                for (t, v) in tj[8 * h..8 * h + 8].iter_mut().zip(v) {
                    *t += f64::from(v);
                }
            }
        }
        t0 = t1;
    }
    tot
}

/// Widens int8 weight rows (`q`, rows of `k`) to i16 rows of `kw` words,
/// zeros past `k`.
#[target_feature(enable = "avx2,fma,f16c")]
fn widen_rows(q: &[i8], k: usize, kw: usize, dst: &mut [i16]) {
    for (row, d) in q.chunks_exact(k).zip(dst.chunks_exact_mut(kw)) {
        for (d, &v) in d.iter_mut().zip(row) {
            *d = i16::from(v);
        }
        d[k..].fill(0);
    }
}

thread_local! {
    /// Per-thread buffer of [`gemm_fixed`]'s widened weight tile.
    static GEMM_W16: core::cell::RefCell<Vec<Vec<i16>>> = const { core::cell::RefCell::new(Vec::new()) };
}

/// Per-channel int8 GEMM of prompts on 16-bit fixed-point activations
/// (`x86_64-i8fx16-avx2-panel`): `out[i][r] = xp.finish(i, Σ_p q[r][p] ·
/// x_q[i][p], s[r])` for the pair panels in `xp`
/// ([`FixedX::pack_pair_panels`]), tiles of [`FGW`] weight rows (widened to
/// i16 once per tile) × 16 activation rows. Exact integer sums, so bit for
/// bit the twin `fixed::gemv_i8` on the same `x_q`, for any blocking or
/// thread count. `vpmaddwd` does 16 multiply-adds where an FMA does 8, and
/// Zen 3 issues two of them per cycle, but each needs a `vpaddd` too: in a
/// register-only loop there, 12 `vpmaddwd` + 12 `vpaddd` ran 1.3 `vpmaddwd`
/// per cycle (53–60 G multiply-adds/s on one core) against 42–45 for FMAs.
/// The GEMM reaches that: int8, a temporary harness, alternating, one thread
/// 64 × 2560² 52–55 against 39–41 on f32 panels (59–61 since the loop no
/// longer spills); two threads, 64 × 2560² best 96–103 against 80–84, 300 ×
/// 2560² 96–103 against 82–84.
///
/// # Panics
/// If `w` is not per-channel int8, `xp` has no pair panels or another
/// number of rows than `out`, or as [`gemm`].
pub(super) fn gemm_fixed(_isa: Avx2Isa, xp: &FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I8(q, s) = w else { panic!("gemm_fixed: per-channel int8 weights only") };
    let (m, k) = (xp.m(), xp.k());
    let n = super::check_fixed_shapes(out, m, k, w);
    if m == 0 || k == 0 || n == 0 {
        return;
    }
    let pairs = xp.pairs();
    let kw = 2 * pairs;
    let mut buf = super::take_spare_len(&GEMM_W16, FGW * kw, 0);
    let mut j0 = 0;
    while j0 < n {
        let nw = FGW.min(n - j0);
        // SAFETY: `_isa` proves the features.
        unsafe { widen_rows(&q[j0 * k..(j0 + nw) * k], k, kw, &mut buf[..nw * kw]) };
        let pf = next_tile_bytes(w, k, j0 + nw, n);
        for p in 0..m.div_ceil(super::fixed::PAIR_PANEL) {
            let tile = (&buf[..nw * kw], kw, pf);
            // SAFETY: `_isa` proves the features; `buf` holds nw widened rows of kw.
            unsafe {
                match nw {
                    6 => gemm_fixed_into::<6>(xp, p, tile, (j0, s), out),
                    5 => gemm_fixed_into::<5>(xp, p, tile, (j0, s), out),
                    4 => gemm_fixed_into::<4>(xp, p, tile, (j0, s), out),
                    3 => gemm_fixed_into::<3>(xp, p, tile, (j0, s), out),
                    2 => gemm_fixed_into::<2>(xp, p, tile, (j0, s), out),
                    _ => gemm_fixed_into::<1>(xp, p, tile, (j0, s), out),
                }
            }
        }
        j0 += nw;
    }
    super::give_back(&GEMM_W16, buf);
}

/// [`gemm_fixed_tile`] for the `NW` widened weight rows `j0..j0 + NW` in
/// `buf` (stride `kw`) and pair panel `p` of `xp`, written to the output
/// rows that exist (as [`gemm_tile_into`] does for f32 panels), each scaled
/// by its row's `s`.
///
/// # Safety
/// `buf` holds `NW` rows of `kw >= 2 · pairs` words; features present.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn gemm_fixed_into<const NW: usize>(
    xp: &FixedX,
    p: usize,
    (buf, kw, pf): (&[i16], usize, &[u8]),
    (j0, s): (usize, &[f32]),
    out: &mut [&mut [f32]],
) {
    let pairs = xp.pairs();
    assert!(buf.len() >= NW * kw && kw >= 2 * pairs);
    let wp: [*const i16; NW] = core::array::from_fn(|j| buf[j * kw..].as_ptr());
    // SAFETY: the panel holds 32 · pairs words (`FixedX::pair_panel`), each
    // widened row kw >= 2 · pairs (asserted); the caller's features.
    let tot = unsafe { gemm_fixed_tile::<NW>(xp.pair_panel(p).as_ptr(), wp, pairs, pf) };
    let rows = (xp.m() - 16 * p).min(16);
    for (j, t) in tot.iter().enumerate() {
        for (l, &d) in t[..rows].iter().enumerate() {
            // |d| < 2⁵³: an exact integer.
            out[16 * p + l][j0 + j] = xp.finish(16 * p + l, d as i64, s[j0 + j]);
        }
    }
}

/// Weight rows per block of [`dot_rows_words`]: 4 rows × 2 words = 8
/// accumulators, plus the 2 word vectors and a weight vector, in the 16
/// `ymm` registers.
const FX_RB: usize = 4;
/// Weights per chunk of [`dot_rows_words`], after which its i32 lanes are
/// added into i64: each lane takes one `vpmaddwd` pair per 16 weights,
/// `|q₀·lo₀ + q₁·lo₁| ≤ 2 · 128 · 4095 = 1 048 320`, and `2048` of them
/// (32768 weights) stay below 2³¹ (`2 146 959 360`); the `hi` words
/// (`|hi| ≤ 2048`) half of that.
const FX_CHUNK: usize = 32768;

// Prefetch: the kernels below ask for the weights of the rows after the
// ones they work on into L2, because short rows (2560 bytes for OPT-2.7B's
// q/k/v/o and fc1) leave the hardware prefetcher too little of each row to
// ramp up on. Zen 2, 2 threads, weights from DRAM (16 or 4 distinct
// matrices in turn, a temporary harness, two rounds each, GB/s):
//
// | int8, prefetch | 2560² | 10240 × 2560 | 2560 × 10240 |
// |---|---|---|---|
// | 512 bytes ahead in the row, L1 | 17.3 / 17.9 | 17.3 / 19.2 | 24.9 / 27.3 |
// | the next block, L2 (kept) | 19.2 / 22.2 | 23.6 / 24.7 | 31.2 / 30.3 |
// | the next block, L1 | 22.1 / 22.4 | 24.9 / 23.9 | 26.5 / 30.5 |
// | 512 ahead, L1, and the next block, L2 | 21.5 / 21.9 | 24.9 / 24.1 | 29.3 / 29.4 |
//
// (One matrix over and over, partly from L3: 25.8 GB/s at 10240 × 2560
// without prefetch, 30–32 with 512 bytes ahead.)
//
// End to end (`avblip bench`, OPT-2.7B int8, alternating): 8.22 / 8.39 /
// 8.10 tok/s with 512 bytes ahead in the row, 11.34 / 10.81 / 11.21 with the
// next block into L2. Int4 (one row at a time), the same three shapes: none
// 11.8–13.0 / 13.5–13.6 / 13.0–13.5, one row ahead 14.2–14.7 / 15.6–15.9 /
// 15.7–16.1, two rows ahead (kept) 14.9–15.0 / 16.0–16.2 / 16.3, four
// 15.1–15.2 / 16.2–16.6 / 15.8–16.3.
//
// Streams (Zen 3): blocks of 4 consecutive rows make 4 streams that restart
// every 10 KB. So the int8 GEMVs take a task's rows in `RB` streams of
// consecutive rows instead (rows `t + r·sr`, `sr = n / RB`), each asking for
// its next row. Plain AVX2 reads of the int8 model file, 2 threads,
// tasks of 100 rows of 2560 bytes (a temporary harness, two rounds, GB/s):
// 4-row blocks 24.4–26.8, 4 streams through consecutive rows 28.9–30.3,
// 4 streams of half a gigabyte each 29.1–31.2. The m = 1 GEMV,
// 2 threads, weights from DRAM (median G weights/s, three alternating
// rounds): 1 × 40960 × 2560 21.2–25.5 against 32.1–34.4, 1 × 10240² 27.8–30.5
// against 30.8–35.4. Beams (compute-bound) measured the same either way.

/// Rows ahead that [`dot_row_i4g_words`] prefetches.
const I4_PF_ROWS: usize = 2;

/// Adds the 8 i32 lanes of `v` as i64.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
fn hsum_i64(v: __m256i) -> i64 {
    let mut t = [0i32; 8];
    // SAFETY: `t` has room for 8 i32.
    unsafe { _mm256_storeu_si256(t.as_mut_ptr().cast(), v) };
    t.iter().map(|&x| i64::from(x)).sum()
}

/// Calls `step(j, wv)` for the 16-weight steps `j` of columns `c0..c1` of
/// `RB` int8 weight rows of `k` weights, row `r` at `w + r·stride`, `wv[r]`
/// row `r`'s weights `j..j + 16` widened to i16 (`vpmovsxbw`); a last step
/// shorter than 16 (only at `c1 = k`) through a zero-padded copy. Every
/// fourth step asks for the same columns of the row after each (`k` bytes
/// on, the next row of its stream) into L2 (see the prefetch note above).
///
/// # Safety
/// Each row `w + r·stride .. + k` readable, `c0 % 16 == 0`, `c1 <= k`, and
/// `c1 % 16 == 0` or `c1 == k`; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn widened_steps<const RB: usize>(
    w: *const i8,
    (stride, k): (usize, usize),
    (c0, c1): (usize, usize),
    mut step: impl FnMut(usize, [__m256i; RB]),
) {
    let mut j = c0;
    while j + 16 <= c1 {
        if j % 64 == 0 {
            for r in 0..RB {
                // A hint only: past the task's last rows it is another
                // task's, or none.
                _mm_prefetch::<_MM_HINT_T1>(w.wrapping_add(r * stride + k + j).cast());
            }
        }
        // SAFETY: weights j..j + 16 of each row r, inside it (j + 16 <= k).
        let wv =
            core::array::from_fn(|r| _mm256_cvtepi8_epi16(unsafe { _mm_loadu_si128(w.add(r * stride + j).cast()) }));
        step(j, wv);
        j += 16;
    }
    if j < c1 {
        let len = c1 - j;
        let wv = core::array::from_fn(|r| {
            // SAFETY: weights j..k of row r (len < 16 of them).
            let buf = unsafe { pad::<_, 16>(w.add(r * stride + j), len) };
            // SAFETY: 16 bytes of a stack buffer.
            _mm256_cvtepi8_epi16(unsafe { _mm_loadu_si128(buf.as_ptr().cast()) })
        });
        step(j, wv);
    }
}

/// `Σ_j q[r][j] · x_q[j]` (exact) for `RB` int8 weight rows of `k` weights,
/// row `r` at `w + r·stride`, and one activation row given as its word
/// planes `lo`, `hi` (`x_q = lo + 2¹²·hi`, zero-padded to a multiple of 16):
/// per 16 weights, one widening to i16 (`vpmovsxbw`) and one `vpmaddwd` per
/// word and row. The last `k % 16` weights of each row go through a
/// zero-padded copy. Each row's next row (`k` bytes on) is prefetched.
///
/// # Safety
/// Rows `w + r·stride .. + k` readable; `lo` and `hi` readable for `k`
/// rounded up to 16; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_words<const RB: usize>(
    lo: *const i16,
    hi: *const i16,
    k: usize,
    w: *const i8,
    stride: usize,
) -> [i64; RB] {
    let mut tot = [0i64; RB];
    let mut c0 = 0;
    while c0 < k {
        let c1 = (c0 + FX_CHUNK).min(k);
        let mut al = [_mm256_setzero_si256(); RB];
        let mut ah = [_mm256_setzero_si256(); RB];
        // SAFETY: the caller's rows; j + 16 <= k rounded up to 16: inside the planes.
        unsafe {
            widened_steps::<RB>(w, (stride, k), (c0, c1), |j, wv| {
                words_step(lo.add(j), hi.add(j), wv, &mut al, &mut ah)
            });
        }
        for r in 0..RB {
            tot[r] += hsum_i64(al[r]) + (hsum_i64(ah[r]) << 12);
        }
        c0 = c1;
    }
    tot
}

/// One 16-weight step of [`dot_rows_words`]: `al[r] += vpmaddwd(wv[r], lo)`,
/// `ah[r] += vpmaddwd(wv[r], hi)`.
///
/// # Safety
/// `lo..lo+16` and `hi..hi+16` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn words_step<const RB: usize>(
    lo: *const i16,
    hi: *const i16,
    wv: [__m256i; RB],
    al: &mut [__m256i; RB],
    ah: &mut [__m256i; RB],
) {
    // SAFETY: 16 readable i16 each (the contract).
    let (l, h) = unsafe { (_mm256_loadu_si256(lo.cast()), _mm256_loadu_si256(hi.cast())) };
    for r in 0..RB {
        al[r] = _mm256_add_epi32(al[r], _mm256_madd_epi16(wv[r], l));
        ah[r] = _mm256_add_epi32(ah[r], _mm256_madd_epi16(wv[r], h));
    }
}

/// Per-channel int8 decode GEMV on fixed-point activations
/// (`x86_64-i8fx24-avx2`): `out[i][r] = xp.finish(i, Σ_j q[r][j] · x_q[i][j],
/// s[r])`, the integer sums exact, so bit-identical to the scalar twin
/// `fixed::gemv_i8` (and to the VNNI and AMX kernels). `xp` must hold the
/// word planes ([`FixedX::pack_words`]).
///
/// Widening each weight to f32 costs the f32 GEMV a `vpmovsxbd` and a
/// `vcvtdq2ps` per 8 weights; here one `vpmovsxbw` per 16 feeds two
/// `vpmaddwd`. Zen 2, one thread, weights in L2 (a temporary harness):
/// 25.8 against 17.7 Gweights/s.
///
/// # Panics
/// If `w` is not per-channel int8, `xp` has no word planes or another
/// number of rows than `out`, or as [`gemv`].
pub(super) fn gemv_fixed(_isa: Avx2Isa, xp: &FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I8(q, s) = w else { panic!("gemv_fixed: per-channel int8 weights only") };
    let (m, k) = (out.len(), xp.k());
    let n = super::check_fixed_shapes(out, xp.m(), k, w);
    if m == 0 {
        return;
    }
    for (i, o) in out.iter_mut().enumerate() {
        let (lo, hi) = xp.words(i);
        assert!(lo.len() >= k.next_multiple_of(16) && hi.len() == lo.len(), "gemv_fixed: word planes");
        // Rows t, t + sr, t + 2·sr, t + 3·sr at a time: FX_RB streams, each
        // through consecutive rows (see the prefetch note above).
        let sr = n / FX_RB;
        for t in 0..sr {
            // SAFETY: `_isa` proves the features; `check_rows` gives rows
            // t + r·sr < FX_RB·sr <= n their k weights; the planes were asserted.
            let d = unsafe { dot_rows_words::<FX_RB>(lo.as_ptr(), hi.as_ptr(), k, q[t * k..].as_ptr(), sr * k) };
            for (r, d) in d.into_iter().enumerate() {
                o[t + r * sr] = xp.finish(i, d, s[t + r * sr]);
            }
        }
        for r in FX_RB * sr..n {
            // SAFETY: as above, row r < n.
            let [d] = unsafe { dot_rows_words::<1>(lo.as_ptr(), hi.as_ptr(), k, q[r * k..].as_ptr(), k) };
            o[r] = xp.finish(i, d, s[r]);
        }
    }
}

/// Weights per chunk of [`dot_rows_w16`], after which its i32 lanes are
/// added into i64: one `vpmaddwd` pair per 16 weights, `|q₀·x₀ + q₁·x₁| ≤ 2
/// · 128 · QMAX16 = 8 388 352`, and 256 of them (4096 weights) stay below
/// 2³¹.
const W16_CHUNK: usize = 4096;

/// `Σ_j q[r][j] · x_q[i][j]` (exact) for `RB` int8 weight rows of `k`
/// weights and `MX` activation rows of 16-bit words (`x[i]`, zero-padded to a
/// multiple of 16): per 16 weights, one widening to i16 per weight row
/// (shared by the activation rows), one word load per activation row, and
/// one `vpmaddwd` + `vpaddd` per pair. The last `k % 16` weights of each
/// row go through a zero-padded copy. Row `r` is at `w + r·stride`, and
/// each row's next row (`k` bytes on) is prefetched. Returns `[i][r]`.
///
/// # Safety
/// Rows `w + r·stride .. + k` readable; each `x[i]` readable for `k`
/// rounded up to 16; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_w16<const RB: usize, const MX: usize>(
    x: [*const i16; MX],
    k: usize,
    w: *const i8,
    stride: usize,
) -> [[i64; RB]; MX] {
    let mut tot = [[0i64; RB]; MX];
    let mut c0 = 0;
    while c0 < k {
        let c1 = (c0 + W16_CHUNK).min(k);
        let mut acc = [[_mm256_setzero_si256(); RB]; MX];
        let mut step = |j: usize, wv: [__m256i; RB]| {
            for i in 0..MX {
                // SAFETY: j + 16 <= k rounded up to 16: inside the padded words.
                let xv = unsafe { _mm256_loadu_si256(x[i].add(j).cast()) };
                for r in 0..RB {
                    acc[i][r] = _mm256_add_epi32(acc[i][r], _mm256_madd_epi16(wv[r], xv));
                }
            }
        };
        // SAFETY: the caller's rows.
        unsafe { widened_steps::<RB>(w, (stride, k), (c0, c1), &mut step) };
        for (t, a) in tot.iter_mut().zip(&acc) {
            for (t, &a) in t.iter_mut().zip(a) {
                *t += hsum_i64(a);
            }
        }
        c0 = c1;
    }
    tot
}

/// Per-channel int8 GEMV of several activation rows (beams) on 16-bit
/// fixed point (`x86_64-i8fx16-avx2`): `out[i][r] = xp.finish(i, Σ_j
/// q[r][j] · x_q[i][j], s[r])` for the words of [`FixedX::pack_words16`],
/// the integer sums exact, so bit-identical to the twin `fixed::gemv_i8` on
/// that packing. Up to 4 activation rows at a time against 2 weight rows (8
/// i32 accumulators), more rows in further passes over the task's block
/// (from L2): 5 rows in one pass (10 accumulators) measured slower, 72–78
/// against 94–104 G multiply-adds/s (Zen 3, 2 threads, the decode shapes,
/// alternating). Against the f32 GEMV (two FMAs per 16 weights and row,
/// plus the shared widening to f32), 5 rows: 90–102 against 35–42 median.
///
/// # Panics
/// If `w` is not per-channel int8, `xp` has no 16-bit words or another
/// number of rows than `out`, or as [`gemv`].
pub(super) fn gemv_fixed_w16(isa: Avx2Isa, xp: &FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I8(_, _) = w else { panic!("gemv_fixed_w16: per-channel int8 weights only") };
    let (m, k) = (out.len(), xp.k());
    super::check_fixed_shapes(out, xp.m(), k, w);
    let mut i0 = 0;
    while i0 < m {
        let mx = (m - i0).min(W16_MX);
        let outs = &mut out[i0..i0 + mx];
        match mx {
            1 => w16_rows::<1, 4>(isa, xp, i0, w, outs),
            2 => w16_rows::<2, 2>(isa, xp, i0, w, outs),
            3 => w16_rows::<3, 2>(isa, xp, i0, w, outs),
            _ => w16_rows::<W16_MX, 2>(isa, xp, i0, w, outs),
        }
        i0 += mx;
    }
}

/// Activation rows per pass of [`gemv_fixed_w16`].
const W16_MX: usize = 4;

/// [`gemv_fixed_w16`] for the `MX` activation rows `i0..i0 + MX` of `xp`
/// (`outs`, shapes checked): weight rows `RB` at a time from `RB` streams
/// of consecutive rows, the rest alone.
fn w16_rows<const MX: usize, const RB: usize>(
    _isa: Avx2Isa,
    xp: &FixedX,
    i0: usize,
    w: Rows<'_>,
    outs: &mut [&mut [f32]],
) {
    let Rows::I8(q, s) = w else { unreachable!("checked by gemv_fixed_w16") };
    let k = xp.k();
    let n = outs[0].len();
    let x: [*const i16; MX] = core::array::from_fn(|i| {
        let row = xp.words16(i0 + i);
        assert!(row.len() >= k.next_multiple_of(16), "gemv_fixed_w16: words");
        row.as_ptr()
    });
    // Rows t + r·sr, r < RB, at a time: RB streams, as in `gemv_fixed`.
    let sr = n / RB;
    for t in 0..sr {
        // SAFETY: `_isa` proves the features; `check_rows` gives rows
        // t + r·sr < RB·sr <= n their k weights; the words were asserted.
        let d = unsafe { dot_rows_w16::<RB, MX>(x, k, q[t * k..].as_ptr(), sr * k) };
        for (i, d) in d.into_iter().enumerate() {
            for (r, d) in d.into_iter().enumerate() {
                outs[i][t + r * sr] = xp.finish(i0 + i, d, s[t + r * sr]);
            }
        }
    }
    for r in RB * sr..n {
        // SAFETY: as above, row r < n.
        let d = unsafe { dot_rows_w16::<1, MX>(x, k, q[r * k..].as_ptr(), k) };
        for (i, [d]) in d.into_iter().enumerate() {
            outs[i][r] = xp.finish(i0 + i, d, s[r]);
        }
    }
}

/// `Σ u · x_q` over one int4 block (32 weights, 16 bytes at `w`) as 8
/// lanes of 4 products each (`u = q + 8`, the stored nibble), exact i32
/// (`|·| ≤ 4 · 15 · 2¹⁵`): the low nibbles (weights 0..16) against words
/// `j..j + 16`, the high ones against `j + 16..j + 32`, one `vpmaddwd` each.
///
/// # Safety
/// `w..w+16` and `x..x+32` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn i4_block_words(w: *const u8, x: *const i16) -> __m256i {
    // SAFETY: the caller guarantees the 16 weight bytes and 32 words.
    unsafe {
        // Bytes 0..8 zero-extended to words in the low half, 8..16 in the
        // high half: one in-lane shuffle of the block broadcast to both
        // halves (`vpmovzxbw ymm` crosses lanes).
        #[rustfmt::skip]
        let widen = _mm256_setr_epi8(
            0, -1, 1, -1, 2, -1, 3, -1, 4, -1, 5, -1, 6, -1, 7, -1,
            8, -1, 9, -1, 10, -1, 11, -1, 12, -1, 13, -1, 14, -1, 15, -1,
        );
        let v = _mm256_shuffle_epi8(_mm256_broadcastsi128_si256(_mm_loadu_si128(w.cast())), widen);
        let (u0, u1) = (_mm256_and_si256(v, _mm256_set1_epi16(0xF)), _mm256_srli_epi16::<4>(v));
        _mm256_add_epi32(
            _mm256_madd_epi16(u0, _mm256_loadu_si256(x.cast())),
            _mm256_madd_epi16(u1, _mm256_loadu_si256(x.add(16).cast())),
        )
    }
}

/// The block sums of blocks `b0..b0 + 8` of one row in two halves
/// `[u0, u1]`: `u_h` holds, per 128-bit half, the sums of blocks
/// `4h..4h + 4` over that half's lanes. Blocks from `b0 + nbi` on are zeros
/// (`FULL`: all 8 exist).
///
/// # Safety
/// Blocks `b0..b0 + nbi` of the row readable, with their words; features
/// present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn block_quads<const FULL: bool>(x: *const i16, w: *const u8, b0: usize, nbi: usize) -> [__m256i; 2] {
    // No closures: they would not inherit the target features (as closures
    // they ran at 8.6 against 14.9 Gweights/s).
    let mut c = [_mm256_setzero_si256(); 8];
    for (bi, c) in c.iter_mut().enumerate() {
        if FULL || bi < nbi {
            let b = b0 + bi;
            // SAFETY: block b of the row and its words (the contract).
            *c = unsafe { i4_block_words(w.add(16 * b), x.add(32 * b)) };
        }
    }
    let mut quads = [_mm256_setzero_si256(); 2];
    for (h, u) in quads.iter_mut().enumerate() {
        let p0 = _mm256_hadd_epi32(c[4 * h], c[4 * h + 1]);
        let p1 = _mm256_hadd_epi32(c[4 * h + 2], c[4 * h + 3]);
        *u = _mm256_hadd_epi32(p0, p1);
    }
    quads
}

/// `a[h] = fma(D, s, a[h])` for the 8 blocks `b0..b0 + 8` of one step of
/// [`dot_row_i4g_words`]: their exact sums `D = Σ u · x_q − corr` from the
/// halves `u` of [`block_quads`], to f64, times their f16 scales; blocks
/// from `b0 + nbi` on have scale 0 and `D` 0.
///
/// # Safety
/// `corr` holds `b0 + 8` values; scales `b0..b0 + nbi` readable; features present.
#[target_feature(enable = "avx2,fma,f16c")]
#[inline]
unsafe fn scale_blocks(
    [u0, u1]: [__m256i; 2],
    corr: *const i32,
    s: *const u16,
    b0: usize,
    nbi: usize,
    a: &mut [__m256d; 2],
) {
    let sum = _mm256_add_epi32(_mm256_permute2x128_si256::<0x20>(u0, u1), _mm256_permute2x128_si256::<0x31>(u0, u1));
    // SAFETY: corr holds b0 + 8 values (the contract).
    let d = _mm256_sub_epi32(sum, unsafe { _mm256_loadu_si256(corr.add(b0).cast()) });
    let sv = if nbi == 8 {
        // SAFETY: scales b0..b0 + 8 (the contract).
        unsafe { _mm_loadu_si128(s.add(b0).cast()) }
    } else {
        // SAFETY: scales b0..b0 + nbi; missing blocks get scale 0 and D 0 (corr is 0 past nb).
        let buf = unsafe { pad::<u16, 8>(s.add(b0), nbi) };
        // SAFETY: 16 bytes of a stack buffer.
        unsafe { _mm_loadu_si128(buf.as_ptr().cast()) }
    };
    let sf = _mm256_cvtph_ps(sv);
    let (s0, s1) = (_mm256_cvtps_pd(_mm256_castps256_ps128(sf)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(sf)));
    let (d0, d1) =
        (_mm256_cvtepi32_pd(_mm256_castsi256_si128(d)), _mm256_cvtepi32_pd(_mm256_extracti128_si256::<1>(d)));
    a[0] = _mm256_fmadd_pd(d0, s0, a[0]);
    a[1] = _mm256_fmadd_pd(d1, s1, a[1]);
}

/// One weight row of [`gemv_fixed_i4`] (`k/2` bytes at `w`, `k/32` scales
/// at `s`): the eight f64 partial sums `acc[b % 8] = fma(D_b, s_b,
/// acc[b % 8])` of the twin `fixed::gemv_i4g`, eight blocks at a time:
/// their exact block sums `D_b = Σ u · x_q − corr_b` in one vector, to f64,
/// and two `vfmadd` with the 8 scales.
///
/// One row at a time: two rows sharing the word loads spilled the block
/// sums and ran at 70 % of the speed (Zen 2, one thread, weights in L2, a
/// temporary harness: 10.4 against 14.9 Gweights/s).
///
/// # Safety
/// The row and its scales readable; `x` holds `k` words; `corr` holds
/// `k/32` rounded up to 8 values; `k % 32 == 0`; features present.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn dot_row_i4g_words(x: *const i16, corr: *const i32, k: usize, w: *const u8, s: *const u16) -> [f64; 8] {
    let nb = k / 32;
    let mut a = [_mm256_setzero_pd(); 2];
    // Each step's block sums are scaled one step later, so that the long
    // chain from the products to the f64 FMAs overlaps the next step's
    // products (Zen 2, one thread, 2560² in L3: 18.0–18.9 against
    // 13.3–17.6 G weights/s, six alternating rounds). The same FMAs in the
    // same order, so the same bits.
    let mut prev: Option<(usize, usize, [__m256i; 2])> = None;
    let mut b0 = 0;
    while b0 < nb {
        let nbi = (nb - b0).min(8);
        // The same 256 weights two rows ahead into L2 (a hint only, as in
        // `dot_rows_words`).
        for line in [0, 64] {
            _mm_prefetch::<_MM_HINT_T1>(w.wrapping_add(I4_PF_ROWS * k / 2 + 16 * b0 + line).cast());
        }
        // SAFETY: blocks b0..b0 + nbi of the row and their words (the contract).
        let q =
            unsafe { if nbi == 8 { block_quads::<true>(x, w, b0, 8) } else { block_quads::<false>(x, w, b0, nbi) } };
        if let Some((pb, pn, pq)) = prev {
            // SAFETY: step pb < nb was read above; corr and the scales per the contract.
            unsafe { scale_blocks(pq, corr, s, pb, pn, &mut a) };
        }
        prev = Some((b0, nbi, q));
        b0 += 8;
    }
    if let Some((pb, pn, pq)) = prev {
        // SAFETY: as above.
        unsafe { scale_blocks(pq, corr, s, pb, pn, &mut a) };
    }
    let [a0, a1] = a;
    let mut acc = [0.0f64; 8];
    // SAFETY: `acc` has room for 8 f64.
    unsafe {
        _mm256_storeu_pd(acc.as_mut_ptr(), a0);
        _mm256_storeu_pd(acc.as_mut_ptr().add(4), a1);
    }
    acc
}

/// Int4 (group 32) decode GEMV on 16-bit fixed-point activations
/// (`x86_64-i4fx16-avx2`), bit-identical to the scalar twin
/// `fixed::gemv_i4g` on the same packing. `xp` must come from
/// [`FixedI4::pack_words`].
///
/// # Panics
/// If `w` is not int4 with group 32, `xp` has no word planes or another
/// number of rows than `out`, or as [`gemv`].
pub(super) fn gemv_fixed_i4(_isa: Avx2Isa, xp: &FixedI4, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I4G(q, s, 32) = w else { panic!("gemv_fixed_i4: int4 with group 32 only") };
    let k = xp.x().k();
    super::check_fixed_shapes(out, xp.x().m(), k, w);
    let nb = k / 32;
    for (i, o) in out.iter_mut().enumerate() {
        let (x, corr) = (xp.words(i), xp.corr(i));
        assert!(x.len() >= k && corr.len() >= nb.next_multiple_of(8), "gemv_fixed_i4: packing");
        for (r, v) in o.iter_mut().enumerate() {
            let (row, sc) = (q[r * k / 2..].as_ptr(), s[r * nb..].as_ptr());
            // SAFETY: `check_rows` passed, so row r < n has its k/2 bytes and
            // k/32 scales; the planes and corrections were asserted.
            let acc = unsafe { dot_row_i4g_words(x.as_ptr(), corr.as_ptr(), k, row, sc) };
            *v = xp.finish(i, acc);
        }
    }
}
