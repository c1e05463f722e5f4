//! AMX-BF16 tile kernels for prefill with int8 / int4 weights:
//! `x86_64-i8bf16-amx`, `x86_64-i4bf16-amx`.
//!
//! Decode (`m <= GEMV_MAX_M`) and every float scheme keep the AVX-512 code
//! paths; only the int8 / int4 prefill GEMM runs on the tiles. On CPUs with
//! AMX-INT8, per-channel int8 (decode beams and prefill) runs on the
//! fixed-point kernels of `x86_64_amx_int8.rs` instead, which share this
//! file's tile plumbing (`Tiles`, `Line`).
//!
//! # Roles
//! `tdpbf16ps C, A, B` computes `C[16][16] += A[16][32] · B[32][16]` (bf16
//! pairs, f32 accumulate), with `B` stored in the VNNI pair layout. We put
//! the **weights in A** and the **activations in B**, so a weight row
//! (32 consecutive `k` values of one output channel) is one A-tile row and
//! the weight panel needs no transpose; `C` is then `out` transposed
//! (`C[n][m]`), which is transposed back once per output tile (`m · n`
//! work instead of `n · k`).
//!
//! # Precision
//! bf16 has an 8-bit significand, too coarse for f32 activations, so every
//! operand that is not exact in bf16 is split: `x = x_hi + x_lo` with
//! `x_hi = bf16(x)`, `x_lo = bf16(x − x_hi)` (round to nearest even; `x − x_hi`
//! is exact in f32), which represents `x` to `|x − x_hi − x_lo| ≤ 2⁻¹⁸ |x|`.
//! * Per-channel int8 / int4: the weights `q` are small integers, exact in
//!   bf16. `C = q·x_hi + q·x_lo` (2 tile products), then `out = s[n] · C` in
//!   f32.
//! * Group-wise int8 / int4: `w = q · s[n][g]` (f32, exact: at most 8 + 11
//!   significant bits) is split the same way, `w = w_hi + w_lo`, and
//!   `C = w_lo·x_hi + w_hi·x_hi + w_hi·x_lo` (3 tile products; `w_lo·x_lo`,
//!   at most `2⁻¹⁸ |w x|`, is dropped). For int4 `w` has at most 14
//!   significant bits and the split is exact; for int8 it is within
//!   `2⁻¹⁸ |w|`. Folding the scale into the weights avoids taking each
//!   group's partial sum out of the tiles (a tile store and 16 FMAs per
//!   16×16 tile every 32 `k` for int4-g32, every 128 for int8-g128); that
//!   alternative was not implemented, so it is not measured.
//!
//! Error bound (each output, against the exact product of the dequantized
//! weights and the f32 activations): with `P = Σ_j |w_j x_j|` and `ε = 2⁻²⁴`,
//! `|out − exact| ≤ (3 · 2⁻¹⁸ + (3k + 64) · ε) · P` (the second term is the
//! f32 accumulation of at most `3k` products, 2 or 3 per `k`, plus the
//! scale; summation inside the tile unit runs in f32 with round to nearest
//! even, denormals flushed). Measured over the shapes of
//! `tests/quant_kernels.rs` (Gaussian data with ×40 outliers): worst
//! `|error| / P` = 1.8·10⁻⁵, typically 1–10·10⁻⁶, dominated by the
//! per-element `2⁻¹⁸` split error (with bf16-exact activations the tile
//! accumulation alone gives < 10⁻⁷, better than sequential f32).
//!
//! # Blocking and determinism
//! A task owns a panel of output channels (a function of the shape only).
//! It walks `k` in chunks of up to `KC_BLOCKS · 32` values: packs the
//! panel's weights for the chunk into A tiles (per-thread buffer, stays in
//! L2), then for every pair of 16-row activation blocks and every pair of
//! 16-channel weight blocks runs a 2×2-tile micro-kernel (4 C + 2 A + 2 B
//! = 8 tile registers) over the chunk, reloading `C` from an f32 buffer.
//! The order of every addition depends on the shape only, so results are
//! bitwise identical for any thread count. Activations are packed once per
//! call (hi and lo VNNI tiles, zero padded to 16 rows and 32 `k`).
//!
//! # Safety design
//! AMX instructions are not yet stable intrinsics, so they are written with
//! `asm!` naming `tmm0..tmm7` explicitly. [`AmxIsa`] can only be made after
//! CPUID reports AMX-TILE + AMX-BF16, the OS has enabled the tile state
//! in XCR0, and Linux granted this process the XTILEDATA permission
//! (`arch_prctl(ARCH_REQ_XCOMP_PERM)`); otherwise AMX is simply
//! unavailable. Tile configuration is per thread: every task loads it
//! (`ldtilecfg`) before its first tile instruction and releases the tiles
//! (`tilerelease`) when it ends, so no state leaks between tasks.
#![allow(clippy::incompatible_msrv)] // AVX-512 intrinsics: rustc >= 1.89, see x86_64_avx512.rs
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(clippy::undocumented_unsafe_blocks)]

use core::arch::asm;
use core::arch::x86_64::*;

use std::cell::RefCell;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::x86_64_avx512::{Avx512Isa, transpose16};
use super::{give_back, take_spare_len};
use crate::quant::format::Rows;

/// Proof that the CPU supports AMX-TILE, AMX-BF16, AVX512-BF16 and the
/// features of [`Avx512Isa`], and that the OS let this process use the
/// tiles.
#[derive(Clone, Copy, Debug)]
pub struct AmxIsa {
    avx512: Avx512Isa,
    int8: bool,
}

impl AmxIsa {
    /// Detects AMX at run time (CPUID, XCR0, Linux permission request).
    pub fn new() -> Option<Self> {
        let avx512 = Avx512Isa::new()?;
        let ok = is_x86_feature_detected!("avx512bf16") && amx_cpuid() && amx_permitted();
        // CPUID.(7,0):EDX bit 25: AMX-INT8 (the fixed-point decode tiles).
        // AVX512-DQ: the prefill's i64 → f64 finish (`x86_64_amx_int8.rs`).
        let int8 = (__cpuid_count(7, 0).edx >> 25) & 1 == 1 && is_x86_feature_detected!("avx512dq");
        ok.then_some(AmxIsa { avx512, int8 })
    }

    /// Whether the int8 tile products (`tdpbsud`, `tdpbssd`) are available
    /// for the fixed-point kernels of `x86_64_amx_int8.rs`.
    pub fn has_int8(self) -> bool {
        self.int8 && self.avx512.has_vnni()
    }

    /// The AVX-512 kernels (decode, dequant) that go with this AMX kernel.
    pub fn avx512(self) -> Avx512Isa {
        self.avx512
    }
}

/// CPUID.(7,0):EDX bits 22 (AMX-BF16) and 24 (AMX-TILE), and XCR0 bits 17
/// and 18 (XTILECFG, XTILEDATA enabled by the OS).
fn amx_cpuid() -> bool {
    let leaf0 = __cpuid(0);
    if leaf0.eax < 7 {
        return false;
    }
    let l7 = __cpuid_count(7, 0);
    let amx = (l7.edx >> 22) & 1 == 1 && (l7.edx >> 24) & 1 == 1;
    // OSXSAVE (CPUID.1:ECX bit 27): xgetbv is available.
    let osxsave = (__cpuid(1).ecx >> 27) & 1 == 1;
    if !(amx && osxsave) {
        return false;
    }
    let (lo, _hi): (u32, u32);
    // SAFETY: xgetbv with ecx = 0 is valid when CPUID reports OSXSAVE
    // (checked above); it only reads XCR0 into edx:eax.
    unsafe { asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") _hi, options(nomem, nostack, preserves_flags)) };
    (lo >> 17) & 3 == 3
}

/// Whether Linux granted this process the AMX tile data state (asked once).
fn amx_permitted() -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    *GRANTED.get_or_init(request_xtiledata)
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: process-wide
/// permission to use the 8 KB tile state (Linux >= 5.16).
#[cfg(target_os = "linux")]
fn request_xtiledata() -> bool {
    const SYS_ARCH_PRCTL: usize = 158;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    let ret: isize;
    // SAFETY: a raw arch_prctl syscall; ARCH_REQ_XCOMP_PERM only changes
    // which XSAVE state components this process may use and touches no user
    // memory. `syscall` clobbers rcx and r11, declared below.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL as isize => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        )
    };
    ret == 0
}

#[cfg(not(target_os = "linux"))]
fn request_xtiledata() -> bool {
    false
}

/// Activation rows per B tile (its 16 N-columns) and weight rows per A tile.
const TILE_ROWS: usize = 16;
/// `k` values per tile step (32 bf16 = 64 bytes per tile row).
const TILE_K: usize = 32;
/// Tile steps (of 32 `k`) per chunk. With `TILE_PANEL = 256` a chunk's A
/// tiles (256 rows × 512 k × 2 B, twice for hi/lo), the C buffer
/// (`m × 256` f32) and the B tiles of one activation pair (64 KB) stay in
/// the 2 MB L2. (Timings with 4 to 80 steps were within the noise of a
/// shared machine.)
const KC_BLOCKS: usize = 16;

/// One 64-byte tile row (also used as 16 f32), cache-line aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
pub(super) struct Line([u16; 32]);

pub(super) const ZERO_LINE: Line = Line([0; 32]);

/// `ldtilecfg` operand: palette 1, tmm0..tmm7 all 16 rows × 64 bytes.
#[repr(C, align(64))]
pub(super) struct TileConfig {
    pub(super) palette: u8,
    pub(super) start_row: u8,
    pub(super) _reserved: [u8; 14],
    pub(super) colsb: [u16; 16],
    pub(super) rows: [u8; 16],
}

static TILE_CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    _reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// Tiles configured on this thread; released on drop.
pub(super) struct Tiles {
    _isa: AmxIsa,
}

impl Tiles {
    /// Loads [`TILE_CONFIG`] (tmm0..tmm7, 16 rows × 64 bytes each).
    pub(super) fn configure(isa: AmxIsa) -> Tiles {
        Tiles::configure_with(isa, &TILE_CONFIG)
    }

    /// Loads `cfg`.
    ///
    /// # Panics
    /// If `cfg` is not a palette-1 configuration with zero reserved bytes
    /// and every tile at most 16 rows × 64 bytes.
    pub(super) fn configure_with(isa: AmxIsa, cfg: &TileConfig) -> Tiles {
        assert!(
            cfg.palette == 1
                && cfg.start_row == 0
                && cfg._reserved == [0; 14]
                && cfg.colsb.iter().all(|&c| c <= 64)
                && cfg.rows.iter().all(|&r| r <= 16),
            "amx: invalid tile configuration"
        );
        // SAFETY: `isa` proves AMX-TILE and the OS permission; `cfg` is a
        // valid palette-1 configuration (checked above; 64 bytes, aligned).
        unsafe { asm!("ldtilecfg [{}]", in(reg) cfg, options(nostack, readonly, preserves_flags)) };
        Tiles { _isa: isa }
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: AMX-TILE is present (the token); tilerelease only resets
        // this thread's tile state to its initial (unconfigured) value.
        unsafe { asm!("tilerelease", options(nomem, nostack, preserves_flags)) };
    }
}

/// Activations packed into VNNI B tiles: for 16-row block `mb` and `k` step
/// `kb`, tile `h = 0` (hi) and `h = 1` (lo) at line
/// `((mb · kbs + kb) · 2 + h) · 16`; tile row `p` holds, at u32 column `i`,
/// the bf16 pair `(x[16 mb + i][32 kb + 2p], x[16 mb + i][32 kb + 2p + 1])`.
/// Rows beyond `m` and `k` values beyond `k` are zero.
pub(crate) struct PackedX {
    lines: Vec<Line>,
    m: usize,
    k: usize,
    /// 16-row blocks.
    mbs: usize,
    /// 32-wide `k` steps.
    kbs: usize,
}

impl PackedX {
    fn tile(&self, mb: usize, kb: usize) -> *const Line {
        self.lines[(mb * self.kbs + kb) * 2 * TILE_ROWS..].as_ptr()
    }
}

thread_local! {
    /// The calling thread's activation buffers, reused across calls.
    static XBUF: RefCell<Vec<Vec<Line>>> = const { RefCell::new(Vec::new()) };
    /// Per-thread weight panel (A tiles of one `k` chunk).
    static WBUF: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
    /// Per-thread C accumulators of one panel (f32, 16 per line).
    static ACC: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
}

impl Drop for PackedX {
    fn drop(&mut self) {
        give_back(&XBUF, std::mem::take(&mut self.lines));
    }
}

/// Packs `x[m, k]` (hi and lo halves) for [`gemm`], 16-row blocks in
/// parallel.
///
/// # Panics
/// If `x.len() != m * k`.
pub(super) fn pack_x(isa: AmxIsa, x: &[f32], m: usize, k: usize) -> PackedX {
    assert_eq!(x.len(), m * k, "amx pack_x: x has {} values, shape [{m}, {k}]", x.len());
    let (mbs, kbs) = (m.div_ceil(TILE_ROWS), k.div_ceil(TILE_K));
    let per_block = kbs * 2 * TILE_ROWS;
    // Every line is overwritten below (padding rows and k values as zeros).
    let mut lines = take_spare_len(&XBUF, mbs * per_block, ZERO_LINE);
    if per_block > 0 {
        lines.par_chunks_mut(per_block).enumerate().for_each(|(mb, blk)| {
            let rows = TILE_ROWS.min(m - mb * TILE_ROWS);
            // SAFETY: `isa` proves the features; the slice holds `rows` rows
            // of k values and `blk` kbs hi/lo tile pairs (checked inside).
            unsafe { pack_x_block(isa, &x[mb * TILE_ROWS * k..(mb * TILE_ROWS + rows) * k], k, blk) };
        });
    }
    PackedX { lines, m, k, mbs, kbs }
}

/// Packs one 16-row block of activations (`x.len() / k <= 16` rows; the
/// others are zero) into its hi/lo B tiles: row `i`'s 16 bf16 pairs of step
/// `kb` become column `i` of the tiles (a 16×16 transpose of u32 pairs).
///
/// # Safety
/// The features of [`AmxIsa`] present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
unsafe fn pack_x_block(_isa: AmxIsa, x: &[f32], k: usize, blk: &mut [Line]) {
    let rows = x.len() / k;
    let kbs = k.div_ceil(TILE_K);
    assert!(rows <= TILE_ROWS && blk.len() >= kbs * 2 * TILE_ROWS);
    for kb in 0..kbs {
        let j = kb * TILE_K;
        let len = k - j;
        let mut hi = [_mm512_setzero_si512(); 16];
        let mut lo = [_mm512_setzero_si512(); 16];
        for i in 0..rows {
            let p = x[i * k + j..].as_ptr();
            // SAFETY: masked loads touch only the first min(len, 32) values
            // from `p`, all inside row i; masked-off lanes are never accessed.
            let (x0, x1) = unsafe {
                (
                    _mm512_maskz_loadu_ps(mask16(len), p),
                    _mm512_maskz_loadu_ps(mask16(len.saturating_sub(16)), p.wrapping_add(16)),
                )
            };
            (hi[i], lo[i]) = split_bf16x32(x0, x1);
        }
        transpose16(&mut hi);
        transpose16(&mut lo);
        let t = &mut blk[kb * 2 * TILE_ROWS..(kb + 1) * 2 * TILE_ROWS];
        for p in 0..16 {
            // SAFETY: aligned 64-byte stores into lines of `t`.
            unsafe {
                _mm512_store_si512((&mut t[p] as *mut Line).cast(), hi[p]);
                _mm512_store_si512((&mut t[TILE_ROWS + p] as *mut Line).cast(), lo[p]);
            }
        }
    }
}

/// Mask of the first `len` of 16 lanes (`len` may exceed 16).
pub(super) fn mask16(len: usize) -> __mmask16 {
    if len >= 16 { 0xFFFF } else { ((1u32 << len) - 1) as __mmask16 }
}

/// The 16 u32 lanes of a bf16 vector as two f32 vectors (elements 0..16,
/// 16..32).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
#[inline]
fn bf16x32_to_f32(v: __m512i) -> (__m512, __m512) {
    let lo = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm512_castsi512_si256(v)));
    let hi = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64::<1>(v)));
    (_mm512_castsi512_ps(lo), _mm512_castsi512_ps(hi))
}

/// Rounds 32 f32 (`v0` = elements 0..16, `v1` = 16..32) to bf16, round to
/// nearest even (`vcvtne2ps2bf16`); element `2p, 2p+1` land in u32 lane `p`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
#[inline]
fn to_bf16x32(v0: __m512, v1: __m512) -> __m512i {
    let b: __m512bh = _mm512_cvtne2ps_pbh(v1, v0);
    // SAFETY: __m512bh and __m512i are both 64 bytes of plain SIMD bits.
    unsafe { core::mem::transmute::<__m512bh, __m512i>(b) }
}

/// `(hi, lo)` bf16 split of 32 f32: `v ≈ hi + lo` to `2⁻¹⁸ |v|`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
#[inline]
fn split_bf16x32(v0: __m512, v1: __m512) -> (__m512i, __m512i) {
    let hi = to_bf16x32(v0, v1);
    let (h0, h1) = bf16x32_to_f32(hi);
    // v - bf16(v) is exact in f32.
    let lo = to_bf16x32(_mm512_sub_ps(v0, h0), _mm512_sub_ps(v1, h1));
    (hi, lo)
}

/// `lut[u] = u - 8` (int4 nibble → value).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
#[inline]
fn i4_lut() -> __m512 {
    _mm512_setr_ps(-8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
}

/// Whether the scheme folds its group scales into split (hi, lo) weights.
fn is_split(w: Rows<'_>) -> bool {
    matches!(w, Rows::I8G(..) | Rows::I4G(..))
}

/// Weight values `32 kb .. 32 kb + 32` of row `r` as f32 (zeros beyond
/// `k`): `q` for per-channel schemes, `q · s[r][g]` for group-wise ones.
///
/// # Safety
/// `super::check_rows(k, w, rows)` passed with `r < rows`, `32 kb < k`; the
/// features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
#[inline]
unsafe fn weight_block(k: usize, w: Rows<'_>, r: usize, kb: usize, lut: __m512) -> (__m512, __m512) {
    let j = kb * TILE_K;
    let f16 = |bits: u16| _mm512_set1_ps(half::f16::from_bits(bits).to_f32());
    // int8: the first min(32, k - j) bytes of row r from column j.
    let i8_block = |q: &[i8]| {
        let len = (k - j).min(32);
        let mask = if len == 32 { u32::MAX } else { (1u32 << len) - 1 };
        // SAFETY: only `len` bytes at r·k + j are read, inside row r
        // (check_rows); masked-off lanes are never accessed.
        let b = unsafe { _mm256_maskz_loadu_epi8(mask, q.as_ptr().add(r * k + j)) };
        let lo = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm256_castsi256_si128(b)));
        let hi = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm256_extracti128_si256::<1>(b)));
        (lo, hi)
    };
    // int4: one 16-byte block (32 weights; k % 32 == 0 by check_rows).
    let i4_block = |q: &[u8]| {
        // SAFETY: bytes r·k/2 + 16 kb .. +16 lie inside row r (k % 32 == 0).
        let b = _mm512_cvtepu8_epi32(unsafe { _mm_loadu_si128(q.as_ptr().add(r * k / 2 + 16 * kb).cast()) });
        (_mm512_permutexvar_ps(b, lut), _mm512_permutexvar_ps(_mm512_srli_epi32::<4>(b), lut))
    };
    match w {
        Rows::I8(q, _) => i8_block(q),
        Rows::I8G(q, s, g) => {
            // g % 16 == 0 and k % g == 0: each 16-half lies in one group;
            // the second half exists iff j + 16 < k.
            let ng = k / g;
            let (a, b) = i8_block(q);
            let s1 = if j + 16 < k { f16(s[r * ng + (j + 16) / g]) } else { _mm512_setzero_ps() };
            (_mm512_mul_ps(a, f16(s[r * ng + j / g])), _mm512_mul_ps(b, s1))
        }
        Rows::I4(q, _) => i4_block(q),
        Rows::I4G(q, s, g) => {
            let (a, b) = i4_block(q);
            let sv = f16(s[r * (k / g) + j / g]);
            (_mm512_mul_ps(a, sv), _mm512_mul_ps(b, sv))
        }
        Rows::F32(_) | Rows::F16(_) | Rows::BF16(_) => unreachable!("amx: float weights use the faer path"),
    }
}

/// Rows ahead that [`pack_w`] prefetches.
const PF_ROWS: usize = 4;

/// Software prefetch of `bytes` bytes at `p` into L1, one line at a time.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
#[inline]
fn prefetch(p: *const u8, bytes: usize) {
    let mut o = 0;
    while o < bytes {
        // A prefetch is a hint: it never faults, so any address is fine.
        _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(o).cast());
        o += 64;
    }
}

/// Packs rows `0..rows_pad` (zeros from `nr`) and `k` steps `kb0..kb0+nk`
/// of `w` into A tiles: line `((nb · nk + kbl) · t + h) · 16 + r % 16` for
/// row `r` in block `nb`, step `kb0 + kbl`, part `h < t` (`t = 2` for split
/// weights: hi, lo).
///
/// # Safety
/// `super::check_rows(k, w, nr)` passed; the features present.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
unsafe fn pack_w(k: usize, w: Rows<'_>, nr: usize, rows_pad: usize, kb0: usize, nk: usize, buf: &mut [Line]) {
    let split = is_split(w);
    let t = 1 + split as usize;
    let lut = i4_lut();
    // The packed bytes of the chunk in each row: [row · row_bytes + c0, + c_len).
    let (data, row_bytes, c0, c_len) = match w {
        Rows::I8(q, _) | Rows::I8G(q, _, _) => {
            (q.as_ptr().cast::<u8>(), k, kb0 * TILE_K, (nk * TILE_K).min(k - kb0 * TILE_K))
        }
        _ => {
            let q = match w {
                Rows::I4(q, _) | Rows::I4G(q, _, _) => q,
                _ => unreachable!("amx: float weights use the faer path"),
            };
            (q.as_ptr(), k / 2, kb0 * TILE_K / 2, nk * TILE_K / 2)
        }
    };
    for r in 0..rows_pad {
        let (nb, rr) = (r / TILE_ROWS, r % TILE_ROWS);
        if r + PF_ROWS < nr {
            // Short per-row streams (a chunk of each row) do not wake the
            // L2 streamer: prefetch the row PF_ROWS ahead by hand.
            prefetch(data.wrapping_add((r + PF_ROWS) * row_bytes + c0), c_len);
        }
        for kbl in 0..nk {
            let at = ((nb * nk + kbl) * t) * TILE_ROWS + rr;
            if r >= nr {
                buf[at] = ZERO_LINE;
                if split {
                    buf[at + TILE_ROWS] = ZERO_LINE;
                }
                continue;
            }
            // SAFETY: r < nr rows checked by the caller; 32 (kb0 + kbl) < k.
            let (v0, v1) = unsafe { weight_block(k, w, r, kb0 + kbl, lut) };
            let dst = |buf: &mut [Line], at: usize, v: __m512i| {
                let line: &mut Line = &mut buf[at];
                // SAFETY: `line` is a 64-byte aligned, writable Line.
                unsafe { _mm512_store_si512((line as *mut Line).cast(), v) }
            };
            if split {
                let (hi, lo) = split_bf16x32(v0, v1);
                dst(buf, at, hi);
                dst(buf, at + TILE_ROWS, lo);
            } else {
                // Small integers: exact in bf16.
                dst(buf, at, to_bf16x32(v0, v1));
            }
        }
    }
}

/// Pointers and sizes of one 2×2 (or 2×1) micro-kernel call.
struct Micro {
    /// A tiles of weight blocks n0, n1 at the chunk's first step.
    a: [*const Line; 2],
    /// B tiles (hi; lo follows at +16 lines) of activation blocks m0, m1.
    b: [*const Line; 2],
    /// 4 C tiles (n0m0, n0m1, n1m0, n1m1), 16 lines each.
    c: *mut Line,
    /// Tile steps (≥ 1).
    steps: usize,
    /// Start from zero instead of loading `c`.
    zero: bool,
}

/// `C += Σ_steps A·B` with tiles configured on this thread.
///
/// * `split = false`: `C += A·B_hi + A·B_lo`, A step 1 tile (1 KB).
/// * `split = true`: `C += A_lo·B_hi + A_hi·B_hi + A_hi·B_lo`, A step 2
///   tiles (hi, lo).
/// * `two = false`: only activation block m0 (C tiles n0m0, n1m0).
///
/// # Safety
/// The tiles are configured (`Tiles`) on this thread; every pointer covers
/// `steps` steps (A: 1 or 2 KB each, B: 2 KB each, C: 4 KB).
unsafe fn micro(u: &Micro, split: bool, two: bool) {
    let s = 64usize;
    let z = u.zero as usize;
    let (a0, a1, b0, b1, c, n) = (u.a[0], u.a[1], u.b[0], u.b[1], u.c, u.steps);
    // SAFETY: (all four variants) the caller configured the tiles and
    // guarantees the pointer ranges; the asm reads A/B/C tiles and writes C
    // tiles only, in those ranges, and touches no register other than its
    // operands, the flags and tmm0..tmm7 (which compiled Rust code never
    // uses: no AMX target feature is enabled anywhere).
    unsafe {
        match (split, two) {
            (false, true) => asm!(
                "test {z}, {z}",
                "jz 3f",
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "jmp 4f",
                "3:",
                "tileloadd tmm0, [{c} + {s}]",
                "tileloadd tmm1, [{c} + {s} + 1024]",
                "tileloadd tmm2, [{c} + {s} + 2048]",
                "tileloadd tmm3, [{c} + {s} + 3072]",
                "4:",
                "tileloadd tmm4, [{a0} + {s}]",
                "tileloadd tmm5, [{a1} + {s}]",
                "tileloadd tmm6, [{b0} + {s}]",
                "tileloadd tmm7, [{b1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "tileloadd tmm6, [{b0} + {s} + 1024]",
                "tileloadd tmm7, [{b1} + {s} + 1024]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, 1024",
                "add {a1}, 1024",
                "add {b0}, 2048",
                "add {b1}, 2048",
                "dec {n}",
                "jnz 4b",
                "tilestored [{c} + {s}], tmm0",
                "tilestored [{c} + {s} + 1024], tmm1",
                "tilestored [{c} + {s} + 2048], tmm2",
                "tilestored [{c} + {s} + 3072], tmm3",
                z = in(reg) z, c = in(reg) c, s = in(reg) s,
                a0 = inout(reg) a0 => _, a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _, b1 = inout(reg) b1 => _,
                n = inout(reg) n => _,
                options(nostack)
            ),
            (false, false) => asm!(
                "test {z}, {z}",
                "jz 3f",
                "tilezero tmm0",
                "tilezero tmm2",
                "jmp 4f",
                "3:",
                "tileloadd tmm0, [{c} + {s}]",
                "tileloadd tmm2, [{c} + {s} + 2048]",
                "4:",
                "tileloadd tmm4, [{a0} + {s}]",
                "tileloadd tmm5, [{a1} + {s}]",
                "tileloadd tmm6, [{b0} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tileloadd tmm6, [{b0} + {s} + 1024]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "add {a0}, 1024",
                "add {a1}, 1024",
                "add {b0}, 2048",
                "dec {n}",
                "jnz 4b",
                "tilestored [{c} + {s}], tmm0",
                "tilestored [{c} + {s} + 2048], tmm2",
                z = in(reg) z, c = in(reg) c, s = in(reg) s,
                a0 = inout(reg) a0 => _, a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _,
                n = inout(reg) n => _,
                options(nostack)
            ),
            (true, true) => asm!(
                "test {z}, {z}",
                "jz 3f",
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "jmp 4f",
                "3:",
                "tileloadd tmm0, [{c} + {s}]",
                "tileloadd tmm1, [{c} + {s} + 1024]",
                "tileloadd tmm2, [{c} + {s} + 2048]",
                "tileloadd tmm3, [{c} + {s} + 3072]",
                "4:",
                // w_lo · x_hi
                "tileloadd tmm4, [{a0} + {s} + 1024]",
                "tileloadd tmm5, [{a1} + {s} + 1024]",
                "tileloadd tmm6, [{b0} + {s}]",
                "tileloadd tmm7, [{b1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                // w_hi · x_hi
                "tileloadd tmm4, [{a0} + {s}]",
                "tileloadd tmm5, [{a1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                // w_hi · x_lo
                "tileloadd tmm6, [{b0} + {s} + 1024]",
                "tileloadd tmm7, [{b1} + {s} + 1024]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, 2048",
                "add {a1}, 2048",
                "add {b0}, 2048",
                "add {b1}, 2048",
                "dec {n}",
                "jnz 4b",
                "tilestored [{c} + {s}], tmm0",
                "tilestored [{c} + {s} + 1024], tmm1",
                "tilestored [{c} + {s} + 2048], tmm2",
                "tilestored [{c} + {s} + 3072], tmm3",
                z = in(reg) z, c = in(reg) c, s = in(reg) s,
                a0 = inout(reg) a0 => _, a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _, b1 = inout(reg) b1 => _,
                n = inout(reg) n => _,
                options(nostack)
            ),
            (true, false) => asm!(
                "test {z}, {z}",
                "jz 3f",
                "tilezero tmm0",
                "tilezero tmm2",
                "jmp 4f",
                "3:",
                "tileloadd tmm0, [{c} + {s}]",
                "tileloadd tmm2, [{c} + {s} + 2048]",
                "4:",
                "tileloadd tmm4, [{a0} + {s} + 1024]",
                "tileloadd tmm5, [{a1} + {s} + 1024]",
                "tileloadd tmm6, [{b0} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tileloadd tmm4, [{a0} + {s}]",
                "tileloadd tmm5, [{a1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tileloadd tmm6, [{b0} + {s} + 1024]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "add {a0}, 2048",
                "add {a1}, 2048",
                "add {b0}, 2048",
                "dec {n}",
                "jnz 4b",
                "tilestored [{c} + {s}], tmm0",
                "tilestored [{c} + {s} + 2048], tmm2",
                z = in(reg) z, c = in(reg) c, s = in(reg) s,
                a0 = inout(reg) a0 => _, a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _,
                n = inout(reg) n => _,
                options(nostack)
            ),
        }
    }
}

/// `out[i][r] = Σ_j W[r][j] · x[i][j]` (no bias) for the `nr = out[0].len()`
/// rows in `w` and the `m = out.len()` rows packed in `xp`.
///
/// # Panics
/// If `out` does not have `xp`'s `m` rows of equal length, `w` holds fewer
/// rows than asked for or breaks the layout rules, or `w` is a float scheme.
pub(super) fn gemm(isa: AmxIsa, xp: &PackedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let (m, k) = (xp.m, xp.k);
    assert_eq!(out.len(), m, "amx gemm: {} output rows for m = {m}", out.len());
    if m == 0 || k == 0 {
        return;
    }
    let nr = out[0].len();
    assert!(out.iter().all(|o| o.len() == nr), "amx gemm: output rows differ in length");
    assert!(!matches!(w, Rows::F32(_) | Rows::F16(_) | Rows::BF16(_)), "amx gemm: float weights");
    super::check_rows(k, w, nr);
    if nr == 0 {
        return;
    }
    let split = is_split(w);
    let t = 1 + split as usize;
    let (kbs, mbs) = (xp.kbs, xp.mbs);
    // Weight blocks come in pairs (2 A tiles), activation blocks too (the
    // last pair may hold one block).
    let nps = nr.div_ceil(2 * TILE_ROWS);
    let mps = mbs.div_ceil(2);
    let rows_pad = nps * 2 * TILE_ROWS;
    // Balanced chunks of at most KC_BLOCKS steps.
    let chunks = kbs.div_ceil(KC_BLOCKS);
    let per_chunk = kbs.div_ceil(chunks);
    WBUF.with_borrow_mut(|wbuf| {
        ACC.with_borrow_mut(|acc| {
            wbuf.resize(rows_pad * per_chunk * t, ZERO_LINE);
            // 4 C tiles (64 lines) per (m pair, n pair).
            acc.resize(mps * nps * 4 * TILE_ROWS, ZERO_LINE);
            let tiles = Tiles::configure(isa);
            let mut kb0 = 0;
            while kb0 < kbs {
                let nk = per_chunk.min(kbs - kb0);
                // SAFETY: check_rows passed above; the token proves the features.
                unsafe { pack_w(k, w, nr, rows_pad, kb0, nk, wbuf) };
                for mp in 0..mps {
                    let two = 2 * mp + 1 < mbs;
                    let b0 = xp.tile(2 * mp, kb0);
                    let b1 = if two { xp.tile(2 * mp + 1, kb0) } else { b0 };
                    for pp in 0..nps {
                        let a = |nb: usize| wbuf[(nb * nk) * t * TILE_ROWS..].as_ptr();
                        let u = Micro {
                            a: [a(2 * pp), a(2 * pp + 1)],
                            b: [b0, b1],
                            c: acc[(mp * nps + pp) * 4 * TILE_ROWS..][..4 * TILE_ROWS].as_mut_ptr(),
                            steps: nk,
                            zero: kb0 == 0,
                        };
                        // SAFETY: tiles configured above on this thread; A
                        // blocks 2pp, 2pp+1 hold nk steps of t tiles each
                        // (wbuf has rows_pad rows), B blocks hold kbs - kb0 ≥ nk
                        // steps of 2 tiles, C is the 64-line slice above.
                        unsafe { micro(&u, split, two) };
                    }
                }
                kb0 += nk;
            }
            drop(tiles);
            // SAFETY: the token proves the features; acc holds every tile.
            unsafe { store_out(w, acc, nps, mbs, out) };
        })
    });
}

/// Transposes the C tiles (`C[n][m]`) into `out[m][n]`, times the
/// per-channel scale for per-channel schemes.
///
/// # Safety
/// The features present; `acc` holds `ceil(mbs/2) · nps` groups of 4 tiles
/// and `nps · 32 >= out[0].len()`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
unsafe fn store_out(w: Rows<'_>, acc: &[Line], nps: usize, mbs: usize, out: &mut [&mut [f32]]) {
    let (m, nr) = (out.len(), out[0].len());
    let scales: Option<&[f32]> = match w {
        Rows::I8(_, s) | Rows::I4(_, s) => Some(&s[..nr]),
        _ => None,
    };
    for mb in 0..mbs {
        let (mp, mi) = (mb / 2, mb % 2);
        let rows = TILE_ROWS.min(m - mb * TILE_ROWS);
        for nb in 0..nr.div_ceil(TILE_ROWS) {
            let (pp, ni) = (nb / 2, nb % 2);
            let n0 = nb * TILE_ROWS;
            let mask = mask16(nr - n0);
            let tile = &acc[((mp * nps + pp) * 4 + ni * 2 + mi) * TILE_ROWS..][..TILE_ROWS];
            let mut v = [_mm512_setzero_si512(); 16];
            for (vi, line) in v.iter_mut().zip(tile) {
                // SAFETY: aligned 64-byte load of one line.
                *vi = unsafe { _mm512_load_si512((line as *const Line).cast()) };
            }
            transpose16(&mut v);
            // SAFETY: only the first min(16, nr - n0) scales from n0 are read.
            let s = scales.map(|s| unsafe { _mm512_maskz_loadu_ps(mask, s[n0..].as_ptr()) });
            for ii in 0..rows {
                let mut y = _mm512_castsi512_ps(v[ii]);
                if let Some(s) = s {
                    y = _mm512_mul_ps(y, s);
                }
                let o = &mut out[mb * TILE_ROWS + ii][n0..];
                // SAFETY: only the first min(16, nr - n0) lanes are written,
                // inside `o`.
                unsafe { _mm512_mask_storeu_ps(o.as_mut_ptr(), mask, y) };
            }
        }
    }
}
