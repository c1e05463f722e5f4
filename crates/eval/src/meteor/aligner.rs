//! `edu.cmu.meteor.aligner.Aligner` (METEOR 1.5, coco jar) ported line by line: the exact, stem,
//! synonym and paraphrase matchers fill a `Stage`, one-to-one non-overlapping candidates are
//! fixed, and a beam search (`resolve`, beam 40, `PARTIAL_COMPARE_TOTAL`) picks the alignment.
//!
//! Quirks of the jar reproduced on purpose (they change results):
//! * words are compared by Java `String.hashCode()` (exact, stem and the "different word" test of
//!   the synonym/stem matchers), as `Stage.wordsToKeys` does;
//! * `PartialAlignment.matches1/2` are `int`s, so `matches1 += len * 0.5` truncates;
//! * when branching, the distance of a new path is added to the *parent* path (`path.distance +=`),
//!   so the "skip" path and later siblings carry it;
//! * `Collections.sort` is stable and the beam keeps the first 40 paths.

// Index loops mirror the Java source (and its j-outer / i-inner order) on purpose.
#![allow(clippy::needless_range_loop)]

use std::cmp::Ordering;

use super::resources::MeteorResources;

/// Module ids (`Constants.MODULE_*`), in the order `-l en` runs them.
pub const MODULES: usize = 4;

/// Aligner weights used while searching (`MeteorScorer.loadConfiguration`: 1.0, 0.5, 0.5, 0.5).
const SEARCH_WEIGHTS: [f64; MODULES] = [1.0, 0.5, 0.5, 0.5];

/// Beam size (`Constants.DEFAULT_BEAM_SIZE`).
const BEAM: usize = 40;

/// Java's `String.hashCode()`.
pub fn java_hash(s: &str) -> i32 {
    let mut h: i32 = 0;
    for u in s.encode_utf16() {
        h = h.wrapping_mul(31).wrapping_add(u as i32);
    }
    h
}

/// One candidate match: `length` words of line 2 at `start` against `match_length` words of
/// line 1 at `match_start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Match {
    /// Module index (0 exact, 1 stem, 2 synonym, 3 paraphrase).
    pub module: usize,
    /// Start in line 2 (reference).
    pub start: usize,
    /// Length in line 2.
    pub length: usize,
    /// Start in line 1 (hypothesis).
    pub match_start: usize,
    /// Length in line 1.
    pub match_length: usize,
}

struct Stage {
    words1: Vec<i32>,
    words2: Vec<i32>,
    matches: Vec<Vec<Match>>,
    line1_coverage: Vec<i32>,
    line2_coverage: Vec<i32>,
}

impl Stage {
    fn add(&mut self, m: Match) {
        self.matches[m.start].push(m);
        for k in 0..m.match_length {
            self.line1_coverage[m.match_start + k] += 1;
        }
        for k in 0..m.length {
            self.line2_coverage[m.start + k] += 1;
        }
    }
}

#[derive(Clone)]
struct Partial {
    matches: Vec<Option<Match>>,
    matches1: i32,
    matches2: i32,
    chunks: i32,
    idx: usize,
    last_match_end: i64,
    distance: i32,
    used1: Vec<bool>,
    used2: Vec<bool>,
}

impl Partial {
    fn is_used(&self, m: &Match) -> bool {
        (0..m.length).any(|i| self.used2[m.start + i]) || (0..m.match_length).any(|i| self.used1[m.match_start + i])
    }

    fn set_used(&mut self, m: &Match) {
        for i in 0..m.length {
            self.used2[m.start + i] = true;
        }
        for i in 0..m.match_length {
            self.used1[m.match_start + i] = true;
        }
    }

    fn add_weighted(&mut self, m: &Match) {
        let w = SEARCH_WEIGHTS[m.module];
        // Java: int += double  ==>  (int)(int + double), truncation toward zero.
        self.matches1 = (self.matches1 as f64 + m.match_length as f64 * w) as i32;
        self.matches2 = (self.matches2 as f64 + m.length as f64 * w) as i32;
    }
}

/// `Constants.PARTIAL_COMPARE_TOTAL`: more (weighted, truncated) matches, then fewer chunks,
/// then smaller distance.
fn compare(x: &Partial, y: &Partial) -> Ordering {
    let match_diff = (y.matches1 + y.matches2) - (x.matches1 + x.matches2);
    if match_diff != 0 {
        return match_diff.cmp(&0);
    }
    let chunk_diff = x.chunks - y.chunks;
    if chunk_diff != 0 {
        return chunk_diff.cmp(&0);
    }
    (x.distance - y.distance).cmp(&0)
}

/// The alignment of a hypothesis (line 1) with a reference (line 2) and its counts.
#[derive(Debug, Clone, PartialEq)]
pub struct Alignment {
    /// Words of line 1.
    pub words1: Vec<String>,
    /// Words of line 2.
    pub words2: Vec<String>,
    /// Chosen matches, indexed by start in line 2.
    pub matches: Vec<Option<Match>>,
    /// Function-word count of line 1.
    pub line1_function_words: usize,
    /// Function-word count of line 2.
    pub line2_function_words: usize,
    /// Per module: content words of line 1 matched.
    pub content1: [usize; MODULES],
    /// Per module: content words of line 2 matched.
    pub content2: [usize; MODULES],
    /// Per module: function words of line 1 matched.
    pub function1: [usize; MODULES],
    /// Per module: function words of line 2 matched.
    pub function2: [usize; MODULES],
    /// Total words of line 1 matched.
    pub line1_matches: usize,
    /// Total words of line 2 matched.
    pub line2_matches: usize,
    /// Number of chunks.
    pub chunks: usize,
}

fn stem_keys(words: &[String], res: &Stemmer) -> Vec<i32> {
    words.iter().map(|w| java_hash(&res.stem(w))).collect()
}

/// Snowball English stemmer (`org.tartarus.snowball.ext.englishStemmer`).
pub struct Stemmer(rust_stemmers::Stemmer);

impl Default for Stemmer {
    fn default() -> Self {
        Stemmer(rust_stemmers::Stemmer::create(rust_stemmers::Algorithm::English))
    }
}

impl Stemmer {
    /// Stem one word.
    pub fn stem(&self, w: &str) -> String {
        self.0.stem(w).into_owned()
    }
}

impl std::fmt::Debug for Stemmer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Stemmer(english)")
    }
}

/// Align tokenized line 1 (hypothesis) with line 2 (reference) using all four modules.
pub fn align(words1: Vec<String>, words2: Vec<String>, res: &MeteorResources, stemmer: &Stemmer) -> Alignment {
    let n1 = words1.len();
    let n2 = words2.len();
    let mut s = Stage {
        words1: words1.iter().map(|w| java_hash(w)).collect(),
        words2: words2.iter().map(|w| java_hash(w)).collect(),
        matches: vec![Vec::new(); n2],
        line1_coverage: vec![0; n1],
        line2_coverage: vec![0; n2],
    };
    // Identical sentences: only the exact module runs.
    let mods_used = if n1 == n2 && s.words1 == s.words2 { 1 } else { MODULES };
    for module in 0..mods_used {
        match module {
            0 => {
                for j in 0..n2 {
                    for i in 0..n1 {
                        if s.words1[i] == s.words2[j] {
                            s.add(Match { module, start: j, length: 1, match_start: i, match_length: 1 });
                        }
                    }
                }
            }
            1 => {
                let k1 = stem_keys(&words1, stemmer);
                let k2 = stem_keys(&words2, stemmer);
                for j in 0..n2 {
                    for i in 0..n1 {
                        if k1[i] == k2[j] && s.words1[i] != s.words2[j] {
                            s.add(Match { module, start: j, length: 1, match_start: i, match_length: 1 });
                        }
                    }
                }
            }
            2 => {
                let sets = |w: &String| {
                    let mut v = res.synonyms.syn_sets(w).to_vec();
                    v.extend(res.synonyms.stem_syn_sets(w));
                    v.sort_unstable();
                    v.dedup();
                    v
                };
                let s1: Vec<Vec<i32>> = words1.iter().map(sets).collect();
                let s2: Vec<Vec<i32>> = words2.iter().map(sets).collect();
                for j in 0..n2 {
                    for i in 0..n1 {
                        let syn = s1[i].iter().any(|x| s2[j].binary_search(x).is_ok());
                        if syn && s.words1[i] != s.words2[j] {
                            s.add(Match { module, start: j, length: 1, match_start: i, match_length: 1 });
                        }
                    }
                }
            }
            _ => {
                let pt = &res.paraphrase;
                let l1: Vec<i64> = words1.iter().map(|w| pt.translate(w)).collect();
                let l2: Vec<i64> = words2.iter().map(|w| pt.translate(w)).collect();
                let occurs = |line: &[i64], at: usize, words: &[u32]| {
                    words.iter().enumerate().all(|(k, &w)| at + k < line.len() && line[at + k] == w as i64)
                };
                // Paraphrases in line 1 of line 2
                for j in 0..n2 {
                    for (len, e) in pt.reference_paths(&l2, j) {
                        let words = pt.paraphrase(e);
                        for i in 0..n1 {
                            if occurs(&l1, i, words) {
                                s.add(Match {
                                    module,
                                    start: j,
                                    length: len,
                                    match_start: i,
                                    match_length: words.len(),
                                });
                            }
                        }
                    }
                }
                // Paraphrases in line 2 of line 1
                for i in 0..n1 {
                    for (len, e) in pt.reference_paths(&l1, i) {
                        let words = pt.paraphrase(e);
                        for j in 0..n2 {
                            if occurs(&l2, j, words) {
                                s.add(Match {
                                    module,
                                    start: j,
                                    length: words.len(),
                                    match_start: i,
                                    match_length: len,
                                });
                            }
                        }
                    }
                }
            }
        }
    }

    let mut initial = Partial {
        matches: vec![None; n2],
        matches1: 0,
        matches2: 0,
        chunks: 0,
        idx: 0,
        last_match_end: -1,
        distance: 0,
        used1: vec![false; n1],
        used2: vec![false; n2],
    };
    // One-to-one, non-overlapping matches are definite.
    for i in 0..n2 {
        if s.matches[i].len() == 1 {
            let m = s.matches[i][0];
            let overlap = (0..m.length).any(|j| s.line2_coverage[i + j] != 1)
                || (0..m.match_length).any(|j| s.line1_coverage[m.match_start + j] != 1);
            if !overlap {
                initial.matches[i] = Some(m);
                initial.set_used(&m);
            }
        }
    }
    let best = resolve(&s, initial);

    let fw1: Vec<bool> = words1.iter().map(|w| res.function_words.contains(&w.to_lowercase())).collect();
    let fw2: Vec<bool> = words2.iter().map(|w| res.function_words.contains(&w.to_lowercase())).collect();
    let mut a = Alignment {
        line1_function_words: fw1.iter().filter(|&&b| b).count(),
        line2_function_words: fw2.iter().filter(|&&b| b).count(),
        words1,
        words2,
        matches: best.matches.clone(),
        content1: [0; MODULES],
        content2: [0; MODULES],
        function1: [0; MODULES],
        function2: [0; MODULES],
        line1_matches: 0,
        line2_matches: 0,
        chunks: 0,
    };
    for m in best.matches.iter().flatten() {
        for j in 0..m.match_length {
            if fw1[m.match_start + j] {
                a.function1[m.module] += 1;
            } else {
                a.content1[m.module] += 1;
            }
        }
        for j in 0..m.length {
            if fw2[m.start + j] {
                a.function2[m.module] += 1;
            } else {
                a.content2[m.module] += 1;
            }
        }
    }
    // getCountAndChunks
    let (mut idx, mut last_end, mut chunks) = (0usize, -1i64, 0usize);
    while idx < a.matches.len() {
        match a.matches[idx] {
            None => {
                if last_end != -1 {
                    chunks += 1;
                    last_end = -1;
                }
                idx += 1;
            }
            Some(m) => {
                a.line1_matches += m.match_length;
                a.line2_matches += m.length;
                if last_end != -1 && m.match_start as i64 != last_end {
                    chunks += 1;
                }
                idx = m.start + m.length;
                last_end = (m.match_start + m.match_length) as i64;
            }
        }
    }
    if last_end != -1 {
        chunks += 1;
    }
    a.chunks = chunks;
    a
}

fn resolve(s: &Stage, start: Partial) -> Partial {
    let n = s.matches.len();
    let mut next: Vec<Partial> = vec![start];
    for current in 0..=n {
        let mut paths = std::mem::take(&mut next);
        paths.sort_by(compare);
        let first = paths.first().cloned();
        for mut path in paths.into_iter().take(BEAM) {
            if current == n {
                if path.last_match_end != -1 {
                    path.chunks += 1;
                }
                next.push(path);
                continue;
            }
            if path.used2[current] {
                if current < path.idx {
                    next.push(path);
                } else if let Some(m) = path.matches.get(path.idx).copied().flatten() {
                    path.add_weighted(&m);
                    if path.last_match_end != -1 && m.match_start as i64 != path.last_match_end {
                        path.chunks += 1;
                    }
                    path.idx = m.start + m.length;
                    path.last_match_end = (m.match_start + m.match_length) as i64;
                    path.distance += (m.start as i32 - m.match_start as i32).abs();
                    next.push(path);
                }
                continue;
            }
            for m in &s.matches[current] {
                if path.is_used(m) {
                    continue;
                }
                let mut np = path.clone();
                np.set_used(m);
                np.matches[current] = Some(*m);
                np.add_weighted(m);
                if np.last_match_end != -1 && m.match_start as i64 != np.last_match_end {
                    np.chunks += 1;
                }
                np.idx = m.start + m.length;
                np.last_match_end = (m.match_start + m.match_length) as i64;
                // The jar adds the distance to the parent path, not to the new one.
                path.distance += (m.start as i32 - m.match_start as i32).abs();
                next.push(np);
            }
            if path.last_match_end != -1 {
                path.chunks += 1;
                path.last_match_end = -1;
            }
            path.idx += 1;
            next.push(path);
        }
        if next.is_empty() {
            // "Warning: unexpected conditions - skipping matches until possible to continue"
            if let Some(f) = first {
                next.push(f);
            }
        }
    }
    next.sort_by(compare);
    next.into_iter().next().expect("at least one path")
}
