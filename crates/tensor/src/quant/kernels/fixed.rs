//! Fixed-point activations for the per-channel int8 decode GEMV on VNNI
//! (`vpdpbusd`) and AMX-INT8 tiles (`tdpbsud`/`tdpbssd`), and its scalar
//! twin.
//!
//! Widening every int8 weight to f32 (`vpmovsxbd` + `vcvtdq2ps`) before an
//! FMA costs three vector uops per 16 weights, which caps the f32-activation
//! GEMV near DRAM speed on two cores. VNNI multiplies 64 byte pairs in one uop
//! instead, so the activations are turned into integers once per call:
//!
//! * each activation row `x` (length `k`) is rounded to
//!   `x_q[j] = round(x[j] / s)` with `s = max_j |x[j]| / QMAX`, `QMAX = 2²³ − 1`
//!   (24-bit fixed point, the width of an f32 significand, relative to the
//!   row's largest magnitude);
//! * `out[r] = ((Σ_j q[r][j] · x_q[j]) · s · w_s[r])`, the integer sum exact
//!   (i64), the scales multiplied in f64 and rounded once to f32.
//!
//! The integer sum is exact, so every way of computing it (this twin, the
//! VNNI kernel with any row blocking, any thread count or batch size) gives
//! bit-identical outputs. Against the exact product of the int8 weights with
//! the f32 activations, the only error is the rounding of `x`:
//! `|out − exact| ≤ ½ · s · w_s[r] · Σ_j |q[r][j]|` (plus the final f32
//! rounding), i.e. at most `2⁻²⁴ · max|x| · Σ_j |w[r][j]|`, far below the
//! weights' own int8 rounding. This is not int8 activation quantization
//! (which OPT's outlier channels break): 24 bits are kept per row.
//!
//! VNNI multiplies unsigned bytes by signed bytes, so `x_q` is split into
//! bytes `x_q = d₀ + 2⁸·d₁ + 2¹⁶·d₂` with `d₀, d₁ ∈ [0, 255]` (unsigned, against
//! the signed weights) and `d₂ ∈ [−128, 127]`. For the top digit the roles
//! swap and the weights are made unsigned by adding 128 (`xor 0x80`):
//! `Σ q·d₂ = Σ (q + 128)·d₂ − 128 · Σ d₂`, with `Σ d₂` computed here once.
//!
//! The AMX kernels (`x86_64_amx_int8::gemv_fixed` for beams,
//! `x86_64_amx_int8::gemm_fixed` for prefill) multiply 16 weight rows by up
//! to 16 activation rows per tile product and have a signed × signed form
//! for the top digit; for up to 5 rows (beams) one tile holds every digit,
//! the top one offset by 128 like the weights above ([`TileDigits::Fused`]).
//! Their sums are the same integers.
//!
//! AVX2 has no byte dot product that cannot saturate (`vpmaddubsw` adds
//! two `u8 · i8` products into an i16), so its kernel
//! (`x86_64_avx2::gemv_fixed`) splits `x_q` into two 12-bit words instead,
//! `x_q = lo + 2¹²·hi` with `lo ∈ [0, 4095]` and `hi ∈ [−2048, 2047]`
//! ([`FixedX::pack_words`]), and multiplies them with the weights widened
//! to i16 (`vpmaddwd`: two `i16 · i16` products into an i32, exact). The
//! sums are the same integers, so its outputs are the twin's too.
//!
//! Int4 weights on AVX2 (`x86_64_avx2::gemv_fixed_i4`) take 16-bit fixed
//! point instead (`QMAX16 = 2¹⁵ − 1`, [`FixedI4::pack_words`]): one word per
//! activation, so one `vpmaddwd` per 16 weights where two 12-bit words took
//! two: about 1.35× the speed (Zen 2, one thread, 2560², 17.8–18.5 against
//! 13.3–13.5 G weights/s). The twin is the same ([`gemv_i4g`] on that
//! `x_q`), and so is the bound with `QMAX16` for `QMAX`: `2⁻¹⁶ · max|x| ·
//! Σ_j |w[r][j]|`, still far below the int4 weights' own rounding (a step
//! of `max|w| / 8` per group of 32). Its outputs are its twin's bit for
//! bit, but not the VNNI int4 kernel's.
//!
//! Rows with a NaN or infinity are not packed ([`FixedX::pack`] returns
//! `None`): the caller then runs the f32 kernel, which propagates them.

use std::cell::RefCell;

use super::{give_back, take_spare_len};

#[cfg(test)]
use crate::quant::format::Rows;

/// Largest `|x_q|`: 24-bit signed fixed point.
pub(crate) const QMAX: i32 = (1 << 23) - 1;
/// Largest `|x_q|` of the AVX2 int4 kernel's 16-bit fixed point
/// ([`FixedI4::pack_words`]).
pub(crate) const QMAX16: i32 = (1 << 15) - 1;
/// Bytes per fixed-point value (digit planes per row).
pub(crate) const DIGITS: usize = 3;
/// Digit planes are padded with zeros to a multiple of this (one `zmm`).
pub(crate) const PAD: usize = 64;
/// Most activation rows the VNNI kernel runs on per-row digit planes. Each
/// row costs 3 `vpdpbusd` per 64 weights plus a horizontal sum per digit,
/// against the f32 kernel's 4 FMAs plus a widening shared by all rows:
/// cheaper for 1–2 rows, dearer from about 4. Measured on Sapphire Rapids
/// (OPT-2.7B int8, 5 beams, 2 threads, alternating 8 runs each): 3.65 vs
/// 4.25 tok/s median with 5 rows on planes (2560×2560: 9.2–9.7 vs
/// 11.6–11.7 GB/s). 3–5 rows run on fused digits instead ([`max_m_vnni`]),
/// larger `m` on the f32 GEMV ([`Kernel::pack_gemv_x`]).
///
/// [`Kernel::pack_gemv_x`]: super::Kernel::pack_gemv_x
pub(crate) const MAX_M: usize = 2;
/// The most activation rows the VNNI kernel takes for rows of `k`: up to
/// [`FUSED_MAX_M`] (beams) when `k` is a positive multiple of 64, whose
/// digits are then fused ([`FixedX::with_tile_digits`]) so that 16
/// `vpdpbusd` per 64 weights give every row's digit sums
/// (`x86_64_avx512::gemv_fused`); else [`MAX_M`].
pub(crate) fn max_m_vnni(k: usize) -> usize {
    if k > 0 && k.is_multiple_of(64) { FUSED_MAX_M } else { MAX_M }
}
/// [`MAX_M`] with AMX-INT8 tiles (`x86_64_amx_int8::gemv_fixed`), whose cost per
/// weight does not grow with the rows (up to 16): every decode GEMV.
pub(crate) const MAX_M_TILES: usize = 8;
/// [`MAX_M`] for int4 with group 32 (`x86_64_avx512::gemv_fixed_i4`): one
/// row. Unpacking the nibbles is shared by all rows, but each row costs 6
/// `vpdpbusd` and the block sums per 128 weights, more than the f32 kernel's
/// 8 FMAs on two ports.
///
/// Beams on [`TileDigits::Fused`] digits (as int8 runs 3–5 rows) were tried
/// too: per 32-weight block and weight row, 8 `vpdpbusd` with the unpacked
/// quads broadcast, then the 16 column sums to f64 and two FMAs with the
/// block's scale. Bit-identical to a twin, but no faster than the f32 GEMV
/// (Zen 4, criterion `beams` 5 × 2560², alternating processes: 1.32 / 0.94 /
/// 1.07 ms against 1.18 / 0.86 / 1.14): the per-block conversion and FMAs
/// cost what the f32 kernel's FMAs do.
pub(crate) const MAX_M_I4: usize = 1;
/// Longest row the kernels accept: each digit's sum over `k` products
/// (`|d · q| ≤ 255 · 128`) must fit an i32 (`32640 · 65536 < 2³¹`).
pub(crate) const MAX_K: usize = 1 << 16;
/// Most activation rows the AVX2 kernel runs on 12-bit words
/// ([`FixedX::pack_words`]); more go to the f32 GEMV.
pub(crate) const MAX_M_AVX2: usize = 1;
/// Most activation rows the AVX2 kernel runs on 16-bit words
/// ([`FixedX::pack_words16`], `x86_64-i8fx16-avx2`): from 2 rows (beams) up
/// to every decode GEMV, where the f32 GEMV's two FMAs per 16 weights and
/// row become one `vpmaddwd` and one `vpaddd`.
pub(crate) const MAX_M_AVX2_W16: usize = 8;
/// Words per row of [`FixedX::pack_words`] are padded with zeros to a
/// multiple of this (16 i16 lanes, one `ymm`).
pub(crate) const WORD_PAD: usize = 16;

/// Activation rows per panel of [`FixedX::pack_pair_panels`].
pub(crate) const PAIR_PANEL: usize = 16;
/// Word pairs per chunk of the AVX2 int8 GEMM on [`FixedX::pack_pair_panels`]
/// (`x86_64_avx2::gemm_fixed`), after which its i32 lanes are added into
/// f64: each lane takes one `vpmaddwd` pair per step, `|q₀·x₀ + q₁·x₁| ≤ 2 ·
/// 128 · QMAX16 = 8 388 352`, and 256 of them (`2 147 418 112`) stay below
/// 2³¹.
pub(crate) const PAIR_CHUNK: usize = 256;

/// `m` activation rows as 24-bit fixed point, for [`gemv_i8`] and the VNNI
/// kernel. See the module docs.
pub(crate) struct FixedX {
    m: usize,
    k: usize,
    kp: usize,
    /// `x_q`, `m × k`.
    xq: Vec<i32>,
    /// Per row, [`DIGITS`] planes of `kp` bytes: `d₀`, `d₁` (u8), `d₂` (i8).
    digits: Vec<u8>,
    /// Per row: `s`.
    scale: Vec<f64>,
    /// Per row: `Σ_j d₂[j]`.
    top_sum: Vec<i32>,
    /// Per row, the two word planes of [`FixedX::pack_words`] (`lo`, then
    /// `hi`, each `k` rounded up to [`WORD_PAD`]); empty otherwise.
    words: Vec<i16>,
    /// The digits as AMX B tiles ([`FixedX::with_tile_digits`]).
    tiles: Option<TileDigits>,
}

/// Most activation rows whose three digits share one AMX B tile
/// ([`TileDigits::Fused`]): `3m` digit columns and one constant column fit
/// the tile's 16 i32 columns.
pub(crate) const FUSED_MAX_M: usize = 5;

/// The digits of [`FixedX`] laid out as AMX-INT8 B tiles, per 64-wide `k`
/// step `c` 16 tile rows; tile row `t` holds, per column, the 4 digits of
/// `k = 64c + 4t .. 64c + 4t + 4`.
pub(crate) enum TileDigits {
    /// One tile per digit `d` (`[d][c]`, 16 rows of `4m` bytes): column `i`
    /// is row `i`'s digit `d`, the top one signed (`tdpbssd`).
    Planes([Vec<u8>; DIGITS]),
    /// All three digits of `m <= FUSED_MAX_M` rows in one tile (`[c]`, 16 rows
    /// of 16 u32 columns), so one `tdpbsud` per step computes every digit sum:
    /// column `d·m + i` is row `i`'s digit `d`, the signed top digit made
    /// unsigned as `d₂ + 128` (`xor 0x80`); column `3m` is the constant 128,
    /// so its sum `128 · Σ q` turns the top column's `Σ q · (d₂ + 128)` back
    /// into `Σ q · d₂`; the other columns are 0.
    Fused(Vec<u32>),
    /// The digits of any `m > FUSED_MAX_M` rows packed densely into
    /// groups of 16 columns (`[g][c]`, each group the layout of `Fused`):
    /// column `j = d·m + i` of the `3m` (row `i`'s digit `d`, the top digit
    /// made unsigned as in `Fused`) is column `j % 16` of group `j / 16`,
    /// the last group's unused columns 0. No constant column: the kernel
    /// sums each weight row itself (`x86_64_avx512::gemv_dense`). Rows
    /// straddle groups, so all `⌈3m / 16⌉` groups are summed before any row
    /// is finished, and no lane is spent on the constant or left over
    /// between rows: 6 groups for the Q-former's 32 queries (5-row `Fused`
    /// chunks took 6 and a 2-row tail on digit planes), 12 for 64 rows (13
    /// chunks), 19 for 100 (20), 57 for 300 (60).
    Dense(Vec<u32>),
}

impl FixedX {
    /// Packs `x[m, k]`, or `None` if a value is not finite or `k > MAX_K`.
    pub(crate) fn pack(x: &[f32], m: usize, k: usize) -> Option<Self> {
        let mut p = Self::quantize(x, m, k, QMAX)?;
        let kp = p.kp;
        p.digits = take_spare_len(&DIGIT_BUF, m * DIGITS * kp, 0);
        for i in 0..m {
            let planes = &mut p.digits[i * DIGITS * kp..(i + 1) * DIGITS * kp];
            p.top_sum[i] = split_digits(&p.xq[i * k..(i + 1) * k], planes, kp);
        }
        Some(p)
    }

    /// Packs `x[m, k]` as the 12-bit word planes of the AVX2 kernel
    /// (`x_q = lo + 2¹²·hi`, see the module docs) instead of the byte
    /// digits, or `None` as [`FixedX::pack`].
    pub(crate) fn pack_words(x: &[f32], m: usize, k: usize) -> Option<Self> {
        let mut p = Self::quantize(x, m, k, QMAX)?;
        let kw = p.kw();
        p.words = take_spare_len(&WORD_BUF, m * 2 * kw, 0);
        for i in 0..m {
            let (lo, hi) = p.words[i * 2 * kw..(i + 1) * 2 * kw].split_at_mut(kw);
            split_words(&p.xq[i * k..(i + 1) * k], lo, hi);
        }
        Some(p)
    }

    /// Packs `x[m, k]` as 16-bit fixed point (`QMAX16`, the bound `2⁻¹⁶ ·
    /// max|x| · Σ|w|` of the module docs) for the AVX2 int8 GEMM of prompts
    /// (`x86_64_avx2::gemm_fixed`): panels of [`PAIR_PANEL`] rows, in each
    /// panel the words `2t, 2t + 1` of its 16 rows side by side, `[t][row][2]`
    /// ([`FixedX::pair_panel`]), so that one `vpmaddwd` of a broadcast weight
    /// pair gives 8 rows two products each. Rows past `m` and the word past
    /// an odd `k` are 0. `None` as [`FixedX::pack`].
    pub(crate) fn pack_pair_panels(x: &[f32], m: usize, k: usize) -> Option<Self> {
        let mut p = Self::quantize(x, m, k, QMAX16)?;
        let k2 = k.div_ceil(2);
        p.words = take_spare_len(&WORD_BUF, m.div_ceil(PAIR_PANEL) * PAIR_PANEL * 2 * k2, 0);
        let xq = &p.xq;
        // |x_q| <= QMAX16: every value fits an i16.
        let at = |i: usize, j: usize| if i < m && j < k { xq[i * k + j] as i16 } else { 0 };
        for (q, panel) in p.words.chunks_exact_mut(PAIR_PANEL * 2 * k2).enumerate() {
            for (t, step) in panel.chunks_exact_mut(PAIR_PANEL * 2).enumerate() {
                for (l, pair) in step.chunks_exact_mut(2).enumerate() {
                    let i = PAIR_PANEL * q + l;
                    pair[0] = at(i, 2 * t);
                    pair[1] = at(i, 2 * t + 1);
                }
            }
        }
        Some(p)
    }

    /// Packs `x[m, k]` as 16-bit fixed point (`QMAX16`) for the AVX2 int8
    /// GEMV of several rows (`x86_64_avx2::gemv_fixed_w16`): one word per
    /// activation, each row `k` rounded up to [`WORD_PAD`] words, zeros past
    /// `k` ([`FixedX::words16`]). `None` as [`FixedX::pack`].
    pub(crate) fn pack_words16(x: &[f32], m: usize, k: usize) -> Option<Self> {
        let mut p = Self::quantize(x, m, k, QMAX16)?;
        let kw = p.kw();
        p.words = take_spare_len(&WORD_BUF, m * kw, 0);
        for (row, xq) in p.words.chunks_exact_mut(kw).zip(p.xq.chunks_exact(k.max(1))) {
            // |x_q| <= QMAX16: every value fits an i16.
            for (d, &q) in row.iter_mut().zip(xq) {
                *d = q as i16;
            }
            row[k..].fill(0);
        }
        Some(p)
    }

    /// Row `i`'s words of [`FixedX::pack_words16`], `kw` of them.
    ///
    /// # Panics
    /// If the rows were packed otherwise.
    pub(crate) fn words16(&self, i: usize) -> &[i16] {
        let kw = self.kw();
        assert_eq!(self.words.len(), self.m * kw, "FixedX: no 16-bit words (see pack_words16)");
        &self.words[i * kw..(i + 1) * kw]
    }

    /// Word pairs per row of [`FixedX::pack_pair_panels`]: `⌈k / 2⌉`.
    pub(crate) fn pairs(&self) -> usize {
        self.k.div_ceil(2)
    }

    /// Panel `q` of [`FixedX::pack_pair_panels`]: `32 · pairs` words.
    ///
    /// # Panics
    /// If the rows were packed otherwise, or `q` is past the last panel.
    pub(crate) fn pair_panel(&self, q: usize) -> &[i16] {
        let len = PAIR_PANEL * 2 * self.pairs();
        assert_eq!(self.words.len(), self.m.div_ceil(PAIR_PANEL) * len, "FixedX: no pair panels");
        &self.words[q * len..(q + 1) * len]
    }

    /// Padded row length of a word plane (a multiple of [`WORD_PAD`]).
    pub(crate) fn kw(&self) -> usize {
        self.k.next_multiple_of(WORD_PAD)
    }

    /// Row `i`'s word planes `(lo, hi)` ([`FixedX::pack_words`]), `kw` each.
    ///
    /// # Panics
    /// If the rows were packed without them.
    pub(crate) fn words(&self, i: usize) -> (&[i16], &[i16]) {
        let kw = self.kw();
        assert_eq!(self.words.len(), self.m * 2 * kw, "FixedX: no word planes (see pack_words)");
        self.words[i * 2 * kw..(i + 1) * 2 * kw].split_at(kw)
    }

    /// `x_q` (`|x_q| <= qmax`) and `s` of every row, without the int8 digit
    /// planes (the int4 packing lays its own out), or `None` as
    /// [`FixedX::pack`].
    fn quantize(x: &[f32], m: usize, k: usize, qmax: i32) -> Option<Self> {
        let x = &x[..m * k];
        if k > MAX_K || !all_finite(x) {
            return None;
        }
        let mut p = FixedX {
            m,
            k,
            kp: k.next_multiple_of(PAD),
            xq: take_spare_len(&XQ_BUF, m * k, 0),
            digits: Vec::new(),
            scale: vec![0.0; m],
            top_sum: vec![0; m],
            words: Vec::new(),
            tiles: None,
        };
        for (i, row) in x.chunks_exact(k.max(1)).enumerate().take(m) {
            p.scale[i] = quantize_row(row, &mut p.xq[i * k..(i + 1) * k], qmax);
        }
        Some(p)
    }

    /// Adds the digits as AMX B tiles ([`TileDigits`]; `k % 64 == 0` only,
    /// else unchanged): [`TileDigits::Fused`] for `m <= FUSED_MAX_M`, else
    /// [`TileDigits::Planes`].
    pub(crate) fn with_tile_digits(mut self) -> Self {
        let (m, k, kp) = (self.m, self.k, self.kp);
        if !k.is_multiple_of(64) {
            return self;
        }
        // Quad q = 16c + t of a digit plane goes to step c, tile row t.
        let tiles = if m <= FUSED_MAX_M {
            // As u32 columns: one quad of one digit plane each; zeros elsewhere.
            let mut b = take_spare_len(&FUSED_BUF, k * 4, 0);
            let mut src = [&[][..]; 3 * FUSED_MAX_M];
            for i in 0..m {
                for d in 0..DIGITS {
                    src[d * m + i] = &self.planes(i)[d * kp..d * kp + k];
                }
            }
            fuse_columns(&src[..3 * m], 2 * m, true, &mut b);
            TileDigits::Fused(b)
        } else {
            TileDigits::Planes(core::array::from_fn(|d| {
                let mut b = vec![0u8; m * k];
                for i in 0..m {
                    let plane = &self.planes(i)[d * kp..d * kp + k];
                    for (q, quad) in plane.chunks_exact(4).enumerate() {
                        b[q * 4 * m + 4 * i..q * 4 * m + 4 * i + 4].copy_from_slice(quad);
                    }
                }
                b
            }))
        };
        self.tiles = Some(tiles);
        self
    }

    /// Adds [`TileDigits::Dense`] (`k % 64 == 0` only, else unchanged).
    pub(crate) fn with_dense_digits(mut self) -> Self {
        let (m, k, kp) = (self.m, self.k, self.kp);
        if !k.is_multiple_of(64) {
            return self;
        }
        let cols = DIGITS * m;
        let mut b = take_spare_len(&FUSED_BUF, cols.div_ceil(16) * 4 * k, 0);
        let column = |c: usize| {
            let (d, i) = (c / m, c % m);
            &self.planes(i)[d * kp..d * kp + k]
        };
        let mut src = [&[][..]; 16];
        for (g, bg) in b.chunks_exact_mut(4 * k).enumerate() {
            let n = cols.min(16 * g + 16) - 16 * g;
            for (j, p) in src[..n].iter_mut().enumerate() {
                *p = column(16 * g + j);
            }
            // Columns 2m.. hold the top digits.
            let top = (2 * m).saturating_sub(16 * g).min(n);
            fuse_columns(&src[..n], top, false, bg);
        }
        self.tiles = Some(TileDigits::Dense(b));
        self
    }

    /// The B tiles of [`FixedX::with_tile_digits`], if built.
    pub(crate) fn tile_digits(&self) -> Option<&TileDigits> {
        self.tiles.as_ref()
    }

    /// Activation rows.
    pub(crate) fn m(&self) -> usize {
        self.m
    }

    /// Row length.
    pub(crate) fn k(&self) -> usize {
        self.k
    }

    /// Padded row length of a digit plane (a multiple of [`PAD`]).
    pub(crate) fn kp(&self) -> usize {
        self.kp
    }

    /// Row `i`'s [`DIGITS`] digit planes, `DIGITS · kp` bytes.
    pub(crate) fn planes(&self, i: usize) -> &[u8] {
        &self.digits[i * DIGITS * self.kp..(i + 1) * DIGITS * self.kp]
    }

    /// `Σ q · x_q` from the per-digit sums `t[d] = Σ_j (digit d operand product)`
    /// as the VNNI kernel forms them (see the module docs).
    pub(crate) fn combine(&self, i: usize, t: [i32; DIGITS]) -> i64 {
        i64::from(t[0]) + (i64::from(t[1]) << 8) + ((i64::from(t[2]) - 128 * i64::from(self.top_sum[i])) << 16)
    }

    /// Row `i`'s scale `s` (`x ≈ s · x_q`; 0 for an all-zero row).
    pub(crate) fn scale(&self, i: usize) -> f64 {
        self.scale[i]
    }

    /// The output value of row `i` for the integer dot `dot` and weight scale `ws`.
    pub(crate) fn finish(&self, i: usize, dot: i64, ws: f32) -> f32 {
        (dot as f64 * self.scale[i] * f64::from(ws)) as f32
    }
}

thread_local! {
    /// Per-thread buffers of [`FixedX`] (see [`super::SpareBuf`]): `x_q`, the digit
    /// planes, the fused B tiles.
    static XQ_BUF: RefCell<Vec<Vec<i32>>> = const { RefCell::new(Vec::new()) };
    static DIGIT_BUF: RefCell<Vec<Vec<u8>>> = const { RefCell::new(Vec::new()) };
    static FUSED_BUF: RefCell<Vec<Vec<u32>>> = const { RefCell::new(Vec::new()) };
    static WORD_BUF: RefCell<Vec<Vec<i16>>> = const { RefCell::new(Vec::new()) };
}

impl Drop for FixedX {
    fn drop(&mut self) {
        give_back(&XQ_BUF, std::mem::take(&mut self.xq));
        give_back(&DIGIT_BUF, std::mem::take(&mut self.digits));
        give_back(&WORD_BUF, std::mem::take(&mut self.words));
        if let Some(TileDigits::Fused(b) | TileDigits::Dense(b)) = self.tiles.take() {
            give_back(&FUSED_BUF, b);
        }
    }
}

/// Defines `fn $name` that runs `$body` compiled for AVX-512 where the CPU
/// has it, else as is. The packing loops below vectorize there (the
/// crate's baseline is SSE2); the same IEEE and integer operations either
/// way, so the same results.
macro_rules! avx512_twin {
    ($(#[$meta:meta])* fn $name:ident($($a:ident: $t:ty),*) -> $r:ty = $body:ident) => {
        $(#[$meta])*
        fn $name($($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
                fn fast($($a: $t),*) -> $r {
                    $body($($a),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                {
                    // SAFETY: the features were detected on this CPU.
                    return unsafe { fast($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}

avx512_twin!(
    /// Whether every value is finite.
    fn all_finite(x: &[f32]) -> bool = all_finite_body
);
avx512_twin!(
    /// Rounds `row` to `xq` (`|x_q| <= qmax`: `QMAX` or `QMAX16`, see the
    /// module docs); returns the scale `s = max|x| / qmax`, 0 for an
    /// all-zero row (whose `xq` is set to 0).
    fn quantize_row(row: &[f32], xq: &mut [i32], qmax: i32) -> f64 = quantize_row_body
);
avx512_twin!(
    /// Splits `xq` into the digit planes `d₀, d₁, d₂` (each `kp` bytes) of
    /// `planes`; returns `Σ d₂`.
    fn split_digits(xq: &[i32], planes: &mut [u8], kp: usize) -> i32 = split_digits_body
);

/// The 16 u32 columns of [`TileDigits::Fused`] rows from the digit planes
/// `src` (columns `0..src.len()`; those from `top` on hold top digits,
/// made unsigned with `xor 0x80`), then the constant column `0x80808080`
/// if `constant`, then zeros, into `b` (every element written; `4k` u32
/// for planes of `k` bytes): `x86_64_avx512::fuse_columns` (a register
/// transpose per 64-wide step) where the CPU has AVX-512, else
/// [`fuse_columns_body`], its scalar twin (the same bytes, tested).
fn fuse_columns(src: &[&[u8]], top: usize, constant: bool, b: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = super::x86_64_avx512::Avx512Isa::new() {
        return super::x86_64_avx512::fuse_columns(isa, src, top, constant, b);
    }
    fuse_columns_body(src, top, constant, b)
}

/// Scalar twin of `x86_64_avx512::fuse_columns`: one u32 (a quad of one
/// digit plane) per store.
fn fuse_columns_body(src: &[&[u8]], top: usize, constant: bool, b: &mut [u32]) {
    let cols = src.len();
    assert!(cols + usize::from(constant) <= 16 && top <= cols, "fuse_columns: {cols} planes");
    for (q, row) in b.chunks_exact_mut(16).enumerate() {
        for (c, plane) in src.iter().enumerate() {
            let x = &plane[4 * q..4 * q + 4];
            let v = u32::from_le_bytes([x[0], x[1], x[2], x[3]]);
            row[c] = if c >= top { v ^ 0x8080_8080 } else { v };
        }
        let rest = if constant {
            row[cols] = 0x8080_8080;
            cols + 1
        } else {
            cols
        };
        row[rest..].fill(0);
    }
}

/// Without an early exit, so it vectorizes.
#[inline(always)]
fn all_finite_body(x: &[f32]) -> bool {
    const EXP: u32 = 0x7f80_0000;
    for c in x.chunks(256) {
        let mut bad = 0u32;
        for v in c {
            bad |= u32::from(v.to_bits() & EXP == EXP);
        }
        if bad != 0 {
            return false;
        }
    }
    true
}

#[inline(always)]
fn quantize_row_body(row: &[f32], xq: &mut [i32], qmax: i32) -> f64 {
    let max = row.iter().fold(0.0f32, |a, v| a.max(v.abs()));
    if max == 0.0 {
        xq.fill(0);
        return 0.0; // s = 0, x_q = 0: the outputs are exactly 0.
    }
    let (inv, lim) = (f64::from(qmax) / f64::from(max), f64::from(qmax));
    for (q, &v) in xq.iter_mut().zip(row) {
        // round_ties_even(clamp(y)) (= clamp(round(y)): the bounds are
        // integers), read from the low bits of `y + 1.5 · 2⁵²`, whose
        // addition rounds to an integer: no float-to-int conversion, so
        // the loop vectorizes.
        let t = (f64::from(v) * inv).clamp(-lim, lim) + MAGIC;
        *q = t.to_bits() as u32 as i32;
    }
    f64::from(max) / f64::from(qmax)
}

#[inline(always)]
fn split_digits_body(xq: &[i32], planes: &mut [u8], kp: usize) -> i32 {
    let (d0, rest) = planes.split_at_mut(kp);
    let (d1, d2) = rest.split_at_mut(kp);
    let mut top_sum = 0;
    for (j, &q) in xq.iter().enumerate() {
        d0[j] = q as u8;
        d1[j] = (q >> 8) as u8;
        let top = q >> 16; // in [-128, 127]
        d2[j] = top as i8 as u8;
        top_sum += top;
    }
    // The padding: zeros (the VNNI kernel multiplies d₂'s with 128).
    let k = xq.len();
    for plane in [d0, d1, d2] {
        plane[k..].fill(0);
    }
    top_sum
}

/// Splits `xq` into the word planes `lo = x_q mod 2¹²` and `hi = x_q >> 12`
/// (arithmetic), zeros past `xq.len()`.
fn split_words(xq: &[i32], lo: &mut [i16], hi: &mut [i16]) {
    for ((l, h), &q) in lo.iter_mut().zip(hi.iter_mut()).zip(xq) {
        *l = (q & 0xFFF) as i16;
        *h = (q >> 12) as i16; // |x_q| < 2²³: in [-2048, 2047]
    }
    let k = xq.len();
    lo[k..].fill(0);
    hi[k..].fill(0);
}

/// `1.5 · 2⁵²`: adding it to `|v| < 2⁵¹` rounds `v` to an integer (ties to
/// even) and leaves it in the low mantissa bits (`f64::round_ties_even` is
/// a libm call on baseline x86-64, which has no SSE4.1 `roundsd`).
const MAGIC: f64 = 6_755_399_441_055_744.0;

/// Activations packed by `Kernel::pack_gemv_x`, per weight format.
pub(crate) enum Packed {
    /// Per-channel int8.
    I8(FixedX),
    /// Per-channel int8 on 16-bit words ([`FixedX::pack_words16`]: AVX2, beams).
    I8W16(FixedX),
    /// Int4 with group 32.
    I4(FixedI4),
}

/// Int4 weights (group size 32) in fixed point: the digits of [`FixedX`],
/// laid out for the packed nibbles, for `x86_64_avx512::gemv_fixed_i4`.
///
/// The kernel reads 64 weight bytes (128 weights, four 32-weight blocks)
/// per step and unpacks the low nibbles (the first 16 weights of each
/// block) and the high nibbles (the last 16). So each digit plane holds,
/// per step, the digits of those 64 "low" weights, then of the 64 "high"
/// ones. Every digit is multiplied with the nibble itself, `u = q + 8`
/// (`0..=15`: the signed operand of `vpdpbusd` for digits 0 and 1, the
/// unsigned one for the signed top digit), so each 32-bit lane (eight
/// weights) sums `Σ u · x_q`. The kernel adds a block's four lanes and
/// subtracts the block's correction `8 · Σ x_q`, one i32 per block. In
/// wrapping 32-bit arithmetic throughout: `Σ u · x_q` may pass 2³¹, but the
/// block's sum `D_b = Σ_{j in b} q_j · x_q[j]` is exact (`|D_b| < 2³¹`);
/// see [`gemv_i4g`] for how the blocks are scaled and added.
///
/// The kernel takes steps two at a time, so the planes and the corrections
/// are padded to an even number of steps, with zeros past the row's end.
pub(crate) struct FixedI4 {
    x: FixedX,
    /// Steps of 128 weights per row.
    steps: usize,
    /// Per row, [`DIGITS`] planes of `128 · padded_steps` bytes.
    planes: Vec<u8>,
    /// Per row, `x_q` as `k` words ([`FixedI4::pack_words`]); empty otherwise.
    words: Vec<i16>,
    /// Per row, `4 · padded_steps` block corrections `8 · Σ x_q`.
    corr: Vec<i32>,
}

impl FixedI4 {
    /// Packs `x[m, k]` (`k % 32 == 0`), or `None` as [`FixedX::pack`].
    pub(crate) fn pack(x: &[f32], m: usize, k: usize) -> Option<Self> {
        let fx = if k.is_multiple_of(32) { FixedX::quantize(x, m, k, QMAX)? } else { return None };
        Some(Self::with_corrections(fx, true))
    }

    /// Packs `x[m, k]` (`k % 32 == 0`) for the AVX2 kernel
    /// (`x86_64_avx2::gemv_fixed_i4`) in 16-bit fixed point (`|x_q| <=
    /// QMAX16`, see the module docs): `x_q` as one word per activation in
    /// weight order ([`FixedI4::words`]), no digit planes, and the block
    /// corrections; `None` as [`FixedX::pack`].
    pub(crate) fn pack_words(x: &[f32], m: usize, k: usize) -> Option<Self> {
        let fx = if k.is_multiple_of(32) { FixedX::quantize(x, m, k, QMAX16)? } else { return None };
        let mut p = Self::with_corrections(fx, false);
        // |x_q| <= QMAX16: every value fits an i16.
        p.words = p.x.xq.iter().map(|&q| q as i16).collect();
        Some(p)
    }

    /// The block corrections of `fx`'s rows and, if `digit_planes`, the
    /// digit planes of the VNNI kernel.
    fn with_corrections(fx: FixedX, digit_planes: bool) -> Self {
        let (m, k) = (fx.m, fx.k);
        let steps = k.div_ceil(128);
        let padded = steps.next_multiple_of(2);
        let plane = 128 * padded;
        let mut planes = vec![0u8; if digit_planes { m * DIGITS * plane } else { 0 }];
        let mut corr = vec![0i32; m * 4 * padded];
        for i in 0..m {
            let xq = &fx.xq[i * k..(i + 1) * k];
            block_corrections(xq, &mut corr[i * 4 * padded..(i + 1) * 4 * padded]);
            if !digit_planes {
                continue;
            }
            let pl = &mut planes[i * DIGITS * plane..(i + 1) * DIGITS * plane];
            // Block b (32 weights) of step s = b / 4, slot jb = b % 4: weights
            // 0..16 at plane offset 128s + 16jb, weights 16..32 at + 64. Both
            // halves' weights 4l..4l + 4 fall in lane 4jb + l of the step.
            for (b, blk) in xq.chunks_exact(32).enumerate() {
                let (st, jb) = (b / 4, b % 4);
                for (h, half) in blk.chunks_exact(16).enumerate() {
                    let at = st * 128 + h * 64 + jb * 16;
                    for d in 0..DIGITS {
                        for (p, &q) in pl[d * plane + at..][..16].iter_mut().zip(half) {
                            *p = (q >> (8 * d)) as u8;
                        }
                    }
                }
            }
        }
        FixedI4 { x: fx, steps, planes, words: Vec::new(), corr }
    }

    /// The fixed-point rows (scales, `x_q`).
    pub(crate) fn x(&self) -> &FixedX {
        &self.x
    }

    /// Steps of 128 weights.
    pub(crate) fn steps(&self) -> usize {
        self.steps
    }

    /// Row `i`'s digit planes (`DIGITS` of `128 · padded_steps` bytes,
    /// `padded_steps` = `steps` rounded up to even).
    pub(crate) fn planes(&self, i: usize) -> &[u8] {
        let n = DIGITS * 128 * self.steps.next_multiple_of(2);
        &self.planes[i * n..(i + 1) * n]
    }

    /// Row `i`'s `x_q` as `k` words ([`FixedI4::pack_words`]).
    ///
    /// # Panics
    /// If the rows were packed without them.
    pub(crate) fn words(&self, i: usize) -> &[i16] {
        let k = self.x.k;
        assert_eq!(self.words.len(), self.x.m * k, "FixedI4: no words (see pack_words)");
        &self.words[i * k..(i + 1) * k]
    }

    /// Row `i`'s block corrections (`4 · padded_steps`).
    pub(crate) fn corr(&self, i: usize) -> &[i32] {
        let n = 4 * self.steps.next_multiple_of(2);
        &self.corr[i * n..(i + 1) * n]
    }

    /// Output of row `i` from the eight partial sums of [`gemv_i4g`].
    pub(crate) fn finish(&self, i: usize, acc: [f64; 8]) -> f32 {
        let sum4 = |a: &[f64]| (a[0] + a[1]) + (a[2] + a[3]);
        ((sum4(&acc[..4]) + sum4(&acc[4..])) * self.x.scale[i]) as f32
    }
}

/// `cr[b] = 8 · Σ x_q` over each 32-weight block `b` of one row, in
/// wrapping 32-bit arithmetic (see [`FixedI4`]); the rest of `cr` stays 0.
fn block_corrections(xq: &[i32], cr: &mut [i32]) {
    for (c, blk) in cr.iter_mut().zip(xq.chunks_exact(32)) {
        *c = blk.iter().fold(0i32, |a, &q| a.wrapping_add(q)).wrapping_mul(8);
    }
}

/// Scalar twin of the int4 (group 32) fixed-point kernel: per 32-weight
/// block `b`, the exact `D_b = Σ q · x_q`; eight f64 partial sums
/// `acc[b % 8] = fma(D_b, s_b, acc[b % 8])` in block order; the output
/// `(((acc₀ + acc₁) + (acc₂ + acc₃)) + ((acc₄ + acc₅) + (acc₆ + acc₇))) · s`
/// rounded to f32.
///
/// # Panics
/// If `w` is not int4 with group 32, or as [`gemv_i8`].
#[cfg(test)]
pub(crate) fn gemv_i4g(xp: &FixedI4, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I4G(q, s, 32) = w else { panic!("fixed-point GEMV: int4 with group 32 only") };
    let k = xp.x.k;
    assert_eq!(out.len(), xp.x.m, "fixed-point GEMV: output rows");
    let nib = |row: &[u8], j: usize| {
        let byte = row[(j / 32) * 16 + j % 16];
        i64::from(if j % 32 < 16 { byte & 0xF } else { byte >> 4 }) - 8
    };
    for (i, o) in out.iter_mut().enumerate() {
        let xq = &xp.x.xq[i * k..(i + 1) * k];
        for (r, v) in o.iter_mut().enumerate() {
            let row = &q[r * k / 2..(r + 1) * k / 2];
            let mut acc = [0.0f64; 8];
            for b in 0..k / 32 {
                let d: i64 = (b * 32..(b + 1) * 32).map(|j| nib(row, j) * i64::from(xq[j])).sum();
                let sb = f64::from(half::f16::from_bits(s[r * (k / 32) + b]).to_f32());
                acc[b % 8] = (d as f64).mul_add(sb, acc[b % 8]);
            }
            *v = xp.finish(i, acc);
        }
    }
}

/// Scalar twin of the VNNI kernel: `out[i][r] = finish(Σ_j q[r][j] · x_q[i][j])`
/// for per-channel int8 rows `w`, every activation row of `xp`.
///
/// # Panics
/// If `w` is not per-channel int8, `out` has other than `xp.m()` rows, or
/// the rows differ in length or ask for more weight rows than `w` holds.
#[cfg(test)]
pub(crate) fn gemv_i8(xp: &FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
    let Rows::I8(q, s) = w else { panic!("fixed-point GEMV: per-channel int8 weights only") };
    let k = xp.k;
    assert_eq!(out.len(), xp.m, "fixed-point GEMV: output rows");
    for (i, o) in out.iter_mut().enumerate() {
        let xq = &xp.xq[i * k..(i + 1) * k];
        for (r, v) in o.iter_mut().enumerate() {
            let dot: i64 = q[r * k..(r + 1) * k].iter().zip(xq).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum();
            *v = xp.finish(i, dot, s[r]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quant::format::{QMatrix, QuantScheme};
    #[cfg(target_arch = "x86_64")]
    use crate::quant::kernels::TileX;
    use crate::quant::kernels::{Kernel, KernelKind, available_kernels};

    /// xorshift64*, uniform in [-1, 1).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let u = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40;
            u as f32 / (1u64 << 23) as f32 - 1.0
        }
        fn vec(&mut self, n: usize) -> Vec<f32> {
            (0..n).map(|_| self.next()).collect()
        }
    }

    /// Activations with OPT-like outliers: a few channels 60× the rest,
    /// one all-zero row, one row of a single nonzero value.
    fn activations(rng: &mut Rng, m: usize, k: usize) -> Vec<f32> {
        let mut x = rng.vec(m * k);
        for (i, row) in x.chunks_exact_mut(k).enumerate() {
            match i % 4 {
                1 => row.iter_mut().step_by(7).for_each(|v| *v *= 60.0),
                2 if i == 2 => row.fill(0.0),
                3 => {
                    row.fill(0.0);
                    row[k / 2] = -3.5;
                }
                _ => {}
            }
        }
        x
    }

    /// The `m × n` outputs `f` writes into NaN-filled rows.
    fn outputs(m: usize, n: usize, f: impl FnOnce(&mut [&mut [f32]])) -> Vec<Vec<f32>> {
        let mut rows = vec![vec![f32::NAN; n]; m];
        f(&mut rows.iter_mut().map(|v| &mut v[..]).collect::<Vec<_>>());
        rows
    }

    /// Asserts `got[i][r]` and `want[i][r]` have the same bits everywhere.
    fn assert_same_bits(got: &[Vec<f32>], want: &[Vec<f32>], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: rows");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert_eq!(g.len(), w.len(), "{what}: row {i} length");
            for (r, (a, b)) in g.iter().zip(w).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "{what} [{i},{r}]: {a} vs twin {b}");
            }
        }
    }

    /// The host's kernels whose path `name` (decode or prefill) runs in
    /// fixed point (`fx24`).
    fn fixed_kernels(name: impl Fn(&Kernel) -> &'static str) -> Vec<Kernel> {
        available_kernels().into_iter().filter_map(Kernel::new).filter(|k| name(k).contains("fx24")).collect()
    }

    /// The most activation rows `kernel` runs in fixed point for rows of
    /// `k`, and the fewest it runs on digit tiles (none: above the most).
    fn fixed_rows(kernel: &Kernel, k: usize) -> (usize, usize) {
        let name = kernel.decode_name(QuantScheme::Int8 { group: 0 });
        if name.contains("amx") {
            (MAX_M_TILES, 2)
        } else if name.contains("avx2") {
            (MAX_M_AVX2, MAX_M_AVX2 + 1)
        } else {
            (max_m_vnni(k), MAX_M + 1)
        }
    }

    /// Every kernel that packs fixed-point activations gives the twin's
    /// outputs bit for bit: tails (`k % 64`), 1..8 activation rows, weight
    /// rows that do not fill a block, and the full int8 range (±127).
    #[test]
    fn vnni_kernel_is_bit_identical_to_twin() {
        let kernels: Vec<Kernel> = available_kernels().into_iter().filter_map(Kernel::new).collect();
        let scheme = QuantScheme::Int8 { group: 0 };
        let mut rng = Rng(0x0f1c_ed24);
        let mut cases = 0;
        for k in [1usize, 17, 63, 64, 65, 130, 192, 640, 2565] {
            // 16-row tile groups and the rest (AMX), blocks of 3 (VNNI, two rows).
            for n in [1usize, 2, 3, 9, 16, 37, 80] {
                let w = rng.vec(n * k);
                let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
                for m in 1..=8 {
                    let x = activations(&mut rng, m, k);
                    let xp = FixedX::pack(&x, m, k).expect("finite");
                    let want = outputs(m, n, |o| gemv_i8(&xp, q.rows(0, n), o));
                    for kernel in &kernels {
                        let name = kernel.decode_name(scheme);
                        if !name.contains("fx24") {
                            continue;
                        }
                        // The kernels take any m (VNNI planes in passes of two rows, fused
                        // digits up to 5, tiles up to 16, AVX2 words row by row); calls only
                        // send m <= max_m_vnni(k) (VNNI), MAX_M_TILES or MAX_M_AVX2.
                        let (max_m, min_fused) = fixed_rows(kernel, k);
                        let packed = kernel.pack_gemv_x(scheme, &x, m, k);
                        if name.contains("avx2") && m > MAX_M_AVX2 {
                            // Beams take 16-bit words (`avx2_words16_bit_identical_to_twin`).
                            assert!(matches!(packed, Some(Packed::I8W16(_))), "{name} m={m}: 16-bit words");
                            continue;
                        }
                        assert_eq!(packed.is_some(), m <= max_m, "{name} m={m}");
                        assert_eq!(
                            matches!(&packed, Some(Packed::I8(p)) if p.tile_digits().is_some()),
                            (min_fused..=max_m).contains(&m) && k % 64 == 0,
                            "{name} m={m} k={k}: digit tiles"
                        );
                        let repack = || {
                            if name.contains("avx2") { FixedX::pack_words(&x, m, k) } else { FixedX::pack(&x, m, k) }
                        };
                        let xk = packed.unwrap_or_else(|| Packed::I8(repack().unwrap()));
                        let got = outputs(m, n, |o| kernel.gemv_fixed(&xk, q.rows(0, n), o));
                        assert_same_bits(&got, &want, &format!("{name} m={m} n={n} k={k}"));
                        cases += 1;
                    }
                }
            }
        }
        let fixed: Vec<_> = kernels.iter().map(|k| k.decode_name(scheme)).filter(|n| n.contains("fx24")).collect();
        eprintln!("fixed-point GEMV: {cases} kernel cases ({fixed:?} on this host)");
        assert_eq!(cases > 0, !fixed.is_empty());
    }

    /// The AVX2 GEMV of 2..=8 rows on 16-bit words (`x86_64-i8fx16-avx2`)
    /// gives its twin's bits (`gemv_i8` on the same packing): tails (`k %
    /// 16`), passes of 4 rows and the rest, odd weight rows, several i32
    /// chunks, and rows at the i32 bound (every weight ±127, every
    /// activation at its row's maximum, so a longer chunk overflows).
    #[test]
    fn avx2_words16_bit_identical_to_twin() {
        let scheme = QuantScheme::Int8 { group: 0 };
        let kernels: Vec<Kernel> = available_kernels()
            .into_iter()
            .filter_map(Kernel::new)
            .filter(|k| k.gemv_name(scheme, 2, 64) == "x86_64-i8fx16-avx2")
            .collect();
        if kernels.is_empty() {
            eprintln!("no 16-bit AVX2 GEMV on this host: skipped");
            return;
        }
        let mut rng = Rng(0x3c6e_f372_fe94_f82b);
        let mut cases = 0;
        for k in [1usize, 15, 16, 17, 100, 2565, 8195] {
            for n in [1usize, 2, 3, 37] {
                for m in 2..=MAX_M_AVX2_W16 {
                    let extreme = k == 8195 && n == 3;
                    let (w, x) = if extreme {
                        let w = (0..n * k).map(|i| if (i / k) % 2 == 0 { 1.0 } else { -1.0 }).collect();
                        (w, (0..m * k).map(|i| if (i / k) % 2 == 0 { 2.5 } else { -2.5 }).collect())
                    } else {
                        (rng.vec(n * k), activations(&mut rng, m, k))
                    };
                    let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
                    let twin = FixedX::pack_words16(&x, m, k).expect("finite");
                    let want = outputs(m, n, |o| gemv_i8(&twin, q.rows(0, n), o));
                    if extreme {
                        let full = k as f32 * 2.5;
                        assert!((want[0][0].abs() - full).abs() <= 1e-5 * full, "extreme: {}", want[0][0]);
                    }
                    for kernel in &kernels {
                        let packed = kernel.pack_gemv_x(scheme, &x, m, k).expect("packed");
                        assert!(matches!(packed, Packed::I8W16(_)), "m={m}: 16-bit words");
                        let got = outputs(m, n, |o| kernel.gemv_fixed(&packed, q.rows(0, n), o));
                        assert_same_bits(&got, &want, &format!("x86_64-i8fx16-avx2 m={m} n={n} k={k}"));
                        cases += 1;
                    }
                }
            }
        }
        eprintln!("16-bit AVX2 GEMV: {cases} cases");
    }

    /// At the longest rows (`MAX_K`), with every weight ±127 and every
    /// activation at the row's maximum (`x_q = QMAX`, the largest digits and
    /// words), each fixed-point kernel's partial sums still fit their lanes:
    /// outputs equal the twin's, bit for bit. One row and the largest row
    /// count of each kernel.
    #[test]
    fn fixed_point_sums_do_not_overflow_at_max_k() {
        let scheme = QuantScheme::Int8 { group: 0 };
        let kernels = fixed_kernels(|k| k.decode_name(scheme));
        let (n, k) = (5, MAX_K);
        let mut w = vec![1.0f32; n * k];
        w[k..2 * k].fill(-1.0); // row 1 all −127; row 4 mixed
        for (j, v) in w[4 * k..].iter_mut().enumerate() {
            *v = if j % 3 == 0 { -1.0 } else { 1.0 };
        }
        let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
        for kernel in &kernels {
            let name = kernel.decode_name(scheme);
            for m in [1, fixed_rows(kernel, k).0] {
                let mut x = vec![2.5f32; m * k];
                x[k..].fill(-2.5); // rows after the first at −max
                let packed = kernel.pack_gemv_x(scheme, &x, m, k).expect("packed");
                let twin = FixedX::pack(&x, m, k).unwrap();
                let want = outputs(m, n, |o| gemv_i8(&twin, q.rows(0, n), o));
                let full = k as f32 * 2.5; // Σ 1.0 · 2.5, the top of the range
                assert!((want[0][0] - full).abs() <= 1e-5 * full && (want[0][1] + full).abs() <= 1e-5 * full);
                let got = outputs(m, n, |o| kernel.gemv_fixed(&packed, q.rows(0, n), o));
                assert_same_bits(&got, &want, &format!("{name} m={m} k={k}"));
            }
        }
    }

    /// The AMX-INT8 prefill GEMM gives the twin's outputs bit for bit: one
    /// and several 16-row activation chunks (partial last ones), weight rows
    /// that do not fill a group, `k` of one step, of one and of several
    /// chunks of steps with an odd last chunk. Rows with NaN, and `k % 64 != 0`,
    /// are left to the bf16 tiles.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn prefill_tiles_bit_identical_to_twin() {
        let scheme = QuantScheme::Int8 { group: 0 };
        let kernels = fixed_kernels(|k| k.name(scheme));
        let mut rng = Rng(0x9ef1_1100);
        let mut cases = 0;
        for k in [64usize, 128, 576, 1088, 2560] {
            for n in [1usize, 15, 16, 17, 40] {
                let w = rng.vec(n * k);
                let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
                for m in [9usize, 16, 17, 33, 64] {
                    let x = activations(&mut rng, m, k);
                    let xp = FixedX::pack(&x, m, k).expect("finite");
                    let want = outputs(m, n, |o| gemv_i8(&xp, q.rows(0, n), o));
                    for kernel in &kernels {
                        let xt = kernel.pack_tile_x(scheme, &x, m, k).expect("tiles");
                        assert!(matches!(xt, TileX::Fixed(_)), "m={m} k={k}: not packed as fixed point");
                        let got = outputs(m, n, |o| kernel.tile_gemm(&xt, q.rows(0, n), o));
                        assert_same_bits(&got, &want, &format!("{} prefill m={m} n={n} k={k}", kernel.name(scheme)));
                        cases += 1;
                    }
                }
            }
        }
        for kernel in &kernels {
            let mut x = rng.vec(9 * 128);
            assert!(matches!(kernel.pack_tile_x(scheme, &x[..9 * 96], 9, 96), Some(TileX::Amx(_))), "k % 64 != 0");
            x[5 * 128 + 3] = f32::NAN;
            assert!(matches!(kernel.pack_tile_x(scheme, &x, 9, 128), Some(TileX::Amx(_))), "NaN");
        }
        eprintln!("fixed-point prefill: {cases} kernel cases");
        assert_eq!(cases > 0, !kernels.is_empty());
    }

    /// The twin against the exact f64 product of the int8 weights with the
    /// f32 activations, within the bound of the module docs.
    #[test]
    fn twin_within_fixed_point_bound() {
        let mut rng = Rng(0xb0_b5);
        for (m, n, k) in [(1, 7, 100), (3, 5, 2560), (8, 3, 10240), (2, 4, 1)] {
            let w = rng.vec(n * k);
            let q = QMatrix::quantize(&w, n, k, QuantScheme::Int8 { group: 0 }).unwrap();
            let Rows::I8(qv, s) = q.rows(0, n) else { unreachable!() };
            let x = activations(&mut rng, m, k);
            let xp = FixedX::pack(&x, m, k).unwrap();
            let out = outputs(m, n, |o| gemv_i8(&xp, q.rows(0, n), o));
            for i in 0..m {
                let xi = &x[i * k..(i + 1) * k];
                let max = xi.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64;
                for r in 0..n {
                    let qr = &qv[r * k..(r + 1) * k];
                    let exact: f64 = qr.iter().zip(xi).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() * s[r] as f64;
                    let l1: f64 = qr.iter().map(|&a| (a as f64).abs()).sum::<f64>() * (s[r] as f64).abs();
                    let tol = 0.5 * max / QMAX as f64 * l1 * (1.0 + 1e-9) + exact.abs() * 2f64.powi(-24) + 1e-30;
                    let err = (out[i][r] as f64 - exact).abs();
                    assert!(
                        err <= tol,
                        "m={m} n={n} k={k} [{i},{r}]: {} vs {exact} (err {err:e}, tol {tol:e})",
                        out[i][r]
                    );
                }
            }
        }
    }

    /// The int4 (group 32) fixed-point kernels give their twin's outputs
    /// bit for bit (k with partial 128-weight steps), on their own packing
    /// (24-bit digit planes on VNNI, 16-bit words on AVX2), and the twin
    /// stays within each packing's fixed-point bound of the exact product
    /// (plus f64 rounding).
    #[test]
    fn int4_kernel_is_bit_identical_to_twin() {
        let kernels: Vec<Kernel> = available_kernels().into_iter().filter_map(Kernel::new).collect();
        let scheme = QuantScheme::Int4 { group: 32 };
        let mut rng = Rng(0x1417);
        let mut cases = 0;
        type Pack = fn(&[f32], usize, usize) -> Option<FixedI4>;
        let packings: [(Pack, i32, &str); 2] = [(FixedI4::pack, QMAX, "fx24"), (FixedI4::pack_words, QMAX16, "fx16")];
        for k in [32usize, 64, 96, 128, 160, 384, 2560, 2592] {
            for n in [1usize, 3, 17, 35] {
                let w = rng.vec(n * k);
                let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
                let wf = q.to_f32();
                for m in 1..=3 {
                    let x = activations(&mut rng, m, k);
                    for (pack, qmax, bits) in packings {
                        let xp = pack(&x, m, k).unwrap();
                        let want = outputs(m, n, |o| gemv_i4g(&xp, q.rows(0, n), o));
                        for i in 0..m {
                            let xi = &x[i * k..(i + 1) * k];
                            let max = xi.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64;
                            for r in 0..n {
                                let wr = &wf[r * k..(r + 1) * k];
                                let exact: f64 = wr.iter().zip(xi).map(|(&a, &b)| a as f64 * b as f64).sum();
                                let l1: f64 = wr.iter().map(|&a| (a as f64).abs()).sum();
                                let p: f64 = wr.iter().zip(xi).map(|(&a, &b)| (a as f64 * b as f64).abs()).sum();
                                let tol = 0.5 * max / qmax as f64 * l1 * (1.0 + 1e-6) + p * 2f64.powi(-23) + 1e-30;
                                let err = (want[i][r] as f64 - exact).abs();
                                assert!(err <= tol, "{bits} twin m={m} n={n} k={k} [{i},{r}]: err {err:e} > {tol:e}");
                            }
                        }
                        for kernel in &kernels {
                            let name = kernel.decode_name(scheme);
                            if !name.contains(bits) {
                                continue;
                            }
                            // The kernel's own packing where it takes the rows, else its
                            // layout (the kernels run any m).
                            let own = kernel.pack_gemv_x(scheme, &x, m, k);
                            assert_eq!(own.is_some(), m <= MAX_M_I4, "{name} m={m}");
                            let xk = own.unwrap_or_else(|| Packed::I4(pack(&x, m, k).unwrap()));
                            let got = outputs(m, n, |o| kernel.gemv_fixed(&xk, q.rows(0, n), o));
                            assert_same_bits(&got, &want, &format!("{name} m={m} n={n} k={k}"));
                            cases += 1;
                        }
                    }
                }
            }
        }
        let fixed = kernels.iter().any(|k| k.decode_name(scheme).contains("fx"));
        eprintln!("int4 fixed-point GEMV: {cases} kernel cases");
        assert_eq!(cases > 0, fixed);
    }

    /// Non-finite activations and over-long rows are not packed (the f32
    /// kernel then propagates NaN / inf); all-zero rows give exact zeros.
    /// `quantize_row` (both builds of it) against std's `round_ties_even`:
    /// exact ties, both signs, the ±QMAX ends, and random rows.
    #[test]
    fn quantize_row_rounds_ties_to_even() {
        let q = f64::from(QMAX);
        let want = |row: &[f32]| -> Vec<i32> {
            let max = row.iter().fold(0.0f32, |a, v| a.max(v.abs()));
            let inv = q / f64::from(max);
            row.iter().map(|&v| (f64::from(v) * inv).round_ties_even().clamp(-q, q) as i32).collect()
        };
        // max = QMAX, so x · inv = x: halves are exact ties.
        let mut row: Vec<f32> = vec![QMAX as f32, -(QMAX as f32), 0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 1e6 + 0.5, -3.25];
        row.extend((0..300).map(|i| i as f32 * 0.5 - 75.0));
        let mut rng = Rng(3);
        let random = activations(&mut rng, 1, 1000);
        for r in [&row[..], &random[..], &[0.0f32; 5][..]] {
            let mut got = vec![0i32; r.len()];
            let s = quantize_row(r, &mut got, QMAX);
            let mut plain = vec![0i32; r.len()];
            assert_eq!(quantize_row_body(r, &mut plain, QMAX), s);
            if r.iter().all(|&v| v == 0.0) {
                assert_eq!((s, &got), (0.0, &vec![0; r.len()]));
                continue;
            }
            assert_eq!(got, want(r));
            assert_eq!(plain, got, "the AVX-512 and baseline builds differ");
        }
        assert_eq!(&want(&row)[2..8], &[0, 2, 2, 0, -2, -2]);
    }

    /// The AVX-512 fused-digit layout (a transpose per 64-wide step) has
    /// the bytes of the scalar loop: the 5-row chunks (`3m` planes, the top
    /// digits from `2m`, the constant column) and the dense groups (any
    /// number of planes up to 16, the top digits from any column, no
    /// constant), on random planes.
    #[test]
    fn fused_digits_avx512_equal_scalar() {
        #[cfg(target_arch = "x86_64")]
        {
            let Some(isa) = super::super::x86_64_avx512::Avx512Isa::new() else {
                eprintln!("skipped: no AVX-512 here");
                return;
            };
            let mut rng = Rng(0x5eed_f05e);
            let mut cases: Vec<(usize, usize, bool)> = (1..=FUSED_MAX_M).map(|m| (3 * m, 2 * m, true)).collect();
            cases.extend([
                (16, 0, false),
                (16, 16, false),
                (16, 5, false),
                (7, 3, false),
                (1, 1, false),
                (12, 12, false),
            ]);
            for (cols, top, constant) in cases {
                for k in [64, 192, 768] {
                    let planes: Vec<Vec<u8>> =
                        (0..cols).map(|_| (0..k).map(|_| ((rng.next() + 1.0) * 127.99) as u8).collect()).collect();
                    let src: Vec<&[u8]> = planes.iter().map(|p| &p[..]).collect();
                    let (mut want, mut got) = (vec![7u32; 4 * k], vec![7u32; 4 * k]);
                    fuse_columns_body(&src, top, constant, &mut want);
                    super::super::x86_64_avx512::fuse_columns(isa, &src, top, constant, &mut got);
                    assert_eq!(got, want, "{cols} planes, top from {top}, constant {constant}, k = {k}");
                }
            }
        }
    }

    #[test]
    fn pack_refuses_non_finite_and_long_rows() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut x = vec![0.5f32; 2 * 70];
            x[75] = bad;
            assert!(FixedX::pack(&x, 2, 70).is_none(), "{bad}");
        }
        assert!(FixedX::pack(&vec![1.0f32; MAX_K + 1], 1, MAX_K + 1).is_none());
        let p = FixedX::pack(&[0.0f32; 64], 1, 64).unwrap();
        assert!(p.planes(0).iter().all(|&b| b == 0) && p.finish(0, p.combine(0, [0; DIGITS]), 3.0) == 0.0);
        // The scalar kernel never packs; AVX2 packs one row of per-channel
        // int8 as 12-bit words and up to 8 as 16-bit ones, VNNI more; none
        // packs other int8 or float schemes.
        for kind in available_kernels() {
            let kernel = Kernel::new(kind).unwrap();
            let x = [0.25f32; 128];
            let int8 = |m| kernel.pack_gemv_x(QuantScheme::Int8 { group: 0 }, &x, m, 64);
            if kind == KernelKind::Scalar {
                assert!(int8(1).is_none());
            }
            if kind == KernelKind::Avx2 {
                assert!(matches!(int8(1), Some(Packed::I8(p)) if p.words(0).0.len() == 64));
                assert!(matches!(int8(2), Some(Packed::I8W16(p)) if p.words16(1).len() == 64));
                assert!(int8(MAX_M_AVX2_W16 + 1).is_none());
            }
            assert!(kernel.pack_gemv_x(QuantScheme::Int8 { group: 64 }, &x, 1, 64).is_none());
            assert!(kernel.pack_gemv_x(QuantScheme::F32, &x, 1, 64).is_none());
        }
    }
}
