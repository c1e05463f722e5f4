//! OPT decoder, as Hugging Face `OPTForCausalLM`
//! (`transformers/models/opt/modeling_opt.py`; ARCH_SPEC §2).
//!
//! Every configuration HF supports: pre-LN (`do_layer_norm_before`, 125m,
//! 1.3b, 2.7b, …) and post-LN (350m), `word_embed_proj_dim ≠ hidden_size`
//! with `project_in`/`project_out`, learned positions with offset 2, ReLU FFN,
//! final LayerNorm, and an `lm_head` tied to `embed_tokens` when the
//! checkpoint has none.
//!
//! The forward pass runs a batch of `b` sequences of `t` new positions each,
//! all with the same number of cached positions (what greedy and beam search
//! need), against a preallocated [`KvCache`].

use std::path::Path;

use avblip_loader::{Checkpoint, LoadError, VarBuilder, read_json};
use avblip_tensor::attention::{AttnDims, Mask, attention_beams, attention_split};
use avblip_tensor::{Buffer, ops};
use rayon::prelude::*;
use serde::Deserialize;

use crate::ModelError;
use crate::nn::{LayerNorm, Linear, Weight};

/// `config.json` of an OPT model (HF `OPTConfig`, with its defaults).
#[derive(Clone, Debug, Deserialize)]
pub struct OptConfig {
    /// Must be `"opt"` when present.
    #[serde(default)]
    pub model_type: Option<String>,
    /// Rows of `embed_tokens`.
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    /// Model width.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// Decoder layers.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// FFN width.
    #[serde(default = "d_ffn")]
    pub ffn_dim: usize,
    /// Attention heads.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// Positions (the table has 2 more rows).
    #[serde(default = "d_pos")]
    pub max_position_embeddings: usize,
    /// Pre-LN (true) or post-LN (false, opt-350m).
    #[serde(default = "d_true")]
    pub do_layer_norm_before: bool,
    /// Kept for old checkpoints: drops the final LayerNorm.
    #[serde(default, rename = "_remove_final_layer_norm")]
    pub remove_final_layer_norm: bool,
    /// Width of the token embeddings (defaults to `hidden_size`).
    #[serde(default)]
    pub word_embed_proj_dim: Option<usize>,
    /// Only `"relu"` is used by released OPT models.
    #[serde(default = "d_act")]
    pub activation_function: String,
    /// Bias on the linear layers.
    #[serde(default = "d_true")]
    pub enable_bias: bool,
    /// LayerNorm weights and biases.
    #[serde(default = "d_true")]
    pub layer_norm_elementwise_affine: bool,
    /// BOS id.
    #[serde(default = "d_bos")]
    pub bos_token_id: u32,
    /// EOS id (a number or a list in some configs).
    #[serde(default)]
    pub eos_token_id: Option<serde_json::Value>,
    /// PAD id.
    #[serde(default = "d_pad")]
    pub pad_token_id: Option<u32>,
    /// Whether `lm_head` shares `embed_tokens`.
    #[serde(default = "d_true")]
    pub tie_word_embeddings: bool,
}

fn d_vocab() -> usize {
    50272
}
fn d_hidden() -> usize {
    768
}
fn d_layers() -> usize {
    12
}
fn d_ffn() -> usize {
    3072
}
fn d_heads() -> usize {
    12
}
fn d_pos() -> usize {
    2048
}
fn d_true() -> bool {
    true
}
fn d_act() -> String {
    "relu".into()
}
fn d_bos() -> u32 {
    2
}
fn d_pad() -> Option<u32> {
    Some(1)
}

/// Positions reserved at the start of the position table (HF's `offset = 2`).
pub const POSITION_OFFSET: usize = 2;
/// `nn.LayerNorm` default epsilon (OPT passes none).
pub const LAYER_NORM_EPS: f32 = 1e-5;

impl OptConfig {
    /// Width of the token embeddings and of `lm_head`'s input.
    pub fn embed_dim(&self) -> usize {
        self.word_embed_proj_dim.unwrap_or(self.hidden_size)
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// EOS ids declared by the config (a number or a list).
    pub fn eos_ids(&self) -> Vec<u32> {
        crate::generate::ids_from_json(self.eos_token_id.as_ref())
    }

    /// Checks the values the forward pass relies on.
    pub fn validate(&self, path: &Path) -> Result<(), LoadError> {
        let err = |m: String| Err(LoadError::config(path, m));
        if let Some(t) = &self.model_type
            && t != "opt"
        {
            return err(format!("model_type is \"{t}\"; this loader reads OPT models (\"opt\")"));
        }
        if self.num_attention_heads == 0 || !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return err(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.activation_function != "relu" {
            return err(format!(
                "activation_function \"{}\" is not supported (OPT uses \"relu\")",
                self.activation_function
            ));
        }
        if self.vocab_size == 0 || self.hidden_size == 0 || self.max_position_embeddings == 0 {
            return err("vocab_size, hidden_size and max_position_embeddings must be positive".into());
        }
        Ok(())
    }
}

/// One `OPTDecoderLayer`.
#[derive(Debug)]
pub struct OptLayer {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    self_attn_layer_norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    final_layer_norm: LayerNorm,
}

/// `OPTForCausalLM` at inference.
#[derive(Debug)]
pub struct OptModel {
    /// The configuration.
    pub config: OptConfig,
    embed_tokens: Weight,
    embed_positions: Buffer,
    project_in: Option<Linear>,
    project_out: Option<Linear>,
    layers: Vec<OptLayer>,
    final_layer_norm: Option<LayerNorm>,
    lm_head: Weight,
    /// Where the decoder's tensors were found (`model.decoder`, `decoder`, …).
    pub prefix: String,
}

/// Name prefixes under which checkpoints store the decoder, and their `lm_head`.
const LAYOUTS: &[(&str, &str)] = &[
    ("model.decoder", "lm_head.weight"),
    ("decoder", "lm_head.weight"),
    ("language_model.model.decoder", "language_model.lm_head.weight"),
    ("model.language_model", "lm_head.weight"), // transformers 5 BLIP-2 layout
];

impl OptModel {
    /// Loads a `save_pretrained` directory of an OPT model: `config.json` and
    /// the safetensors weights.
    pub fn from_dir(dir: &Path) -> Result<(Self, Checkpoint), ModelError> {
        if !dir.is_dir() {
            return Err(
                LoadError::NotFound { path: dir.to_path_buf(), what: "model directory does not exist".into() }.into()
            );
        }
        let cfg_path = dir.join("config.json");
        if !cfg_path.is_file() {
            return Err(LoadError::NotFound {
                path: dir.to_path_buf(),
                what: "no config.json in the model directory".into(),
            }
            .into());
        }
        let config: OptConfig = read_json(&cfg_path)?;
        config.validate(&cfg_path)?;
        let ckpt = Checkpoint::open(dir)?;
        let model = Self::load(config, &ckpt, None)?;
        Ok((model, ckpt))
    }

    /// Loads the decoder from `ckpt`, finding its prefix among the known
    /// layouts unless `prefix` is given.
    pub fn load(config: OptConfig, ckpt: &Checkpoint, prefix: Option<&str>) -> Result<Self, LoadError> {
        let (prefix, head_name) = match prefix {
            Some(p) => (p.to_string(), None),
            None => {
                let found = LAYOUTS.iter().find(|(p, _)| ckpt.contains(&format!("{p}.embed_tokens.weight")));
                match found {
                    Some((p, h)) => (p.to_string(), Some(*h)),
                    None => {
                        return Err(LoadError::MissingTensor {
                            name: "embed_tokens.weight".into(),
                            path: ckpt.root().to_path_buf(),
                            hint: format!(
                                " under any known prefix ({})",
                                LAYOUTS.iter().map(|(p, _)| format!("{p}.")).collect::<Vec<_>>().join(", ")
                            ),
                        });
                    }
                }
            }
        };
        let vb = VarBuilder::new(ckpt, &prefix);
        let c = &config;
        let (h, e, f) = (c.hidden_size, c.embed_dim(), c.ffn_dim);
        let embed_tokens = Weight::load(&vb.pp("embed_tokens"), "weight", c.vocab_size, e)?;
        let embed_positions =
            vb.pp("embed_positions").get("weight", &[c.max_position_embeddings + POSITION_OFFSET, h])?;
        let (project_in, project_out) = if e != h {
            (
                Some(Linear::load(&vb.pp("project_in"), e, h, false)?),
                Some(Linear::load(&vb.pp("project_out"), h, e, false)?),
            )
        } else {
            (None, None)
        };
        let affine = c.layer_norm_elementwise_affine;
        let bias = c.enable_bias;
        let mut layers = Vec::with_capacity(c.num_hidden_layers);
        for i in 0..c.num_hidden_layers {
            let l = vb.pp("layers").pp(i);
            let a = l.pp("self_attn");
            layers.push(OptLayer {
                q_proj: Linear::load(&a.pp("q_proj"), h, h, bias)?,
                k_proj: Linear::load(&a.pp("k_proj"), h, h, bias)?,
                v_proj: Linear::load(&a.pp("v_proj"), h, h, bias)?,
                out_proj: Linear::load(&a.pp("out_proj"), h, h, bias)?,
                self_attn_layer_norm: LayerNorm::load(&l.pp("self_attn_layer_norm"), h, LAYER_NORM_EPS, affine)?,
                fc1: Linear::load(&l.pp("fc1"), h, f, bias)?,
                fc2: Linear::load(&l.pp("fc2"), f, h, bias)?,
                final_layer_norm: LayerNorm::load(&l.pp("final_layer_norm"), h, LAYER_NORM_EPS, affine)?,
            });
        }
        let final_layer_norm = if c.do_layer_norm_before && !c.remove_final_layer_norm {
            Some(LayerNorm::load(&vb.pp("final_layer_norm"), h, LAYER_NORM_EPS, affine)?)
        } else {
            None
        };
        // lm_head: stored in some checkpoints, tied (absent) in most.
        let head_candidates: Vec<String> = match head_name {
            Some(n) => vec![n.to_string()],
            None => vec!["lm_head.weight".into()],
        };
        let lm_head = match head_candidates.iter().find(|n| ckpt.contains(n)) {
            Some(n) => {
                let (scope, last) = n.rsplit_once('.').unwrap_or(("", n));
                Weight::load(&VarBuilder::new(ckpt, scope), last, c.vocab_size, e)?
            }
            None => embed_tokens.clone(),
        };
        Ok(OptModel {
            config,
            embed_tokens,
            embed_positions,
            project_in,
            project_out,
            layers,
            final_layer_norm,
            lm_head,
            prefix,
        })
    }

    /// Weight bytes streamed by one decode step (every matrix once, the
    /// position row and LayerNorms aside).
    pub fn decode_weight_bytes(&self) -> usize {
        let lin = |l: &Linear| l.weight.bytes() + l.bias.as_ref().map_or(0, |b| b.len() * 4);
        let layers: usize = self
            .layers
            .iter()
            .map(|l| lin(&l.q_proj) + lin(&l.k_proj) + lin(&l.v_proj) + lin(&l.out_proj) + lin(&l.fc1) + lin(&l.fc2))
            .sum();
        layers
            + self.lm_head.bytes()
            + self.project_in.as_ref().map_or(0, lin)
            + self.project_out.as_ref().map_or(0, lin)
    }

    /// The storage scheme of the decoder's largest matrices (`fc1` of layer 0).
    pub fn scheme(&self) -> avblip_tensor::quant::QuantScheme {
        self.layers.first().map_or(avblip_tensor::quant::QuantScheme::F32, |l| l.fc1.weight.scheme())
    }

    /// Width of token embeddings (what a prefix of input embeddings must have).
    pub fn embed_dim(&self) -> usize {
        self.config.embed_dim()
    }

    /// Rows of the output distribution.
    pub fn vocab_size(&self) -> usize {
        self.config.vocab_size
    }

    /// The largest number of positions (prefix + generated) the model accepts.
    pub fn max_positions(&self) -> usize {
        self.config.max_position_embeddings
    }

    /// `embed_tokens(ids)`: `[ids.len(), embed_dim]`.
    pub fn embed(&self, ids: &[u32]) -> Result<Vec<f32>, ModelError> {
        let (e, v) = (self.embed_dim(), self.config.vocab_size);
        let mut out = vec![0.0; ids.len() * e];
        for (row, &id) in out.chunks_exact_mut(e.max(1)).zip(ids) {
            let id = id as usize;
            if id >= v {
                return Err(ModelError::Input(format!("token id {id} is outside the model's vocabulary of {v} rows")));
            }
            self.embed_tokens.row(id, v, e, row);
        }
        Ok(out)
    }

    /// A cache for `batch` sequences of up to `capacity` positions.
    pub fn new_cache(&self, batch: usize, capacity: usize) -> KvCache {
        KvCache::new(self.layers.len(), batch, capacity, self.config.hidden_size)
    }

    /// Runs `t` new positions of each of `b` sequences.
    ///
    /// `embeds`: `[b, t, embed_dim]` token embeddings (from [`OptModel::embed`]
    /// or a caller's prefix). Positions continue after the `cache.len()`
    /// cached ones. Returns logits `[b, vocab]` for the last position of each
    /// sequence, or `[b, t, vocab]` when `all_logits`. When `hidden` is given,
    /// it receives the hidden states HF reports (`output_hidden_states`): the
    /// input to every layer, then the final output after the last LayerNorm /
    /// `project_out` (ARCH_SPEC §2).
    pub fn forward(
        &self,
        embeds: &[f32],
        b: usize,
        t: usize,
        cache: &mut KvCache,
        all_logits: bool,
        hidden: Option<&mut Vec<Vec<f32>>>,
    ) -> Result<Vec<f32>, ModelError> {
        // Other workers poll between the layers' parallel regions (see `busy_workers`).
        avblip_tensor::busy_workers(|| self.forward_inner(embeds, b, t, cache, all_logits, hidden))
    }

    fn forward_inner(
        &self,
        embeds: &[f32],
        b: usize,
        t: usize,
        cache: &mut KvCache,
        all_logits: bool,
        mut hidden: Option<&mut Vec<Vec<f32>>>,
    ) -> Result<Vec<f32>, ModelError> {
        let c = &self.config;
        let (h, e, heads, hd) = (c.hidden_size, self.embed_dim(), c.num_attention_heads, c.head_dim());
        let past = cache.len;
        if embeds.len() != b * t * e {
            return Err(ModelError::Input(format!(
                "input embeddings have {} values, expected {b}×{t}×{e}",
                embeds.len()
            )));
        }
        if b != cache.batch {
            return Err(ModelError::Input(format!("batch of {b} sequences but the cache holds {}", cache.batch)));
        }
        if past + t > cache.capacity || past + t > c.max_position_embeddings {
            return Err(ModelError::TooLong {
                positions: past + t,
                max: cache.capacity.min(c.max_position_embeddings),
            });
        }
        let rows = b * t;
        // Token embeddings (+ project_in) + learned positions (offset 2).
        let mut x = match &self.project_in {
            Some(p) => p.forward(embeds, rows),
            None => embeds.to_vec(),
        };
        let pos = self.embed_positions.as_slice();
        for r in 0..rows {
            let p = past + r % t + POSITION_OFFSET;
            ops::add_inplace(&mut x[r * h..(r + 1) * h], &pos[p * h..(p + 1) * h]);
        }
        let scaling = (hd as f32).powf(-0.5);
        let mut q = vec![0.0; rows * h];
        let (mut keys, mut values) = (vec![0.0; rows * h], vec![0.0; rows * h]);
        let mut ctx = vec![0.0; rows * h];
        let mut tmp = vec![0.0; rows * h];
        let mut ffn = vec![0.0; rows * c.ffn_dim];
        for (li, layer) in self.layers.iter().enumerate() {
            if let Some(hs) = hidden.as_deref_mut() {
                hs.push(x.clone());
            }
            // --- self-attention block ---
            let mut a = x.clone();
            if c.do_layer_norm_before {
                layer.self_attn_layer_norm.forward(&mut a);
            }
            // One pass over q, k and v for decode (they read the same `a`).
            Linear::forward_shared(
                &[&layer.q_proj, &layer.k_proj, &layer.v_proj],
                &a,
                rows,
                &mut [&mut q, &mut keys, &mut values],
            );
            q.iter_mut().for_each(|v| *v *= scaling); // HF scales q before q·kᵀ
            let lc = &mut cache.layers[li];
            let at = past - cache.shared;
            lc.write_k(&keys, t, at, h);
            lc.write_v(&values, t, at, h);
            if t == 1 && b > 1 {
                // Beam step: every beam's query over the shared prompt once, then its own keys.
                let shared = cache.seq(li, 0, past + 1).0;
                let own: Vec<KvRows<'_>> = (0..b).map(|s| cache.seq(li, s, past + 1).1).collect();
                attention_beams(&q, shared, cache.shared, &own, past + 1, heads, hd, 1.0, &mut ctx);
            } else {
                for s in 0..b {
                    let (shared, own) = cache.seq(li, s, past + t);
                    let dims = AttnDims { lq: t, lk: past + t, heads, head_dim: hd };
                    let mask = Mask { causal_past: Some(past), key_bias: None };
                    let (qs, out) = (&q[s * t * h..(s + 1) * t * h], &mut ctx[s * t * h..(s + 1) * t * h]);
                    attention_split(qs, shared, cache.shared, own, dims, 1.0, mask, out);
                }
            }
            layer.out_proj.forward_into(&ctx, rows, &mut tmp);
            ops::add_inplace(&mut x, &tmp);
            if !c.do_layer_norm_before {
                layer.self_attn_layer_norm.forward(&mut x);
            }
            // --- feed-forward block ---
            a.copy_from_slice(&x);
            if c.do_layer_norm_before {
                layer.final_layer_norm.forward(&mut a);
            }
            layer.fc1.forward_into(&a, rows, &mut ffn);
            ops::relu(&mut ffn);
            layer.fc2.forward_into(&ffn, rows, &mut tmp);
            ops::add_inplace(&mut x, &tmp);
            if !c.do_layer_norm_before {
                layer.final_layer_norm.forward(&mut x);
            }
        }
        cache.len = past + t;
        // Final LayerNorm, project_out, then the (tied) head.
        let keep: Vec<usize> = if all_logits { (0..rows).collect() } else { (0..b).map(|s| s * t + t - 1).collect() };
        let mut last = Vec::with_capacity(keep.len() * h);
        if let Some(hs) = hidden {
            let mut y = x.clone();
            if let Some(ln) = &self.final_layer_norm {
                ln.forward(&mut y);
            }
            hs.push(match &self.project_out {
                Some(p) => p.forward(&y, rows),
                None => y,
            });
        }
        for &r in &keep {
            last.extend_from_slice(&x[r * h..(r + 1) * h]);
        }
        if let Some(ln) = &self.final_layer_norm {
            ln.forward(&mut last);
        }
        let last = match &self.project_out {
            Some(p) => p.forward(&last, keep.len()),
            None => last,
        };
        let v = c.vocab_size;
        let mut logits = vec![0.0; keep.len() * v];
        self.lm_head.matmul(&last, keep.len(), e, None, v, &mut logits);
        Ok(logits)
    }
}

/// Per-layer keys and values for `batch` sequences, preallocated to
/// `capacity` positions.
///
/// The first `shared` positions are stored once for all sequences: when a
/// one-sequence prompt fans out to K beams ([`KvCache::reorder`]), its keys
/// and values become the shared segment instead of being copied K times, so
/// a beam step reads the prompt's cache once rather than once per beam
/// (from cache, mostly) and a reorder copies only the generated positions of
/// the beams that fork. Each sequence owns a `[capacity − shared, hidden]`
/// buffer for the rest.
#[derive(Clone, Debug)]
pub struct KvCache {
    layers: Vec<LayerCache>,
    batch: usize,
    capacity: usize,
    width: usize,
    /// Cached positions (the same for every sequence).
    len: usize,
    /// Leading positions held in the shared segment.
    shared: usize,
}

/// Keys and values of some cached rows, `[rows, width]` each.
type KvRows<'a> = (&'a [f32], &'a [f32]);

#[derive(Clone, Debug)]
struct LayerCache {
    /// Shared by all sequences: `[shared, width]`.
    shared_k: Vec<f32>,
    shared_v: Vec<f32>,
    /// Per sequence: `[capacity − shared, width]`.
    k: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl LayerCache {
    /// Writes `t` new positions per sequence, starting at own-segment row `at`.
    fn write(bufs: &mut [Vec<f32>], src: &[f32], t: usize, at: usize, w: usize) {
        for (s, buf) in bufs.iter_mut().enumerate() {
            buf[at * w..(at + t) * w].copy_from_slice(&src[s * t * w..(s + 1) * t * w]);
        }
    }
    fn write_k(&mut self, src: &[f32], t: usize, at: usize, w: usize) {
        Self::write(&mut self.k, src, t, at, w);
    }
    fn write_v(&mut self, src: &[f32], t: usize, at: usize, w: usize) {
        Self::write(&mut self.v, src, t, at, w);
    }
}

/// `new[i] = old[origin[i]]`, moving each old buffer once and copying the
/// first `used` values for every further use of the same origin.
fn gather(old: &mut Vec<Vec<f32>>, origin: &[usize], used: usize) {
    let mut taken: Vec<Option<Vec<f32>>> = old.drain(..).map(Some).collect();
    // Buffers no new sequence comes from are recycled for the duplicated ones:
    // a fresh multi-MB buffer per duplicate and beam step costs page faults and
    // zeroing on the order of the step's own weight reads. Only `..used` is ever
    // read (positions past it are written before they are attended to), so a
    // recycled buffer needs no clearing.
    let mut wanted = vec![false; taken.len()];
    for &o in origin {
        wanted[o] = true;
    }
    let mut spare: Vec<Vec<f32>> =
        taken.iter_mut().zip(&wanted).filter(|(_, w)| !**w).filter_map(|(t, _)| t.take()).collect();
    let mut first_use = vec![usize::MAX; taken.len()];
    for (i, &o) in origin.iter().enumerate() {
        let buf = match taken[o].take() {
            Some(b) => {
                first_use[o] = i;
                b
            }
            None => {
                let src: &Vec<f32> = &old[first_use[o]];
                let mut b = spare.pop().unwrap_or_else(|| vec![0.0; src.len()]);
                b[..used].copy_from_slice(&src[..used]);
                b
            }
        };
        old.push(buf);
    }
}

impl KvCache {
    fn new(n_layers: usize, batch: usize, capacity: usize, width: usize) -> Self {
        let seqs = vec![vec![0.0; capacity * width]; batch];
        let layer = LayerCache { shared_k: Vec::new(), shared_v: Vec::new(), k: seqs.clone(), v: seqs };
        KvCache { layers: vec![layer; n_layers], batch, capacity, width, len: 0, shared: 0 }
    }

    /// Cached positions.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Sequences held.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Keys and values of sequence `s` in layer `l`, first `len` positions:
    /// the shared segment (`self.shared` rows) and the sequence's own rows.
    fn seq(&self, l: usize, s: usize, len: usize) -> (KvRows<'_>, KvRows<'_>) {
        let lc = &self.layers[l];
        let own = (len - self.shared) * self.width;
        ((&lc.shared_k, &lc.shared_v), (&lc.k[s][..own], &lc.v[s][..own]))
    }

    /// Reorders sequences so that new sequence `i` is old sequence
    /// `origin[i]` (beam search: which beam each continuation came from).
    /// The batch size may change (a one-sequence prefix fanned out to K beams).
    pub fn reorder(&mut self, origin: &[usize]) {
        assert!(origin.iter().all(|&o| o < self.batch), "reorder: origin out of range");
        if origin.len() == self.batch && origin.iter().enumerate().all(|(i, &o)| i == o) {
            return;
        }
        if self.batch == 1 && self.shared == 0 && self.len > 0 {
            // Fan-out of a prompt: its positions become the shared segment.
            let (len, w, own) = (self.len, self.width, (self.capacity - self.len) * self.width);
            for l in &mut self.layers {
                for (shared, bufs) in [(&mut l.shared_k, &mut l.k), (&mut l.shared_v, &mut l.v)] {
                    let mut b = std::mem::take(&mut bufs[0]);
                    b.truncate(len * w);
                    *shared = b;
                    // Not `vec![vec![0.0; own]; n]`: its clones copy the first
                    // buffer's untouched (zero-page) memory, and every later
                    // write to that buffer takes a copy-on-write fault.
                    *bufs = (0..origin.len()).map(|_| vec![0.0; own]).collect();
                }
            }
            self.shared = len;
            self.batch = origin.len();
            return;
        }
        let used = (self.len - self.shared) * self.width;
        // Layers in parallel: the copies for duplicated beams are the step's
        // only serial memory traffic besides the logits (pure copies, so the
        // result does not depend on the threads).
        self.layers.par_iter_mut().for_each(|l| {
            gather(&mut l.k, origin, used);
            gather(&mut l.v, origin, used);
        });
        self.batch = origin.len();
    }
}

#[cfg(test)]
mod tests {
    use super::gather;

    #[test]
    fn gather_duplicates_drops_and_recycles() {
        // Four sequences of capacity 6, 4 values used; new order keeps 2, duplicates 0 twice, drops 1 and 3.
        let mut bufs: Vec<Vec<f32>> = (0..4).map(|s| (0..6).map(|j| (10 * s + j) as f32).collect()).collect();
        let ptrs: Vec<*const f32> = bufs.iter().map(|b| b.as_ptr()).collect();
        gather(&mut bufs, &[2, 0, 0, 0], 4);
        assert_eq!(bufs.len(), 4);
        for (b, src) in bufs.iter().zip([2, 0, 0, 0]) {
            let want: Vec<f32> = (0..4).map(|j| (10 * src + j) as f32).collect();
            assert_eq!(&b[..4], &want[..]);
            assert_eq!(b.len(), 6);
        }
        // No allocation: the two dropped buffers (1, 3) hold two of the three copies of 0.
        let now: Vec<*const f32> = bufs.iter().map(|b| b.as_ptr()).collect();
        assert_eq!(now[0], ptrs[2]);
        assert_eq!(now[1], ptrs[0]);
        assert!(now[2..].iter().all(|p| *p == ptrs[1] || *p == ptrs[3]));
        // Fan-out from one sequence allocates what it must.
        let mut one = vec![vec![1.0f32, 2.0, 0.0]];
        gather(&mut one, &[0, 0, 0], 2);
        assert!(one.iter().all(|b| b[..2] == [1.0, 2.0] && b.len() == 3));
    }
}
