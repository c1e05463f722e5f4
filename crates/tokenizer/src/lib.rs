//! GPT-2 byte-level BPE tokenizer as configured for OPT (ARCH_SPEC §3), in pure Rust.
//!
//! It reproduces Hugging Face's GPT-2/OPT tokenizer id for id: the added/special-token split
//! (leftmost-longest), the GPT-2 pre-tokenization regex (implemented by hand, Unicode 16 general
//! categories, `\s` = `White_Space`), `bytes_to_unicode`, the rank-ordered merge loop of the slow
//! `GPT2Tokenizer`, and byte-level decoding with UTF-8 replacement.
//!
//! A tokenizer is read from a directory holding either `tokenizer.json` (what transformers 5
//! `save_pretrained` writes) or `vocab.json` + `merges.txt` (+ `tokenizer_config.json`,
//! `special_tokens_map.json`, `added_tokens.json`, as in the `facebook/opt-*` repositories):
//!
//! ```no_run
//! use avblip_tokenizer::Tokenizer;
//! let tok = Tokenizer::from_dir(std::path::Path::new("tokenizer/")).unwrap();
//! let ids = tok.encode("pick fish, place fish on towel\n"); // [2, ..., 50118] for OPT
//! let text = tok.decode(&ids, true);
//! ```
//!
//! Which settings are read, and from where, is described on [`Tokenizer::from_dir`].

#![warn(missing_docs)]

mod added;
mod bpe;
mod bytelevel;
mod error;
mod load;

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::RwLock;

pub use bytelevel::{bytes_to_unicode, pre_tokenize};
pub use error::TokenizerError;

use added::{AddedTrie, Segment};
use bpe::Bpe;
use bytelevel::PreTokens;

/// Pre-tokens longer than this (in bytes) are not cached.
const CACHE_MAX_WORD: usize = 64;
/// The cache is emptied when it holds this many words.
const CACHE_MAX_ENTRIES: usize = 1 << 16;

/// A GPT-2 byte-level BPE tokenizer (OPT's when loaded from OPT's files). `Send + Sync`: one
/// instance can encode from several threads (the per-word cache sits behind an `RwLock`).
pub struct Tokenizer {
    /// Token text → id, model vocabulary and added tokens.
    vocab: HashMap<String, u32>,
    /// Id → token text.
    tokens: Vec<Option<String>>,
    /// Number of distinct ids.
    vocab_size: usize,
    /// Ids dropped by `decode(.., true)`.
    special_ids: HashSet<u32>,
    bpe: Bpe,
    added: AddedTrie,
    /// Inverse of `bytes_to_unicode`, indexed by code point (all are below U+0144).
    byte_decoder: Vec<Option<u8>>,
    unk_id: Option<u32>,
    bos_id: Option<u32>,
    eos_id: Option<u32>,
    pad_id: Option<u32>,
    /// Ids put before / after the text by `encode` (the post-processor's single template).
    prefix: Vec<u32>,
    suffix: Vec<u32>,
    /// ByteLevel `add_prefix_space`: a space is put before each text segment not starting with one.
    add_prefix_space: bool,
    /// BPE `ignore_merges`: a pre-token found whole in the vocabulary is not merged.
    ignore_merges: bool,
    /// `clean_up_tokenization_spaces` of `tokenizer_config.json` (applied by `decode`).
    clean_up_tokenization_spaces: bool,
    cache: RwLock<HashMap<String, Vec<u32>>>,
}

/// Everything a loader gathers before the tokenizer is assembled.
#[derive(Debug, Default)]
pub(crate) struct Parts {
    pub vocab: HashMap<String, u32>,
    pub merges: Vec<(String, String)>,
    pub added: Vec<added::AddedToken>,
    pub unk: Option<u32>,
    pub bos: Option<u32>,
    pub eos: Option<u32>,
    pub pad: Option<u32>,
    pub prefix: Vec<u32>,
    pub suffix: Vec<u32>,
    pub add_prefix_space: bool,
    pub ignore_merges: bool,
    pub clean_up_tokenization_spaces: bool,
}

impl Tokenizer {
    /// Loads the tokenizer in `dir`.
    ///
    /// * `tokenizer.json` (preferred when present): `model` must be BPE (`vocab`, `merges` as
    ///   `"a b"` strings or `["a", "b"]` pairs, `unk_token`, `ignore_merges`); `added_tokens` with
    ///   their `special`/`lstrip`/`rstrip` flags; a `ByteLevel` pre-tokenizer (its
    ///   `add_prefix_space` is honoured); the `post_processor` (`TemplateProcessing`,
    ///   `RobertaProcessing`, `BertProcessing`, `ByteLevel` or a `Sequence` of them) decides
    ///   whether `encode` adds BOS — as in transformers 5, `add_bos_token` in
    ///   `tokenizer_config.json` does not override it.
    /// * otherwise `vocab.json` + `merges.txt` (a first line starting with `#` is the version
    ///   header; blank lines are skipped); then `add_bos_token: true` (or `add_eos_token`) in
    ///   `tokenizer_config.json` makes `encode` prepend BOS (append EOS). With no config the
    ///   GPT-2 defaults apply: `<|endoftext|>` (when in the vocabulary) is BOS, EOS and UNK, and
    ///   no BOS is added.
    ///
    /// In both cases `tokenizer_config.json` (and, as a fallback, `special_tokens_map.json`)
    /// names `bos_token`, `eos_token`, `unk_token`, `pad_token` (strings or `{"content": ..}`
    /// objects) and `additional_special_tokens`/`extra_special_tokens`, which become special
    /// added tokens; `added_tokens_decoder` (and `added_tokens.json`) add tokens with fixed ids;
    /// `clean_up_tokenization_spaces` (default false) is applied by [`Tokenizer::decode`].
    pub fn from_dir(dir: &Path) -> Result<Tokenizer, TokenizerError> {
        load::from_dir(dir).map(Tokenizer::assemble)
    }

    /// Loads a plain GPT-2 tokenizer from a `vocab.json` and a `merges.txt`, with GPT-2's defaults
    /// (`<|endoftext|>` as BOS/EOS/UNK when it is in the vocabulary) and no BOS added by `encode`.
    pub fn from_vocab_merges(vocab: &Path, merges: &Path) -> Result<Tokenizer, TokenizerError> {
        load::from_vocab_merges(vocab, merges, None).map(Tokenizer::assemble)
    }

    fn assemble(p: Parts) -> Tokenizer {
        let bpe = Bpe::new(&p.merges, &p.vocab);
        let mut vocab = p.vocab;
        for t in &p.added {
            vocab.insert(t.content.clone(), t.id);
        }
        let max_id = vocab.values().copied().max().map_or(0, |m| m as usize + 1);
        let mut tokens: Vec<Option<String>> = vec![None; max_id];
        // Model vocabulary first, then added tokens over it (they own their ids).
        for (s, &id) in &vocab {
            tokens[id as usize] = Some(s.clone());
        }
        for t in &p.added {
            tokens[t.id as usize] = Some(t.content.clone());
        }
        let vocab_size = tokens.iter().filter(|t| t.is_some()).count();
        let special_ids = p.added.iter().filter(|t| t.special).map(|t| t.id).collect();
        let mut byte_decoder = vec![None; 0x144];
        for (b, c) in bytes_to_unicode().iter().enumerate() {
            byte_decoder[*c as usize] = Some(b as u8);
        }
        Tokenizer {
            vocab,
            tokens,
            vocab_size,
            special_ids,
            bpe,
            added: AddedTrie::new(p.added),
            byte_decoder,
            unk_id: p.unk,
            bos_id: p.bos,
            eos_id: p.eos,
            pad_id: p.pad,
            prefix: p.prefix,
            suffix: p.suffix,
            add_prefix_space: p.add_prefix_space,
            ignore_merges: p.ignore_merges,
            clean_up_tokenization_spaces: p.clean_up_tokenization_spaces,
            cache: RwLock::new(HashMap::new()),
        }
    }

    /// Encodes `text` as Hugging Face's `tokenizer(text).input_ids` does: with BOS (or whatever the
    /// post-processor's template puts around a single sequence) when the configuration adds it.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let mut ids = self.prefix.clone();
        self.encode_into(text, &mut ids);
        ids.extend_from_slice(&self.suffix);
        ids
    }

    /// Encodes `text` without any BOS/EOS (HF `add_special_tokens=False`). Special tokens written
    /// in the text (`</s>`, `<pad>`, ...) are still mapped to their ids.
    pub fn encode_plain(&self, text: &str) -> Vec<u32> {
        let mut ids = Vec::new();
        self.encode_into(text, &mut ids);
        ids
    }

    fn encode_into(&self, text: &str, ids: &mut Vec<u32>) {
        for seg in self.added.split(text) {
            match seg {
                Segment::Added(id) => ids.push(id),
                Segment::Text(t) => {
                    let spaced;
                    let t = if self.add_prefix_space && !t.starts_with(' ') {
                        spaced = format!(" {t}");
                        spaced.as_str()
                    } else {
                        t
                    };
                    for piece in (PreTokens { rest: t }) {
                        self.encode_piece(piece, ids);
                    }
                }
            }
        }
    }

    /// BPE-encodes one pre-token (raw text; byte-mapped here).
    fn encode_piece(&self, piece: &str, ids: &mut Vec<u32>) {
        let cacheable = piece.len() <= CACHE_MAX_WORD;
        if cacheable
            && let Ok(cache) = self.cache.read()
            && let Some(hit) = cache.get(piece)
        {
            ids.extend_from_slice(hit);
            return;
        }
        let start = ids.len();
        if self.ignore_merges {
            let table = bytes_to_unicode();
            let mapped: String = piece.bytes().map(|b| table[b as usize]).collect();
            if let Some(&id) = self.vocab.get(&mapped) {
                ids.push(id);
            }
        }
        if ids.len() == start {
            let mut syms = Vec::with_capacity(piece.len());
            self.bpe.merge_word(piece.as_bytes(), &mut syms);
            for s in syms {
                // Every merge result is checked to be in the vocabulary at load time; only a
                // single byte missing from a hand-made vocabulary can be unknown here.
                if let Some(id) = self.bpe.vocab_id(s).or(self.unk_id) {
                    ids.push(id);
                }
            }
        }
        if cacheable && let Ok(mut cache) = self.cache.write() {
            if cache.len() >= CACHE_MAX_ENTRIES {
                cache.clear();
            }
            cache.insert(piece.to_owned(), ids[start..].to_vec());
        }
    }

    /// Decodes ids to text: token strings concatenated, mapped back to bytes through the inverse of
    /// [`bytes_to_unicode`], then read as UTF-8 with U+FFFD for invalid sequences. A token with a
    /// character outside the byte table (an added token such as `日本`) contributes its own UTF-8
    /// bytes. With `skip_special_tokens`, special tokens (`</s>`, `<pad>`, ...) are dropped. Ids
    /// with no token are ignored.
    pub fn decode(&self, ids: &[u32], skip_special_tokens: bool) -> String {
        let mut bytes = Vec::new();
        for &id in ids {
            if skip_special_tokens && self.special_ids.contains(&id) {
                continue;
            }
            let Some(tok) = self.id_to_token(id) else {
                continue;
            };
            let start = bytes.len();
            let mut mapped = true;
            for c in tok.chars() {
                match self.byte_decoder.get(c as usize).copied().flatten() {
                    Some(b) => bytes.push(b),
                    None => {
                        mapped = false;
                        break;
                    }
                }
            }
            if !mapped {
                bytes.truncate(start);
                bytes.extend_from_slice(tok.as_bytes());
            }
        }
        let text = String::from_utf8_lossy(&bytes).into_owned();
        if self.clean_up_tokenization_spaces { clean_up_tokenization(&text) } else { text }
    }

    /// The id of a token string (vocabulary or added token), e.g. `"Ġfish"` or `"</s>"`.
    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.vocab.get(token).copied()
    }

    /// The token string of an id.
    pub fn id_to_token(&self, id: u32) -> Option<&str> {
        self.tokens.get(id as usize).and_then(|t| t.as_deref())
    }

    /// Number of distinct token ids, added tokens included (HF `len(tokenizer)`).
    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }

    /// The BOS id (`</s>` = 2 for OPT), if one is configured.
    pub fn bos_token_id(&self) -> Option<u32> {
        self.bos_id
    }

    /// The EOS id (`</s>` = 2 for OPT), if one is configured.
    pub fn eos_token_id(&self) -> Option<u32> {
        self.eos_id
    }

    /// The padding id (`<pad>` = 1 for OPT), if one is configured.
    pub fn pad_token_id(&self) -> Option<u32> {
        self.pad_id
    }

    /// Whether [`Tokenizer::encode`] puts ids before the text (BOS for OPT).
    pub fn adds_bos(&self) -> bool {
        !self.prefix.is_empty()
    }
}

impl std::fmt::Debug for Tokenizer {
    /// A summary: the vocabulary itself is not printed.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer")
            .field("vocab_size", &self.vocab_size)
            .field("added_tokens", &self.added.len())
            .field("bos_token_id", &self.bos_id)
            .field("eos_token_id", &self.eos_id)
            .field("pad_token_id", &self.pad_id)
            .field("unk_token_id", &self.unk_id)
            .field("prefix", &self.prefix)
            .field("suffix", &self.suffix)
            .field("add_prefix_space", &self.add_prefix_space)
            .finish_non_exhaustive()
    }
}

/// transformers' `clean_up_tokenization`: removes the space before some punctuation and
/// English contractions.
fn clean_up_tokenization(s: &str) -> String {
    s.replace(" .", ".")
        .replace(" ?", "?")
        .replace(" !", "!")
        .replace(" ,", ",")
        .replace(" ' ", "'")
        .replace(" n't", "n't")
        .replace(" 'm", "'m")
        .replace(" 's", "'s")
        .replace(" 've", "'ve")
        .replace(" 're", "'re")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn send_sync() {
        fn check<T: Send + Sync>() {}
        check::<Tokenizer>();
    }

    #[test]
    fn debug_is_a_summary() {
        let tok = Tokenizer::assemble(Parts::default());
        let s = format!("{tok:?}");
        assert!(s.starts_with("Tokenizer { vocab_size: 0,") && s.len() < 400, "{s}");
    }

    #[test]
    fn clean_up() {
        assert_eq!(clean_up_tokenization("Hi , it 's me . Is n't it ?"), "Hi, it's me. Isn't it?");
    }
}
