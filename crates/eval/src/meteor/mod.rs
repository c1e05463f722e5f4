//! METEOR 1.5 exactly as coco-caption runs it: `java -jar meteor-1.5.jar - - -stdio -l en -norm`
//! driven by `pycocoevalcap/meteor/meteor.py` (one `SCORE` line per segment, then one `EVAL`
//! line whose last answer is the corpus score from summed sufficient statistics).
//!
//! * Task "rank" parameters α 0.85, β 0.2, γ 0.6, δ 0.75; module weights 1.0 0.6 0.8 0.6 for
//!   exact, stem (Snowball English), synonym (WordNet synsets), paraphrase.
//! * `-norm`: [`normalize::normalize_line`] then lower-casing, for the hypothesis and each
//!   reference; the reference with the highest segment score is kept (first one on ties).
//! * [`aligner`]: the four matchers and the beam search, with the jar's quirks.
//!
//! ```no_run
//! use avblip_eval::meteor::{Meteor, MeteorResources};
//! let res = MeteorResources::load(&MeteorResources::locate(None)).unwrap();
//! let m = Meteor::new(res);
//! let r = m.score_corpus(&[("pick cup", vec!["pick up cup"])]);
//! assert!((r.segments[0] - 0.35036496350364965).abs() < 1e-12);
//! ```

// Index loops mirror MeteorScorer / MeteorStats (operation order matters for rounding).
#![allow(clippy::needless_range_loop)]

pub mod aligner;
pub mod normalize;
pub mod resources;

pub use aligner::{Alignment, Stemmer};
pub use resources::{MeteorResources, RawSections};

use normalize::java_trim;

/// α, β, γ, δ for `-l en`, task rank (`Constants.PARAM_RANK[LANG_EN]`).
pub const PARAMS: [f64; 4] = [0.85, 0.2, 0.6, 0.75];
/// Module weights for scoring (`Constants.WEIGHT_RANK[LANG_EN]`).
pub const WEIGHTS: [f64; 4] = [1.0, 0.6, 0.8, 0.6];

/// Sufficient statistics of one segment (or, summed, of a corpus): `MeteorStats`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MeteorStats {
    /// Hypothesis length.
    pub test_length: f64,
    /// Reference length.
    pub reference_length: f64,
    /// Function words in the hypothesis.
    pub test_function_words: f64,
    /// Function words in the reference.
    pub reference_function_words: f64,
    /// Per module: matched content words of the hypothesis.
    pub test_content: [f64; 4],
    /// Per module: matched content words of the reference.
    pub reference_content: [f64; 4],
    /// Per module: matched function words of the hypothesis.
    pub test_function: [f64; 4],
    /// Per module: matched function words of the reference.
    pub reference_function: [f64; 4],
    /// Chunks.
    pub chunks: f64,
    /// Matched hypothesis words (unweighted).
    pub test_word_matches: f64,
    /// Matched reference words (unweighted).
    pub reference_word_matches: f64,
    /// Σ of test content + function matches.
    pub test_total_matches: f64,
    /// Σ of reference content + function matches.
    pub reference_total_matches: f64,
    /// Precision (set by [`compute_metrics`]).
    pub precision: f64,
    /// Recall.
    pub recall: f64,
    /// Fmean.
    pub f_mean: f64,
    /// Fragmentation penalty.
    pub frag_penalty: f64,
    /// Score.
    pub score: f64,
}

impl MeteorStats {
    fn from_alignment(a: &Alignment) -> Self {
        let f = |x: [usize; 4]| x.map(|v| v as f64);
        let mut s = MeteorStats {
            test_length: a.words1.len() as f64,
            reference_length: a.words2.len() as f64,
            test_function_words: a.line1_function_words as f64,
            reference_function_words: a.line2_function_words as f64,
            test_content: f(a.content1),
            reference_content: f(a.content2),
            test_function: f(a.function1),
            reference_function: f(a.function2),
            chunks: a.chunks as f64,
            ..Default::default()
        };
        for i in 0..4 {
            s.test_total_matches += s.test_content[i];
            s.test_total_matches += s.test_function[i];
            s.reference_total_matches += s.reference_content[i];
            s.reference_total_matches += s.reference_function[i];
            s.test_word_matches += (a.content1[i] + a.function1[i]) as f64;
            s.reference_word_matches += (a.content2[i] + a.function2[i]) as f64;
        }
        compute_metrics(&mut s);
        s
    }

    /// The jar's `MeteorStats.toString()` line (what `SCORE` prints), e.g. `"2.0 3.0 0.0 1.0 ..."`.
    pub fn to_jar_string(&self) -> String {
        let mut v =
            vec![self.test_length, self.reference_length, self.test_function_words, self.reference_function_words];
        for i in 0..4 {
            v.extend([
                self.test_content[i],
                self.reference_content[i],
                self.test_function[i],
                self.reference_function[i],
            ]);
        }
        v.extend([self.chunks, self.test_word_matches, self.reference_word_matches]);
        v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(" ")
    }

    /// Parse a `SCORE` line as `new MeteorStats(String)` does (totals recomputed), and score it.
    pub fn parse_jar_string(line: &str) -> Option<Self> {
        let v: Vec<f64> = line.split_whitespace().map(|t| t.parse().ok()).collect::<Option<_>>()?;
        if v.len() != 4 + 16 + 3 {
            return None;
        }
        let mut s = MeteorStats {
            test_length: v[0],
            reference_length: v[1],
            test_function_words: v[2],
            reference_function_words: v[3],
            ..Default::default()
        };
        for i in 0..4 {
            let b = 4 + 4 * i;
            s.test_content[i] = v[b];
            s.reference_content[i] = v[b + 1];
            s.test_total_matches += v[b];
            s.reference_total_matches += v[b + 1];
        }
        for i in 0..4 {
            let b = 4 + 4 * i;
            s.test_function[i] = v[b + 2];
            s.reference_function[i] = v[b + 3];
            s.test_total_matches += v[b + 2];
            s.reference_total_matches += v[b + 3];
        }
        s.chunks = v[20];
        s.test_word_matches = v[21];
        s.reference_word_matches = v[22];
        compute_metrics(&mut s);
        Some(s)
    }

    /// `MeteorStats.addStats`: sum every field, except that the chunks of a perfect one-chunk
    /// segment are not added.
    pub fn add(&mut self, o: &MeteorStats) {
        self.test_length += o.test_length;
        self.reference_length += o.reference_length;
        self.test_function_words += o.test_function_words;
        self.reference_function_words += o.reference_function_words;
        self.test_total_matches += o.test_total_matches;
        self.reference_total_matches += o.reference_total_matches;
        for i in 0..4 {
            self.test_content[i] += o.test_content[i];
            self.reference_content[i] += o.reference_content[i];
            self.test_function[i] += o.test_function[i];
            self.reference_function[i] += o.reference_function[i];
        }
        if !(o.test_total_matches == o.test_length
            && o.reference_total_matches == o.reference_length
            && o.chunks == 1.0)
        {
            self.chunks += o.chunks;
        }
        self.test_word_matches += o.test_word_matches;
        self.reference_word_matches += o.reference_word_matches;
    }
}

/// `MeteorScorer.computeMetrics`, same operation order.
pub fn compute_metrics(s: &mut MeteorStats) {
    let [alpha, beta, gamma, delta] = PARAMS;
    let twl = (delta * (s.test_length - s.test_function_words)) + ((1.0 - delta) * s.test_function_words);
    let rwl =
        (delta * (s.reference_length - s.reference_function_words)) + ((1.0 - delta) * s.reference_function_words);
    let (mut tw, mut rw) = (0.0, 0.0);
    for i in 0..4 {
        tw += s.test_content[i] * WEIGHTS[i] * delta;
    }
    for i in 0..4 {
        rw += s.reference_content[i] * WEIGHTS[i] * delta;
    }
    for i in 0..4 {
        tw += s.test_function[i] * WEIGHTS[i] * (1.0 - delta);
    }
    for i in 0..4 {
        rw += s.reference_function[i] * WEIGHTS[i] * (1.0 - delta);
    }
    s.precision = tw / twl;
    s.recall = rw / rwl;
    s.f_mean = 1.0 / (((1.0 - alpha) / s.precision) + (alpha / s.recall));
    let frag = if s.test_total_matches == s.test_length
        && s.reference_total_matches == s.reference_length
        && s.chunks == 1.0
    {
        0.0
    } else {
        s.chunks / ((s.test_word_matches + s.reference_word_matches) / 2.0)
    };
    s.frag_penalty = gamma * frag.powf(beta);
    let score = s.f_mean * (1.0 - s.frag_penalty);
    s.score = if score.is_nan() { 0.0 } else { score.max(0.0) };
}

/// METEOR corpus result as `Meteor().compute_score` returns it.
#[derive(Debug, Clone, PartialEq)]
pub struct MeteorResult {
    /// The final (aggregate) score.
    pub score: f64,
    /// Per-segment scores.
    pub segments: Vec<f64>,
    /// Per-segment sufficient statistics (of the best reference).
    pub stats: Vec<MeteorStats>,
}

/// A METEOR 1.5 scorer with loaded resources.
#[derive(Debug)]
pub struct Meteor {
    res: MeteorResources,
    stemmer: Stemmer,
}

impl Meteor {
    /// Wrap loaded resources.
    pub fn new(res: MeteorResources) -> Self {
        Meteor { res, stemmer: Stemmer::default() }
    }

    /// The resources in use.
    pub fn resources(&self) -> &MeteorResources {
        &self.res
    }

    /// `-norm` + lower-casing of one line, and its tokens as the aligner sees them.
    pub fn normalize(&self, line: &str) -> Vec<String> {
        let n = normalize::normalize_line(line, &self.res.nonbreaking).to_lowercase();
        normalize::java_tokens(&n).map(str::to_string).collect()
    }

    /// Sufficient statistics for one hypothesis against its references, as the jar's `SCORE`
    /// command computes them from the strings it is given.
    pub fn segment_stats(&self, hyp: &str, refs: &[&str]) -> MeteorStats {
        let test = self.normalize(hyp);
        let mut best: Option<MeteorStats> = None;
        for r in refs {
            let a = aligner::align(test.clone(), self.normalize(r), &self.res, &self.stemmer);
            let cur = MeteorStats::from_alignment(&a);
            if best.as_ref().is_none_or(|b| cur.score > b.score) {
                best = Some(cur);
            }
        }
        best.unwrap_or_else(|| MeteorStats { score: -1.0, ..Default::default() })
    }

    /// Segment scores and the aggregate score for `(hypothesis, references)` pairs, going through
    /// the same `SCORE ||| r1 ||| ... ||| h` line the Python wrapper writes (hypothesis with
    /// `|||` removed and double spaces collapsed once; fields split on `|||` and trimmed).
    pub fn score_corpus<H: AsRef<str>, R: AsRef<str>>(&self, pairs: &[(H, Vec<R>)]) -> MeteorResult {
        let mut agg = MeteorStats::default();
        let mut segments = Vec::with_capacity(pairs.len());
        let mut stats = Vec::with_capacity(pairs.len());
        for (h, rs) in pairs {
            let (hyp, refs) = wrapper_fields(h.as_ref(), rs);
            let refs: Vec<&str> = refs.iter().map(String::as_str).collect();
            let st = self.segment_stats(&hyp, &refs);
            // The stats travel as text (`toString` / `new MeteorStats(String)`): lossless here.
            let parsed = MeteorStats::parse_jar_string(&st.to_jar_string()).unwrap_or_else(|| st.clone());
            segments.push(parsed.score);
            agg.add(&parsed);
            stats.push(parsed);
        }
        compute_metrics(&mut agg);
        MeteorResult { score: agg.score, segments, stats }
    }
}

/// The hypothesis and references the jar ends up with for one wrapper `SCORE` line.
fn wrapper_fields<R: AsRef<str>>(hyp: &str, refs: &[R]) -> (String, Vec<String>) {
    let h = hyp.replace("|||", "").replacen("  ", " ", usize::MAX);
    let joined: Vec<&str> = refs.iter().map(|r| r.as_ref()).collect();
    let line = format!("SCORE ||| {} ||| {}", joined.join(" ||| "), h);
    // Java String.split drops trailing empty strings.
    let mut parts: Vec<&str> = line.split("|||").collect();
    while parts.last().is_some_and(|p| p.is_empty()) {
        parts.pop();
    }
    if parts.len() < 3 {
        return (String::new(), Vec::new());
    }
    let hyp = java_trim(parts[parts.len() - 1]).to_string();
    let refs = parts[1..parts.len() - 1].iter().map(|p| java_trim(p).to_string()).collect();
    (hyp, refs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_check_from_spec() {
        // hyp "pick cup", ref "pick up cup" ("up" a function word): 0.35036496350364965
        let mut s = MeteorStats {
            test_length: 2.0,
            reference_length: 3.0,
            test_function_words: 0.0,
            reference_function_words: 1.0,
            chunks: 2.0,
            test_word_matches: 2.0,
            reference_word_matches: 2.0,
            test_total_matches: 2.0,
            reference_total_matches: 2.0,
            ..Default::default()
        };
        s.test_content[0] = 2.0;
        s.reference_content[0] = 2.0;
        compute_metrics(&mut s);
        assert_eq!(s.score, 0.35036496350364965);
        let p = MeteorStats::parse_jar_string(&s.to_jar_string()).unwrap();
        assert_eq!(p.score, s.score);
    }

    #[test]
    fn wrapper_line_fields() {
        let (h, r) = wrapper_fields("a  b|||c", &["x", " y "]);
        assert_eq!(h, "a bc");
        assert_eq!(r, vec!["x", "y"]);
        let (h, r) = wrapper_fields("", &["x"]);
        assert_eq!(h, "");
        assert_eq!(r, vec!["x"]);
    }
}
