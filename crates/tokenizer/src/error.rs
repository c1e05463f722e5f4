//! The error type of the crate.

use std::path::PathBuf;

/// Why a tokenizer could not be loaded. Every message names the file (or directory) involved and
/// what was expected there.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    /// The directory given to [`crate::Tokenizer::from_dir`] does not exist or is not a directory.
    #[error("tokenizer directory {} does not exist or is not a directory", path.display())]
    DirMissing {
        /// The directory that was asked for.
        path: PathBuf,
    },

    /// The directory holds none of the files a tokenizer can be read from.
    #[error(
        "no tokenizer files in {}: looked for tokenizer.json, or vocab.json together with merges.txt{}",
        dir.display(),
        if found.is_empty() { String::new() } else { format!(" (found only {})", found.join(", ")) }
    )]
    NoTokenizerFiles {
        /// The directory searched.
        dir: PathBuf,
        /// The tokenizer files that were present (e.g. `vocab.json` without `merges.txt`).
        found: Vec<String>,
    },

    /// A file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },

    /// A file is not valid JSON.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What serde_json reported (with line and column).
        #[source]
        source: serde_json::Error,
    },

    /// A JSON file is well formed but does not have the expected structure.
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What was expected and what was found.
        message: String,
    },

    /// A line of `merges.txt` is not two tokens separated by a space.
    #[error("{}:{line}: expected a merge of two space-separated tokens, found {content:?}", path.display())]
    BadMergeLine {
        /// The merges file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The offending line.
        content: String,
    },

    /// A merge uses (or produces) a token that is not in the vocabulary.
    #[error(
        "{}: merge #{index} ({left:?} {right:?}) needs the token {token:?}, which is not in the vocabulary",
        path.display()
    )]
    MergeNotInVocab {
        /// The file holding the merges (`merges.txt` or `tokenizer.json`).
        path: PathBuf,
        /// 1-based position of the merge in the list (for `merges.txt`: the line number).
        index: usize,
        /// Left part of the merge.
        left: String,
        /// Right part of the merge.
        right: String,
        /// The missing token (`left`, `right` or their concatenation).
        token: String,
    },

    /// A special or added token named by a configuration file has no id.
    #[error(
        "{}: {role} {token:?} is not in the vocabulary (and no id is given for it)",
        path.display()
    )]
    SpecialTokenNotInVocab {
        /// The configuration file that names the token.
        path: PathBuf,
        /// Which setting named it (`bos_token`, `added_tokens_decoder`, ...).
        role: String,
        /// The token text.
        token: String,
    },

    /// `tokenizer.json` holds a model other than BPE.
    #[error("{}: unsupported tokenizer model type {found:?}; expected \"BPE\"", path.display())]
    UnsupportedModel {
        /// The `tokenizer.json` file.
        path: PathBuf,
        /// The `model.type` found.
        found: String,
    },

    /// `tokenizer.json` uses a component (normalizer, pre-tokenizer, post-processor, ...) this
    /// crate does not implement; encoding with it would silently differ from Hugging Face.
    #[error("{}: unsupported {component}: {found}; expected {expected}", path.display())]
    Unsupported {
        /// The `tokenizer.json` file.
        path: PathBuf,
        /// Which component (`pre_tokenizer`, `normalizer`, ...).
        component: String,
        /// What was found (a JSON excerpt or type name).
        found: String,
        /// What this crate supports.
        expected: String,
    },
}
