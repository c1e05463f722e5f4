//! Runtime ISA dispatch for the quantized kernels (after rten's `Kernel`
//! selection).
//!
//! * [`Kernel`] values can only be made by [`Kernel::new`], which checks the
//!   CPU: holding one is the proof that its instructions are supported. The
//!   x86 variants carry an ISA token (`Avx2Isa`, `Avx512Isa`, `AmxIsa`)
//!   whose only constructor runs `is_x86_feature_detected!` (and for AMX
//!   CPUID, XCR0 and the Linux tile-permission request).
//! * `amx` is `avx512` plus AMX-BF16 tiles for the int8 / int4 prefill
//!   GEMM (`Kernel::pack_tile_x`, `Kernel::tile_gemm`); decode, dequant
//!   and every float scheme run the AVX-512 code, so `AVBLIP_KERNEL=avx512`
//!   is exactly the kernel without the tiles. With AMX-INT8, per-channel
//!   int8 prefill runs on fixed-point activations instead of bf16
//!   (`x86_64_amx_int8.rs`), the same integers as the decode GEMV.
//! * Per-channel int8 decode runs on fixed-point activations
//!   (`Kernel::pack_gemv_x`, `Kernel::gemv_fixed`, see `fixed.rs`): with
//!   AVX-512 VNNI one or two rows (`avx512`; beams stay on the f32 GEMV,
//!   faster from about four rows), with AMX-INT8 tiles every `m <= 8`
//!   (`amx`: VNNI for one row, tiles for beams). Exact integer sums, so both
//!   are bit-identical to the scalar twin `fixed::gemv_i8`, and within
//!   `2⁻²⁴ · max|x| · Σ|w|` of the f32 product. Int4 with group 32 runs
//!   one row that way on VNNI (`fixed::gemv_i4g` is its twin). With AVX2
//!   only, one row of int8 runs on the same integers as 12-bit words
//!   (`vpmaddwd`, `x86_64-i8fx24-avx2`; beams, 2–8 rows, on 16-bit words,
//!   `x86_64-i8fx16-avx2`), so greedy int8 decode is bit-identical
//!   across all of these kernels; one row of int4-g32 runs on 16-bit fixed
//!   point (`x86_64-i4fx16-avx2`, one word per activation), bit-identical
//!   to the same twin on that packing, within `2⁻¹⁶ · max|x| · Σ|w|`.
//! * With AVX2 but not AVX-512, products of 9 to 512 rows (the Q-former,
//!   prompts) run the kernel's own GEMM on activation panels
//!   (`Kernel::small_gemm`, `PanelX`), bit-identical to the twin
//!   `scalar::gemm_dot`; per-channel int8 there runs on 16-bit fixed-point
//!   pair panels instead (`Kernel::fixed_gemm`, `x86_64-i8fx16-avx2-panel`),
//!   bit-identical to `fixed::gemv_i8` on that packing; elsewhere they run
//!   dequant + faer (or tiles).
//! * [`selected_kernel`] picks one kernel at first use and keeps it in a
//!   `OnceLock`: the best available (`amx → avx512 → avx2 → scalar`), or the
//!   one named by `AVBLIP_KERNEL=scalar|avx2|avx512|amx`. A forced kernel that is
//!   unknown or unsupported is an error ([`QuantError::BadKernel`]), never
//!   a silent fallback and never an illegal instruction.
//! * [`available_kernels`] lists every kernel this host can run, so tests
//!   compare each one with the scalar twin.
//!
//! All `unsafe` lives in the `x86_64_*.rs` files; this file and
//! `scalar.rs` are safe code.

use std::sync::OnceLock;

use crate::quant::format::{QuantError, QuantScheme, Rows};

/// Per-thread packing buffers: taken for one call's packed operands and
/// handed back when they are dropped, so calls reuse their pages (fresh
/// allocations of a few hundred KB go back to the OS when freed and
/// page-fault again on the next call). One call holds one vector of each
/// pool; a pool keeps a few, in case packings overlap.
pub(crate) type SpareBuf<T> = std::thread::LocalKey<std::cell::RefCell<Vec<Vec<T>>>>;

/// Most vectors a [`SpareBuf`] keeps.
const SPARES: usize = 32;

/// Takes one of `buf`'s vectors (an empty one if there is none or `buf` is busy).
pub(crate) fn take_spare<T: 'static>(buf: &'static SpareBuf<T>) -> Vec<T> {
    buf.with(|b| b.try_borrow_mut().ok().and_then(|mut b| b.pop()).unwrap_or_default())
}

/// One of `buf`'s vectors ([`take_spare`]) cut or grown to `len`, new
/// elements `fill`: the values a previous call left in it stay, so every
/// user writes all `len` elements itself (padding included) and nothing is
/// zeroed twice. Zeroing them first was 7 % of the int8 Q-former's
/// main-thread samples on Zen 4.
pub(crate) fn take_spare_len<T: Clone + 'static>(buf: &'static SpareBuf<T>, len: usize, fill: T) -> Vec<T> {
    let mut v = take_spare(buf);
    v.truncate(len);
    v.resize(len, fill);
    v
}

/// Hands `v` back to `buf` for the next call (skipped if busy, if `v` has
/// no allocation, or if `buf` already holds [`SPARES`] vectors).
pub(crate) fn give_back<T: 'static>(buf: &'static SpareBuf<T>, v: Vec<T>) {
    if v.capacity() == 0 {
        return;
    }
    buf.with(|b| {
        if let Ok(mut b) = b.try_borrow_mut()
            && b.len() < SPARES
        {
            b.push(v);
        }
    });
}

/// Activations `x[m, k]` for [`Kernel::gemm`], packed once per call as
/// panels of 16 rows, `[panel][p][16]` (rows past `m` zero), each panel
/// 64-byte aligned.
pub(crate) struct PanelX {
    data: Vec<f32>,
    /// Offset of the first panel in `data` (alignment).
    off: usize,
    pub(crate) m: usize,
    pub(crate) k: usize,
}

thread_local! {
    static PANEL_BUF: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl PanelX {
    /// Packs `x[m, k]` (row-major, at least `m · k` values): with `isa`'s
    /// transposes where the kernel has them, else by [`scalar::pack_panels`]
    /// (the same values).
    pub(crate) fn pack(kernel: &Kernel, x: &[f32], m: usize, k: usize) -> Self {
        assert!(x.len() >= m * k, "PanelX: x has {} values for {m} rows of {k}", x.len());
        let len = m.div_ceil(16) * 16 * k;
        let mut data = take_spare_len(&PANEL_BUF, len + 16, 0.0);
        let off = data.as_ptr().align_offset(64).min(16);
        let dst = &mut data[off..off + len];
        match kernel.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Avx2(isa) => x86_64_avx2::pack_panels(isa, x, m, k, dst),
            _ => scalar::pack_panels(x, m, k, dst),
        }
        PanelX { data, off, m, k }
    }

    /// Panel `q`: `16 · k` values, `[p][16]`.
    pub(crate) fn panel(&self, q: usize) -> &[f32] {
        &self.data[self.off + q * 16 * self.k..self.off + (q + 1) * 16 * self.k]
    }
}

impl Drop for PanelX {
    fn drop(&mut self) {
        give_back(&PANEL_BUF, std::mem::take(&mut self.data));
    }
}

pub(crate) mod fixed;
pub(crate) mod scalar;
#[cfg(target_arch = "x86_64")]
mod x86_64_amx;
#[cfg(target_arch = "x86_64")]
mod x86_64_amx_int8;
#[cfg(target_arch = "x86_64")]
mod x86_64_avx2;
#[cfg(target_arch = "x86_64")]
mod x86_64_avx512;

/// Most activation rows [`Kernel::gemm`] runs (AVX2): the Q-former's 32
/// queries and 100 frames, and prompts. Against dequant + faer, Zen 2, 2
/// threads, G multiply-adds/s (n × k after m; a temporary harness, the two
/// alternating):
/// * f32, m = 32, weights from DRAM: 768 × 768 83 against 70, 3072 × 768
///   81 / 64, 768 × 3072 78 / 51; m = 100, 768 × 1024: 75–81 / 67–72
///   (one thread 40–42 / 36–37).
/// * int8:
///   * m = 64: 2560² 85 / 71, 10240 × 2560 87 / 72, 2560 × 10240 87 / 59;
///   * m = 128: 91 / 81, 90 / 81, 87 / 73;
///   * m = 300: 88 / 79, 90 / 84, and 60 / 78 at k = 10240 (hence
///     [`SMALL_GEMM_MAX_MK`]);
///   * m = 512: 86 / 87, 90 / 84, 28 / 78.
pub(crate) const SMALL_GEMM_MAX_M: usize = 512;

/// Most activations (`m · k`) [`Kernel::gemm`] runs: 8 MB of f32, half the
/// L3, which every weight tile streams past once per panel. Int8, `k =
/// 10240`, 2 threads, G multiply-adds/s against dequant + faer: m = 64 79
/// / 53, 128 80 / 64, 200 70 / 66 (2.05 M activations), 256 52 / 69, 300
/// 60 / 78, 512 28 / 78.
pub(crate) const SMALL_GEMM_MAX_MK: usize = 1 << 21;

/// [`SMALL_GEMM_MAX_MK`] for the 16-bit fixed-point GEMM
/// ([`Kernel::fixed_gemm`]): twice the activations in the same 8 MB. Zen 3,
/// 2 threads, int8 300 × 2560 × 10240 (`fc2` of a 300-token prompt; a
/// temporary harness, two alternating rounds): 89–90 G multiply-adds/s
/// median against 74–75 on dequant + faer.
pub(crate) const FIXED_GEMM_MAX_MK: usize = 1 << 22;

/// Environment variable that forces a kernel: `scalar`, `avx2`, `avx512` or `amx`.
pub const KERNEL_ENV: &str = "AVBLIP_KERNEL";

/// The kernel families, fastest last.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum KernelKind {
    /// Portable scalar reference (`generic-*-scalar`).
    Scalar,
    /// AVX2 + FMA + F16C (`x86_64-*-avx2`).
    Avx2,
    /// AVX-512 F/BW/VL (`x86_64-*-avx512`).
    Avx512,
    /// AVX-512 plus AMX-BF16 tiles for int8 / int4 prefill
    /// (`x86_64-i8bf16-amx`, `x86_64-i4bf16-amx`; float schemes and decode
    /// as `avx512`).
    Amx,
}

impl KernelKind {
    /// All kinds, in order of preference (best first).
    pub const PREFERENCE: [KernelKind; 4] = [KernelKind::Amx, KernelKind::Avx512, KernelKind::Avx2, KernelKind::Scalar];

    /// The `AVBLIP_KERNEL` spelling: `scalar`, `avx2`, `avx512`, `amx`.
    pub fn name(self) -> &'static str {
        match self {
            KernelKind::Scalar => "scalar",
            KernelKind::Avx2 => "avx2",
            KernelKind::Avx512 => "avx512",
            KernelKind::Amx => "amx",
        }
    }

    /// Parses [`KernelKind::name`].
    pub fn parse(s: &str) -> Option<Self> {
        Self::PREFERENCE.into_iter().find(|k| k.name().eq_ignore_ascii_case(s.trim()))
    }
}

/// A kernel the host supports. See the module docs.
#[derive(Clone, Copy, Debug)]
pub struct Kernel {
    inner: Inner,
}

#[derive(Clone, Copy, Debug)]
enum Inner {
    Scalar,
    #[cfg(target_arch = "x86_64")]
    Avx2(x86_64_avx2::Avx2Isa),
    #[cfg(target_arch = "x86_64")]
    Avx512(x86_64_avx512::Avx512Isa),
    #[cfg(target_arch = "x86_64")]
    Amx(x86_64_amx::AmxIsa),
}

/// Activations packed for [`Kernel::tile_gemm`], once per call.
pub(crate) enum TileX {
    #[cfg(target_arch = "x86_64")]
    Amx(x86_64_amx::PackedX),
    /// Per-channel int8 with AMX-INT8: 24-bit fixed-point digit tiles.
    #[cfg(target_arch = "x86_64")]
    Fixed(x86_64_amx_int8::FixedTiles),
}

impl Kernel {
    /// The kernel of this kind, if the CPU supports it.
    pub fn new(kind: KernelKind) -> Option<Self> {
        let inner = match kind {
            KernelKind::Scalar => Some(Inner::Scalar),
            #[cfg(target_arch = "x86_64")]
            KernelKind::Avx2 => x86_64_avx2::Avx2Isa::new().map(Inner::Avx2),
            #[cfg(target_arch = "x86_64")]
            KernelKind::Avx512 => x86_64_avx512::Avx512Isa::new().map(Inner::Avx512),
            #[cfg(target_arch = "x86_64")]
            KernelKind::Amx => x86_64_amx::AmxIsa::new().map(Inner::Amx),
            #[cfg(not(target_arch = "x86_64"))]
            _ => None,
        };
        inner.map(|inner| Kernel { inner })
    }

    /// The portable scalar kernel (always available).
    pub fn scalar() -> Self {
        Kernel { inner: Inner::Scalar }
    }

    /// The best kernel this host supports.
    pub fn best() -> Self {
        KernelKind::PREFERENCE.into_iter().find_map(Kernel::new).unwrap_or_else(Kernel::scalar)
    }

    /// Which family this is.
    pub fn kind(&self) -> KernelKind {
        match self.inner {
            Inner::Scalar => KernelKind::Scalar,
            #[cfg(target_arch = "x86_64")]
            Inner::Avx2(_) => KernelKind::Avx2,
            #[cfg(target_arch = "x86_64")]
            Inner::Avx512(_) => KernelKind::Avx512,
            #[cfg(target_arch = "x86_64")]
            Inner::Amx(_) => KernelKind::Amx,
        }
    }

    /// rten-style `{arch}-{dtypes}-{variant}` name of the code path that
    /// runs `scheme`, e.g. `x86_64-i8f32-avx512` or `generic-f16f32-scalar`.
    /// For `amx` this is the prefill path: `x86_64-i8fx24-amx` for
    /// per-channel int8 with AMX-INT8 (fixed-point digit tiles; rows of
    /// `k % 64 != 0` or with NaN / inf take the bf16 tiles), else
    /// `x86_64-i8bf16-amx` / `x86_64-i4bf16-amx`; its float schemes run the
    /// `avx512` code, its decode [`Kernel::decode_name`].
    pub fn name(&self, scheme: QuantScheme) -> &'static str {
        #[cfg(target_arch = "x86_64")]
        if let (Inner::Amx(isa), QuantScheme::Int8 { group: 0 }) = (self.inner, scheme)
            && isa.has_int8()
        {
            return "x86_64-i8fx24-amx";
        }
        const NAMES: [[&str; 5]; 4] = [
            [
                "generic-f32-scalar",
                "generic-f16f32-scalar",
                "generic-bf16f32-scalar",
                "generic-i8f32-scalar",
                "generic-i4f32-scalar",
            ],
            ["x86_64-f32-avx2", "x86_64-f16f32-avx2", "x86_64-bf16f32-avx2", "x86_64-i8f32-avx2", "x86_64-i4f32-avx2"],
            [
                "x86_64-f32-avx512",
                "x86_64-f16f32-avx512",
                "x86_64-bf16f32-avx512",
                "x86_64-i8f32-avx512",
                "x86_64-i4f32-avx512",
            ],
            [
                "x86_64-f32-avx512",
                "x86_64-f16f32-avx512",
                "x86_64-bf16f32-avx512",
                "x86_64-i8bf16-amx",
                "x86_64-i4bf16-amx",
            ],
        ];
        NAMES[self.kind() as usize][dtype_index(scheme)]
    }

    /// Name of the code path that runs the decode GEMV (`m <= 8`) of
    /// `scheme`: for per-channel int8 the fixed-point kernels,
    /// `x86_64-i8fx24-amx` (AMX-INT8 tiles for beams, VNNI for one row) or
    /// `x86_64-i8fx24-avx512vnni` (up to 5 rows, see [`Kernel::gemv_name`]); else
    /// the AVX-512 code for `amx`, else [`Kernel::name`].
    pub fn decode_name(&self, scheme: QuantScheme) -> &'static str {
        match (self.inner, scheme) {
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx512(isa), QuantScheme::Int8 { group: 0 }) if isa.has_vnni() => "x86_64-i8fx24-avx512vnni",
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), QuantScheme::Int8 { group: 0 }) if isa.has_int8() => "x86_64-i8fx24-amx",
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), QuantScheme::Int8 { group: 0 }) if isa.avx512().has_vnni() => "x86_64-i8fx24-avx512vnni",
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx2(_), QuantScheme::Int8 { group: 0 }) => "x86_64-i8fx24-avx2",
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx2(_), QuantScheme::Int4 { group: 32 }) => "x86_64-i4fx16-avx2",
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx512(isa), QuantScheme::Int4 { group: 32 }) if isa.has_vnni() => "x86_64-i4fx24-avx512vnni",
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), QuantScheme::Int4 { group: 32 }) if isa.avx512().has_vnni() => "x86_64-i4fx24-avx512vnni",
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), _) => Kernel { inner: Inner::Avx512(isa.avx512()) }.name(scheme),
            _ => self.name(scheme),
        }
    }

    /// How this kernel runs the decode GEMV of `scheme` for `m` rows of
    /// `k` finite values: `None` on the f32 GEMV ([`Kernel::gemv`]), else in
    /// fixed point, `Some(true)` with the digits laid out as tiles
    /// ([`fixed::TileDigits`]: AMX-INT8 for 2..=8 rows, VNNI's fused digits
    /// for 3..=5). With AVX2 only, `Some(false)`: for per-channel int8 12-bit
    /// word planes up to [`fixed::MAX_M_AVX2`] rows and 16-bit words from
    /// there to [`fixed::MAX_M_AVX2_W16`] (beams), and [`fixed::MAX_M_I4`]
    /// rows of int4-g32.
    fn fixed_plan(&self, scheme: QuantScheme, m: usize, k: usize) -> Option<bool> {
        #[cfg(target_arch = "x86_64")]
        if let Inner::Avx2(_) = self.inner {
            let rows = match scheme {
                QuantScheme::Int8 { group: 0 } => fixed::MAX_M_AVX2_W16,
                QuantScheme::Int4 { group: 32 } => fixed::MAX_M_I4,
                _ => 0,
            };
            return (1..=rows).contains(&m).then_some(false);
        }
        // (VNNI, AMX-INT8 tiles)
        let (vnni, tiles) = match self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Avx512(isa) => (isa.has_vnni(), false),
            #[cfg(target_arch = "x86_64")]
            Inner::Amx(isa) => (isa.avx512().has_vnni(), isa.has_int8()),
            _ => (false, false),
        };
        match scheme {
            _ if !vnni || m == 0 => None,
            // One row runs on VNNI even with tiles (see `x86_64_amx_int8::gemv_fixed`).
            QuantScheme::Int8 { group: 0 } if tiles => (m <= fixed::MAX_M_TILES).then_some(m > 1),
            QuantScheme::Int8 { group: 0 } => (m <= fixed::max_m_vnni(k)).then_some(m > fixed::MAX_M),
            QuantScheme::Int4 { group: 32 } => (m <= fixed::MAX_M_I4).then_some(false),
            _ => None,
        }
    }

    /// Whether the decode GEMV of `scheme` for rows of `k` runs 3–5 rows
    /// on fused digits without AMX tiles (VNNI, `x86_64_avx512::gemv_fused`),
    /// and so prompts on dense fused digits ([`Kernel::pack_dense_x`]).
    pub(crate) fn fused_gemv(&self, scheme: QuantScheme, k: usize) -> bool {
        #[cfg(target_arch = "x86_64")]
        if matches!(self.inner, Inner::Avx512(_)) {
            return self.fixed_plan(scheme, fixed::FUSED_MAX_M, k) == Some(true);
        }
        let _ = (scheme, k);
        false
    }

    /// Name of the code path that runs the decode GEMV of `scheme` for `m`
    /// activation rows of length `k` (`m <= 8`): [`Kernel::decode_name`]
    /// where that runs in fixed point, else the f32 GEMV's name (for
    /// example int4-g32 with beams).
    pub fn gemv_name(&self, scheme: QuantScheme, m: usize, k: usize) -> &'static str {
        match (self.fixed_plan(scheme, m, k), self.inner) {
            #[cfg(target_arch = "x86_64")]
            (Some(_), Inner::Avx2(_)) if scheme == (QuantScheme::Int8 { group: 0 }) && m > fixed::MAX_M_AVX2 => {
                "x86_64-i8fx16-avx2"
            }
            (Some(_), _) => self.decode_name(scheme),
            // The amx kernel's GEMV is the AVX-512 one.
            #[cfg(target_arch = "x86_64")]
            (None, Inner::Amx(isa)) => Kernel { inner: Inner::Avx512(isa.avx512()) }.name(scheme),
            (None, _) => self.name(scheme),
        }
    }

    /// Name of the code path [`matmul_q_with`](crate::quant::matmul_q_with)
    /// runs for `m` rows of `k` finite values: [`Kernel::gemv_name`] for
    /// decode (`m <= GEMV_MAX_M`); up to `FUSED_GEMM_MAX_M` (512) rows on
    /// VNNI, per-channel int8 runs on dense fused digits, the decode GEMV's
    /// integers ([`Kernel::decode_name`]); with AVX2 alone, where
    /// `Kernel::small_gemm` holds, `x86_64-*-avx2-panel` (its own GEMM on
    /// activation panels); else [`Kernel::name`] (dequant + faer, or the tiles
    /// of the `amx` kernel).
    pub fn matmul_name(&self, scheme: QuantScheme, m: usize, k: usize) -> &'static str {
        if m <= super::matmul::GEMV_MAX_M {
            self.gemv_name(scheme, m, k)
        } else if m <= super::matmul::FUSED_GEMM_MAX_M && self.fused_gemv(scheme, k) {
            self.decode_name(scheme)
        } else if self.small_gemm_q(scheme, m, k) {
            if self.fixed_gemm(scheme) {
                return "x86_64-i8fx16-avx2-panel";
            }
            const PANEL: [&str; 5] = [
                "x86_64-f32-avx2-panel",
                "x86_64-f16f32-avx2-panel",
                "x86_64-bf16f32-avx2-panel",
                "x86_64-i8f32-avx2-panel",
                "x86_64-i4f32-avx2-panel",
            ];
            PANEL[dtype_index(scheme)]
        } else {
            self.name(scheme)
        }
    }

    /// Packs `x[m, k]` as fixed point for [`Kernel::gemv_fixed`] if this
    /// kernel runs the decode GEMV of `scheme` that way
    /// ([`Kernel::fixed_plan`]); `None` means [`Kernel::gemv`] (also when a
    /// value is not finite).
    pub(crate) fn pack_gemv_x(&self, scheme: QuantScheme, x: &[f32], m: usize, k: usize) -> Option<fixed::Packed> {
        let tiles = self.fixed_plan(scheme, m, k)?;
        match scheme {
            #[cfg(target_arch = "x86_64")]
            QuantScheme::Int8 { .. } if matches!(self.inner, Inner::Avx2(_)) => {
                if m <= fixed::MAX_M_AVX2 {
                    fixed::FixedX::pack_words(x, m, k).map(fixed::Packed::I8)
                } else {
                    fixed::FixedX::pack_words16(x, m, k).map(fixed::Packed::I8W16)
                }
            }
            #[cfg(target_arch = "x86_64")]
            _ if matches!(self.inner, Inner::Avx2(_)) => fixed::FixedI4::pack_words(x, m, k).map(fixed::Packed::I4),
            QuantScheme::Int8 { .. } => {
                let xp = fixed::FixedX::pack(x, m, k)?;
                Some(fixed::Packed::I8(if tiles { xp.with_tile_digits() } else { xp }))
            }
            _ => fixed::FixedI4::pack(x, m, k).map(fixed::Packed::I4),
        }
    }

    /// Packs all `m > FUSED_MAX_M` rows of `x[m, k]` as one
    /// [`fixed::TileDigits::Dense`] operand for [`Kernel::gemv_fixed`], where
    /// this kernel runs prompts on fused digits ([`Kernel::fused_gemv`]);
    /// `None` otherwise, or when a value is not finite.
    pub(crate) fn pack_dense_x(&self, scheme: QuantScheme, x: &[f32], m: usize, k: usize) -> Option<fixed::Packed> {
        if m <= fixed::FUSED_MAX_M || !self.fused_gemv(scheme, k) {
            return None;
        }
        Some(fixed::Packed::I8(fixed::FixedX::pack(x, m, k)?.with_dense_digits()))
    }

    /// `out[i][r] = dot(x_i, W[r])` (no bias) for the rows in `w` and every
    /// activation row packed in `xp` (`out.len()` of them).
    ///
    /// # Panics
    /// If `xp` did not come from [`Kernel::pack_gemv_x`] of this kernel, or
    /// as [`Kernel::gemv`].
    pub(crate) fn gemv_fixed(&self, xp: &fixed::Packed, w: Rows<'_>, out: &mut [&mut [f32]]) {
        match (self.inner, xp) {
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx2(isa), fixed::Packed::I8(xp)) => x86_64_avx2::gemv_fixed(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx2(isa), fixed::Packed::I4(xp)) => x86_64_avx2::gemv_fixed_i4(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx2(isa), fixed::Packed::I8W16(xp)) => x86_64_avx2::gemv_fixed_w16(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx512(isa), fixed::Packed::I8(xp)) => x86_64_avx512::gemv_fixed(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), fixed::Packed::I8(xp)) if isa.has_int8() => x86_64_amx_int8::gemv_fixed(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), fixed::Packed::I8(xp)) => x86_64_avx512::gemv_fixed(isa.avx512(), xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Avx512(isa), fixed::Packed::I4(xp)) => x86_64_avx512::gemv_fixed_i4(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), fixed::Packed::I4(xp)) => x86_64_avx512::gemv_fixed_i4(isa.avx512(), xp, w, out),
            #[allow(unreachable_patterns)]
            _ => panic!("gemv_fixed: {} has no fixed-point GEMV", self.kind().name()),
        }
    }

    /// `out[i][r] = dot(x[i*k..(i+1)*k], W[r])` for the rows in `w` (no
    /// bias) and each activation row `i < out.len()`; all `out[i]` have the
    /// same length, the number of weight rows used.
    pub(crate) fn gemv(&self, x: &[f32], k: usize, w: Rows<'_>, out: &mut [&mut [f32]]) {
        match self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Avx512(isa) => x86_64_avx512::gemv(isa, x, k, w, out),
            #[cfg(target_arch = "x86_64")]
            Inner::Amx(isa) => x86_64_avx512::gemv(isa.avx512(), x, k, w, out),
            #[cfg(target_arch = "x86_64")]
            Inner::Avx2(isa) => x86_64_avx2::gemv(isa, x, k, w, out),
            _ => {
                for (i, o) in out.iter_mut().enumerate() {
                    check_rows(k, w, o.len());
                    scalar::gemv(&x[i * k..(i + 1) * k], k, w, o)
                }
            }
        }
    }

    /// Whether [`Kernel::gemm`] runs products of `m` rows of `k` (where the
    /// decode GEMV does not, `m > GEMV_MAX_M`): with AVX2 but not AVX-512,
    /// up to [`SMALL_GEMM_MAX_M`] rows and [`SMALL_GEMM_MAX_MK`] activations,
    /// any scheme. A function of the shape only.
    pub(crate) fn small_gemm(&self, m: usize, k: usize) -> bool {
        #[cfg(target_arch = "x86_64")]
        if let Inner::Avx2(_) = self.inner {
            return (crate::quant::GEMV_MAX_M + 1..=SMALL_GEMM_MAX_M).contains(&m) && m * k <= SMALL_GEMM_MAX_MK;
        }
        let _ = (m, k);
        false
    }

    /// Whether the products of `scheme` with `m` rows of `k` run on this
    /// kernel's own GEMM: [`Kernel::small_gemm`], or, on 16-bit fixed point
    /// ([`Kernel::fixed_gemm`]), up to [`SMALL_GEMM_MAX_M`] rows and
    /// [`FIXED_GEMM_MAX_MK`] activations.
    pub(crate) fn small_gemm_q(&self, scheme: QuantScheme, m: usize, k: usize) -> bool {
        self.small_gemm(m, k)
            || (self.fixed_gemm(scheme)
                && (crate::quant::GEMV_MAX_M + 1..=SMALL_GEMM_MAX_M).contains(&m)
                && m * k <= FIXED_GEMM_MAX_MK)
    }

    /// `out[i][r] = dot(x_i, W[r])` for the rows in `w` (no bias) and every
    /// activation row packed in `xp`, where [`Kernel::small_gemm`] holds.
    ///
    /// # Panics
    /// If this kernel has no such GEMM, or as [`Kernel::gemv`].
    pub(crate) fn gemm(&self, xp: &PanelX, w: Rows<'_>, out: &mut [&mut [f32]]) {
        match self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Avx2(isa) => x86_64_avx2::gemm(isa, xp, w, out),
            _ => panic!("gemm: {} has no small-m GEMM", self.kind().name()),
        }
    }

    /// Whether the products of `scheme` that [`Kernel::gemm`] runs
    /// ([`Kernel::small_gemm_q`]) run on 16-bit fixed-point activations instead
    /// ([`Kernel::pack_gemm_fixed`], [`Kernel::gemm_fixed`]): per-channel int8
    /// with AVX2 (`x86_64-i8fx16-avx2-panel`).
    pub(crate) fn fixed_gemm(&self, scheme: QuantScheme) -> bool {
        #[cfg(target_arch = "x86_64")]
        if let Inner::Avx2(_) = self.inner {
            return scheme == QuantScheme::Int8 { group: 0 };
        }
        let _ = scheme;
        false
    }

    /// Packs `x[m, k]` as the 16-bit fixed-point pair panels of
    /// [`Kernel::gemm_fixed`] where this kernel runs the product that way
    /// ([`Kernel::fixed_gemm`] and [`Kernel::small_gemm_q`]); `None`
    /// otherwise, or when a value is not finite or a row is longer than
    /// `fixed::MAX_K` (then [`Kernel::gemm`] runs it on f32 panels, which
    /// propagate NaN and infinity, also past [`SMALL_GEMM_MAX_MK`]).
    pub(crate) fn pack_gemm_fixed(&self, scheme: QuantScheme, x: &[f32], m: usize, k: usize) -> Option<fixed::FixedX> {
        if !self.fixed_gemm(scheme) || !self.small_gemm_q(scheme, m, k) {
            return None;
        }
        fixed::FixedX::pack_pair_panels(x, m, k)
    }

    /// `out[i][r] = dot(x_i, W[r])` (no bias) for the rows in `w` and every
    /// activation row packed in `xp` by [`Kernel::pack_gemm_fixed`]:
    /// bit-identical to `fixed::gemv_i8` on the same packing.
    ///
    /// # Panics
    /// If this kernel has no such GEMM, `w` is not per-channel int8, or the
    /// shapes disagree.
    pub(crate) fn gemm_fixed(&self, xp: &fixed::FixedX, w: Rows<'_>, out: &mut [&mut [f32]]) {
        match self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Avx2(isa) => x86_64_avx2::gemm_fixed(isa, xp, w, out),
            _ => panic!("gemm_fixed: {} has no fixed-point GEMM", self.kind().name()),
        }
    }

    /// Dequantizes the rows in `w` into `dst` (`dst.len() / k` rows × `k`),
    /// bit-identical across kernels.
    pub(crate) fn dequant(&self, k: usize, w: Rows<'_>, dst: &mut [f32]) {
        match self.inner {
            Inner::Scalar => scalar::dequant(k, w, dst),
            #[cfg(target_arch = "x86_64")]
            Inner::Avx2(isa) => x86_64_avx2::dequant(isa, k, w, dst),
            #[cfg(target_arch = "x86_64")]
            Inner::Avx512(isa) => x86_64_avx512::dequant(isa, k, w, dst),
            #[cfg(target_arch = "x86_64")]
            Inner::Amx(isa) => x86_64_avx512::dequant(isa.avx512(), k, w, dst),
        }
    }

    /// Packs `x[m, k]` for [`Kernel::tile_gemm`] if this kernel runs the
    /// prefill of `scheme` on tiles (AMX, int8 / int4 only); `None` means
    /// dequantized panels + faer.
    pub(crate) fn pack_tile_x(&self, scheme: QuantScheme, x: &[f32], m: usize, k: usize) -> Option<TileX> {
        match (self.inner, scheme) {
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), QuantScheme::Int8 { .. } | QuantScheme::Int4 { .. }) => {
                let fixed = match scheme {
                    QuantScheme::Int8 { group: 0 } => x86_64_amx_int8::pack_fixed(isa, x, m, k),
                    _ => None,
                };
                Some(fixed.map_or_else(|| TileX::Amx(x86_64_amx::pack_x(isa, x, m, k)), TileX::Fixed))
            }
            _ => None,
        }
    }

    /// `out[i][r] = dot(x_i, W[r])` (no bias) for the rows in `w` and every
    /// activation row packed in `xp` (`out.len()` of them).
    ///
    /// # Panics
    /// If `xp` was not packed by this kernel, or as [`Kernel::gemv`].
    pub(crate) fn tile_gemm(&self, xp: &TileX, w: Rows<'_>, out: &mut [&mut [f32]]) {
        match (self.inner, xp) {
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), TileX::Amx(xp)) => x86_64_amx::gemm(isa, xp, w, out),
            #[cfg(target_arch = "x86_64")]
            (Inner::Amx(isa), TileX::Fixed(xt)) => x86_64_amx_int8::gemm_fixed(isa, xt, w, out),
            #[allow(unreachable_patterns)]
            _ => panic!("tile_gemm: activations packed for another kernel"),
        }
    }
}

/// The column of `scheme` in the kernel name tables: f32, f16, bf16, int8, int4.
fn dtype_index(scheme: QuantScheme) -> usize {
    match scheme {
        QuantScheme::F32 => 0,
        QuantScheme::F16 => 1,
        QuantScheme::BF16 => 2,
        QuantScheme::Int8 { .. } => 3,
        QuantScheme::Int4 { .. } => 4,
    }
}

/// Asserts that `w` holds at least `n` rows of length `k` in its layout and
/// that the layout rules hold. The SIMD kernels rely on this for every
/// pointer they form.
///
/// # Panics
/// If any slice is too short or a group rule is broken.
pub(crate) fn check_rows(k: usize, w: Rows<'_>, n: usize) {
    let ok = match w {
        Rows::F32(d) => d.len() >= n * k,
        Rows::F16(d) | Rows::BF16(d) => d.len() >= n * k,
        Rows::I8(q, s) => q.len() >= n * k && s.len() >= n,
        Rows::I8G(q, s, g) => g > 0 && g % 16 == 0 && k.is_multiple_of(g) && q.len() >= n * k && s.len() >= n * (k / g),
        Rows::I4(q, s) => k.is_multiple_of(32) && q.len() >= n * k / 2 && s.len() >= n,
        Rows::I4G(q, s, g) => {
            g > 0 && g % 32 == 0 && k.is_multiple_of(g) && q.len() >= n * k / 2 && s.len() >= n * (k / g)
        }
    };
    assert!(ok, "quant kernel: weights do not hold {n} rows of k = {k}");
}

/// The shape checks of the fixed-point GEMVs: `out` has the `xp_m` rows of
/// `xp`, all of one length `n` (returned), and `w` holds `n` rows of `k`
/// (`check_rows`).
///
/// # Panics
/// If any of these does not hold.
#[cfg(target_arch = "x86_64")]
pub(crate) fn check_fixed_shapes(out: &[&mut [f32]], xp_m: usize, k: usize, w: Rows<'_>) -> usize {
    let m = out.len();
    assert_eq!(m, xp_m, "gemv_fixed: {m} output rows for {xp_m} activation rows");
    let n = out.first().map_or(0, |o| o.len());
    assert!(out.iter().all(|o| o.len() == n), "gemv_fixed: output rows differ in length");
    check_rows(k, w, n);
    n
}

/// Every kernel this host can run, scalar first.
pub fn available_kernels() -> Vec<KernelKind> {
    let mut v: Vec<KernelKind> = KernelKind::PREFERENCE.into_iter().filter(|&k| Kernel::new(k).is_some()).collect();
    v.reverse();
    v
}

/// Picks the kernel named by `forced` (the `AVBLIP_KERNEL` value), or the
/// best one if `None` or empty.
pub fn choose_kernel(forced: Option<&str>) -> Result<Kernel, QuantError> {
    match forced.map(str::trim).filter(|s| !s.is_empty()) {
        None => Ok(Kernel::best()),
        Some(s) => {
            let kind = KernelKind::parse(s).ok_or_else(|| {
                QuantError::BadKernel(s.to_string(), "unknown kernel; expected scalar, avx2, avx512 or amx".into())
            })?;
            Kernel::new(kind).ok_or_else(|| {
                let avail: Vec<_> = available_kernels().into_iter().map(KernelKind::name).collect();
                QuantError::BadKernel(
                    s.to_string(),
                    format!("not supported by this CPU (available: {})", avail.join(", ")),
                )
            })
        }
    }
}

/// The process-wide kernel: chosen once, from `AVBLIP_KERNEL` or the CPU.
///
/// Call it at start-up to report a bad `AVBLIP_KERNEL` cleanly;
/// [`crate::quant::matmul_q`] panics with the same message otherwise.
pub fn selected_kernel() -> Result<Kernel, QuantError> {
    static SELECTED: OnceLock<Result<Kernel, QuantError>> = OnceLock::new();
    SELECTED.get_or_init(|| choose_kernel(std::env::var(KERNEL_ENV).ok().as_deref())).clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choose_kernel_env_values() {
        assert_eq!(choose_kernel(None).unwrap().kind(), Kernel::best().kind());
        assert_eq!(choose_kernel(Some("")).unwrap().kind(), Kernel::best().kind());
        assert_eq!(choose_kernel(Some("scalar")).unwrap().kind(), KernelKind::Scalar);
        assert!(matches!(choose_kernel(Some("neon9")), Err(QuantError::BadKernel(..))));
        for kind in KernelKind::PREFERENCE {
            let r = choose_kernel(Some(kind.name()));
            assert_eq!(r.is_ok(), available_kernels().contains(&kind), "{kind:?}");
        }
    }

    /// A generator of `n` xorshift values in [-1, 1) per call.
    fn values(mut state: u64) -> impl FnMut(usize) -> Vec<f32> {
        move |n| {
            (0..n)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
                })
                .collect()
        }
    }

    /// Every kernel with a small-m GEMM gives its twin's bits
    /// (`scalar::gemm_dot` on the scalar dequantization): row tails of the
    /// 16-row panels, every tile width, odd `k`, each scheme.
    #[test]
    fn small_gemm_is_bit_identical_to_twin() {
        use crate::quant::format::QMatrix;
        let mut vec = values(0x9e37_79b9_7f4a_7c15);
        let schemes =
            [QuantScheme::F32, QuantScheme::F16, QuantScheme::Int8 { group: 0 }, QuantScheme::Int4 { group: 32 }];
        let kernels: Vec<Kernel> =
            available_kernels().into_iter().filter_map(Kernel::new).filter(|k| k.small_gemm(9, 64)).collect();
        let mut cases = 0;
        for k in [1usize, 7, 8, 9, 64, 513, 1024, 1537] {
            for scheme in schemes {
                if scheme.validate(k).is_err() {
                    continue;
                }
                for n in [1usize, 5, 6, 7, 13, 64] {
                    let q = QMatrix::quantize(&vec(n * k), n, k, scheme).unwrap();
                    let mut wf = vec![0.0; n * k];
                    scalar::dequant(k, q.rows(0, n), &mut wf);
                    for m in [1usize, 2, 15, 16, 17, 33] {
                        let x = vec(m * k);
                        let run = |f: &dyn Fn(&mut [&mut [f32]])| {
                            let mut o = vec![f32::NAN; m * n];
                            f(&mut o.chunks_mut(n).collect::<Vec<_>>());
                            o
                        };
                        let want = run(&|o| scalar::gemm_dot(&x, k, &wf, o));
                        let mut xs = vec![f32::NAN; m.div_ceil(16) * 16 * k];
                        scalar::pack_panels(&x, m, k, &mut xs);
                        for kernel in &kernels {
                            let xp = PanelX::pack(kernel, &x, m, k);
                            assert_eq!(xp.data[xp.off..xp.off + xs.len()], xs[..], "panels m={m} k={k}");
                            let got = run(&|o| kernel.gemm(&xp, q.rows(0, n), o));
                            let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                            assert!(same, "{} {scheme} m={m} n={n} k={k}", kernel.name(scheme));
                            cases += 1;
                        }
                    }
                }
            }
        }
        eprintln!("{cases} small-GEMM cases");
    }

    /// Every kernel with a fixed-point GEMM of prompts (AVX2, per-channel
    /// int8 on 16-bit pair panels) gives the bits of its twin
    /// `fixed::gemv_i8` on the same packing: row tails of the 16-row panels,
    /// every tile width, odd `k`, several i32 chunks per row, and a row at
    /// the i32 bound (every activation and weight at its largest magnitude,
    /// so a longer [`fixed::PAIR_CHUNK`] overflows).
    #[test]
    fn fixed_gemm_is_bit_identical_to_twin() {
        use crate::quant::format::QMatrix;
        let scheme = QuantScheme::Int8 { group: 0 };
        let mut vec = values(0x94d0_49bb_1331_11eb);
        let kernels: Vec<Kernel> =
            available_kernels().into_iter().filter_map(Kernel::new).filter(|k| k.fixed_gemm(scheme)).collect();
        if kernels.is_empty() {
            eprintln!("no fixed-point GEMM on this host: skipped");
            return;
        }
        let mut cases = 0;
        for k in [1usize, 2, 7, 64, 513, 1024, 1537] {
            for n in [1usize, 5, 6, 7, 13, 64] {
                for m in [1usize, 9, 15, 16, 17, 33] {
                    let extreme = k == 1537 && n == 7 && m == 17;
                    let (wv, x) = if extreme {
                        // Signs alternate per weight row; every |x_q| = QMAX16, |q| = 127.
                        let wv = (0..n * k).map(|i| if (i / k) % 2 == 0 { 1.0 } else { -1.0 }).collect();
                        let x = (0..m * k).map(|i| if i % 2 == 0 { 3.0 } else { 3.0 - 1e-7 * i as f32 }).collect();
                        (wv, x)
                    } else {
                        (vec(n * k), vec(m * k))
                    };
                    let q = QMatrix::quantize(&wv, n, k, scheme).unwrap();
                    let xp = fixed::FixedX::pack_pair_panels(&x, m, k).unwrap();
                    let run = |f: &dyn Fn(&mut [&mut [f32]])| {
                        let mut o = vec![f32::NAN; m * n];
                        f(&mut o.chunks_mut(n).collect::<Vec<_>>());
                        o
                    };
                    let want = run(&|o| fixed::gemv_i8(&xp, q.rows(0, n), o));
                    if extreme {
                        // The twin's exact sums: ±127 · Σ x_q, and x_q = ±QMAX16 at the row maximum.
                        assert!(want.iter().all(|v| v.abs() > 0.99 * 3.0 * k as f32), "extreme case: {want:?}");
                    }
                    for kernel in &kernels {
                        let got = run(&|o| kernel.gemm_fixed(&xp, q.rows(0, n), o));
                        let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(
                            same,
                            "{} m={m} n={n} k={k}: {:?} vs {:?}",
                            kernel.matmul_name(scheme, 9, k),
                            &got[..n.min(4)],
                            &want[..n.min(4)]
                        );
                        cases += 1;
                    }
                }
            }
        }
        eprintln!("{cases} fixed-point GEMM cases");
    }

    /// The f32 GEMV of several activation rows (beams; int8 passes its
    /// columns in chunks when rows are long) gives each row the bits of
    /// that row run alone, for every kernel.
    #[test]
    fn gemv_rows_match_one_row_at_a_time() {
        use crate::quant::format::QMatrix;
        let mut vec = values(0x2545_f491_4f6c_dd1d);
        let mut cases = 0;
        for kernel in available_kernels().into_iter().filter_map(Kernel::new) {
            for scheme in [QuantScheme::F32, QuantScheme::Int8 { group: 0 }, QuantScheme::Int4 { group: 32 }] {
                for k in [64usize, 1024, 1056, 2080, 2567] {
                    if scheme.validate(k).is_err() {
                        continue;
                    }
                    for n in [1usize, 3, 6] {
                        let q = QMatrix::quantize(&vec(n * k), n, k, scheme).unwrap();
                        let x = vec(8 * k);
                        let alone: Vec<Vec<f32>> = (0..8)
                            .map(|i| {
                                let mut o = vec![f32::NAN; n];
                                kernel.gemv(&x[i * k..(i + 1) * k], k, q.rows(0, n), &mut [&mut o[..]]);
                                o
                            })
                            .collect();
                        for m in 2..=8 {
                            let mut o = vec![f32::NAN; m * n];
                            kernel.gemv(&x, k, q.rows(0, n), &mut o.chunks_mut(n).collect::<Vec<_>>());
                            for (i, row) in o.chunks(n).enumerate() {
                                let same = row.iter().zip(&alone[i]).all(|(a, b)| a.to_bits() == b.to_bits());
                                assert!(same, "{} {scheme} m={m} n={n} k={k}: row {i}", kernel.name(scheme));
                            }
                            cases += 1;
                        }
                    }
                }
            }
        }
        eprintln!("{cases} multi-row GEMV cases");
    }

    #[test]
    fn names() {
        let k = Kernel::scalar();
        assert_eq!(k.name(QuantScheme::Int8 { group: 0 }), "generic-i8f32-scalar");
        if let Some(k) = Kernel::new(KernelKind::Avx512) {
            assert_eq!(k.name(QuantScheme::Int4 { group: 32 }), "x86_64-i4f32-avx512");
        }
        if let Some(k) = Kernel::new(KernelKind::Amx) {
            let int8 = matches!(k.inner, Inner::Amx(isa) if isa.has_int8());
            let i8_name = if int8 { "x86_64-i8fx24-amx" } else { "x86_64-i8bf16-amx" };
            assert_eq!(k.name(QuantScheme::Int8 { group: 0 }), i8_name);
            assert_eq!(k.name(QuantScheme::Int8 { group: 128 }), "x86_64-i8bf16-amx");
            assert_eq!(k.name(QuantScheme::F32), "x86_64-f32-avx512");
        }
    }
}
