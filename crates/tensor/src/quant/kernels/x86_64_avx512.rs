//! AVX-512 kernels (16 f32 lanes): `x86_64-*-avx512`.
//!
//! Weights are widened to f32 in registers and multiplied with f32
//! activations by FMA (weight-only quantization: OPT's activation outliers
//! rule out int8 activations). Decode is memory-bound; these loops only have
//! to keep up with DRAM, which the widening (three uops per 16 weights) barely
//! does on two cores. So per-channel int8 decode on CPUs with AVX-512 VNNI runs
//! [`gemv_fixed`] instead: activations as 24-bit fixed point split into three
//! bytes (`fixed.rs`), 64 weights per `vpdpbusd` and digit, exact integer sums.
//! For 3–5 activation rows (beams) it runs [`gemv_fused`]: all rows' digits
//! fused into 16 u32 lanes, 16 `vpdpbusd` per 64 weights for every row.
//!
//! * Four rows share each activation load (`R = 4`, then `R = 1` for the
//!   remainder), and two activation rows share each widened weight vector
//!   (`MX = 2`, then 1: beam search / small prefill). Each (row, activation
//!   row) sees the same operations whatever the blocking, so results do not
//!   depend on block boundaries, thread count or batch size up to
//!   `GEMV_MAX_M`.
//! * Short rows (< 4 KB: int8/int4 at `k = 2560`) get a software prefetch of
//!   the block two ahead: four short interleaved streams defeat the L2
//!   streamer (measured: int4 decode from DRAM 10 → 18 GB/s per CPU-second).
//! * Tails (`k % 16`) use masked loads, which do not touch masked-off lanes.
//! * int4 is unpacked with `vpermps` through a 16-entry table (`q + 8 → q`),
//!   which reads the low 4 bits of each lane: no mask, no subtract.
//!
//! Every function with `#[target_feature]` is reached only through
//! [`Avx512Isa`], whose constructor checks those features.
//!
//! The AVX-512 intrinsics are stable since Rust 1.89: this file (and so
//! the crate) needs rustc >= 1.89 even though the workspace still
//! declares `rust-version = "1.85"`.
#![allow(clippy::incompatible_msrv)] // see the paragraph above
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(clippy::undocumented_unsafe_blocks)]

use core::arch::x86_64::*;

use std::cell::RefCell;

use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};

use super::fixed::{DIGITS, FUSED_MAX_M, FixedI4, FixedX, TileDigits};
use crate::quant::format::Rows;

/// Proof that the CPU supports AVX-512 F/BW/VL, AVX2, FMA and F16C, and
/// whether it also has AVX-512 VNNI (for the fixed-point int8 GEMV).
#[derive(Clone, Copy, Debug)]
pub struct Avx512Isa {
    vnni: bool,
}

impl Avx512Isa {
    /// Detects the features at run time. The list must match `FEATURES`
    /// in the `#[target_feature]` attributes below.
    pub fn new() -> Option<Self> {
        let ok = is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vl")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
            && is_x86_feature_detected!("f16c");
        ok.then(|| Avx512Isa { vnni: is_x86_feature_detected!("avx512vnni") })
    }

    /// Whether [`gemv_fixed`] can run here (AVX-512 VNNI).
    pub fn has_vnni(self) -> bool {
        self.vnni
    }
}

/// Rows per block: four weight streams share each activation load.
const R: usize = 4;

/// Loads 16 weights of one format as f32 lanes.
trait Load16 {
    type Elem;
    /// Weights `p[0..16]`.
    ///
    /// # Safety
    /// `p..p+16` readable; the AVX-512 features of [`Avx512Isa`] present.
    unsafe fn load(p: *const Self::Elem) -> __m512;
    /// Weights `p[0..len]`, zeros above (`len < 16`).
    ///
    /// # Safety
    /// `p..p+len` readable; the AVX-512 features present.
    unsafe fn load_tail(p: *const Self::Elem, len: usize) -> __m512;
}

/// Mask of the first `len` lanes.
fn tail_mask(len: usize) -> __mmask16 {
    debug_assert!(len < 16);
    ((1u32 << len) - 1) as __mmask16
}

struct F32s;
struct F16s;
struct BF16s;
struct I8s;

impl Load16 for F32s {
    type Elem = f32;
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const f32) -> __m512 {
        // SAFETY: the caller guarantees 16 readable f32.
        unsafe { _mm512_loadu_ps(p) }
    }
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load_tail(p: *const f32, len: usize) -> __m512 {
        // SAFETY: only the first `len` lanes, which are readable, are accessed.
        unsafe { _mm512_maskz_loadu_ps(tail_mask(len), p) }
    }
}

impl Load16 for F16s {
    type Elem = u16;
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const u16) -> __m512 {
        // SAFETY: the caller guarantees 16 readable u16 (32 bytes).
        _mm512_cvtph_ps(unsafe { _mm256_loadu_si256(p.cast()) })
    }
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load_tail(p: *const u16, len: usize) -> __m512 {
        // SAFETY: only the first `len` lanes, which are readable, are accessed.
        _mm512_cvtph_ps(unsafe { _mm256_maskz_loadu_epi16(tail_mask(len), p.cast()) })
    }
}

/// bf16 → f32 is a 16-bit left shift of the bit pattern.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
fn bf16_to_f32(v: __m256i) -> __m512 {
    _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(v)))
}

impl Load16 for BF16s {
    type Elem = u16;
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const u16) -> __m512 {
        // SAFETY: the caller guarantees 16 readable u16 (32 bytes).
        bf16_to_f32(unsafe { _mm256_loadu_si256(p.cast()) })
    }
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load_tail(p: *const u16, len: usize) -> __m512 {
        // SAFETY: only the first `len` lanes, which are readable, are accessed.
        bf16_to_f32(unsafe { _mm256_maskz_loadu_epi16(tail_mask(len), p.cast()) })
    }
}

impl Load16 for I8s {
    type Elem = i8;
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load(p: *const i8) -> __m512 {
        // SAFETY: the caller guarantees 16 readable bytes.
        _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(unsafe { _mm_loadu_si128(p.cast()) }))
    }
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
    #[inline]
    unsafe fn load_tail(p: *const i8, len: usize) -> __m512 {
        // SAFETY: only the first `len` lanes, which are readable, are accessed.
        _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(unsafe { _mm_maskz_loadu_epi8(tail_mask(len), p) }))
    }
}

/// One f16 scale, broadcast to 16 lanes.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
fn splat_f16(bits: u16) -> __m512 {
    _mm512_cvtph_ps(_mm256_set1_epi16(bits as i16))
}

/// Unpacks one int4 block (16 bytes → weights 0..16 and 16..32 as f32).
///
/// # Safety
/// `p..p+16` readable; the AVX-512 features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn load_i4_block(p: *const u8, lut: __m512) -> (__m512, __m512) {
    // SAFETY: the caller guarantees 16 readable bytes.
    let b = _mm512_cvtepu8_epi32(unsafe { _mm_loadu_si128(p.cast()) });
    // vpermps indexes with the low 4 bits of each lane: the low nibble, and
    // after a shift by 4 the high nibble. `lut[u] = u - 8`.
    let lo = _mm512_permutexvar_ps(b, lut);
    let hi = _mm512_permutexvar_ps(_mm512_srli_epi32::<4>(b), lut);
    (lo, hi)
}

/// How many row blocks ahead the software prefetch runs.
const PF_BLOCKS: usize = 2;
/// Rows at least this long (bytes) stream well without software prefetch.
const PF_MAX_ROW_BYTES: usize = 4096;

/// Software prefetch of `bytes` bytes at `p` into L2, one line at a time.
///
/// The hardware streamer ramps up too slowly on the short per-row streams
/// of a 4-row block (1–10 KB each), so each kernel prefetches the *next*
/// block linearly while it works on the current one.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
fn prefetch(p: *const u8, bytes: usize) {
    let mut o = 0;
    while o < bytes {
        // A prefetch is a hint: it never faults and has no observable
        // effect, so any address (even past the end) is fine.
        _mm_prefetch::<_MM_HINT_T1>(p.wrapping_add(o).cast());
        o += 64;
    }
}

/// The 32 activations of block `b` of every row of `x`, as two vectors each.
///
/// # Safety
/// `x[i]..x[i] + 32b + 32` readable for every row; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn load_x_block<const MX: usize>(x: [*const f32; MX], b: usize) -> [[__m512; 2]; MX] {
    let mut xv = [[_mm512_setzero_ps(); 2]; MX];
    for (v, &xi) in xv.iter_mut().zip(&x) {
        // SAFETY: the caller's contract.
        *v = unsafe { [_mm512_loadu_ps(xi.add(32 * b)), _mm512_loadu_ps(xi.add(32 * b + 16))] };
    }
    xv
}

/// `lut[u] = u - 8` for u in 0..16.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
fn i4_lut() -> __m512 {
    _mm512_setr_ps(-8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
}

/// `Σ_j w[r][j] · x_i[j]` for `RR` consecutive rows of stride `k` and `MX`
/// activation rows: each weight vector is widened once and used `MX` times.
/// Returns `[i][r]`.
///
/// # Safety
/// Each `x[i]..x[i]+k` and `w..w+RR*k` readable; the AVX-512 features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows<L: Load16, const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const L::Elem,
) -> [[f32; RR]; MX] {
    let mut a0 = [[_mm512_setzero_ps(); RR]; MX];
    let mut a1 = [[_mm512_setzero_ps(); RR]; MX];
    let esize = size_of::<L::Elem>();
    let next = w.cast::<u8>().wrapping_add(PF_BLOCKS * RR * k * esize);
    let mut j = 0;
    // SAFETY (all loads below): `j + 32 <= k`, `j + 16 <= k` or the tail
    // length `k - j` keeps every access inside row r's `k` elements and x's.
    while j + 32 <= k {
        let mut xv = [[_mm512_setzero_ps(); 2]; MX];
        for i in 0..MX {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            xv[i] = unsafe { [_mm512_loadu_ps(x[i].add(j)), _mm512_loadu_ps(x[i].add(j + 16))] };
        }
        for r in 0..RR {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let p = unsafe { w.add(r * k + j) };
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let (w0, w1) = unsafe { (L::load(p), L::load(p.add(16))) };
            for i in 0..MX {
                a0[i][r] = _mm512_fmadd_ps(w0, xv[i][0], a0[i][r]);
                a1[i][r] = _mm512_fmadd_ps(w1, xv[i][1], a1[i][r]);
            }
        }
        if k * esize < PF_MAX_ROW_BYTES {
            prefetch(next.wrapping_add(j * RR * esize), RR * 32 * esize);
        }
        j += 32;
    }
    if j + 16 <= k {
        for r in 0..RR {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let w0 = unsafe { L::load(w.add(r * k + j)) };
            for i in 0..MX {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                a0[i][r] = _mm512_fmadd_ps(w0, unsafe { _mm512_loadu_ps(x[i].add(j)) }, a0[i][r]);
            }
        }
        j += 16;
    }
    if j < k {
        let len = k - j;
        for r in 0..RR {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let wt = unsafe { L::load_tail(w.add(r * k + j), len) };
            for i in 0..MX {
                a1[i][r] =
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    _mm512_fmadd_ps(wt, unsafe { F32s::load_tail(x[i].add(j), len) }, a1[i][r]);
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = _mm512_reduce_add_ps(_mm512_add_ps(a0[i][r], a1[i][r]));
        }
    }
    out
}

/// Group-wise int8: `Σ_g s[r][g] · Σ_{j in g} q[r][j] x_i[j]`, `g % 16 == 0`.
///
/// # Safety
/// Each `x[i]..x[i]+k`, `w..w+RR*k` and `s..s+RR*(k/g)` (scales as f32)
/// readable; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_i8g<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    g: usize,
    w: *const i8,
    s: *const f32,
) -> [[f32; RR]; MX] {
    let ng = k / g;
    let next = w.cast::<u8>().wrapping_add(PF_BLOCKS * RR * k);
    let mut tot = [[_mm512_setzero_ps(); RR]; MX];
    for gi in 0..ng {
        let mut acc = [[_mm512_setzero_ps(); RR]; MX];
        let mut j = gi * g;
        while j < (gi + 1) * g {
            for r in 0..RR {
                // SAFETY: j + 16 <= (gi + 1) * g <= k: inside row r and x[i].
                let wv = unsafe { I8s::load(w.add(r * k + j)) };
                for i in 0..MX {
                    acc[i][r] =
                        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                        _mm512_fmadd_ps(wv, unsafe { _mm512_loadu_ps(x[i].add(j)) }, acc[i][r]);
                }
            }
            if k < PF_MAX_ROW_BYTES {
                prefetch(next.wrapping_add(j * RR), RR * 16);
            }
            j += 16;
        }
        for r in 0..RR {
            // SAFETY: r * ng + gi < RR * ng.
            let sv = _mm512_set1_ps(unsafe { *s.add(r * ng + gi) });
            for i in 0..MX {
                tot[i][r] = _mm512_fmadd_ps(acc[i][r], sv, tot[i][r]);
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = _mm512_reduce_add_ps(tot[i][r]);
        }
    }
    out
}

/// Per-channel int4 (unscaled): `Σ_j q[r][j] x_i[j]`, `k % 32 == 0`.
///
/// # Safety
/// Each `x[i]..x[i]+k` and `w..w+RR*k/2` readable; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_i4<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    w: *const u8,
) -> [[f32; RR]; MX] {
    let lut = i4_lut();
    let next = w.wrapping_add(PF_BLOCKS * RR * k / 2);
    let mut a0 = [[_mm512_setzero_ps(); RR]; MX];
    let mut a1 = [[_mm512_setzero_ps(); RR]; MX];
    for b in 0..k / 32 {
        if k / 2 < PF_MAX_ROW_BYTES {
            prefetch(next.wrapping_add(16 * b * RR), 16 * RR);
        }
        // SAFETY: block b < k / 32: inside every x[i].
        let xv = unsafe { load_x_block(x, b) };
        for r in 0..RR {
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let (lo, hi) = unsafe { load_i4_block(w.add(r * k / 2 + 16 * b), lut) };
            for i in 0..MX {
                a0[i][r] = _mm512_fmadd_ps(lo, xv[i][0], a0[i][r]);
                a1[i][r] = _mm512_fmadd_ps(hi, xv[i][1], a1[i][r]);
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = _mm512_reduce_add_ps(_mm512_add_ps(a0[i][r], a1[i][r]));
        }
    }
    out
}

/// Group-wise int4, `g % 32 == 0`. One accumulator per (row, x row) and
/// group, to fit `RR = 4, MX = 2` in the 32 vector registers; with `g = 32`
/// the block's weights are scaled instead and added straight into the sums.
///
/// # Safety
/// Each `x[i]..x[i]+k`, `w..w+RR*k/2` and `s..s+RR*(k/g)` (scales as f32)
/// readable; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_i4g<const RR: usize, const MX: usize>(
    x: [*const f32; MX],
    k: usize,
    g: usize,
    w: *const u8,
    s: *const f32,
) -> [[f32; RR]; MX] {
    let lut = i4_lut();
    let ng = k / g;
    let next = w.wrapping_add(PF_BLOCKS * RR * k / 2);
    let mut tot = [[_mm512_setzero_ps(); RR]; MX];
    if g == 32 {
        // One block per group: the weights are scaled once, then go
        // straight into the sums of every activation row (2 FMAs per row
        // and block, against 3 for per-group partial sums). For every MX,
        // so that a row's bits do not depend on the batch (test
        // rows_do_not_depend_on_the_batch), although one row pays a
        // multiply more per block than it saves (AVX-512 without VNNI
        // decodes int4-g32 here; with VNNI one row is fixed point). Zen 4, 2
        // threads, 5 rows (int4-g32 beams), alternating: criterion 2560²
        // 5.76–5.94 GiB/s against 3.33–4.37; `avblip bench` OPT-2.7B,
        // 5 beams, 2.63 / 2.89 / 3.63 tok/s against 2.07 / 2.20 / 2.62.
        for b in 0..ng {
            if k / 2 < PF_MAX_ROW_BYTES {
                prefetch(next.wrapping_add(16 * b * RR), 16 * RR);
            }
            // SAFETY: block b < k / 32: inside every x[i].
            let xv = unsafe { load_x_block(x, b) };
            for r in 0..RR {
                // SAFETY: block b of row r < RR, and its scale (r * ng + b < RR * ng).
                let (lo, hi, sv) = unsafe {
                    let (lo, hi) = load_i4_block(w.add(r * k / 2 + 16 * b), lut);
                    (lo, hi, _mm512_set1_ps(*s.add(r * ng + b)))
                };
                let (lo, hi) = (_mm512_mul_ps(lo, sv), _mm512_mul_ps(hi, sv));
                for i in 0..MX {
                    tot[i][r] = _mm512_fmadd_ps(lo, xv[i][0], tot[i][r]);
                    tot[i][r] = _mm512_fmadd_ps(hi, xv[i][1], tot[i][r]);
                }
            }
        }
    } else {
        for gi in 0..ng {
            let mut acc = [[_mm512_setzero_ps(); RR]; MX];
            for b in gi * g / 32..(gi + 1) * g / 32 {
                if k / 2 < PF_MAX_ROW_BYTES {
                    prefetch(next.wrapping_add(16 * b * RR), 16 * RR);
                }
                // SAFETY: block b < k / 32: inside every x[i].
                let xv = unsafe { load_x_block(x, b) };
                for r in 0..RR {
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    let (lo, hi) = unsafe { load_i4_block(w.add(r * k / 2 + 16 * b), lut) };
                    for i in 0..MX {
                        acc[i][r] = _mm512_fmadd_ps(lo, xv[i][0], acc[i][r]);
                        acc[i][r] = _mm512_fmadd_ps(hi, xv[i][1], acc[i][r]);
                    }
                }
            }
            for r in 0..RR {
                // SAFETY: r * ng + gi < RR * ng.
                let sv = _mm512_set1_ps(unsafe { *s.add(r * ng + gi) });
                for i in 0..MX {
                    tot[i][r] = _mm512_fmadd_ps(acc[i][r], sv, tot[i][r]);
                }
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = _mm512_reduce_add_ps(tot[i][r]);
        }
    }
    out
}

/// Activation rows handled together, at most: weights are widened once per
/// group of rows. Five covers the default beam count in one pass over the
/// weights (a beam step then costs the FMAs, not the widening, five times).
const MX_MAX: usize = 6;

/// Weight rows per block for `mx` activation rows: the `2·mx·rb`
/// accumulators, `2·mx` activation vectors and two weight vectors of
/// [`dot_rows`] must fit in the 32 vector registers. Every row's arithmetic
/// is the same whatever the block (each row has its own accumulators), so
/// results do not depend on `m` or on how rows are grouped.
const fn block_rows(mx: usize) -> usize {
    if mx <= 2 { R } else { 2 }
}

/// For the `MX` output rows `outs`, runs `$body` (which yields
/// `[[f32; RR]; MX]` for weight rows `r0..r0+RR`) on blocks of `$rb` rows,
/// then of 1 row.
macro_rules! for_row_blocks {
    ($outs:expr, $mx:ident, $rb:expr, |$r0:ident, $rr:ident| $body:expr) => {{
        let outs: &mut [&mut [f32]; $mx] = $outs;
        let n = outs[0].len();
        let mut $r0 = 0;
        while $r0 + $rb <= n {
            const $rr: usize = $rb;
            let v: [[f32; $rr]; $mx] = $body;
            for i in 0..$mx {
                outs[i][$r0..$r0 + $rr].copy_from_slice(&v[i]);
            }
            $r0 += $rr;
        }
        while $r0 < n {
            const $rr: usize = 1;
            let v: [[f32; 1]; $mx] = $body;
            for i in 0..$mx {
                outs[i][$r0] = v[i][0];
            }
            $r0 += 1;
        }
    }};
}

/// The per-format kernels over the rows of `$w`, in blocks of `$rb` rows.
macro_rules! gemv_rows {
    ($w:expr, $x:expr, $k:expr, $sf:expr, $outs:expr, $mx:ident, $rb:expr) => {{
        let (x, k, sf) = ($x, $k, $sf);
        // SAFETY (every call below): the caller's `_isa` proves the target
        // features; its `check_rows` bounds every weight/scale pointer to `n`
        // rows and guarantees the group rules each kernel relies on.
        match $w {
            Rows::F32(d) => for_row_blocks!($outs, $mx, $rb, |r0, RR| {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                unsafe { dot_rows::<F32s, RR, $mx>(x, k, d.as_ptr().add(r0 * k)) }
            }),
            Rows::F16(d) => for_row_blocks!($outs, $mx, $rb, |r0, RR| {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                unsafe { dot_rows::<F16s, RR, $mx>(x, k, d.as_ptr().add(r0 * k)) }
            }),
            Rows::BF16(d) => for_row_blocks!($outs, $mx, $rb, |r0, RR| {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                unsafe { dot_rows::<BF16s, RR, $mx>(x, k, d.as_ptr().add(r0 * k)) }
            }),
            Rows::I8(q, s) => for_row_blocks!($outs, $mx, $rb, |r0, RR| {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                let v = unsafe { dot_rows::<I8s, RR, $mx>(x, k, q.as_ptr().add(r0 * k)) };
                v.map(|vi| core::array::from_fn(|r| vi[r] * s[r0 + r]))
            }),
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            Rows::I8G(q, _, g) => for_row_blocks!($outs, $mx, $rb, |r0, RR| unsafe {
                dot_rows_i8g::<RR, $mx>(x, k, g, q.as_ptr().add(r0 * k), sf.as_ptr().add(r0 * (k / g)))
            }),
            Rows::I4(q, s) => for_row_blocks!($outs, $mx, $rb, |r0, RR| {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                let v = unsafe { dot_rows_i4::<RR, $mx>(x, k, q.as_ptr().add(r0 * k / 2)) };
                v.map(|vi| core::array::from_fn(|r| vi[r] * s[r0 + r]))
            }),
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            Rows::I4G(q, _, g) => for_row_blocks!($outs, $mx, $rb, |r0, RR| unsafe {
                dot_rows_i4g::<RR, $mx>(x, k, g, q.as_ptr().add(r0 * k / 2), sf.as_ptr().add(r0 * (k / g)))
            }),
        }
    }};
}

/// `outs[i][r] = W[r] · x_i` for `MX` activation rows.
///
/// # Safety
/// Each `x[i]..x[i]+k` readable, every `outs[i]` as long as `outs[0]`,
/// `check_rows(k, w, outs[0].len())` passed, and for group schemes `sf`
/// holds the group scales of those rows as f32.
unsafe fn gemv_mx<const MX: usize>(
    _isa: Avx512Isa,
    x: [*const f32; MX],
    k: usize,
    w: Rows<'_>,
    sf: &[f32],
    outs: &mut [&mut [f32]; MX],
) {
    // `block_rows(MX)` as literals: a const item cannot name the generic `MX`.
    if block_rows(MX) == R { gemv_rows!(w, x, k, sf, outs, MX, R) } else { gemv_rows!(w, x, k, sf, outs, MX, 2) }
}

/// `out[i][r] = W[r] · x[i*k..(i+1)*k]` for every row `r` in `w` and every
/// activation row `i < out.len()`. Activation rows go in pairs, then one.
///
/// # Panics
/// If `x` is shorter than `out.len()` rows, the output rows differ in
/// length, or `w` holds fewer rows than they ask for.
pub(super) fn gemv(isa: Avx512Isa, x: &[f32], k: usize, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let m = out.len();
    if m == 0 {
        return;
    }
    let n = out[0].len();
    assert!(x.len() >= m * k, "gemv: x has {} values for {m} rows of k = {k}", x.len());
    assert!(out.iter().all(|o| o.len() == n), "gemv: output rows differ in length");
    super::check_rows(k, w, n);
    // Group scales as f32, once per call (F16C, via `half`): the kernels
    // then broadcast them straight from memory, which costs no ALU uops
    // (an f16 broadcast + convert per group costs int4-g32 about 30%).
    SCALES.with_borrow_mut(|sf| {
        sf.clear();
        if let Rows::I8G(_, s, g) | Rows::I4G(_, s, g) = w {
            let s: &[half::f16] = s[..n * (k / g)].reinterpret_cast();
            sf.resize(s.len(), 0.0);
            s.convert_to_f32_slice(sf);
        }
        let sf: &[f32] = sf;
        let mut i = 0;
        while i < m {
            let mx = (m - i).min(MX_MAX);
            // SAFETY: rows i..i+mx of x hold k values each; output lengths,
            // `check_rows` and the f32 scales checked above.
            unsafe {
                match mx {
                    1 => gemv_group::<1>(isa, &x[i * k..], k, w, sf, &mut out[i..i + mx]),
                    2 => gemv_group::<2>(isa, &x[i * k..], k, w, sf, &mut out[i..i + mx]),
                    3 => gemv_group::<3>(isa, &x[i * k..], k, w, sf, &mut out[i..i + mx]),
                    4 => gemv_group::<4>(isa, &x[i * k..], k, w, sf, &mut out[i..i + mx]),
                    5 => gemv_group::<5>(isa, &x[i * k..], k, w, sf, &mut out[i..i + mx]),
                    _ => gemv_group::<MX_MAX>(isa, &x[i * k..], k, w, sf, &mut out[i..i + mx]),
                }
            }
            i += mx;
        }
    });
}

/// [`gemv_mx`] for the first `MX` rows of `x` into `out` (`MX` rows).
///
/// # Safety
/// As [`gemv_mx`]: `x` holds `MX` rows of `k` values, `out.len() == MX`.
unsafe fn gemv_group<const MX: usize>(
    isa: Avx512Isa,
    x: &[f32],
    k: usize,
    w: Rows<'_>,
    sf: &[f32],
    out: &mut [&mut [f32]],
) {
    let xs: [*const f32; MX] = core::array::from_fn(|i| x[i * k..].as_ptr());
    let mut outs: [&mut [f32]; MX] = {
        let mut it = out.iter_mut();
        core::array::from_fn(|_| &mut **it.next().expect("MX rows"))
    };
    // SAFETY: forwarded from the caller.
    unsafe { gemv_mx::<MX>(isa, xs, k, w, sf, &mut outs) }
}

thread_local! {
    /// Per-thread f32 copy of the current task's group scales.
    static SCALES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// `dst[j..] = L(w[j..]) · scale`, `len` values (`scale = None`: no multiply).
///
/// # Safety
/// `w..w+len` readable, `dst..dst+len` writable; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn dequant_run<L: Load16>(w: *const L::Elem, len: usize, scale: Option<__m512>, dst: *mut f32) {
    let mut j = 0;
    // SAFETY (loads and stores): j + 16 <= len, or the masked tail of
    // `len - j` lanes.
    while j + 16 <= len {
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        let mut v = unsafe { L::load(w.add(j)) };
        if let Some(s) = scale {
            v = _mm512_mul_ps(v, s);
        }
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { _mm512_storeu_ps(dst.add(j), v) };
        j += 16;
    }
    if j < len {
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        let mut v = unsafe { L::load_tail(w.add(j), len - j) };
        if let Some(s) = scale {
            v = _mm512_mul_ps(v, s);
        }
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { _mm512_mask_storeu_ps(dst.add(j), tail_mask(len - j), v) };
    }
}

/// Dequantizes every row of `w` into `dst` (`rows × k`), bit-identical to
/// the scalar twin (one f32 multiply per weight).
///
/// # Safety
/// `check_rows(k, w, dst.len() / k)` passed; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
unsafe fn dequant_impl(k: usize, w: Rows<'_>, dst: &mut [f32]) {
    if k == 0 {
        return;
    }
    let n = dst.len() / k;
    let lut = i4_lut();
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
            Rows::I8(q, s) => unsafe { dequant_run::<I8s>(q.as_ptr().add(r * k), k, Some(_mm512_set1_ps(s[r])), d) },
            Rows::I8G(q, s, g) => {
                for gi in 0..k / g {
                    let sv = splat_f16(s[r * (k / g) + gi]);
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    unsafe { dequant_run::<I8s>(q.as_ptr().add(r * k + gi * g), g, Some(sv), d.add(gi * g)) }
                }
            }
            Rows::I4(q, s) => {
                for b in 0..k / 32 {
                    let sv = _mm512_set1_ps(s[r]);
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    unsafe { dequant_i4_block(q.as_ptr().add(r * k / 2 + 16 * b), lut, sv, d.add(32 * b)) }
                }
            }
            Rows::I4G(q, s, g) => {
                for b in 0..k / 32 {
                    let sv = splat_f16(s[r * (k / g) + 32 * b / g]);
                    // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                    unsafe { dequant_i4_block(q.as_ptr().add(r * k / 2 + 16 * b), lut, sv, d.add(32 * b)) }
                }
            }
        }
    }
}

/// `dst[0..32] = unpack(p[0..16]) · scale`.
///
/// # Safety
/// `p..p+16` readable, `dst..dst+32` writable; features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
#[inline]
unsafe fn dequant_i4_block(p: *const u8, lut: __m512, scale: __m512, dst: *mut f32) {
    // SAFETY: as the caller guarantees.
    unsafe {
        let (lo, hi) = load_i4_block(p, lut);
        _mm512_storeu_ps(dst, _mm512_mul_ps(lo, scale));
        _mm512_storeu_ps(dst.add(16), _mm512_mul_ps(hi, scale));
    }
}

/// Dequantizes `dst.len() / k` rows of `w` into `dst`.
///
/// # Panics
/// If `w` holds fewer rows than `dst` asks for, or the int layout rules
/// (`g % 16`, `k % 32`, ...) are broken.
pub(super) fn dequant(_isa: Avx512Isa, k: usize, w: Rows<'_>, dst: &mut [f32]) {
    if k == 0 {
        return;
    }
    assert!(dst.len().is_multiple_of(k));
    super::check_rows(k, w, dst.len() / k);
    // SAFETY: `_isa` proves the target features; `check_rows` passed.
    unsafe { dequant_impl(k, w, dst) }
}

/// How far ahead of each weight row [`dot_rows_vnni`] prefetches (bytes).
/// `quickbench_dram`, one run: none 16–18 GB/s, 1 KB 19–22, 2–4 KB 19–24.
const VNNI_PF_BYTES: usize = 2048;
/// A second prefetch of [`dot_rows_vnni`] and the int4 kernel, into L2
/// (`prefetcht1`), this far ahead. The likely reason it helps (this VM has
/// no counters to confirm it): each L1 prefetch holds one of a core's ~16
/// line-fill buffers, too few lines in flight to cover DRAM latency, while
/// L2 prefetches queue in the L2's larger miss queue.
///
/// Measured, OPT-2.7B greedy decode (`avblip bench`, 2 threads, alternating
/// runs):
/// * Sapphire Rapids, medians of 6: none against 4 KB, int8 7.12 → 8.47
///   tok/s, int4-g32 7.60 → 8.43 (of 5); 3 KB and 6 KB were no better than
///   4 KB; the same second prefetch in the beam tile loop gave nothing.
/// * AMD EPYC family 25 (Zen 4, 32 KB L1), three rounds: 4 KB against 8 KB,
///   int8 9.54 / 9.06 / 8.70 against 11.05 / 10.85 / 11.08 tok/s. Streaming
///   ~1 GB of one decode shape from DRAM, interleaved in one process
///   (medians of 9, GB/s, 4 KB → 8 KB): 2560² 26.6 → 32.4 and 24.6 → 33.4,
///   10240×2560 25.4 → 29.4 and 22.4 → 25.3, 2560×10240 20.8 → 22.8 and
///   20.5 → 21.7; 12 and 16 KB measured as 8 KB. 8 KB was not measured on
///   Sapphire Rapids or Zen 5.
const VNNI_PF_L2_BYTES: usize = 8192;
/// [`VNNI_PF_L2_BYTES`] of the int4 pair kernel, whose two rows advance
/// together: 8 KB, twice the one-row distance it was measured with (4 KB).
/// Zen 4 did not tell 8 KB from 16 KB (three alternating rounds: 8.01 /
/// 10.42 / 11.09 against 9.73 / 11.58 / 7.62 tok/s).
const I4_PF_L2_BYTES: usize = 8192;

/// VNNI fixed-point int8 GEMV (see `fixed.rs`): for `RR` weight rows of
/// stride `k` and `MX` activation rows (digit planes at `d[i]`, plane
/// stride `kp`), the per-digit sums `[i][r][digit]`. The weight tail
/// (`k % 64`) is a masked load; the digit planes are zero-padded to `kp`.
///
/// # Safety
/// `w..w+RR*k` readable, each `d[i]..d[i]+DIGITS*kp` readable, `k <= kp`,
/// `kp % 64 == 0`; AVX-512 F/BW and VNNI present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_vnni<const RR: usize, const MX: usize>(
    d: [*const u8; MX],
    kp: usize,
    k: usize,
    w: *const i8,
) -> [[[i32; DIGITS]; RR]; MX] {
    let mut acc = [[[_mm512_setzero_si512(); DIGITS]; RR]; MX];
    let ahead = w.cast::<u8>().wrapping_add(VNNI_PF_BYTES);
    let ahead2 = w.cast::<u8>().wrapping_add(VNNI_PF_L2_BYTES);
    let mut j = 0;
    while j + 64 <= k {
        // SAFETY: j + 64 <= k <= kp; as the caller guarantees.
        unsafe { vnni_step(&mut acc, d, kp, w, k, j, None) };
        for r in 0..RR {
            // A prefetch is a hint: it never faults, any address is fine.
            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(r * k + j).cast());
            _mm_prefetch::<_MM_HINT_T1>(ahead2.wrapping_add(r * k + j).cast());
        }
        j += 64;
    }
    if j < k {
        // SAFETY: the mask covers bytes j..k of each row; j < k <= kp.
        unsafe { vnni_step(&mut acc, d, kp, w, k, j, Some(u64::MAX >> (64 - (k - j)))) };
    }
    // Plain loops: a closure here would not inherit the target features.
    let mut out = [[[0; DIGITS]; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            for t in 0..DIGITS {
                out[i][r][t] = _mm512_reduce_add_epi32(acc[i][r][t]);
            }
        }
    }
    out
}

/// One 64-byte step of [`dot_rows_vnni`] at `j`: `mask` (the tail) selects
/// the weight bytes to read.
///
/// # Safety
/// As [`dot_rows_vnni`], and `j + 64 <= kp`; without a mask `j + 64 <= k`,
/// with one only the bytes of `j..k` selected.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
#[inline]
unsafe fn vnni_step<const RR: usize, const MX: usize>(
    acc: &mut [[[__m512i; DIGITS]; RR]; MX],
    d: [*const u8; MX],
    kp: usize,
    w: *const i8,
    k: usize,
    j: usize,
    mask: Option<__mmask64>,
) {
    let bias = _mm512_set1_epi8(i8::MIN);
    let mut wv = [_mm512_setzero_si512(); RR];
    for (r, v) in wv.iter_mut().enumerate() {
        // SAFETY: row r's bytes j..j+64 (or the masked ones below k) exist.
        let p = unsafe { w.add(r * k + j) };
        *v = match mask {
            // SAFETY: see above.
            None => unsafe { _mm512_loadu_si512(p.cast()) },
            // SAFETY: see above; masked-off bytes are not read.
            Some(mk) => unsafe { _mm512_maskz_loadu_epi8(mk, p) },
        };
    }
    let mut wu = [_mm512_setzero_si512(); RR];
    for r in 0..RR {
        wu[r] = _mm512_xor_si512(wv[r], bias); // q + 128 as u8
    }
    // Each activation row's three digit vectors are loaded once per step
    // and used for all RR weight rows; loading them next to their use keeps
    // the accumulators in registers.
    for i in 0..MX {
        // SAFETY: j + 64 <= kp: inside row i's digit planes.
        let (d0, d1, d2) = unsafe {
            let p = d[i].add(j);
            (
                _mm512_loadu_si512(p.cast()),
                _mm512_loadu_si512(p.add(kp).cast()),
                _mm512_loadu_si512(p.add(2 * kp).cast()),
            )
        };
        for r in 0..RR {
            acc[i][r][0] = _mm512_dpbusd_epi32(acc[i][r][0], d0, wv[r]);
            acc[i][r][1] = _mm512_dpbusd_epi32(acc[i][r][1], d1, wv[r]);
            acc[i][r][2] = _mm512_dpbusd_epi32(acc[i][r][2], wu[r], d2);
        }
    }
}

/// Activation rows per VNNI pass over a task's weights (the caller sends
/// at most `fixed::MAX_M`; more go in passes of this many, reading the
/// task's weights again from L2).
const VNNI_MX_MAX: usize = 2;

/// Weight rows per VNNI block for `mx` activation rows: `3 · mx · rb`
/// accumulators, `2 · rb` weight vectors and 3 digit vectors fit the 32
/// registers. One row at a time for greedy decode: a task's rows are then
/// one sequential stream, which with [`VNNI_PF_BYTES`] of software prefetch
/// measured faster than 4 or 8 interleaved rows (`quickbench_dram`,
/// 2560×2560 and 10240×2560: 19–23 vs 17–22 GB/s). Results do not depend on
/// it (the sums are exact integers).
const fn vnni_block_rows(mx: usize) -> usize {
    if mx == 2 { 3 } else { 1 }
}

/// [`gemv_fixed`] for `MX` activation rows starting at row `i0` of `xp`.
///
/// # Safety
/// `check_rows(k, w, n)` passed for `n = outs[0].len()` and every `outs[i]`
/// has that length; `i0 + MX <= xp.m()`; VNNI present.
unsafe fn gemv_fixed_mx<const MX: usize>(xp: &FixedX, i0: usize, q: &[i8], s: &[f32], outs: &mut [&mut [f32]; MX]) {
    let (k, kp) = (xp.k(), xp.kp());
    let d: [*const u8; MX] = core::array::from_fn(|i| xp.planes(i0 + i).as_ptr());
    let n = outs[0].len();
    let mut r0 = 0;
    macro_rules! block {
        ($rb:expr) => {
            while n - r0 >= $rb {
                // SAFETY: rows r0..r0+$rb < n of `q` hold k weights each
                // (`check_rows`); the planes and VNNI as the caller guarantees.
                let v = unsafe { dot_rows_vnni::<{ $rb }, MX>(d, kp, k, q.as_ptr().add(r0 * k)) };
                for i in 0..MX {
                    for r in 0..$rb {
                        outs[i][r0 + r] = xp.finish(i0 + i, xp.combine(i0 + i, v[i][r]), s[r0 + r]);
                    }
                }
                r0 += $rb;
            }
        };
    }
    if vnni_block_rows(MX) == 3 {
        block!(3);
    }
    block!(1);
}

/// `out[i][r] = W[r] · x_i` for per-channel int8 rows `w` and the
/// fixed-point activations `xp` (`out.len() == xp.m()`), with `vpdpbusd`.
/// Bit-identical to `fixed::gemv_i8`.
///
/// # Panics
/// If the CPU lacks VNNI, `w` is not per-channel int8, or the shapes do
/// not match (as [`gemv`]).
pub(super) fn gemv_fixed(isa: Avx512Isa, xp: &FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    assert!(isa.vnni, "gemv_fixed: the CPU has no AVX-512 VNNI");
    let Rows::I8(q, s) = w else { panic!("gemv_fixed: per-channel int8 weights only") };
    let (m, k) = (out.len(), xp.k());
    super::check_fixed_shapes(out, xp.m(), k, w);
    if m == 0 {
        return;
    }
    if let Some(TileDigits::Dense(b)) = xp.tile_digits() {
        assert!(k.is_multiple_of(64) && b.len() == (3 * m).div_ceil(16) * 4 * k, "gemv_fixed: dense digit layout");
        // SAFETY: `check_rows` passed for n rows, the layout asserted, `isa.vnni` holds.
        return unsafe { gemv_dense(xp, b, q, s, out) };
    }
    if let Some(TileDigits::Fused(b)) = xp.tile_digits() {
        assert!(m <= FUSED_MAX_M && k.is_multiple_of(64) && b.len() == 4 * k, "gemv_fixed: fused digit layout");
        // SAFETY: `check_rows` passed for n rows, the layout asserted, `isa.vnni` holds.
        return unsafe { gemv_fused(xp, b, q, s, out) };
    }
    let mut i = 0;
    while i < m {
        let mx = (m - i).min(VNNI_MX_MAX);
        macro_rules! group {
            ($mx:literal) => {{
                let mut it = out[i..i + $mx].iter_mut();
                let mut outs: [&mut [f32]; $mx] = core::array::from_fn(|_| &mut **it.next().expect("rows"));
                // SAFETY: `check_rows` passed for n rows, all outputs have n
                // values, rows i..i+mx exist in `xp`, and `isa.vnni` holds.
                unsafe { gemv_fixed_mx::<$mx>(xp, i, q, s, &mut outs) }
            }};
        }
        match mx {
            1 => group!(1),
            _ => group!(2),
        }
        i += mx;
    }
}

/// Weight rows per block of [`dot_rows_fused`]: independent accumulators
/// (one `vpdpbusd` chain each) to cover the instruction's latency.
const FUSED_RB: usize = 16;
/// Prefetch distance of [`dot_rows_fused`] in each of its rows.
const FUSED_PF_BYTES: usize = 256;

/// [`gemv_fused`] for `RB` weight rows of stride `k` (`steps = k / 64`):
/// per row, the 16 lane sums of [`TileDigits::Fused`] (column `d·m + i`
/// is digit `d` of activation row `i`, column `3m` is `128 · Σ q`). Each
/// step loads the 16 fused digit vectors once (tile row `t` holds the 4
/// digits of `k = 64c + 4t ..+ 4` of every column) and, per weight row,
/// multiplies vector `t` with the row's 4 weights of that quad broadcast
/// to all lanes: `vpdpbusd` adds `Σ_{j<4} digit[j] · q[j]` to every
/// column, the weights as the signed operand.
///
/// Prefetch: each row [`FUSED_PF_BYTES`] ahead into L1, and for `RB > 1`
/// the next block of `RB` rows (`RB` lines per step, in address order) into
/// L2. Without the second, on Zen 4 the 16 row streams kept the kernel at
/// 55–67 % of one `vpdpbusd` per cycle when the weights came from DRAM
/// (91–102 % from L3), although one row streams 2–3 times the bytes it
/// needs. Measured on Zen 4, 2 threads, one binary with the next-block
/// prefetch switched, alternating: `avblip bench` OPT-2.7B int8, 5 beams,
/// 5.93 6.27 6.78 6.89 6.22 6.58 against 5.69 5.77 5.86 6.29 5.77 6.03
/// tok/s; criterion qformer-int8 47.8 43.0 42.6 against 52.6 46.3 54.3 ms;
/// a 64-token prefill 1.505 1.437 1.348 against 1.524 1.566 1.526 s.
///
/// # Safety
/// `w..w + RB·k` and `b..b + 256·steps` readable, `steps · 64 == k`;
/// AVX-512 F/BW and VNNI present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
#[inline]
unsafe fn dot_rows_fused<const RB: usize>(b: *const u32, steps: usize, k: usize, w: *const i8) -> [[i32; 16]; RB] {
    let mut acc = [_mm512_setzero_si512(); RB];
    for c in 0..steps {
        for t in 0..16 {
            // SAFETY: step c's tile row t (16 u32) is inside `b`.
            let bv = unsafe { _mm512_loadu_si512(b.add(256 * c + 16 * t).cast()) };
            for (r, a) in acc.iter_mut().enumerate() {
                // SAFETY: bytes 64c + 4t .. +4 of row r < RB exist (64 · steps == k).
                let quad = unsafe { w.add(r * k + 64 * c + 4 * t).cast::<i32>().read_unaligned() };
                *a = _mm512_dpbusd_epi32(*a, bv, _mm512_set1_epi32(quad));
            }
        }
        for r in 0..RB {
            // A prefetch is a hint: it never faults, any address is fine.
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(r * k + 64 * c + FUSED_PF_BYTES).cast());
        }
        if RB > 1 {
            // The next block (rows RB..2RB) into L2, in address order: RB
            // lines per step cover it by this block's end.
            for j in 0..RB {
                _mm_prefetch::<_MM_HINT_T1>(w.wrapping_add(RB * k + (c * RB + j) * 64).cast());
            }
        }
    }
    let mut out = [[0; 16]; RB];
    for (o, a) in out.iter_mut().zip(acc) {
        // SAFETY: `o` is 16 i32 = 64 bytes.
        unsafe { _mm512_storeu_si512(o.as_mut_ptr().cast(), a) };
    }
    out
}

/// Transposes a 16×16 matrix of 32-bit lanes held as 16 row vectors, in
/// place: 32-bit, then 64-bit unpacks within 128-bit lanes, then two
/// rounds of 128-bit lane shuffles (64 shuffles, no index tables). Shared
/// by the fused-digit kernels here and the AMX packings.
///
/// Against the `vpermt2d` butterfly it replaced (the AMX file's, 4 stages
/// of 16 with index tables), criterion qformer-int8 on Zen 4, alternating:
/// 52.4 59.3 50.7 53.1 ms against 54.7 59.4 54.3 55.8 ms.
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) fn transpose16(r: &mut [__m512i; 16]) {
    // t[2j], t[2j+1]: rows 2j and 2j+1 interleaved; per 128-bit lane L,
    // columns 4L, 4L+1 (lo) and 4L+2, 4L+3 (hi).
    let t: [__m512i; 16] = core::array::from_fn(|i| {
        let (a, b) = (r[i & !1], r[i | 1]);
        if i % 2 == 0 { _mm512_unpacklo_epi32(a, b) } else { _mm512_unpackhi_epi32(a, b) }
    });
    // u[4j+q]: lane L holds rows 4j..4j+4 of column 4L + q.
    let u: [__m512i; 16] = core::array::from_fn(|i| {
        let (j, q) = (i / 4, i % 4);
        let (a, b) = (t[4 * j + q / 2], t[4 * j + 2 + q / 2]);
        if q % 2 == 0 { _mm512_unpacklo_epi64(a, b) } else { _mm512_unpackhi_epi64(a, b) }
    });
    // Column 4L + q: lane L of u[q], u[4 + q], u[8 + q], u[12 + q].
    for q in 0..4 {
        let v0 = _mm512_shuffle_i32x4::<0x44>(u[q], u[4 + q]);
        let v1 = _mm512_shuffle_i32x4::<0xEE>(u[q], u[4 + q]);
        let v2 = _mm512_shuffle_i32x4::<0x44>(u[8 + q], u[12 + q]);
        let v3 = _mm512_shuffle_i32x4::<0xEE>(u[8 + q], u[12 + q]);
        r[q] = _mm512_shuffle_i32x4::<0x88>(v0, v2);
        r[4 + q] = _mm512_shuffle_i32x4::<0xDD>(v0, v2);
        r[8 + q] = _mm512_shuffle_i32x4::<0x88>(v1, v3);
        r[12 + q] = _mm512_shuffle_i32x4::<0xDD>(v1, v3);
    }
}

/// `fixed::fuse_columns` for planes of `k % 64 == 0` bytes: per 64-wide
/// step, the plane vectors (those from `top` on made unsigned, `xor
/// 0x80`), the constant column `0x80808080` if `constant`, and zero
/// columns are the 16 rows of a [`transpose16`], whose columns are the
/// step's 16 tile rows. The same bytes as the scalar loop (tested), which
/// wrote 4 bytes per store: that loop was 2.2 % of the int8 Q-former's
/// samples, on the thread that packs while the other waits.
///
/// # Panics
/// If `src` holds more than 16 planes (15 with `constant`), `top` is past
/// them, or a plane is not `b.len() / 4` bytes, a multiple of 64.
pub(super) fn fuse_columns(_isa: Avx512Isa, src: &[&[u8]], top: usize, constant: bool, b: &mut [u32]) {
    let (cols, k) = (src.len(), b.len() / 4);
    assert!(
        cols + usize::from(constant) <= 16 && top <= cols && k.is_multiple_of(64),
        "fuse_columns: {cols} planes of {k}"
    );
    assert!(src.iter().all(|p| p.len() == k), "fuse_columns: planes of {k} bytes");
    // SAFETY: the token proves AVX-512 F; the loads stay in the planes
    // (64c + 64 <= k) and the stores in `b` (256c + 256 <= 4k).
    unsafe { fuse_columns_avx512(src, top, constant, b) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
unsafe fn fuse_columns_avx512(src: &[&[u8]], top: usize, constant: bool, b: &mut [u32]) {
    let (cols, k) = (src.len(), b.len() / 4);
    let (flip, zero) = (_mm512_set1_epi32(0x8080_8080u32 as i32), _mm512_setzero_si512());
    for c in 0..k / 64 {
        let mut rows: [__m512i; 16] = core::array::from_fn(|j| match j {
            _ if j < cols => {
                // SAFETY: bytes 64c..64c + 64 of plane j exist (the caller's checks).
                let v = unsafe { _mm512_loadu_si512(src[j].as_ptr().add(64 * c).cast()) };
                if j >= top { _mm512_xor_si512(v, flip) } else { v }
            }
            _ if j == cols && constant => flip,
            _ => zero,
        });
        transpose16(&mut rows);
        for (t, v) in rows.into_iter().enumerate() {
            // SAFETY: tile row 16c + t is b[256c + 16t ..+ 16].
            unsafe { _mm512_storeu_si512(b.as_mut_ptr().add(256 * c + 16 * t).cast(), v) };
        }
    }
}

/// The outputs of 16 weight rows (`r0..r0 + 16`, scales `ws`) from their
/// fused lane sums: transposed ([`transpose16`]) so that each of the
/// `3m + 1` columns holds its 16 rows, then per activation row `i`, 8 rows
/// per vector, `dot = d₀ + 2⁸ d₁ + 2¹⁶ (d₂ − offset)` and `(dot · s_i) · ws`
/// in f64, rounded to f32: `FixedX::finish` of the same integer. Every term
/// and partial sum is an integer below 2⁵³, so summing them in f64 is exact
/// and equals `dot as f64`; `d₂ − offset = Σ q · d₂` fits an i32.
///
/// Measured: the scalar loop it replaced was 9 % of the int8 Q-former's
/// samples; the Q-former (criterion) went from 42.8 to 34–37 ms (Zen 5).
/// Gathering the columns (`vpgatherdd`, 3m + 1 per call) instead of the
/// transpose: 5.8 % of criterion qformer-int8's samples on Zen 4 (2.2 %
/// with it), against 40 % in the fused kernel.
///
/// # Safety
/// `out[i][r0..r0 + 16]` exist for every `i < out.len() <= FUSED_MAX_M`;
/// `ws.len() == 16`; AVX-512 F present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
unsafe fn finish16(xp: &FixedX, sums: &[[i32; 16]; 16], ws: &[f32], out: &mut [&mut [f32]], r0: usize) {
    let mut cols = [_mm512_setzero_si512(); 16];
    // SAFETY: the same contract.
    unsafe { transpose_sums(sums, &mut cols) };
    let offset = cols[3 * out.len()];
    // SAFETY: the same contract.
    unsafe { finish_cols(xp, &cols, offset, ws, out, r0) }
}

/// `cols[c]` = column `c` of the 16 weight rows' lane sums `sums[r][c]`
/// (one [`transpose16`]).
///
/// # Safety
/// AVX-512 F present.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn transpose_sums(sums: &[[i32; 16]; 16], cols: &mut [__m512i; 16]) {
    for (c, r) in cols.iter_mut().zip(sums) {
        // SAFETY: each sums[r] is 16 i32 = 64 bytes.
        *c = unsafe { _mm512_loadu_si512(r.as_ptr().cast()) };
    }
    transpose16(cols);
}

/// The f64 arithmetic of [`finish16`] on the digit columns `cols` (column
/// `d·m + i` holds digit `d`'s sums of activation row `i` for the 16
/// weight rows) and `offset = 128 · Σ q` of each weight row.
///
/// # Safety
/// As [`finish16`], and `cols.len() >= 3 · out.len()`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma,f16c")]
unsafe fn finish_cols(xp: &FixedX, cols: &[__m512i], offset: __m512i, ws: &[f32], out: &mut [&mut [f32]], r0: usize) {
    let m = out.len();
    // SAFETY: ws holds 16 values.
    let w = unsafe {
        [_mm512_cvtps_pd(_mm256_loadu_ps(ws.as_ptr())), _mm512_cvtps_pd(_mm256_loadu_ps(ws.as_ptr().add(8)))]
    };
    for (i, o) in out.iter_mut().enumerate() {
        let (d0, d1) = (cols[i], cols[m + i]);
        let d2 = _mm512_sub_epi32(cols[2 * m + i], offset);
        let si = _mm512_set1_pd(xp.scale(i));
        for (h, wh) in w.iter().enumerate() {
            let half = |v: __m512i| {
                let v = if h == 0 { _mm512_castsi512_si256(v) } else { _mm512_extracti64x4_epi64::<1>(v) };
                _mm512_cvtepi32_pd(v)
            };
            let dot = _mm512_fmadd_pd(
                half(d2),
                _mm512_set1_pd(65536.0),
                _mm512_fmadd_pd(half(d1), _mm512_set1_pd(256.0), half(d0)),
            );
            let y = _mm512_cvtpd_ps(_mm512_mul_pd(_mm512_mul_pd(dot, si), *wh));
            // SAFETY: o[r0 + 8h .. + 8] exists (the caller's contract).
            unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(r0 + 8 * h), y) };
        }
    }
}

/// Output `r0` of every activation row from one weight row's lane sums
/// `t` (column `d·m + i`: digit `d` of row `i`) and its `offset = 128 · Σ
/// q`: `FixedX::finish` of `d₀ + 2⁸ d₁ + 2¹⁶ (d₂ − offset)`, the scalar
/// form of [`finish_cols`] for a lone last row.
fn finish_row(xp: &FixedX, t: &[i32], offset: i64, ws: f32, out: &mut [&mut [f32]], r0: usize) {
    let m = out.len();
    for (i, o) in out.iter_mut().enumerate() {
        let dot = i64::from(t[i]) + (i64::from(t[m + i]) << 8) + ((i64::from(t[2 * m + i]) - offset) << 16);
        o[r0] = xp.finish(i, dot, ws);
    }
}

/// `128 · Σ_j q[r][j]` of 16 weight rows of stride `k` (`steps = k / 64`),
/// one per lane: the constant column that [`TileDigits::Dense`] leaves
/// out, at one `vpdpbusd` (ones times the row) per 64 weights of a row,
/// 1/16 of a digit group.
///
/// # Safety
/// `w..w + 16·k` readable, `steps · 64 == k`; AVX-512 F/BW and VNNI present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn offsets16(w: *const i8, steps: usize, k: usize) -> __m512i {
    let ones = _mm512_set1_epi8(1);
    let mut acc = [_mm512_setzero_si512(); 16];
    for c in 0..steps {
        for (r, a) in acc.iter_mut().enumerate() {
            // SAFETY: bytes 64c..64c + 64 of row r < 16 exist.
            let v = unsafe { _mm512_loadu_si512(w.add(r * k + 64 * c).cast()) };
            *a = _mm512_dpbusd_epi32(*a, ones, v);
        }
    }
    transpose16(&mut acc);
    let sum = acc.iter().fold(_mm512_setzero_si512(), |s, &a| _mm512_add_epi32(s, a));
    _mm512_slli_epi32::<7>(sum)
}

/// From this `k` on, [`gemv_dense`] runs each digit group over all of a
/// task's 16-row blocks in turn (the group's `16k` bytes of digits then
/// stay in L2 while the task's weight rows stream past), below it each
/// block over all groups (its 16 weight rows in L1/L2, all groups'
/// digits streaming). Measured on Zen 4 (throttled to ~2.2 GHz, 2 threads,
/// the two orders alternating in one process, ratio of medians of 15 in
/// two runs, group-by-group over block-by-block time, m × n × k): 300 ×
/// 2560 × 10240 0.85 / 0.90, 32 × 768 × 3072 0.95 / 0.97; with k ≤ 2560
/// 0.96–1.07 (64 × 2560 × 2560 1.03 / 1.04, 300 × 2560 × 2560 1.04 / 1.07,
/// 32 × 3072 × 768 1.06 / 1.07).
const DENSE_GROUP_MAJOR_K: usize = 3072;

/// [`gemv_fixed`] for any `m > FUSED_MAX_M` activation rows (prompts and
/// the Q-former, `matmul.rs`) on [`TileDigits::Dense`] digits `b`: per 16
/// weight rows, every group's lane sums ([`dot_rows_fused`]), each weight
/// row's constant ([`offsets16`]), then [`finish_cols`] on all columns;
/// the loops in the order of [`DENSE_GROUP_MAJOR_K`]. The same exact
/// integers as the decode kernels, so every row has its decode bits.
///
/// # Safety
/// `check_rows(k, w, n)` passed for the output length `n`, `b` is the
/// dense layout of `xp` (`⌈3m / 16⌉` groups of `4k` u32, `k % 64 == 0`);
/// VNNI present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn gemv_dense(xp: &FixedX, b: &[u32], q: &[i8], s: &[f32], out: &mut [&mut [f32]]) {
    let (m, k, n) = (out.len(), xp.k(), out[0].len());
    let (steps, groups, blocks) = (k / 64, (3 * m).div_ceil(16), n / FUSED_RB);
    // Group g's columns of block bl (16 vectors of its 16 weight rows).
    let sum_group = |g: usize, bl: usize, cols: &mut [__m512i]| {
        // SAFETY: rows 16bl..16bl + 16 <= n hold k weights (`check_rows`),
        // group g's 4k u32 are in `b` (the caller's layout).
        let sums = unsafe {
            dot_rows_fused::<FUSED_RB>(b.as_ptr().add(g * 4 * k), steps, k, q.as_ptr().add(bl * FUSED_RB * k))
        };
        // SAFETY: AVX-512 F present.
        unsafe { transpose_sums(&sums, (&mut cols[16 * g..16 * g + 16]).try_into().expect("16 columns")) };
    };
    let mut finish_block = |bl: usize, cols: &[__m512i]| {
        let r0 = bl * FUSED_RB;
        // SAFETY: as above; rows r0..r0 + 16 of `s` and of every output row exist.
        unsafe {
            let offset = offsets16(q.as_ptr().add(r0 * k), steps, k);
            finish_cols(xp, cols, offset, &s[r0..r0 + FUSED_RB], out, r0);
        }
    };
    if k >= DENSE_GROUP_MAJOR_K {
        let mut cols = vec![_mm512_setzero_si512(); 16 * groups * blocks];
        for g in 0..groups {
            for (bl, cb) in cols.chunks_exact_mut(16 * groups).enumerate() {
                sum_group(g, bl, cb);
            }
        }
        for (bl, cb) in cols.chunks_exact(16 * groups).enumerate() {
            finish_block(bl, cb);
        }
    } else {
        let mut cols = vec![_mm512_setzero_si512(); 16 * groups];
        for bl in 0..blocks {
            for g in 0..groups {
                sum_group(g, bl, &mut cols);
            }
            finish_block(bl, &cols);
        }
    }
    let mut t = vec![0i32; 16 * groups];
    for r0 in blocks * FUSED_RB..n {
        let row = &q[r0 * k..(r0 + 1) * k];
        for (g, tg) in t.chunks_exact_mut(16).enumerate() {
            // SAFETY: as above, one row.
            let [sums] = unsafe { dot_rows_fused::<1>(b.as_ptr().add(g * 4 * k), steps, k, row.as_ptr()) };
            tg.copy_from_slice(&sums);
        }
        finish_row(xp, &t, 128 * row.iter().map(|&v| i64::from(v)).sum::<i64>(), s[r0], out, r0);
    }
}

/// [`gemv_fixed`] for up to `FUSED_MAX_M` activation rows (beams) on the
/// fused digits `b` ([`TileDigits::Fused`], `k % 64 == 0`): 16 `vpdpbusd`
/// per 64 weights of a row give all `3m` digit sums at once, where the
/// per-row planes take `3m` and a horizontal sum per digit and row. The
/// same exact integers as the twin, so the same bits.
///
/// Measured on AMD EPYC family 26 (Zen 5; `vpdpbusd zmm` two per cycle,
/// like its FMAs, in a register-only loop): `avblip bench`, OPT-2.7B int8,
/// 5 beams, 2 threads, three alternating rounds against the f32 GEMV:
/// 10.74 / 10.66 / 7.86 tok/s against 5.36 / 7.56 / 7.05 (28 against
/// 14–20 GB/s). Prefetching 256 bytes ahead in each of the 16 rows, against
/// 2 KB (the one-row VNNI distance, which with 16 rows fills L1 with
/// prefetched lines): criterion `beams`, cache-warm, 27–29 against 20–23
/// GiB/s; 128, 512 and 1024 bytes were slower; 192 bytes measured 33–34
/// GiB/s in a later criterion run but the same as 256 in the model (8.9–10.5
/// against 7.9–10.7 tok/s, alternating). The same loop in assembly, with the row addresses as
/// four base registers plus `0, k, 2k, 3k` (no address arithmetic in the
/// body), measured the same as this one.
///
/// # Safety
/// `check_rows(k, w, n)` passed for the output length `n`, `b` is the
/// fused layout of `xp` (`b.len() == 4k`, `k % 64 == 0`); VNNI present.
unsafe fn gemv_fused(xp: &FixedX, b: &[u32], q: &[i8], s: &[f32], out: &mut [&mut [f32]]) {
    let (m, k, n) = (out.len(), xp.k(), out[0].len());
    let steps = k / 64;
    let mut r0 = 0;
    while n - r0 >= FUSED_RB {
        // SAFETY: rows r0..r0+FUSED_RB <= n hold k weights (`check_rows`), `b` as the caller guarantees.
        let sums = unsafe { dot_rows_fused::<FUSED_RB>(b.as_ptr(), steps, k, q.as_ptr().add(r0 * k)) };
        // SAFETY: rows r0..r0+16 <= n of `s` and of every output row exist; AVX-512 F present.
        unsafe { finish16(xp, &sums, &s[r0..r0 + FUSED_RB], out, r0) };
        r0 += FUSED_RB;
    }
    while r0 < n {
        // SAFETY: as above, one row.
        let [t] = unsafe { dot_rows_fused::<1>(b.as_ptr(), steps, k, q.as_ptr().add(r0 * k)) };
        finish_row(xp, &t, i64::from(t[3 * m]), s[r0], out, r0);
        r0 += 1;
    }
}

/// Two int4 (group 32) weight rows against one fixed-point activation row
/// (`fixed::FixedI4`): per row, the eight f64 partial sums of
/// `fixed::gemv_i4g`. The rows share every digit-plane load; each row's
/// lanes see exactly the operations of the twin, so a row's result does
/// not depend on its partner (a lone last row is passed as both). Each row
/// is prefetched twice as far ahead as a lone row would be: the pair
/// consumes two rows per step (into L2: [`I4_PF_L2_BYTES`]).
///
/// Against one row per call (and `q = u − 8` unpacked for the low digits),
/// OPT-2.7B int4-g32 decode shapes, 2 threads: cache-warm (criterion)
/// 2560² 11.4 → 17.5 GiB/s, 10240×2560 13.6 → 21.3, 2560×10240 13.5 →
/// 16.4; streaming 530 MB of weights from DRAM, interleaved in one process,
/// medians of 20 per run: +2 to +15 % in nine runs (10.7–17.0 GB/s
/// against 9.8–16.6 on this noisy machine).
///
/// # Safety
/// For both rows, `w[r]..w[r]+k/2` and the f16 scales `s[r]..s[r]+k/32`
/// readable; the padded planes (`DIGITS · 128 · padded_steps` bytes) and
/// corrections (`4 · padded_steps`) of `xp`'s row; `k % 32 == 0`; AVX-512
/// F/BW/VL and VNNI present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
#[inline]
unsafe fn dot_row_pair_i4g_vnni(
    planes: *const u8,
    corr: *const i32,
    steps: usize,
    k: usize,
    w: [*const u8; 2],
    s: [*const u16; 2],
) -> [[f64; 8]; 2] {
    let (pairs, blocks) = (steps.div_ceil(2), k / 32);
    // Pairs of steps whose eight blocks all exist: no masks.
    let full = if blocks.is_multiple_of(8) { pairs } else { pairs - 1 };
    let mut acc = [_mm512_setzero_pd(); 2];
    for p in 0..pairs {
        // SAFETY: as the caller guarantees; pair p < pairs.
        let (d, sc) = unsafe {
            if p < full {
                pair_i4g::<false>(planes, corr, steps, k, w, s, p)
            } else {
                pair_i4g::<true>(planes, corr, steps, k, w, s, p)
            }
        };
        for r in 0..2 {
            acc[r] = _mm512_fmadd_pd(d[r], sc[r], acc[r]);
        }
    }
    let mut out = [[0.0f64; 8]; 2];
    for (o, a) in out.iter_mut().zip(acc) {
        // SAFETY: 8 f64 of stack.
        unsafe { _mm512_storeu_pd(o.as_mut_ptr(), a) };
    }
    out
}

/// Steps `2p` and `2p + 1` of [`dot_row_pair_i4g_vnni`]: per row, the
/// eight block sums `D_b` (blocks `8p..8p + 8`, f64) and their scales.
///
/// Per step and row: 64 weight bytes, unpacked to the low and high
/// nibbles `u`; six `vpdpbusd` with the digit planes; the digits combined
/// (`a0 + a1·2⁸ + a2·2¹⁶`, wrapping), so each 32-bit lane sums `Σ u · x_q`
/// over its eight weights, four lanes per block. The two steps' four
/// vectors are then reduced together: two rounds of unpacks and adds leave
/// lane `4L + 2s + r` with block `L` of step `s` and row `r`, a permute
/// puts them in block order per row, and the block corrections (the same
/// for both rows) are subtracted. Against reducing each step alone (one
/// `vpermd` and two adds more per step, and four lane corrections per step
/// subtracted before the sums), on Zen 4 with one thread and weights in L2,
/// the old and new kernels alternating in one process (a throttled host),
/// medians of 15 in three runs: 19.8 / 22.7 / 38.0 against 17.7 / 20.8 /
/// 35.1 ns per step of both rows (−7 to −11 %). Without the reductions
/// and scales at all, the step's loads, unpacks, `vpdpbusd` and digit
/// combining alone took 11.6–16.6 ns in the same harness.
///
/// `MASKED` is the last pair when the row ends inside it: weights and
/// scales past the row's end are loaded as zeros, so their blocks add
/// `fma(0, 0, acc) = acc` exactly (`acc` starts at `+0` and is never `−0`).
///
/// # Safety
/// As [`dot_row_pair_i4g_vnni`], and `p < steps.div_ceil(2)`; without
/// `MASKED`, blocks `8p..8p + 8` exist.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
#[inline]
unsafe fn pair_i4g<const MASKED: bool>(
    planes: *const u8,
    corr: *const i32,
    steps: usize,
    k: usize,
    w: [*const u8; 2],
    s: [*const u16; 2],
    p: usize,
) -> ([__m512d; 2], [__m512d; 2]) {
    let low = _mm512_set1_epi8(0x0F);
    let plane = 128 * steps.next_multiple_of(2);
    let (bytes, blocks) = (k / 2, k / 32);
    let mut t = [_mm512_setzero_si512(); 2];
    for (h, t) in t.iter_mut().enumerate() {
        let st = 2 * p + h;
        let o = st * 64;
        // SAFETY: step st < padded_steps: its 128 bytes of each plane exist.
        let (d0l, d0h, d1l, d1h, d2l, d2h) = unsafe {
            let q = planes.add(st * 128);
            (
                _mm512_loadu_si512(q.cast()),
                _mm512_loadu_si512(q.add(64).cast()),
                _mm512_loadu_si512(q.add(plane).cast()),
                _mm512_loadu_si512(q.add(plane + 64).cast()),
                _mm512_loadu_si512(q.add(2 * plane).cast()),
                _mm512_loadu_si512(q.add(2 * plane + 64).cast()),
            )
        };
        let mut c = [_mm512_setzero_si512(); 2];
        for (c, &w) in c.iter_mut().zip(&w) {
            // SAFETY: bytes o..o+64 of the row, or (masked) only those below k/2.
            let b = unsafe {
                if MASKED {
                    let n = bytes.saturating_sub(o).min(64);
                    let mask = if n == 0 { 0 } else { u64::MAX >> (64 - n) };
                    _mm512_maskz_loadu_epi8(mask, w.wrapping_add(o).cast())
                } else {
                    _mm512_loadu_si512(w.add(o).cast())
                }
            };
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(2 * VNNI_PF_BYTES + o).cast());
            _mm_prefetch::<_MM_HINT_T1>(w.wrapping_add(I4_PF_L2_BYTES + o).cast());
            let ulo = _mm512_and_si512(b, low);
            let uhi = _mm512_and_si512(_mm512_srli_epi16::<4>(b), low);
            let z = _mm512_setzero_si512();
            let a0 = _mm512_dpbusd_epi32(_mm512_dpbusd_epi32(z, d0l, ulo), d0h, uhi);
            let a1 = _mm512_dpbusd_epi32(_mm512_dpbusd_epi32(z, d1l, ulo), d1h, uhi);
            let a2 = _mm512_dpbusd_epi32(_mm512_dpbusd_epi32(z, ulo, d2l), uhi, d2h);
            // Per lane Σ u · x_q over its 8 weights, mod 2³².
            *c = _mm512_add_epi32(_mm512_add_epi32(a0, _mm512_slli_epi32::<8>(a1)), _mm512_slli_epi32::<16>(a2));
        }
        // Per 128-bit lane L (block L of the step): [r0: l0+l2, r1: l0+l2, r0: l1+l3, r1: l1+l3].
        *t = _mm512_add_epi32(_mm512_unpacklo_epi32(c[0], c[1]), _mm512_unpackhi_epi32(c[0], c[1]));
    }
    // Lane 4L + 2s + r: block L of step s, row r.
    let u = _mm512_add_epi32(_mm512_unpacklo_epi64(t[0], t[1]), _mm512_unpackhi_epi64(t[0], t[1]));
    // Lane 8r + 4s + L: row r's blocks 8p..8p + 8 in order.
    let order = _mm512_setr_epi32(0, 4, 8, 12, 2, 6, 10, 14, 1, 5, 9, 13, 3, 7, 11, 15);
    // SAFETY: blocks 8p..8p + 8 < 4 · padded_steps of the corrections.
    let cr = unsafe { _mm512_broadcast_i64x4(_mm256_loadu_si256(corr.add(8 * p).cast())) };
    let d = _mm512_sub_epi32(_mm512_permutexvar_epi32(order, u), cr);
    let d = [_mm512_cvtepi32_pd(_mm512_castsi512_si256(d)), _mm512_cvtepi32_pd(_mm512_extracti64x4_epi64::<1>(d))];
    let sc = core::array::from_fn(|r| {
        // SAFETY: the row's scales of blocks 8p..8p + 8, or (masked) of those below k/32.
        let h = unsafe {
            if MASKED {
                let mask = (1u32 << (blocks - 8 * p).min(8)) - 1;
                _mm_maskz_loadu_epi16(mask as u8, s[r].wrapping_add(8 * p).cast())
            } else {
                _mm_loadu_si128(s[r].add(8 * p).cast())
            }
        };
        _mm512_cvtps_pd(_mm256_cvtph_ps(h))
    });
    (d, sc)
}

/// `out[i][r] = W[r] · x_i` for int4 rows with group 32 and the
/// fixed-point activations `xp`, bit-identical to `fixed::gemv_i4g`.
///
/// # Panics
/// If the CPU lacks VNNI, `w` is not int4 with group 32, or the shapes do
/// not match (as [`gemv`]).
pub(super) fn gemv_fixed_i4(isa: Avx512Isa, xp: &FixedI4, w: Rows<'_>, out: &mut [&mut [f32]]) {
    assert!(isa.vnni, "gemv_fixed_i4: the CPU has no AVX-512 VNNI");
    let Rows::I4G(q, s, 32) = w else { panic!("gemv_fixed_i4: int4 with group 32 only") };
    let k = xp.x().k();
    super::check_fixed_shapes(out, xp.x().m(), k, w);
    let (row, scales) = (|r: usize| q[r * k / 2..].as_ptr(), |r: usize| s[r * (k / 32)..].as_ptr());
    for (i, o) in out.iter_mut().enumerate() {
        let (planes, corr) = (xp.planes(i), xp.corr(i));
        for (p, v) in o.chunks_mut(2).enumerate() {
            // A lone last row is its own partner.
            let (r0, r1) = (2 * p, 2 * p + v.len() - 1);
            // SAFETY: `check_rows` passed, so rows r0, r1 < n and their
            // scales exist; planes and corrections are row i's (FixedI4);
            // VNNI checked.
            let acc = unsafe {
                dot_row_pair_i4g_vnni(
                    planes.as_ptr(),
                    corr.as_ptr(),
                    xp.steps(),
                    k,
                    [row(r0), row(r1)],
                    [scales(r0), scales(r1)],
                )
            };
            for (v, a) in v.iter_mut().zip(acc) {
                *v = xp.finish(i, a);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`transpose16`] moves lane `c` of row `r` to lane `r` of row `c`.
    #[test]
    fn transpose16_transposes() {
        if Avx512Isa::new().is_none() {
            eprintln!("skipped: no AVX-512 here");
            return;
        }
        #[target_feature(enable = "avx512f")]
        fn run() -> [[i32; 16]; 16] {
            let mut r: [__m512i; 16] = core::array::from_fn(|i| {
                let row: [i32; 16] = core::array::from_fn(|c| (16 * i + c) as i32);
                // SAFETY: `row` is 16 i32.
                unsafe { _mm512_loadu_si512(row.as_ptr().cast()) }
            });
            transpose16(&mut r);
            let mut out = [[0; 16]; 16];
            for (o, v) in out.iter_mut().zip(r) {
                // SAFETY: `o` is 16 i32.
                unsafe { _mm512_storeu_si512(o.as_mut_ptr().cast(), v) };
            }
            out
        }
        // SAFETY: AVX-512 F was detected above.
        let out = unsafe { run() };
        for (c, row) in out.iter().enumerate() {
            for (r, &v) in row.iter().enumerate() {
                assert_eq!(v, (16 * r + c) as i32, "row {c} lane {r}");
            }
        }
    }
}
