//! Reading `tokenizer.json`, `vocab.json` + `merges.txt` and the configuration files.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::Parts;
use crate::added::AddedToken;
use crate::error::TokenizerError;

const TOKENIZER_JSON: &str = "tokenizer.json";
const VOCAB_JSON: &str = "vocab.json";
const MERGES_TXT: &str = "merges.txt";
const TOKENIZER_CONFIG: &str = "tokenizer_config.json";
const SPECIAL_TOKENS_MAP: &str = "special_tokens_map.json";
const ADDED_TOKENS_JSON: &str = "added_tokens.json";

/// Role name of `additional_special_tokens` / `extra_special_tokens` in messages.
const EXTRA_SPECIAL: &str = "additional special token";

/// Ids at or above this are refused (a vocabulary is far smaller; this keeps a corrupt file from
/// making `from_dir` allocate gigabytes for the id → token table).
const MAX_ID: u64 = 1 << 24;

/// Merge pairs in rank order.
type Merges = Vec<(String, String)>;

/// GPT-2's default BOS/EOS/UNK token (`GPT2Tokenizer.__init__`).
const GPT2_ENDOFTEXT: &str = "<|endoftext|>";

fn read_text(path: &Path) -> Result<String, TokenizerError> {
    std::fs::read_to_string(path).map_err(|source| TokenizerError::Io { path: path.to_owned(), source })
}

fn read_json(path: &Path) -> Result<Value, TokenizerError> {
    let text = read_text(path)?;
    serde_json::from_str(&text).map_err(|source| TokenizerError::Json { path: path.to_owned(), source })
}

fn format_err(path: &Path, message: impl Into<String>) -> TokenizerError {
    TokenizerError::Format { path: path.to_owned(), message: message.into() }
}

/// A short excerpt of a JSON value for error messages.
fn excerpt(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 80 { format!("{}...", s.chars().take(80).collect::<String>()) } else { s }
}

fn as_id(path: &Path, what: &str, v: &Value) -> Result<u32, TokenizerError> {
    v.as_u64().filter(|&n| n < MAX_ID).map(|n| n as u32).ok_or_else(|| {
        format_err(path, format!("{what}: expected a token id (unsigned integer below {MAX_ID}), found {}", excerpt(v)))
    })
}

pub(crate) fn from_dir(dir: &Path) -> Result<Parts, TokenizerError> {
    if !dir.is_dir() {
        return Err(TokenizerError::DirMissing { path: dir.to_owned() });
    }
    let config = Config::read(dir)?;
    let tokenizer_json = dir.join(TOKENIZER_JSON);
    if tokenizer_json.is_file() {
        return from_tokenizer_json(&tokenizer_json, &config);
    }
    let vocab = dir.join(VOCAB_JSON);
    let merges = dir.join(MERGES_TXT);
    if vocab.is_file() && merges.is_file() {
        return from_vocab_merges(&vocab, &merges, Some(&config));
    }
    let found = [VOCAB_JSON, MERGES_TXT, TOKENIZER_CONFIG, SPECIAL_TOKENS_MAP, ADDED_TOKENS_JSON]
        .iter()
        .filter(|n| dir.join(n).is_file())
        .map(|n| n.to_string())
        .collect();
    Err(TokenizerError::NoTokenizerFiles { dir: dir.to_owned(), found })
}

// ------------------------------------------------------------------------------------------------
// tokenizer_config.json / special_tokens_map.json
// ------------------------------------------------------------------------------------------------

/// A token setting: absent, explicitly null, or a token text.
#[derive(Debug, Clone, Default)]
enum Named {
    #[default]
    Unset,
    Null,
    Token(String),
}

/// What the optional configuration files say (`Default` = no files).
#[derive(Debug, Default)]
pub(crate) struct Config {
    /// The last configuration file read (for error messages).
    path: PathBuf,
    /// The file each token setting (`bos_token`, ...) came from.
    sources: HashMap<String, PathBuf>,
    bos: Named,
    eos: Named,
    unk: Named,
    pad: Named,
    /// `additional_special_tokens` / `extra_special_tokens`.
    extra_special: Vec<String>,
    /// `added_tokens_decoder` (from the config) and `added_tokens.json`.
    added: Vec<AddedToken>,
    add_bos_token: Option<bool>,
    add_eos_token: Option<bool>,
    add_prefix_space: Option<bool>,
    clean_up_tokenization_spaces: Option<bool>,
}

/// Reads a token given as `"text"`, `{"content": "text", ...}` or `null`.
fn named(path: &Path, key: &str, v: Option<&Value>) -> Result<Named, TokenizerError> {
    match v {
        None => Ok(Named::Unset),
        Some(Value::Null) => Ok(Named::Null),
        Some(Value::String(s)) => Ok(Named::Token(s.clone())),
        Some(Value::Object(o)) => match o.get("content") {
            Some(Value::String(s)) => Ok(Named::Token(s.clone())),
            _ => Err(format_err(path, format!("{key}: expected a string or an object with a \"content\" string"))),
        },
        Some(other) => Err(format_err(
            path,
            format!("{key}: expected a string, an object with \"content\", or null; found {}", excerpt(other)),
        )),
    }
}

fn token_list(path: &Path, key: &str, v: Option<&Value>) -> Result<Vec<String>, TokenizerError> {
    let Some(v) = v else { return Ok(Vec::new()) };
    let items: Vec<&Value> = match v {
        Value::Null => return Ok(Vec::new()),
        Value::Array(a) => a.iter().collect(),
        // transformers 5 may write `extra_special_tokens` as a {name: token} map.
        Value::Object(o) => o.values().collect(),
        other => {
            return Err(format_err(path, format!("{key}: expected a list of tokens, found {}", excerpt(other))));
        }
    };
    let mut out = Vec::new();
    for item in items {
        if let Named::Token(t) = named(path, key, Some(item))? {
            out.push(t);
        }
    }
    Ok(out)
}

fn opt_bool(path: &Path, key: &str, obj: &serde_json::Map<String, Value>) -> Result<Option<bool>, TokenizerError> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(Value::Bool(b)) => Ok(Some(*b)),
        Some(other) => Err(format_err(path, format!("{key}: expected true or false, found {}", excerpt(other)))),
    }
}

fn bool_field(
    path: &Path,
    what: &str,
    obj: &serde_json::Map<String, Value>,
    key: &str,
) -> Result<bool, TokenizerError> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(false),
        Some(Value::Bool(b)) => Ok(*b),
        Some(other) => Err(format_err(path, format!("{what}.{key}: expected true or false, found {}", excerpt(other)))),
    }
}

/// One added-token object (`added_tokens` of tokenizer.json or an `added_tokens_decoder` value).
fn added_token(
    path: &Path,
    what: &str,
    id: u32,
    v: &Value,
    default_special: bool,
) -> Result<AddedToken, TokenizerError> {
    let (content, obj) = match v {
        Value::String(s) => (s.clone(), None),
        Value::Object(o) => match o.get("content") {
            Some(Value::String(s)) => (s.clone(), Some(o)),
            _ => {
                return Err(format_err(path, format!("{what}: expected a \"content\" string")));
            }
        },
        other => {
            return Err(format_err(path, format!("{what}: expected an added-token object, found {}", excerpt(other))));
        }
    };
    let mut tok = AddedToken { content, id, special: default_special, lstrip: false, rstrip: false };
    if let Some(o) = obj {
        if o.contains_key("special") {
            tok.special = bool_field(path, what, o, "special")?;
        }
        tok.lstrip = bool_field(path, what, o, "lstrip")?;
        tok.rstrip = bool_field(path, what, o, "rstrip")?;
        if bool_field(path, what, o, "single_word")? {
            return Err(TokenizerError::Unsupported {
                path: path.to_owned(),
                component: format!("{what} (token {:?})", tok.content),
                found: "\"single_word\": true".into(),
                expected: "\"single_word\": false".into(),
            });
        }
    }
    Ok(tok)
}

impl Config {
    fn read(dir: &Path) -> Result<Config, TokenizerError> {
        let mut cfg = Config { path: dir.join(TOKENIZER_CONFIG), ..Config::default() };
        // special_tokens_map.json first; tokenizer_config.json overrides it.
        let map_path = dir.join(SPECIAL_TOKENS_MAP);
        if map_path.is_file() {
            cfg.path = map_path.clone();
            cfg.apply(&map_path, &read_json(&map_path)?)?;
        }
        let cfg_path = dir.join(TOKENIZER_CONFIG);
        if cfg_path.is_file() {
            cfg.path = cfg_path.clone();
            cfg.apply(&cfg_path, &read_json(&cfg_path)?)?;
        }
        let added_path = dir.join(ADDED_TOKENS_JSON);
        if added_path.is_file() {
            let v = read_json(&added_path)?;
            let Value::Object(o) = &v else {
                return Err(format_err(&added_path, "expected an object mapping token strings to ids"));
            };
            for (content, id) in o {
                let id = as_id(&added_path, &format!("token {content:?}"), id)?;
                cfg.added.push(AddedToken {
                    content: content.clone(),
                    id,
                    special: false,
                    lstrip: false,
                    rstrip: false,
                });
            }
        }
        Ok(cfg)
    }

    fn apply(&mut self, path: &Path, v: &Value) -> Result<(), TokenizerError> {
        let Value::Object(o) = v else {
            return Err(format_err(path, format!("expected a JSON object, found {}", excerpt(v))));
        };
        for (key, slot) in [
            ("bos_token", &mut self.bos),
            ("eos_token", &mut self.eos),
            ("unk_token", &mut self.unk),
            ("pad_token", &mut self.pad),
        ] {
            match named(path, key, o.get(key))? {
                Named::Unset => {}
                n => {
                    *slot = n;
                    self.sources.insert(key.to_owned(), path.to_owned());
                }
            }
        }
        for key in ["additional_special_tokens", "extra_special_tokens"] {
            for t in token_list(path, key, o.get(key))? {
                self.sources.insert(EXTRA_SPECIAL.to_owned(), path.to_owned());
                if !self.extra_special.contains(&t) {
                    self.extra_special.push(t);
                }
            }
        }
        if let Some(dec) = o.get("added_tokens_decoder") {
            let Value::Object(dec) = dec else {
                return Err(format_err(path, "added_tokens_decoder: expected an object mapping ids to tokens"));
            };
            for (id, tok) in dec {
                let what = format!("added_tokens_decoder[{id:?}]");
                let id: u32 = id
                    .parse()
                    .map_err(|_| format_err(path, format!("{what}: the key must be a token id (unsigned integer)")))?;
                self.added.push(added_token(path, &what, id, tok, false)?);
            }
        }
        self.add_bos_token = opt_bool(path, "add_bos_token", o)?.or(self.add_bos_token);
        self.add_eos_token = opt_bool(path, "add_eos_token", o)?.or(self.add_eos_token);
        self.add_prefix_space = opt_bool(path, "add_prefix_space", o)?.or(self.add_prefix_space);
        self.clean_up_tokenization_spaces =
            opt_bool(path, "clean_up_tokenization_spaces", o)?.or(self.clean_up_tokenization_spaces);
        Ok(())
    }
}

/// Resolves the configured special tokens into ids and special added tokens of `parts`.
/// `gpt2_defaults`: unset BOS/EOS/UNK fall back to `<|endoftext|>` when it is in the vocabulary.
fn apply_config(parts: &mut Parts, cfg: &Config, gpt2_defaults: bool) -> Result<(), TokenizerError> {
    // Tokens with fixed ids from the config first: they may define the special tokens' ids.
    for t in &cfg.added {
        // A token tokenizer.json already lists keeps its flags from there.
        if !parts.added.iter().any(|a| a.id == t.id) {
            parts.added.push(t.clone());
        }
    }
    let lookup = |parts: &Parts, tok: &str| -> Option<u32> {
        parts.added.iter().rev().find(|a| a.content == tok).map(|a| a.id).or_else(|| parts.vocab.get(tok).copied())
    };
    let special = |parts: &mut Parts, role: &str, tok: &str| -> Result<u32, TokenizerError> {
        let Some(id) = lookup(parts, tok) else {
            return Err(TokenizerError::SpecialTokenNotInVocab {
                path: cfg.sources.get(role).unwrap_or(&cfg.path).clone(),
                role: role.to_owned(),
                token: tok.to_owned(),
            });
        };
        match parts.added.iter_mut().find(|a| a.id == id && a.content == tok) {
            Some(a) => a.special = true,
            None => parts.added.push(AddedToken {
                content: tok.to_owned(),
                id,
                special: true,
                lstrip: false,
                rstrip: false,
            }),
        }
        Ok(id)
    };
    let default = |n: &Named, parts: &Parts| -> Option<String> {
        match n {
            Named::Token(t) => Some(t.clone()),
            Named::Null => None,
            Named::Unset if gpt2_defaults && parts.vocab.contains_key(GPT2_ENDOFTEXT) => {
                Some(GPT2_ENDOFTEXT.to_owned())
            }
            Named::Unset => None,
        }
    };
    let pad = match &cfg.pad {
        Named::Token(t) => Some(t.clone()),
        _ => None,
    };
    let roles = [
        ("unk_token", default(&cfg.unk, parts)),
        ("bos_token", default(&cfg.bos, parts)),
        ("eos_token", default(&cfg.eos, parts)),
        ("pad_token", pad),
    ];
    for (role, tok) in roles {
        let Some(tok) = tok else { continue };
        let id = special(parts, role, &tok)?;
        match role {
            "unk_token" => parts.unk = parts.unk.or(Some(id)),
            "bos_token" => parts.bos = Some(id),
            "eos_token" => parts.eos = Some(id),
            _ => parts.pad = Some(id),
        }
    }
    for tok in &cfg.extra_special {
        special(parts, EXTRA_SPECIAL, tok)?;
    }
    if let Some(c) = cfg.clean_up_tokenization_spaces {
        parts.clean_up_tokenization_spaces = c;
    }
    Ok(())
}

// ------------------------------------------------------------------------------------------------
// vocab.json + merges.txt
// ------------------------------------------------------------------------------------------------

fn read_vocab_json(path: &Path) -> Result<HashMap<String, u32>, TokenizerError> {
    let text = read_text(path)?;
    let vocab = serde_json::from_str::<HashMap<String, u32>>(&text)
        .map_err(|source| TokenizerError::Json { path: path.to_owned(), source })?;
    if let Some((tok, id)) = vocab.iter().find(|&(_, &id)| u64::from(id) >= MAX_ID) {
        return Err(format_err(path, format!("token {tok:?}: expected an id below {MAX_ID}, found {id}")));
    }
    Ok(vocab)
}

/// Parses `merges.txt`: an optional `#version` header line, then one `left right` pair a line
/// (blank lines are skipped). Returns the merges and the 1-based line number of each.
fn read_merges_txt(path: &Path) -> Result<(Merges, Vec<usize>), TokenizerError> {
    let text = read_text(path)?;
    let mut merges = Vec::new();
    let mut lines = Vec::new();
    for (i, line) in text.split('\n').enumerate() {
        let line_no = i + 1;
        if i == 0 && line.starts_with('#') {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(a), Some(b), None) = (parts.next(), parts.next(), parts.next()) else {
            if line.trim().is_empty() {
                continue;
            }
            return Err(TokenizerError::BadMergeLine {
                path: path.to_owned(),
                line: line_no,
                content: line.to_owned(),
            });
        };
        merges.push((a.to_owned(), b.to_owned()));
        lines.push(line_no);
    }
    Ok((merges, lines))
}

/// Checks that both parts of every merge and their concatenation are in the vocabulary (as the
/// `tokenizers` BPE builder does). `index_of(i)` gives the number reported for merge `i`.
fn check_merges(
    path: &Path,
    merges: &[(String, String)],
    vocab: &HashMap<String, u32>,
    index_of: impl Fn(usize) -> usize,
) -> Result<(), TokenizerError> {
    let mut joined = String::new();
    for (i, (a, b)) in merges.iter().enumerate() {
        joined.clear();
        joined.push_str(a);
        joined.push_str(b);
        for tok in [a.as_str(), b.as_str(), joined.as_str()] {
            if !vocab.contains_key(tok) {
                return Err(TokenizerError::MergeNotInVocab {
                    path: path.to_owned(),
                    index: index_of(i),
                    left: a.clone(),
                    right: b.clone(),
                    token: tok.to_owned(),
                });
            }
        }
    }
    Ok(())
}

/// `cfg`: the directory's configuration files, when loading a directory.
pub(crate) fn from_vocab_merges(
    vocab_path: &Path,
    merges_path: &Path,
    cfg: Option<&Config>,
) -> Result<Parts, TokenizerError> {
    let vocab = read_vocab_json(vocab_path)?;
    let (merges, line_numbers) = read_merges_txt(merges_path)?;
    check_merges(merges_path, &merges, &vocab, |i| line_numbers[i])?;
    let mut parts = Parts { vocab, merges, ..Parts::default() };
    let empty = Config::default();
    let cfg = cfg.unwrap_or(&empty);
    apply_config(&mut parts, cfg, true)?;
    if cfg.add_bos_token == Some(true) {
        parts.prefix = parts.bos.into_iter().collect();
    }
    if cfg.add_eos_token == Some(true) {
        parts.suffix = parts.eos.into_iter().collect();
    }
    parts.add_prefix_space = cfg.add_prefix_space.unwrap_or(false);
    Ok(parts)
}

// ------------------------------------------------------------------------------------------------
// tokenizer.json
// ------------------------------------------------------------------------------------------------

fn unsupported(path: &Path, component: &str, found: &Value, expected: &str) -> TokenizerError {
    TokenizerError::Unsupported {
        path: path.to_owned(),
        component: component.to_owned(),
        found: excerpt(found),
        expected: expected.to_owned(),
    }
}

fn type_of(v: &Value) -> Option<&str> {
    v.get("type").and_then(Value::as_str)
}

fn from_tokenizer_json(path: &Path, cfg: &Config) -> Result<Parts, TokenizerError> {
    let root = read_json(path)?;
    let Value::Object(root_obj) = &root else {
        return Err(format_err(path, "expected a JSON object at the top level"));
    };
    let model = root_obj.get("model").ok_or_else(|| format_err(path, "missing \"model\""))?;
    let Value::Object(model_obj) = model else {
        return Err(format_err(path, "model: expected an object"));
    };
    match model_obj.get("type") {
        Some(Value::String(t)) if t == "BPE" => {}
        Some(Value::String(t)) => {
            return Err(TokenizerError::UnsupportedModel { path: path.to_owned(), found: t.clone() });
        }
        Some(other) => {
            return Err(TokenizerError::UnsupportedModel { path: path.to_owned(), found: excerpt(other) });
        }
        // The type tag is optional in the format; a BPE model is recognised by its merges.
        None if model_obj.contains_key("merges") => {}
        None => {
            return Err(TokenizerError::UnsupportedModel { path: path.to_owned(), found: "(no type)".into() });
        }
    }

    // model.vocab
    let Some(Value::Object(vocab_obj)) = model_obj.get("vocab") else {
        return Err(format_err(path, "model.vocab: expected an object mapping token strings to ids"));
    };
    let mut vocab = HashMap::with_capacity(vocab_obj.len());
    for (tok, id) in vocab_obj {
        vocab.insert(tok.clone(), as_id(path, &format!("model.vocab[{tok:?}]"), id)?);
    }

    // model.merges
    let Some(Value::Array(merges_arr)) = model_obj.get("merges") else {
        return Err(format_err(path, "model.merges: expected a list of merges"));
    };
    let mut merges = Vec::with_capacity(merges_arr.len());
    for (i, m) in merges_arr.iter().enumerate() {
        let pair = match m {
            Value::String(s) => {
                let mut it = s.split(' ');
                match (it.next(), it.next(), it.next()) {
                    (Some(a), Some(b), None) if !a.is_empty() && !b.is_empty() => Some((a.to_owned(), b.to_owned())),
                    _ => None,
                }
            }
            Value::Array(a) if a.len() == 2 => match (&a[0], &a[1]) {
                (Value::String(x), Value::String(y)) => Some((x.clone(), y.clone())),
                _ => None,
            },
            _ => None,
        };
        let Some(pair) = pair else {
            return Err(format_err(
                path,
                format!("model.merges[{i}]: expected \"left right\" or [\"left\", \"right\"], found {}", excerpt(m)),
            ));
        };
        merges.push(pair);
    }
    check_merges(path, &merges, &vocab, |i| i + 1)?;

    // Model options this crate implements, and those it refuses.
    let dropout_ok = match model_obj.get("dropout") {
        None | Some(Value::Null) => true,
        Some(v) => v.as_f64() == Some(0.0),
    };
    if !dropout_ok {
        return Err(unsupported(path, "model.dropout", &model_obj["dropout"], "null"));
    }
    for key in ["continuing_subword_prefix", "end_of_word_suffix"] {
        match model_obj.get(key) {
            None | Some(Value::Null) => {}
            Some(Value::String(s)) if s.is_empty() => {}
            Some(v) => {
                return Err(unsupported(path, &format!("model.{key}"), v, "null or \"\""));
            }
        }
    }
    if bool_field(path, "model", model_obj, "byte_fallback")? {
        return Err(unsupported(path, "model.byte_fallback", &Value::Bool(true), "false (byte-level BPE)"));
    }
    let ignore_merges = bool_field(path, "model", model_obj, "ignore_merges")?;
    let unk = match model_obj.get("unk_token") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => {
            vocab.get(s).copied().map(Some).ok_or_else(|| TokenizerError::SpecialTokenNotInVocab {
                path: path.to_owned(),
                role: "model.unk_token".into(),
                token: s.clone(),
            })?
        }
        Some(v) => {
            return Err(format_err(path, format!("model.unk_token: expected a string or null, found {}", excerpt(v))));
        }
    };

    // normalizer: none (GPT-2 has none).
    match root_obj.get("normalizer") {
        None | Some(Value::Null) => {}
        Some(n)
            if type_of(n) == Some("Sequence")
                && n.get("normalizers").and_then(Value::as_array).is_some_and(|a| a.is_empty()) => {}
        Some(n) => return Err(unsupported(path, "normalizer", n, "null")),
    }

    // pre_tokenizer: ByteLevel (possibly alone in a Sequence).
    let add_prefix_space = match root_obj.get("pre_tokenizer") {
        Some(p) => byte_level_pre_tokenizer(path, p)?,
        None => {
            return Err(format_err(path, "missing \"pre_tokenizer\" (expected ByteLevel)"));
        }
    };

    // decoder: ByteLevel (or none).
    match root_obj.get("decoder") {
        None | Some(Value::Null) => {}
        Some(d) if type_of(d) == Some("ByteLevel") => {}
        Some(d) => return Err(unsupported(path, "decoder", d, "ByteLevel")),
    }

    // added_tokens
    let mut added = Vec::new();
    if let Some(list) = root_obj.get("added_tokens") {
        let Value::Array(list) = list else {
            return Err(format_err(path, "added_tokens: expected a list"));
        };
        for (i, t) in list.iter().enumerate() {
            let what = format!("added_tokens[{i}]");
            let id = t.get("id").ok_or_else(|| format_err(path, format!("{what}: missing \"id\"")))?;
            let id = as_id(path, &format!("{what}.id"), id)?;
            added.push(added_token(path, &what, id, t, false)?);
        }
    }

    let mut parts = Parts { vocab, merges, added, unk, add_prefix_space, ignore_merges, ..Parts::default() };

    // post_processor → the template around a single sequence.
    if let Some(pp) = root_obj.get("post_processor") {
        let (prefix, suffix) = post_processor(path, pp, &parts)?;
        parts.prefix = prefix;
        parts.suffix = suffix;
    }

    apply_config(&mut parts, cfg, false)?;
    if parts.bos.is_none() && parts.prefix.len() == 1 {
        parts.bos = Some(parts.prefix[0]);
    }
    Ok(parts)
}

/// Returns `add_prefix_space` of a ByteLevel pre-tokenizer with `use_regex`.
fn byte_level_pre_tokenizer(path: &Path, p: &Value) -> Result<bool, TokenizerError> {
    let expected = "ByteLevel with use_regex true";
    match type_of(p) {
        Some("ByteLevel") => {
            if p.get("use_regex").and_then(Value::as_bool) == Some(false) {
                return Err(unsupported(path, "pre_tokenizer", p, expected));
            }
            Ok(p.get("add_prefix_space").and_then(Value::as_bool).unwrap_or(false))
        }
        Some("Sequence") => match p.get("pretokenizers").and_then(Value::as_array).map(Vec::as_slice) {
            Some([one]) => byte_level_pre_tokenizer(path, one),
            _ => Err(unsupported(path, "pre_tokenizer", p, expected)),
        },
        _ => Err(unsupported(path, "pre_tokenizer", p, expected)),
    }
}

/// The (prefix, suffix) ids a post-processor puts around a single sequence.
fn post_processor(path: &Path, pp: &Value, parts: &Parts) -> Result<(Vec<u32>, Vec<u32>), TokenizerError> {
    // Token given as ["text", id].
    let pair_token = |key: &str| -> Result<u32, TokenizerError> {
        match pp.get(key) {
            Some(Value::Array(a)) if a.len() == 2 => as_id(path, &format!("post_processor.{key}"), &a[1]),
            _ => Err(format_err(path, format!("post_processor.{key}: expected [\"token\", id]"))),
        }
    };
    match type_of(pp) {
        None if pp.is_null() => Ok((Vec::new(), Vec::new())),
        Some("ByteLevel") => Ok((Vec::new(), Vec::new())),
        Some("RobertaProcessing") | Some("BertProcessing") => Ok((vec![pair_token("cls")?], vec![pair_token("sep")?])),
        Some("Sequence") => {
            let Some(list) = pp.get("processors").and_then(Value::as_array) else {
                return Err(format_err(path, "post_processor.processors: expected a list"));
            };
            let (mut prefix, mut suffix) = (Vec::new(), Vec::new());
            for p in list {
                let (pre, suf) = post_processor(path, p, parts)?;
                prefix.splice(0..0, pre);
                suffix.extend(suf);
            }
            Ok((prefix, suffix))
        }
        Some("TemplateProcessing") => {
            let Some(single) = pp.get("single").and_then(Value::as_array) else {
                return Err(format_err(path, "post_processor.single: expected a list of template pieces"));
            };
            let specials = pp.get("special_tokens").and_then(Value::as_object);
            let (mut prefix, mut suffix) = (Vec::new(), Vec::new());
            let mut seen_sequence = false;
            for piece in single {
                if piece.get("Sequence").is_some() {
                    seen_sequence = true;
                    continue;
                }
                let Some(name) = piece.get("SpecialToken").and_then(|s| s.get("id")).and_then(Value::as_str) else {
                    return Err(format_err(
                        path,
                        format!(
                            "post_processor.single: expected {{\"Sequence\"}} or {{\"SpecialToken\"}}, found {}",
                            excerpt(piece)
                        ),
                    ));
                };
                let ids: Vec<u32> = match specials.and_then(|s| s.get(name)).and_then(|s| s.get("ids")) {
                    Some(Value::Array(ids)) => ids
                        .iter()
                        .map(|v| as_id(path, &format!("post_processor.special_tokens[{name:?}].ids"), v))
                        .collect::<Result<_, _>>()?,
                    _ => match parts
                        .added
                        .iter()
                        .find(|a| a.content == name)
                        .map(|a| a.id)
                        .or(parts.vocab.get(name).copied())
                    {
                        Some(id) => vec![id],
                        None => {
                            return Err(TokenizerError::SpecialTokenNotInVocab {
                                path: path.to_owned(),
                                role: "post_processor special token".into(),
                                token: name.to_owned(),
                            });
                        }
                    },
                };
                if seen_sequence { suffix.extend(ids) } else { prefix.extend(ids) }
            }
            Ok((prefix, suffix))
        }
        _ => Err(unsupported(
            path,
            "post_processor",
            pp,
            "TemplateProcessing, RobertaProcessing, BertProcessing, ByteLevel or a Sequence of them",
        )),
    }
}
