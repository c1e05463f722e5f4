//! AVX2 + FMA + F16C kernels (8 f32 lanes): `x86_64-*-avx2`.
//!
//! Same structure as the AVX-512 file: weights widened to f32 in registers,
//! four rows per activation load, the same per-row operations for `R = 4`
//! and `R = 1`; for int4, up to five activation rows (beams) share each
//! unpacked weight vector, again with each row's operations unchanged.
//! Tails (`k % 8`) go through a zero-padded stack buffer, as AVX2 has no
//! byte-granular masked loads.
//!
//! Every function with `#[target_feature]` is reached only through
//! [`Avx2Isa`], whose constructor checks those features.
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(clippy::undocumented_unsafe_blocks)]

use core::arch::x86_64::*;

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

/// Copies `len < 8` elements into a zero-padded buffer.
///
/// # Safety
/// `p..p+len` readable.
#[inline]
unsafe fn pad8<T: Copy + Default>(p: *const T, len: usize) -> [T; 8] {
    let mut buf = [T::default(); 8];
    // SAFETY: the caller guarantees `len` readable elements; len < 8.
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
    let mut a0 = [[_mm256_setzero_ps(); RR]; MX];
    let mut a1 = [[_mm256_setzero_ps(); RR]; MX];
    let mut j = 0;
    // SAFETY (all loads below): `j + 16 <= k`, `j + 8 <= k`, or the tail of
    // `k - j < 8` elements copied through `pad8`.
    while j + 16 <= k {
        // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
        unsafe { step16::<L, RR, MX>(x, k, w, j, &mut a0, &mut a1) };
        j += 16;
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
            let wb = unsafe { pad8(w.add(r * k + j), len) };
            // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
            let wt = unsafe { L::load(wb.as_ptr()) };
            for i in 0..MX {
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                let xb = unsafe { pad8(x[i].add(j), len) };
                // SAFETY: in bounds per the SAFETY note above / the fn contract; ISA token proves the features.
                a1[i][r] = _mm256_fmadd_ps(wt, unsafe { _mm256_loadu_ps(xb.as_ptr()) }, a1[i][r]);
            }
        }
    }
    let mut out = [[0.0; RR]; MX];
    for i in 0..MX {
        for r in 0..RR {
            out[i][r] = hsum(_mm256_add_ps(a0[i][r], a1[i][r]));
        }
    }
    out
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
            for i in 0..MX {
                // SAFETY: block b of x[i], as the caller guarantees.
                let xv = unsafe { [0, 8, 16, 24].map(|o| _mm256_loadu_ps(x[i].add(32 * b + o))) };
                a0[i][r] = _mm256_fmadd_ps(q[0], xv[0], a0[i][r]);
                a1[i][r] = _mm256_fmadd_ps(q[1], xv[1], a1[i][r]);
                a0[i][r] = _mm256_fmadd_ps(q[2], xv[2], a0[i][r]);
                a1[i][r] = _mm256_fmadd_ps(q[3], xv[3], a1[i][r]);
            }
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
    // 4.0–4.5 GiB/s against 2.3–2.6 one row at a time. The formats widened
    // by one conversion per 8 weights run one activation row at a time, over
    // the task's block from L2: sharing measured no faster for int8 (6.0–6.4
    // against 5.9–6.8 GiB/s at 5 × 10240 × 2560) and slower for f16 (7.2–14.6
    // against 13.1–16.7 at 5 × 2560²), alternating.
    let mx = if matches!(w, Rows::I4(..) | Rows::I4G(..)) { MX_MAX } else { 1 };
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
        let wb = unsafe { pad8(w.add(j), len - j) };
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
