//! Fused multi-head attention with an online softmax.
//!
//! For every query row `i` and head `h`:
//! `out[i, h] = Σ_j softmax_j(scale · q[i,h]·k[j,h] + key_bias[j]) · v[j,h]`,
//! over the keys `j` the mask allows. Below [`GEMM_MIN_LQ`] query rows (decode,
//! beams, short prompts) the softmax is computed in one pass over
//! the keys (running max and sum, rescaling the accumulator when the max
//! grows, once per block of 64 keys), so no `[Lq, Lk]` score matrix is built
//! and K/V are read straight from the cache. From [`GEMM_MIN_LQ`] rows (the
//! Q-former's 32 queries, prefills) each head is two faer GEMMs around a row
//! softmax.
//!
//! Layout: `q` is `[lq, heads·head_dim]`, `k` and `v` are `[lk, heads·head_dim]`
//! (rows of the KV cache), `out` is `[lq, heads·head_dim]`, all row-major, head
//! `h` occupying columns `h·head_dim .. (h+1)·head_dim`.

use rayon::prelude::*;

use crate::ops::exp_f32;

/// Keys scored per block of the online softmax.
const KEY_BLOCK: usize = 64;

/// Query rows from which attention runs per head as two GEMMs (scores
/// `Q_h·K_hᵀ`, softmax, `P·V_h`) rather than the fused online-softmax loop:
/// prefills and the Q-former's 32 queries, where the fused loop's
/// per-(query, key block) work is latency-bound and faer's packed products
/// are faster.
///
/// Was 64. At 16, perf of criterion qformer-int8 (Zen 4, 12 heads × 64,
/// 32 queries over 32 and 100 keys): attention 4.5 % of the samples in the
/// fused loop, 2.1 % as GEMMs (softmax 0.8 %); wall clock, alternating, 5
/// rounds on a noisy host: 115 76 94 76 86 ms at 64, 83 81 77 72 63 at 16.
pub const GEMM_MIN_LQ: usize = 16;

/// Which keys each query may see, and additive key biases.
#[derive(Clone, Copy, Debug, Default)]
pub struct Mask<'a> {
    /// Causal: query `i` sees keys `0 ..= past + i` (decoder self-attention,
    /// `past` = number of cached positions before the first query).
    pub causal_past: Option<usize>,
    /// Additive bias per key, `[lk]` (padding masks: 0 for kept keys; HF uses
    /// −10000 for the Q-former self mask and `f32::MIN` for encoder/decoder
    /// padding).
    pub key_bias: Option<&'a [f32]>,
}

/// Shapes of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttnDims {
    /// Query rows.
    pub lq: usize,
    /// Key/value rows.
    pub lk: usize,
    /// Number of heads.
    pub heads: usize,
    /// Width of one head.
    pub head_dim: usize,
}

impl AttnDims {
    fn check(&self, q: &[f32], k: &[f32], v: &[f32], out: &[f32], mask: &Mask<'_>) {
        let w = self.heads * self.head_dim;
        assert!(q.len() >= self.lq * w, "attention: q has {} values, need [{}, {w}]", q.len(), self.lq);
        assert!(k.len() >= self.lk * w, "attention: k has {} values, need [{}, {w}]", k.len(), self.lk);
        assert!(v.len() >= self.lk * w, "attention: v has {} values, need [{}, {w}]", v.len(), self.lk);
        assert!(out.len() >= self.lq * w, "attention: out has {} values, need [{}, {w}]", out.len(), self.lq);
        if let Some(b) = mask.key_bias {
            assert!(b.len() >= self.lk, "attention: key_bias has {} values, need {}", b.len(), self.lk);
        }
    }

    /// Number of keys query `i` may see.
    fn visible(&self, mask: &Mask<'_>, i: usize) -> usize {
        match mask.causal_past {
            Some(p) => (p + i + 1).min(self.lk),
            None => self.lk,
        }
    }
}

#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent partial sums: vectorizes, and fixes the summation order.
    // Fused multiply-adds, as the AVX2 build computes them (on a CPU without
    // FMA `mul_add` is a correctly rounded software routine: slow, same bits).
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] = x[l].mul_add(y[l], acc[l]);
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s = x.mul_add(*y, s);
    }
    s
}

/// What one (query row, head) task reads: the two key/value segments
/// (see [`attention_split`]) and the score transform.
struct Keys<'a> {
    k0: &'a [f32],
    v0: &'a [f32],
    n0: usize,
    k1: &'a [f32],
    v1: &'a [f32],
    w: usize,
    d: usize,
    scale: f32,
    key_bias: Option<&'a [f32]>,
}

impl Keys<'_> {
    /// Columns of head `h` in logical key row `j`, of K and of V.
    #[inline(always)]
    fn row(&self, j: usize, h: usize) -> (&[f32], &[f32]) {
        let (w, d) = (self.w, self.d);
        if j < self.n0 {
            (&self.k0[j * w + h * d..j * w + (h + 1) * d], &self.v0[j * w + h * d..j * w + (h + 1) * d])
        } else {
            let r = j - self.n0;
            (&self.k1[r * w + h * d..r * w + (h + 1) * d], &self.v1[r * w + h * d..r * w + (h + 1) * d])
        }
    }
}

/// [`dot`] with AVX2 intrinsics, bit for bit: the same eight partial sums
/// (one 8-lane register, fused multiply-add), the same pairwise reduction
/// `((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7))`, the same scalar tail.
/// (LLVM vectorizes the portable [`dot`] poorly: 4-lane halves and shuffles.)
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let mut acc = _mm256_setzero_ps();
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: i + 8 <= n, inside both slices.
        let (x, y) = unsafe { (_mm256_loadu_ps(a.as_ptr().add(i)), _mm256_loadu_ps(b.as_ptr().add(i))) };
        acc = _mm256_fmadd_ps(x, y, acc);
        i += 8;
    }
    // t = [a0+a4, a1+a5, a2+a6, a3+a7]; u = [t0+t1, ., t2+t3, .]; s = u0 + u2.
    let t = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps::<1>(acc));
    let u = _mm_add_ps(t, _mm_shuffle_ps::<0b10_11_00_01>(t, t));
    let mut s = _mm_cvtss_f32(u) + _mm_cvtss_f32(_mm_movehl_ps(u, u));
    while i < n {
        s = a[i].mul_add(b[i], s);
        i += 1;
    }
    s
}

/// `out[t] = qi · K[j0 + t, h]` for the keys of a block, with AVX2, eight keys
/// at a time when the head width is a multiple of 8: eight independent
/// accumulators (one per key) instead of one dependency chain, and their
/// horizontal sums taken together. Each key's products and sums are exactly
/// [`dot_avx2`]'s (and so [`dot`]'s): the same fused multiply-add per 8-lane
/// chunk in the same order, and the same pairwise reduction
/// `((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7))`, done for eight
/// registers at once by 128-bit lane swaps and two horizontal adds (which
/// add the same pairs; addition is commutative).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scores_avx2(keys: &Keys<'_>, qi: &[f32], h: usize, j0: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let d = qi.len();
    let mut t = 0;
    if d.is_multiple_of(8) {
        while t + 8 <= out.len() {
            let k: [&[f32]; 8] = std::array::from_fn(|u| keys.row(j0 + t + u, h).0);
            let mut a = [_mm256_setzero_ps(); 8];
            let mut c = 0;
            while c < d {
                // SAFETY: c + 8 <= d = qi.len() = every key row's length.
                unsafe {
                    let x = _mm256_loadu_ps(qi.as_ptr().add(c));
                    for (au, ku) in a.iter_mut().zip(&k) {
                        *au = _mm256_fmadd_ps(x, _mm256_loadu_ps(ku.as_ptr().add(c)), *au);
                    }
                }
                c += 8;
            }
            // T[u] = [a_u.lo + a_u.hi | a_{u+4}.lo + a_{u+4}.hi]: the four pair sums of keys u and u + 4.
            let tt: [__m256; 4] = std::array::from_fn(|u| {
                _mm256_add_ps(
                    _mm256_permute2f128_ps::<0x20>(a[u], a[u + 4]),
                    _mm256_permute2f128_ps::<0x31>(a[u], a[u + 4]),
                )
            });
            // hadd(hadd(T0, T1), hadd(T2, T3)) = [s0, s1, s2, s3 | s4, s5, s6, s7].
            let s = _mm256_hadd_ps(_mm256_hadd_ps(tt[0], tt[1]), _mm256_hadd_ps(tt[2], tt[3]));
            // SAFETY: t + 8 <= out.len().
            unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(t), s) };
            t += 8;
        }
    }
    for (u, o) in out.iter_mut().enumerate().skip(t) {
        // SAFETY: the caller's contract (AVX2 + FMA).
        *o = unsafe { dot_avx2(qi, keys.row(j0 + u, h).0) };
    }
}

/// `o[c] += p[t] · V[j0 + t, h][c]` for every key `t` of a block, with AVX2:
/// up to 96 output columns are held in registers while the block's keys run
/// innermost (one independent chain per 8 columns; the portable loop stores
/// `o` back after every key). Each `o[c]` still adds its products in key
/// order, one fused multiply-add each, so the result is bit for bit the portable loop's.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2(keys: &Keys<'_>, p: &[f32], j0: usize, h: usize, o: &mut [f32]) {
    let d = o.len();
    let mut rows = [std::ptr::null::<f32>(); KEY_BLOCK];
    for (t, r) in rows.iter_mut().take(p.len()).enumerate() {
        *r = keys.row(j0 + t, h).1.as_ptr();
    }
    let rows = &rows[..p.len()];
    let mut c = 0;
    while c + 96 <= d {
        // SAFETY: c + 96 <= d = o.len() = every row's length; AVX2 + FMA per the contract.
        unsafe { accumulate_cols::<12>(rows, p, o.as_mut_ptr().add(c), c) };
        c += 96;
    }
    // SAFETY (every arm): c + 8·N <= d, as above.
    unsafe {
        let op = o.as_mut_ptr().add(c);
        match (d - c) / 8 {
            0 => {}
            1 => accumulate_cols::<1>(rows, p, op, c),
            2 => accumulate_cols::<2>(rows, p, op, c),
            3 => accumulate_cols::<3>(rows, p, op, c),
            4 => accumulate_cols::<4>(rows, p, op, c),
            5 => accumulate_cols::<5>(rows, p, op, c),
            6 => accumulate_cols::<6>(rows, p, op, c),
            7 => accumulate_cols::<7>(rows, p, op, c),
            8 => accumulate_cols::<8>(rows, p, op, c),
            9 => accumulate_cols::<9>(rows, p, op, c),
            10 => accumulate_cols::<10>(rows, p, op, c),
            _ => accumulate_cols::<11>(rows, p, op, c),
        }
    }
    c += (d - c) / 8 * 8;
    for (cc, oc) in o.iter_mut().enumerate().skip(c) {
        for (r, &pt) in rows.iter().zip(p) {
            // SAFETY: cc < d = every row's length.
            *oc = pt.mul_add(unsafe { *r.add(cc) }, *oc);
        }
    }
}

/// `op[0..8N] += Σ_t p[t] · rows[t][c..c + 8N]`, keys in order, with `N`
/// 8-lane accumulators held in registers.
///
/// # Safety
/// AVX2 + FMA; `op..op + 8N` writable and every `rows[t] + c .. + 8N` readable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn accumulate_cols<const N: usize>(rows: &[*const f32], p: &[f32], op: *mut f32, c: usize) {
    use std::arch::x86_64::*;
    // SAFETY (all loads and stores): the ranges of the contract.
    unsafe {
        let mut a: [__m256; N] = std::array::from_fn(|u| _mm256_loadu_ps(op.add(8 * u)));
        for (&r, &pt) in rows.iter().zip(p) {
            let pv = _mm256_set1_ps(pt);
            let vp = r.add(c);
            for (u, au) in a.iter_mut().enumerate() {
                *au = _mm256_fmadd_ps(pv, _mm256_loadu_ps(vp.add(8 * u)), *au);
            }
        }
        for (u, au) in a.iter().enumerate() {
            _mm256_storeu_ps(op.add(8 * u), *au);
        }
    }
}

/// `o = softmax(scale · qi·K[..n, h]ᵀ + bias) · V[..n, h]` for one query row
/// and head, online over blocks of [`KEY_BLOCK`] keys. `AVX2` selects
/// [`dot_avx2`]; it is only instantiated by [`head_avx2`].
#[inline(always)]
fn head<const AVX2: bool>(keys: &Keys<'_>, qi: &[f32], h: usize, n: usize, o: &mut [f32]) {
    let (mut m, mut l) = (f32::NEG_INFINITY, 0.0f32);
    o.fill(0.0);
    for j0 in (0..n).step_by(KEY_BLOCK) {
        head_block::<AVX2>(keys, qi, h, j0, KEY_BLOCK.min(n - j0), (&mut m, &mut l), o);
    }
    head_finish(l, o);
}

/// One block of [`head`]: keys `j0..j0 + nb`, updating the running max `m`,
/// sum `l` and accumulator `o`. Keys in blocks: scores of a block first, then
/// one rescale per block and a vectorizable exp over the block (flash-attention
/// style).
#[inline(always)]
fn head_block<const AVX2: bool>(
    keys: &Keys<'_>,
    qi: &[f32],
    h: usize,
    j0: usize,
    nb: usize,
    (m, l): (&mut f32, &mut f32),
    o: &mut [f32],
) {
    let mut scores = [0.0f32; KEY_BLOCK];
    let sc = &mut scores[..nb];
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        // SAFETY: `head_block::<true>` is only instantiated by `head_avx2` and
        // `queries_head_avx2`, whose contract is that the CPU supports AVX2.
        unsafe { scores_avx2(keys, qi, h, j0, sc) };
    }
    for (t, sj) in sc.iter_mut().enumerate() {
        let j = j0 + t;
        if !AVX2 {
            *sj = dot(qi, keys.row(j, h).0);
        }
        *sj = *sj * keys.scale + keys.key_bias.map_or(0.0, |b| b[j]);
    }
    let bm = sc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if bm == f32::NEG_INFINITY {
        return; // every key of the block is masked with -inf: they contribute nothing
    }
    if bm > *m {
        // New running max: rescale what was accumulated so far.
        let c = exp_f32(*m - bm);
        *l *= c;
        o.iter_mut().for_each(|a| *a *= c);
        *m = bm;
    }
    for sj in sc.iter_mut() {
        *sj = exp_f32(*sj - *m);
    }
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        // SAFETY: as for `dot_avx2` above.
        unsafe { accumulate_avx2(keys, sc, j0, h, o) };
        for &p in sc.iter() {
            *l += p;
        }
        return;
    }
    for (t, &p) in sc.iter().enumerate() {
        *l += p;
        for (a, &x) in o.iter_mut().zip(keys.row(j0 + t, h).1) {
            *a = p.mul_add(x, *a);
        }
    }
}

#[inline(always)]
fn head_finish(l: f32, o: &mut [f32]) {
    if l > 0.0 {
        let inv = 1.0 / l;
        o.iter_mut().for_each(|a| *a *= inv);
    }
}

/// Queries `0..n_q` of head `h`, key block outer and query inner, so a block's
/// keys and values are read from memory once and from L1 for every other
/// query. Query `i` uses `keys[i]` when `per_query` (beams: each has its own
/// segment), else `keys[0]`; it sees `n(i)` keys and writes
/// `o[i·d..(i+1)·d]`. Each query runs exactly [`head`]'s operations in the
/// same order, so results are bit-identical to the query alone.
#[inline(always)]
fn queries_head<const AVX2: bool>(
    keys: &[Keys<'_>],
    per_query: bool,
    q: &[f32],
    w: usize,
    h: usize,
    n: &dyn Fn(usize) -> usize,
    o: &mut [f32],
) {
    let d = keys[0].d;
    let n_q = o.len() / d.max(1);
    let mut state = vec![(f32::NEG_INFINITY, 0.0f32); n_q];
    let n_max = (0..n_q).map(n).max().unwrap_or(0);
    o.fill(0.0);
    for j0 in (0..n_max).step_by(KEY_BLOCK) {
        for (i, ((m, l), oi)) in state.iter_mut().zip(o.chunks_exact_mut(d)).enumerate() {
            let ni = n(i);
            if j0 >= ni {
                continue;
            }
            let ks = &keys[if per_query { i } else { 0 }];
            let qi = &q[i * w + h * d..i * w + (h + 1) * d];
            head_block::<AVX2>(ks, qi, h, j0, KEY_BLOCK.min(ni - j0), (m, l), oi);
        }
    }
    for ((_, l), oi) in state.iter().zip(o.chunks_exact_mut(d)) {
        head_finish(*l, oi);
    }
}

/// [`queries_head`] compiled with AVX2 enabled.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn queries_head_avx2(
    keys: &[Keys<'_>],
    per_query: bool,
    q: &[f32],
    w: usize,
    h: usize,
    n: &dyn Fn(usize) -> usize,
    o: &mut [f32],
) {
    queries_head::<true>(keys, per_query, q, w, h, n, o)
}

/// Runs [`queries_head`] for every head (in parallel over heads) and
/// scatters each head's `[n_q, d]` block into `out` (`[n_q, heads·d]`).
#[allow(clippy::too_many_arguments)]
fn all_heads(
    keys: &[Keys<'_>],
    per_query: bool,
    q: &[f32],
    n_q: usize,
    heads: usize,
    n: &(dyn Fn(usize) -> usize + Sync),
    out: &mut [f32],
    avx2: bool,
) {
    let d = keys[0].d;
    let w = heads * d;
    let one = |h: usize| {
        let mut o = vec![0.0f32; n_q * d];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the caller passes `avx2` only when `avx2_available()`.
            unsafe { queries_head_avx2(keys, per_query, q, w, h, n, &mut o) };
            return o;
        }
        let _ = avx2;
        queries_head::<false>(keys, per_query, q, w, h, n, &mut o);
        o
    };
    run_heads(heads, d, one, out);
}

/// Runs `one(h)` (head `h`'s `[n_q, d]` result) for every head, in parallel
/// unless the pool has one thread, and scatters each into its columns of
/// `out` (`[n_q, heads·d]`). Which thread runs a head never changes what it
/// computes.
fn run_heads(heads: usize, d: usize, one: impl Fn(usize) -> Vec<f32> + Sync, out: &mut [f32]) {
    let w = heads * d;
    let per_head: Vec<Vec<f32>> = if rayon::current_num_threads() == 1 || heads == 1 {
        (0..heads).map(&one).collect()
    } else {
        (0..heads).into_par_iter().map(&one).collect()
    };
    for (h, o) in per_head.iter().enumerate() {
        for (i, oi) in o.chunks_exact(d).enumerate() {
            out[i * w + h * d..i * w + (h + 1) * d].copy_from_slice(oi);
        }
    }
}

/// Decode attention for `b` sequences with one new query each (`q`, `out`:
/// `[b, heads·head_dim]`), over a shared segment of `n0` keys plus each
/// sequence's own keys (`own[s]`, `lk − n0` rows; beam search: the prompt
/// and each beam's generated tokens). Each query sees all `lk` keys. Work is
/// split by head and every key block is scored for all sequences before the
/// next, so the shared cache is read from memory once per step rather than
/// once per sequence; each sequence's result is bit for bit
/// [`attention_split`]'s (tested).
///
/// # Panics
/// If a slice is shorter than its shape.
#[allow(clippy::too_many_arguments)]
pub fn attention_beams(
    q: &[f32],
    (k0, v0): (&[f32], &[f32]),
    n0: usize,
    own: &[(&[f32], &[f32])],
    lk: usize,
    heads: usize,
    head_dim: usize,
    scale: f32,
    out: &mut [f32],
) {
    let (b, d) = (own.len(), head_dim);
    let w = heads * d;
    assert!(n0 <= lk && k0.len() >= n0 * w && v0.len() >= n0 * w, "attention_beams: shared segment too short");
    assert!(
        own.iter().all(|(k, v)| k.len() >= (lk - n0) * w && v.len() >= (lk - n0) * w),
        "attention_beams: own too short"
    );
    assert!(q.len() >= b * w && out.len() >= b * w, "attention_beams: q/out shorter than [{b}, {w}]");
    if b == 0 || w == 0 {
        return;
    }
    let keys: Vec<Keys<'_>> =
        own.iter().map(|&(k1, v1)| Keys { k0, v0, n0, k1, v1, w, d, scale, key_bias: None }).collect();
    all_heads(&keys, true, q, b, heads, &|_| lk, out, avx2_available());
}

/// [`head`] compiled with AVX2 and FMA enabled: 8-lane vectors for [`dot`]'s
/// eight partial sums and the value accumulation. The operations are the
/// same (every product-sum is one fused multiply-add, `f32::mul_add` in the
/// portable build), so results are bit-identical to the baseline build
/// (tested), only faster.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn head_avx2(keys: &Keys<'_>, qi: &[f32], h: usize, n: usize, o: &mut [f32]) {
    head::<true>(keys, qi, h, n, o)
}

/// Whether [`head_avx2`] may run here.
fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Fused attention; see the module docs. Work is split by head: one task
/// walks the key blocks once and runs every query's step on each block.
pub fn attention(q: &[f32], k: &[f32], v: &[f32], dims: AttnDims, scale: f32, mask: Mask<'_>, out: &mut [f32]) {
    attention_split(q, (k, v), dims.lk, (&[], &[]), dims, scale, mask, out)
}

/// [`attention`] over keys stored in two segments: logical key `j < n0` is
/// row `j` of `(k0, v0)`, key `j ≥ n0` row `j − n0` of `(k1, v1)`;
/// `dims.lk` counts both. On the fused loop (below [`GEMM_MIN_LQ`] query
/// rows) blocks and summation order follow the logical index, so the result
/// is bit-identical to [`attention`] on the concatenation; on the GEMM path
/// each segment is its own product, equal to the concatenation's up to
/// rounding (tested). Beam search keeps the prompt's keys once, shared by
/// every beam, and each beam's generated keys in its own segment.
///
/// # Panics
/// If a segment is shorter than its rows or `n0 > dims.lk`.
#[allow(clippy::too_many_arguments)]
pub fn attention_split(
    q: &[f32],
    (k0, v0): (&[f32], &[f32]),
    n0: usize,
    (k1, v1): (&[f32], &[f32]),
    dims: AttnDims,
    scale: f32,
    mask: Mask<'_>,
    out: &mut [f32],
) {
    attention_impl(q, (k0, v0), n0, (k1, v1), dims, scale, mask, out, avx2_available(), false, false)
}

/// [`attention_split`] on the fused online-softmax loop whatever `lq` (no
/// GEMM path), in one of its builds, for the tests that they change no bit:
/// `avx2: false` forces the portable build of the per-head loop; `per_row:
/// true` runs one task per (query row, head), each query reading its keys
/// itself (the layout before queries were blocked per head).
#[doc(hidden)]
#[allow(clippy::too_many_arguments)]
pub fn attention_split_variant(
    avx2: bool,
    per_row: bool,
    q: &[f32],
    kv0: (&[f32], &[f32]),
    n0: usize,
    kv1: (&[f32], &[f32]),
    dims: AttnDims,
    scale: f32,
    mask: Mask<'_>,
    out: &mut [f32],
) {
    attention_impl(q, kv0, n0, kv1, dims, scale, mask, out, avx2 && avx2_available(), per_row, true)
}

#[allow(clippy::too_many_arguments)]
fn attention_impl(
    q: &[f32],
    (k0, v0): (&[f32], &[f32]),
    n0: usize,
    (k1, v1): (&[f32], &[f32]),
    dims: AttnDims,
    scale: f32,
    mask: Mask<'_>,
    out: &mut [f32],
    avx2: bool,
    per_row: bool,
    fused_only: bool,
) {
    let AttnDims { lq, heads, head_dim: d, .. } = dims;
    let w = heads * d;
    assert!(n0 <= dims.lk, "attention: {n0} shared keys of {}", dims.lk);
    let n1 = dims.lk - n0;
    assert!(k0.len() >= n0 * w && v0.len() >= n0 * w, "attention: shared segment shorter than {n0} rows");
    assert!(k1.len() >= n1 * w && v1.len() >= n1 * w, "attention: own segment shorter than {n1} rows");
    assert!(q.len() >= lq * w && out.len() >= lq * w, "attention: q/out shorter than [{lq}, {w}]");
    if let Some(b) = mask.key_bias {
        assert!(b.len() >= dims.lk, "attention: key_bias has {} values, need {}", b.len(), dims.lk);
    }
    if lq == 0 || w == 0 {
        return;
    }
    let keys = Keys { k0, v0, n0, k1, v1, w, d, scale, key_bias: mask.key_bias };
    if !per_row && !fused_only && lq >= GEMM_MIN_LQ {
        gemm_heads(&keys, q, lq, heads, &|i| dims.visible(&mask, i), &mut out[..lq * w], avx2);
        return;
    }
    if !per_row {
        all_heads(&[keys], false, q, lq, heads, &|i| dims.visible(&mask, i), &mut out[..lq * w], avx2);
        return;
    }
    let one = |(idx, o): (usize, &mut [f32])| {
        let (i, h) = (idx / heads, idx % heads);
        let qi = &q[i * w + h * d..i * w + (h + 1) * d];
        let n = dims.visible(&mask, i);
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: `avx2_available` detected AVX2 on this CPU.
            return unsafe { head_avx2(&keys, qi, h, n, o) };
        }
        let _ = avx2;
        head::<false>(&keys, qi, h, n, o)
    };
    let out = &mut out[..lq * w];
    if rayon::current_num_threads() == 1 || lq * heads == 1 {
        out.chunks_mut(d).enumerate().for_each(one);
    } else {
        out.par_chunks_mut(d).enumerate().for_each(one);
    }
}

/// Attention per head as two GEMMs, for `lq >= GEMM_MIN_LQ`: `S = Q_h·K_hᵀ`
/// over the keys any query sees (each segment into its columns of `S`),
/// `P = exp(scale·S + bias − rowmax)` over each row's visible keys (0
/// elsewhere), `O_h = P·V_h / rowsum`, with the fused loop's per-score
/// formula, f32 row sums and `1/l` scaling. Heads run in parallel, each
/// sequentially, so results do not depend on the thread count; they differ
/// from the fused loop's in the last bits (other summation orders). `avx2`
/// (only when `avx2_available()`) selects the AVX2 build of the row softmax.
fn gemm_heads(
    keys: &Keys<'_>,
    q: &[f32],
    lq: usize,
    heads: usize,
    n: &(dyn Fn(usize) -> usize + Sync),
    out: &mut [f32],
    avx2: bool,
) {
    use crate::matmul::{Strided, matmul_ab, matmul_abt};
    let (d, w, n0) = (keys.d, keys.w, keys.n0);
    let nk = (0..lq).map(n).max().unwrap_or(0);
    let one = |h: usize| -> Vec<f32> {
        let mut o = vec![0.0f32; lq * d];
        if nk == 0 {
            return o;
        }
        let (a, b) = (n0.min(nk), nk - n0.min(nk));
        let mut s = vec![0.0f32; lq * nk];
        let qh = Strided::new(&q[h * d..], lq, d, w);
        if a > 0 {
            matmul_abt(qh, Strided::new(&keys.k0[h * d..], a, d, w), &mut s, nk);
        }
        if b > 0 {
            matmul_abt(qh, Strided::new(&keys.k1[h * d..], b, d, w), &mut s[a..], nk);
        }
        let mut l = vec![0.0f32; lq];
        for (i, (row, li)) in s.chunks_exact_mut(nk).zip(&mut l).enumerate() {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the caller passes `avx2` only when `avx2_available()`.
                *li = unsafe { softmax_row_avx2(row, n(i), keys.scale, keys.key_bias) };
                continue;
            }
            *li = softmax_row(row, n(i), keys.scale, keys.key_bias);
        }
        if a > 0 {
            matmul_ab(Strided::new(&s, lq, a, nk), Strided::new(&keys.v0[h * d..], a, d, w), &mut o, d, false);
        }
        if b > 0 {
            let vb = Strided::new(&keys.v1[h * d..], b, d, w);
            matmul_ab(Strided::new(&s[a..], lq, b, nk), vb, &mut o, d, a > 0);
        }
        for (oi, &li) in o.chunks_exact_mut(d).zip(&l) {
            head_finish(li, oi);
        }
        o
    };
    run_heads(heads, d, one, out);
}

/// One score row of [`gemm_heads`] in place: `p_j = exp(scale·s_j + bias_j −
/// max)` for the `ni` visible keys, 0 for the rest; returns `Σ p_j` (eight
/// partial sums, then pairwise). A row whose visible scores are all −∞ (or
/// that sees no key) becomes zeros with sum 0, as in the fused loop.
#[inline(always)]
fn softmax_row(row: &mut [f32], ni: usize, scale: f32, bias: Option<&[f32]>) -> f32 {
    let (vis, rest) = row.split_at_mut(ni);
    match bias {
        Some(b) => vis.iter_mut().zip(b).for_each(|(sj, &bj)| *sj = *sj * scale + bj),
        None => vis.iter_mut().for_each(|sj| *sj = *sj * scale + 0.0),
    }
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = vis.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (m, &x) in lanes.iter_mut().zip(c) {
            *m = if x > *m { x } else { *m };
        }
    }
    let m = tail.iter().chain(&lanes).copied().fold(f32::NEG_INFINITY, f32::max);
    if m == f32::NEG_INFINITY {
        row.fill(0.0);
        return 0.0;
    }
    vis.iter_mut().for_each(|sj| *sj = exp_f32(*sj - m));
    rest.fill(0.0);
    let mut acc = [0.0f32; 8];
    let chunks = vis.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// [`softmax_row`] compiled with AVX2 and FMA enabled (same operations, so
/// the same bits: Rust does not contract `a * b + c`).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_row_avx2(row: &mut [f32], ni: usize, scale: f32, bias: Option<&[f32]>) -> f32 {
    softmax_row(row, ni, scale, bias)
}

/// Reference twin of [`attention`]: build the score row, soft-max it in f64,
/// take the weighted sum of values. Masked-out keys are skipped.
pub fn attention_ref(q: &[f32], k: &[f32], v: &[f32], dims: AttnDims, scale: f32, mask: Mask<'_>, out: &mut [f32]) {
    dims.check(q, k, v, out, &mask);
    let AttnDims { lq, heads, head_dim: d, .. } = dims;
    let w = heads * d;
    for i in 0..lq {
        let n = dims.visible(&mask, i);
        for h in 0..heads {
            let scores: Vec<f64> = (0..n)
                .map(|j| {
                    let s: f64 = (0..d).map(|t| q[i * w + h * d + t] as f64 * k[j * w + h * d + t] as f64).sum();
                    s * scale as f64 + mask.key_bias.map_or(0.0, |b| b[j] as f64)
                })
                .collect();
            let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
            let sum: f64 = e.iter().sum();
            for t in 0..d {
                let acc: f64 = (0..n).map(|j| e[j] * v[j * w + h * d + t] as f64).sum();
                out[i * w + h * d + t] = if n == 0 { 0.0 } else { (acc / sum) as f32 };
            }
        }
    }
}
