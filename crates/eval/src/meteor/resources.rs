//! The METEOR 1.5 English resources and the compact file that holds them.
//!
//! # File format (`meteor-en.v1.gz`, gzip or plain text, UTF-8)
//!
//! ```text
//! AVBLIP-METEOR-EN 1
//! @function <n>       then n lines of function/english.words            (from meteor-1.5.jar)
//! @nonbreaking <n>    then n lines of nonbreaking/english.prefixes       (from meteor-1.5.jar)
//! @exceptions <n>     then n lines of synonym/english.exceptions         (from meteor-1.5.jar)
//! @synsets <n>        then n lines of synonym/english.synsets            (from meteor-1.5.jar)
//! @paraphrase <n>     then n lines of paraphrase-en.gz (prob / phrase / paraphrase triples)
//! ```
//!
//! Sections are the upstream files verbatim, so `weights-tools/meteor_data.sh` builds the file
//! with `unzip` + `cat` + `gzip`, and each section is read exactly as the Java classes read their
//! file (`BufferedReader.readLine` + `StringTokenizer`). `english.relations` is not included: the
//! jar never loads it (`SynonymDictionary`'s `LOAD_DATA = false`).

use std::collections::{HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};

use super::normalize::{NonBreakingPrefixes, java_lines, java_tokens};
use crate::EvalError;

/// Magic first line of the resource file.
pub const MAGIC: &str = "AVBLIP-METEOR-EN 1";

/// File name of the full resource file in the data directory.
pub const FILE_NAME: &str = "meteor-en.v1.gz";

/// Environment variable naming the resource file (or the directory that holds it).
pub const ENV_VAR: &str = "AVBLIP_METEOR_DATA";

/// The raw sections of a resource file (lines, verbatim).
#[derive(Debug, Clone, Default)]
pub struct RawSections {
    /// `function/english.words`
    pub function: Vec<String>,
    /// `nonbreaking/english.prefixes`
    pub nonbreaking: Vec<String>,
    /// `synonym/english.exceptions` (base line, forms line, ...)
    pub exceptions: Vec<String>,
    /// `synonym/english.synsets` (word line, synset ids line, ...)
    pub synsets: Vec<String>,
    /// `paraphrase-en.gz` (probability, phrase, paraphrase, ...)
    pub paraphrase: Vec<String>,
}

impl RawSections {
    /// Parse the text of a resource file.
    pub fn parse(text: &str) -> Result<Self, EvalError> {
        let b = Sections::parse(text)?;
        let own = |v: Vec<&str>| v.into_iter().map(str::to_string).collect();
        Ok(RawSections {
            function: own(b.function),
            nonbreaking: own(b.nonbreaking),
            exceptions: own(b.exceptions),
            synsets: own(b.synsets),
            paraphrase: own(b.paraphrase),
        })
    }

    /// Serialize in the resource file format (uncompressed).
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        s.push_str(MAGIC);
        s.push('\n');
        for (name, v) in [
            ("function", &self.function),
            ("nonbreaking", &self.nonbreaking),
            ("exceptions", &self.exceptions),
            ("synsets", &self.synsets),
            ("paraphrase", &self.paraphrase),
        ] {
            s.push_str(&format!("@{name} {}\n", v.len()));
            for l in v {
                s.push_str(l);
                s.push('\n');
            }
        }
        s
    }
}

/// The sections of a resource file, borrowed from its text (loading without copying 16 M lines).
#[derive(Debug, Default)]
struct Sections<'a> {
    function: Vec<&'a str>,
    nonbreaking: Vec<&'a str>,
    exceptions: Vec<&'a str>,
    synsets: Vec<&'a str>,
    paraphrase: Vec<&'a str>,
}

impl<'a> Sections<'a> {
    fn parse(text: &'a str) -> Result<Self, EvalError> {
        let bad = |m: String| EvalError::Resources(m);
        let mut lines = java_lines(text);
        match lines.next() {
            Some(l) if l == MAGIC => {}
            other => {
                return Err(bad(format!("not a METEOR resource file (first line {other:?}, want {MAGIC:?})")));
            }
        }
        let mut raw = Sections::default();
        while let Some(h) = lines.next() {
            if h.is_empty() {
                continue;
            }
            let (name, n) = h
                .strip_prefix('@')
                .and_then(|r| r.split_once(' '))
                .and_then(|(a, b)| Some((a, b.trim().parse::<usize>().ok()?)))
                .ok_or_else(|| bad(format!("bad section header {h:?}")))?;
            let dst = match name {
                "function" => &mut raw.function,
                "nonbreaking" => &mut raw.nonbreaking,
                "exceptions" => &mut raw.exceptions,
                "synsets" => &mut raw.synsets,
                "paraphrase" => &mut raw.paraphrase,
                _ => return Err(bad(format!("unknown section {name:?}"))),
            };
            dst.reserve(n);
            for _ in 0..n {
                let l = lines.next().ok_or_else(|| bad(format!("section {name} truncated")))?;
                dst.push(l);
            }
        }
        Ok(raw)
    }
}

/// FxHash (rustc's hasher): the tables are keyed by small integers and short words; SipHash
/// roughly doubles the load time of the 16 M-line paraphrase table.
#[derive(Default, Clone, Copy)]
pub(crate) struct FxHasher(u64);

impl std::hash::Hasher for FxHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(b));
        }
    }
    fn write_u8(&mut self, i: u8) {
        self.write_u64(i as u64);
    }
    fn write_u32(&mut self, i: u32) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

pub(crate) type FxBuild = std::hash::BuildHasherDefault<FxHasher>;

/// Read a file, gunzipping it if it starts with the gzip magic.
pub fn read_maybe_gz(path: &Path) -> Result<String, EvalError> {
    let bytes = std::fs::read(path).map_err(|e| EvalError::Io(path.to_path_buf(), e))?;
    if bytes.starts_with(&[0x1f, 0x8b]) {
        let mut s = String::new();
        flate2::read::MultiGzDecoder::new(&bytes[..])
            .read_to_string(&mut s)
            .map_err(|e| EvalError::Io(path.to_path_buf(), e))?;
        Ok(s)
    } else {
        String::from_utf8(bytes).map_err(|e| EvalError::Resources(format!("{}: not UTF-8: {e}", path.display())))
    }
}

/// WordNet synonym dictionary (`edu.cmu.meteor.aligner.SynonymDictionary`).
#[derive(Debug, Clone, Default)]
pub struct SynonymDictionary {
    word_to_bases: HashMap<String, Vec<String>>,
    word_to_synsets: HashMap<String, Vec<i32>>,
}

const SUFX: [&str; 20] = [
    "s", "ses", "xes", "zes", "ches", "shes", "men", "ies", "s", "ies", "es", "es", "ed", "ed", "ing", "ing", "er",
    "est", "er", "est",
];
const ADDR: [&str; 20] =
    ["", "s", "x", "z", "ch", "sh", "man", "y", "", "y", "e", "", "e", "", "e", "", "", "", "e", "e"];

impl SynonymDictionary {
    /// Build from the exceptions and synsets files' lines.
    pub fn from_lines<S: AsRef<str>>(exceptions: &[S], synsets: &[S]) -> Result<Self, EvalError> {
        let mut word_to_bases: HashMap<String, Vec<String>> = HashMap::new();
        let mut it = exceptions.iter().map(AsRef::as_ref);
        while let Some(base) = it.next() {
            let forms = it.next().unwrap_or("");
            for form in java_tokens(forms) {
                word_to_bases.entry(form.to_string()).or_default().push(base.to_string());
            }
        }
        let mut word_to_synsets = HashMap::new();
        let mut it = synsets.iter().map(AsRef::as_ref);
        while let Some(word) = it.next() {
            let ids = it.next().unwrap_or("");
            let mut set: Vec<i32> = Vec::new();
            for t in java_tokens(ids) {
                let v: i32 =
                    t.parse().map_err(|_| EvalError::Resources(format!("bad synset id {t:?} for {word:?}")))?;
                if !set.contains(&v) {
                    set.push(v);
                }
            }
            word_to_synsets.insert(word.to_string(), set);
        }
        Ok(SynonymDictionary { word_to_bases, word_to_synsets })
    }

    /// `getSynSets(word)`
    pub fn syn_sets(&self, word: &str) -> &[i32] {
        self.word_to_synsets.get(word).map(Vec::as_slice).unwrap_or(&[])
    }

    /// `getStemSynSets(word)`: synsets of the exception-list bases, else of the WordNet morph.
    pub fn stem_syn_sets(&self, word: &str) -> Vec<i32> {
        if let Some(bases) = self.word_to_bases.get(word) {
            let mut v = Vec::new();
            for b in bases {
                v.extend_from_slice(self.syn_sets(b));
            }
            return v;
        }
        self.syn_sets(&self.morph(word)).to_vec()
    }

    /// Every synset key `stem_syn_sets(word)` / `syn_sets(word)` may look up (for subsetting).
    fn keys_reachable(&self, word: &str, out: &mut HashSet<String>) {
        out.insert(word.to_string());
        if let Some(bases) = self.word_to_bases.get(word) {
            out.extend(bases.iter().cloned());
        }
        for (sufx, addr) in SUFX.iter().zip(ADDR) {
            if let Some(stem) = word.strip_suffix(sufx) {
                out.insert(format!("{stem}{addr}"));
            }
        }
    }

    /// WordNet's morphology (`SynonymDictionary.morph`), including its quirks: the `-ful` branch
    /// only re-appends "ful"; words ending in "ss" or of length <= 2 come back unchanged;
    /// no candidate gives "".
    fn morph(&self, word: &str) -> String {
        let end = if word.ends_with("ful") { "ful" } else { "" };
        if word.ends_with("ss") || word.encode_utf16().count() <= 2 {
            return word.to_string();
        }
        for (sufx, addr) in SUFX.iter().zip(ADDR) {
            if let Some(stem) = word.strip_suffix(sufx) {
                let cand = format!("{stem}{addr}");
                if self.word_to_synsets.contains_key(&cand) {
                    return cand + end;
                }
            }
        }
        String::new()
    }
}

/// Paraphrase table as `edu.cmu.meteor.aligner.ParaphraseTransducer`: a trie over the first
/// phrase of each entry, emitting entry indices in file order.
#[derive(Debug, Clone, Default)]
pub struct ParaphraseTable {
    vocab: HashMap<String, u32, FxBuild>,
    trans: HashMap<(u32, u32), u32, FxBuild>,
    /// Per trie node: first and last emitted entry (u32::MAX = none).
    emit_head: Vec<u32>,
    emit_tail: Vec<u32>,
    /// Per entry: next entry emitted by the same node.
    emit_next: Vec<u32>,
    par_off: Vec<u32>,
    par_words: Vec<u32>,
}

const NONE: u32 = u32::MAX;

impl ParaphraseTable {
    fn map(&mut self, w: &str) -> u32 {
        if let Some(&i) = self.vocab.get(w) {
            return i;
        }
        let i = self.vocab.len() as u32;
        self.vocab.insert(w.to_string(), i);
        i
    }

    fn new_node(&mut self) -> u32 {
        self.emit_head.push(NONE);
        self.emit_tail.push(NONE);
        (self.emit_head.len() - 1) as u32
    }

    /// Build from the lines of `paraphrase-en.gz` (triples: probability, phrase, paraphrase).
    pub fn from_lines<S: AsRef<str>>(lines: &[S]) -> Self {
        let mut t = ParaphraseTable::default();
        t.new_node(); // root = 0
        t.par_off.push(0);
        t.emit_next.reserve(lines.len() / 3);
        t.par_off.reserve(lines.len() / 3);
        let mut chunks = lines.chunks(3);
        for c in &mut chunks {
            let refl = c.get(1).map(AsRef::as_ref).unwrap_or("");
            let parl = c.get(2).map(AsRef::as_ref).unwrap_or("");
            let refw: Vec<u32> = java_tokens(refl).map(|w| t.map(w)).collect();
            let parw: Vec<u32> = java_tokens(parl).map(|w| t.map(w)).collect();
            let idx = t.emit_next.len() as u32;
            t.emit_next.push(NONE);
            t.par_words.extend_from_slice(&parw);
            t.par_off.push(t.par_words.len() as u32);
            let mut node = 0u32;
            for w in refw {
                node = match t.trans.get(&(node, w)) {
                    Some(&n) => n,
                    None => {
                        let n = t.new_node();
                        t.trans.insert((node, w), n);
                        n
                    }
                };
            }
            let tail = t.emit_tail[node as usize];
            if tail == NONE {
                t.emit_head[node as usize] = idx;
            } else {
                t.emit_next[tail as usize] = idx;
            }
            t.emit_tail[node as usize] = idx;
        }
        t
    }

    /// `translate(str)`: the word's id, or -1 if unknown.
    pub fn translate(&self, w: &str) -> i64 {
        self.vocab.get(w).map(|&i| i as i64).unwrap_or(-1)
    }

    /// `getReferencePaths(words, start)`: `(phrase length, entry)` pairs, shorter phrases first,
    /// entries of one phrase in file order.
    pub fn reference_paths(&self, words: &[i64], start: usize) -> Vec<(usize, u32)> {
        let mut out = Vec::new();
        let mut node = 0u32;
        for (i, &w) in words[start..].iter().enumerate() {
            if w < 0 {
                break;
            }
            match self.trans.get(&(node, w as u32)) {
                Some(&n) => node = n,
                None => break,
            }
            let mut e = self.emit_head[node as usize];
            while e != NONE {
                out.push((i + 1, e));
                e = self.emit_next[e as usize];
            }
        }
        out
    }

    /// `getParaphrase(entry)`: the word ids of the entry's paraphrase.
    pub fn paraphrase(&self, entry: u32) -> &[u32] {
        let e = entry as usize;
        &self.par_words[self.par_off[e] as usize..self.par_off[e + 1] as usize]
    }
}

/// All resources METEOR 1.5 `-l en` needs.
#[derive(Debug, Clone)]
pub struct MeteorResources {
    /// Function words (`function/english.words`).
    pub function_words: HashSet<String>,
    /// Non-breaking prefixes for `-norm`.
    pub nonbreaking: NonBreakingPrefixes,
    /// WordNet synonyms.
    pub synonyms: SynonymDictionary,
    /// Paraphrase table.
    pub paraphrase: ParaphraseTable,
}

impl MeteorResources {
    /// Build from parsed sections.
    pub fn from_sections(raw: &RawSections) -> Result<Self, EvalError> {
        Ok(MeteorResources {
            function_words: raw.function.iter().cloned().collect(),
            nonbreaking: NonBreakingPrefixes::parse(&raw.nonbreaking.join("\n")),
            synonyms: SynonymDictionary::from_lines(&raw.exceptions, &raw.synsets)?,
            paraphrase: ParaphraseTable::from_lines(&raw.paraphrase),
        })
    }

    /// Load a resource file (gzip or plain). A directory means `<dir>/meteor-en.v1.gz`.
    pub fn load(path: &Path) -> Result<Self, EvalError> {
        let file = if path.is_dir() { path.join(FILE_NAME) } else { path.to_path_buf() };
        if !file.exists() {
            return Err(EvalError::MissingResources(file));
        }
        let text = read_maybe_gz(&file)?;
        let b = Sections::parse(&text)?;
        Ok(MeteorResources {
            function_words: b.function.iter().map(|s| s.to_string()).collect(),
            nonbreaking: NonBreakingPrefixes::parse(&b.nonbreaking.join("\n")),
            synonyms: SynonymDictionary::from_lines(&b.exceptions, &b.synsets)?,
            paraphrase: ParaphraseTable::from_lines(&b.paraphrase),
        })
    }

    /// Where the resource file is looked up when no path is given: `$AVBLIP_METEOR_DATA`, else
    /// [`default_path`].
    pub fn locate(explicit: Option<&Path>) -> PathBuf {
        if let Some(p) = explicit {
            return p.to_path_buf();
        }
        if let Some(p) = std::env::var_os(ENV_VAR).filter(|v| !v.is_empty()) {
            return PathBuf::from(p);
        }
        default_path()
    }
}

/// `$XDG_DATA_HOME/avblip/meteor/meteor-en.v1.gz` (XDG default `~/.local/share`).
pub fn default_path() -> PathBuf {
    let base = std::env::var_os("XDG_DATA_HOME")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/share")))
        .unwrap_or_else(|| PathBuf::from("."));
    base.join("avblip").join("meteor").join(FILE_NAME)
}

/// Restrict the resources to what METEOR can consult when scoring `lines` (already normalized
/// and lower-cased token sequences, hypotheses and references alike).
///
/// Why this cannot change any score on those lines:
/// * function words and non-breaking prefixes are kept whole;
/// * exceptions: `getStemSynSets(w)` reads only the entry for `w` itself, so entries whose form
///   list holds a corpus word are kept (the whole base/forms pair, order preserved);
/// * synsets: a lookup key is either a corpus word `w`, a base of `w`, or a `morph(w)` candidate
///   (`w` minus one of 20 suffixes plus its ending); every such key is kept, and `morph` only
///   asks `containsKey` of those candidates, so it returns the same string;
/// * paraphrases: an entry can only produce a match if its phrase is a contiguous n-gram of one
///   line and its paraphrase a contiguous n-gram of the other (ParaphraseMatcher compares word
///   ids position by position; unknown words get -1 and never match). Entries whose two sides are
///   both n-grams of some corpus line are kept, in file order; the trie then emits the surviving
///   entries in the same relative order, so the candidate-match lists, and hence the beam search,
///   are identical. Word ids change but are compared only for equality. (An empty side would
///   match everywhere, so such entries are kept too.)
pub fn restrict(raw: &RawSections, lines: &[Vec<String>]) -> Result<RawSections, EvalError> {
    let full = SynonymDictionary::from_lines(&raw.exceptions, &raw.synsets)?;
    let words: HashSet<&str> = lines.iter().flatten().map(String::as_str).collect();
    let mut keys = HashSet::new();
    for w in &words {
        full.keys_reachable(w, &mut keys);
    }
    let mut out =
        RawSections { function: raw.function.clone(), nonbreaking: raw.nonbreaking.clone(), ..Default::default() };
    for pair in raw.exceptions.chunks(2) {
        let forms = pair.get(1).map(String::as_str).unwrap_or("");
        if java_tokens(forms).any(|f| words.contains(f)) {
            out.exceptions.extend(pair.iter().cloned());
        }
    }
    for pair in raw.synsets.chunks(2) {
        if keys.contains(pair[0].as_str()) {
            out.synsets.extend(pair.iter().cloned());
        }
    }
    let mut ngrams: HashSet<String> = HashSet::new();
    for l in lines {
        for i in 0..l.len() {
            let mut g = String::new();
            for (k, w) in l[i..].iter().enumerate() {
                if k > 0 {
                    g.push(' ');
                }
                g.push_str(w);
                ngrams.insert(g.clone());
            }
        }
    }
    let norm = |s: &str| java_tokens(s).collect::<Vec<_>>().join(" ");
    for tri in raw.paraphrase.chunks(3) {
        let reachable = |s: &str| {
            let n = norm(s);
            n.is_empty() || ngrams.contains(&n)
        };
        if tri.len() == 3 && reachable(&tri[1]) && reachable(&tri[2]) {
            out.paraphrase.extend(tri.iter().cloned());
        }
    }
    Ok(out)
}
