//! BLEU exactly as coco-caption's `pycocoevalcap/bleu/bleu_scorer.py` (David Chiang's scorer,
//! modified) with `n = 4` and `option = 'closest'` (what `Bleu(4).compute_score` uses).
//!
//! Inputs are already tokenized strings (see [`crate::ptb_tokenize`]); words are obtained with
//! Python's `str.split()` (any run of Unicode whitespace, see [`py_split`]).
//! The floating-point operations are done in the same order as the Python code, so the values are
//! bit-identical on IEEE-754 platforms whose `pow`/`exp` are correctly rounded like CPython's libm.

use std::collections::HashMap;

/// Maximum n-gram order (coco's `Bleu(4)`).
pub const N: usize = 4;

const SMALL: f64 = 1e-9;
const TINY: f64 = 1e-15;

/// Per-segment sufficient statistics (`cook_test` in the Python code).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct BleuStats {
    /// Hypothesis length in words.
    pub testlen: usize,
    /// The closest reference length (ties go to the shorter reference).
    pub reflen: usize,
    /// Number of hypothesis n-grams of order 1..=4.
    pub guess: [usize; N],
    /// Clipped n-gram matches of order 1..=4.
    pub correct: [usize; N],
}

/// Corpus BLEU-1..4 plus the per-segment values, as `Bleu(4).compute_score` returns them.
#[derive(Debug, Clone, PartialEq)]
pub struct BleuResult {
    /// Corpus BLEU-k for k = 1..=4 (`score` in Python).
    pub corpus: [f64; N],
    /// Per-segment BLEU-k (`scores[k][i]` in Python, transposed: `segments[i][k]`).
    pub segments: Vec<[f64; N]>,
    /// Summed statistics over the corpus.
    pub totals: BleuStats,
}

/// Python's `str.isspace()` for one character: Rust's White_Space plus U+001C..U+001F.
fn py_is_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// `s.split()` as in Python 3 (split on runs of whitespace, no empty strings).
pub fn py_split(s: &str) -> Vec<&str> {
    s.split(py_is_space).filter(|w| !w.is_empty()).collect()
}

fn ngram_counts<'a>(words: &[&'a str]) -> HashMap<Vec<&'a str>, usize> {
    let mut counts = HashMap::new();
    for k in 1..=N {
        if words.len() < k {
            break;
        }
        for i in 0..=words.len() - k {
            *counts.entry(words[i..i + k].to_vec()).or_insert(0) += 1;
        }
    }
    counts
}

/// Statistics for one hypothesis against its references (`cook_refs` + `cook_test`, 'closest').
///
/// # Panics
/// If `refs` is empty (coco asserts at least one reference).
pub fn segment_stats(hyp: &str, refs: &[&str]) -> BleuStats {
    assert!(!refs.is_empty(), "BLEU needs at least one reference");
    let mut maxcounts: HashMap<Vec<&str>, usize> = HashMap::new();
    let mut reflens = Vec::with_capacity(refs.len());
    for r in refs {
        let words = py_split(r);
        reflens.push(words.len());
        for (g, c) in ngram_counts(&words) {
            let e = maxcounts.entry(g).or_insert(0);
            *e = (*e).max(c);
        }
    }
    let words = py_split(hyp);
    let testlen = words.len();
    // min((abs(l - testlen), l) for l in reflen)[1]
    let reflen = reflens.iter().copied().min_by_key(|&l| (l.abs_diff(testlen), l)).expect("non-empty");
    let mut guess = [0; N];
    for (k, g) in guess.iter_mut().enumerate() {
        *g = (testlen + 1).saturating_sub(k + 1);
    }
    let mut correct = [0; N];
    for (g, c) in ngram_counts(&words) {
        correct[g.len() - 1] += c.min(maxcounts.get(&g).copied().unwrap_or(0));
    }
    BleuStats { testlen, reflen, guess, correct }
}

fn bleu_from(correct: &[usize; N], guess: &[usize; N], testlen: usize, reflen: usize) -> [f64; N] {
    let mut out = [0.0; N];
    let mut bleu = 1.0f64;
    for k in 0..N {
        bleu *= (correct[k] as f64 + TINY) / (guess[k] as f64 + SMALL);
        out[k] = bleu.powf(1.0 / (k as f64 + 1.0));
    }
    let ratio = (testlen as f64 + TINY) / (reflen as f64 + SMALL);
    if ratio < 1.0 {
        for o in out.iter_mut() {
            *o *= (1.0 - 1.0 / ratio).exp();
        }
    }
    out
}

/// Corpus and segment BLEU-1..4 for `(hypothesis, references)` pairs of tokenized strings.
pub fn bleu<S: AsRef<str>, R: AsRef<str>>(pairs: &[(S, Vec<R>)]) -> BleuResult {
    let mut totals = BleuStats::default();
    let mut segments = Vec::with_capacity(pairs.len());
    for (h, rs) in pairs {
        let refs: Vec<&str> = rs.iter().map(|r| r.as_ref()).collect();
        let st = segment_stats(h.as_ref(), &refs);
        totals.testlen += st.testlen;
        totals.reflen += st.reflen;
        for k in 0..N {
            totals.guess[k] += st.guess[k];
            totals.correct[k] += st.correct[k];
        }
        segments.push(bleu_from(&st.correct, &st.guess, st.testlen, st.reflen));
    }
    let corpus = bleu_from(&totals.correct, &totals.guess, totals.testlen, totals.reflen);
    BleuResult { corpus, segments, totals }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_ties_go_to_shorter() {
        let s = segment_stats("a b c", &["a b", "a b c d"]);
        assert_eq!(s.reflen, 2);
    }

    #[test]
    fn empty_hypothesis_is_zero() {
        let r = bleu(&[("", vec!["a b"])]);
        assert!(r.corpus.iter().all(|&b| b < 1e-10));
    }
}
