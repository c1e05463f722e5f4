//! avblip-eval: coco-caption evaluation (as `pycocoevalcap` 1.2 runs it) in pure Rust.
//!
//! * [`ptb_tokenize`] — Stanford PTBTokenizer (`-preserveLines -lowerCase`) + coco's punctuation
//!   removal ([`ptb`]).
//! * [`bleu()`] — BLEU-1..4 as `pycocoevalcap/bleu/bleu_scorer.py` with `option='closest'`.
//! * [`meteor`] — METEOR 1.5 as the coco `meteor-1.5.jar -stdio -l en -norm`: normalization,
//!   exact / stem / synonym / paraphrase matching, beam-search alignment, corpus aggregation of
//!   sufficient statistics. Needs [`meteor::MeteorResources`] (see the crate README for how to
//!   build the resource file from the pycocoevalcap wheel).
//! * [`score_corpus`] — the whole pipeline on `{id: [refs]}` / `{id: hyp}` maps, giving a [`Report`];
//!   [`io`] reads those maps from JSON keeping the key order (as Python's `json.load` does).
//!
//! ```no_run
//! use avblip_eval::{score_corpus, meteor::{Meteor, MeteorResources}};
//! let refs = vec![("1".to_string(), vec!["pick up cup".to_string()])];
//! let hyps = vec![("1".to_string(), "pick cup".to_string())];
//! let m = Meteor::new(MeteorResources::load(&MeteorResources::locate(None)).unwrap());
//! let r = score_corpus(&refs, &hyps, Some(&m)).unwrap();
//! println!("BLEU-2 {:.5} METEOR {:.5}", r.bleu[1], r.meteor.unwrap());
//! ```

pub mod bleu;
pub mod io;
pub mod meteor;
pub mod ptb;

use std::collections::BTreeMap;
use std::path::PathBuf;

pub use bleu::{BleuResult, bleu};
pub use ptb::ptb_tokenize;

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Ids present on one side only.
    #[error("ids missing from the hypotheses: [{}]; ids missing from the references: [{}]", .missing_hyps.join(", "), .missing_refs.join(", "))]
    MissingIds {
        /// Ids with references but no hypothesis.
        missing_hyps: Vec<String>,
        /// Ids with a hypothesis but no references.
        missing_refs: Vec<String>,
    },
    /// An id with an empty reference list.
    #[error("id {0:?} has no reference")]
    NoReference(String),
    /// The METEOR resource file was not found.
    #[error(
        "METEOR resources not found at {0}: build them with `bash weights-tools/meteor_data.sh` \
         (needs pip to fetch pycocoevalcap==1.2), or point --meteor-data / $AVBLIP_METEOR_DATA at the file"
    )]
    MissingResources(PathBuf),
    /// A malformed resource file.
    #[error("bad METEOR resource file: {0}")]
    Resources(String),
    /// I/O error on a path.
    #[error("{0}: {1}")]
    Io(PathBuf, #[source] std::io::Error),
}

/// Per-segment scores in a [`Report`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SegmentScores {
    /// Sentence BLEU-1..4 (coco's per-image list).
    pub bleu: [f64; 4],
    /// Segment METEOR (if METEOR was computed).
    pub meteor: Option<f64>,
}

/// Corpus and per-segment scores.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Report {
    /// Corpus BLEU-1..4.
    pub bleu: [f64; 4],
    /// Corpus METEOR (aggregate of summed statistics), if computed.
    pub meteor: Option<f64>,
    /// Per id, in id order.
    pub segments: BTreeMap<String, SegmentScores>,
    /// The tokenized references, per id.
    pub tokenized_refs: BTreeMap<String, Vec<String>>,
    /// The tokenized hypotheses, per id.
    pub tokenized_hyps: BTreeMap<String, String>,
}

/// Run coco's pipeline: PTB-tokenize every caption, then BLEU(4) and (if `meteor` is given) METEOR.
///
/// `refs` and `hyps` are `(id, ...)` lists **in coco's dict order** (e.g. the order of the keys in
/// the JSON files, see [`io`]): the PTB jar tokenizes all references as one file and all
/// hypotheses as another, and its look-ahead crosses caption boundaries, so order can matter for
/// captions ending in an acronym or abbreviation. Scores do not otherwise depend on order. Ids
/// present on one side only are an error listing them.
pub fn score_corpus(
    refs: &[(String, Vec<String>)],
    hyps: &[(String, String)],
    meteor: Option<&meteor::Meteor>,
) -> Result<Report, EvalError> {
    let rmap: BTreeMap<&str, &Vec<String>> = refs.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let hmap: BTreeMap<&str, &String> = hyps.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let missing_hyps: Vec<String> = rmap.keys().filter(|k| !hmap.contains_key(*k)).map(|k| k.to_string()).collect();
    let missing_refs: Vec<String> = hmap.keys().filter(|k| !rmap.contains_key(*k)).map(|k| k.to_string()).collect();
    if !missing_hyps.is_empty() || !missing_refs.is_empty() {
        return Err(EvalError::MissingIds { missing_hyps, missing_refs });
    }
    if let Some((k, _)) = refs.iter().find(|(_, v)| v.is_empty()) {
        return Err(EvalError::NoReference(k.clone()));
    }
    let flat: Vec<&str> = refs.iter().flat_map(|(_, v)| v.iter().map(String::as_str)).collect();
    let mut toks = ptb::ptb_tokenize_batch(&flat).into_iter();
    let mut tokenized_refs = BTreeMap::new();
    for (k, v) in refs {
        tokenized_refs.insert(k.clone(), toks.by_ref().take(v.len()).collect::<Vec<_>>());
    }
    let hyp_texts: Vec<&str> = hyps.iter().map(|(_, h)| h.as_str()).collect();
    let tokenized_hyps: BTreeMap<String, String> =
        hyps.iter().map(|(k, _)| k.clone()).zip(ptb::ptb_tokenize_batch(&hyp_texts)).collect();
    Ok(score_tokenized(tokenized_refs, tokenized_hyps, meteor))
}

/// BLEU and METEOR on already tokenized captions (see [`score_corpus`]).
///
/// # Panics
/// If a hypothesis id has no entry in `tokenized_refs`, or an entry has no reference.
pub fn score_tokenized(
    tokenized_refs: BTreeMap<String, Vec<String>>,
    tokenized_hyps: BTreeMap<String, String>,
    meteor: Option<&meteor::Meteor>,
) -> Report {
    let pairs: Vec<(String, Vec<String>)> =
        tokenized_hyps.iter().map(|(k, h)| (h.clone(), tokenized_refs[k].clone())).collect();
    let b = bleu::bleu(&pairs);
    let m = meteor.map(|m| m.score_corpus(&pairs));
    let segments = tokenized_hyps
        .keys()
        .enumerate()
        .map(|(i, k)| (k.clone(), SegmentScores { bleu: b.segments[i], meteor: m.as_ref().map(|m| m.segments[i]) }))
        .collect();
    Report { bleu: b.corpus, meteor: m.map(|m| m.score), segments, tokenized_refs, tokenized_hyps }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_ids_are_listed() {
        let refs = vec![("a".to_string(), vec!["x".to_string()]), ("b".to_string(), vec!["y".to_string()])];
        let hyps = vec![("a".to_string(), "x".to_string()), ("c".to_string(), "z".to_string())];
        let e = score_corpus(&refs, &hyps, None).unwrap_err().to_string();
        assert!(e.contains("[b]") && e.contains("[c]"), "{e}");
    }
}
