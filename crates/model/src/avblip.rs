//! AVBLIP: multimodal clip features → Q-former (+ long-context Q-former and
//! fusion) → projection → frozen OPT, with text conditioning
//! (docs/avblip-format.md; the paper's §3; ARCH_SPEC §7).

use std::collections::BTreeMap;
use std::path::Path;

use avblip_loader::{Checkpoint, LoadError, VarBuilder, read_json};
use avblip_tensor::{Buffer, ops};
use avblip_tokenizer::Tokenizer;
use serde::Deserialize;

use crate::context::ContextSpec;
use crate::features::{ClipFeatures, Modalities, Sidecar, VideoFeatures};
use crate::fusion::{Fusion, FusionConfig};
use crate::generate::Prefix;
use crate::nn::{LayerNorm, Linear};
use crate::qformer::{QFormer, QFormerConfig};
use crate::{ModelError, OptConfig, OptModel};

/// The `context` block of the config.
#[derive(Clone, Debug, Deserialize)]
pub struct ContextConfig {
    /// The spec the model was trained with (the default at inference).
    pub spec: String,
    /// Offsets beyond ±max_offset share the edge embedding.
    #[serde(default = "d_max_offset")]
    pub max_offset: usize,
    /// The context Q-former.
    pub qformer_config: QFormerConfig,
    /// The fusion encoder.
    pub fusion: FusionConfig,
}

fn d_max_offset() -> usize {
    8
}

/// The `text_conditioning` block.
#[derive(Clone, Debug, Default, Deserialize)]
pub struct TextConditioningConfig {
    /// Any of `subtitle`, `description`, in that order.
    #[serde(default)]
    pub sources: Vec<TextSource>,
    /// Token cap (right truncation: the start is kept).
    #[serde(default = "d_max_tokens")]
    pub max_tokens: usize,
}

fn d_max_tokens() -> usize {
    300
}

/// A text-conditioning source.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum TextSource {
    /// The clip's subtitle.
    Subtitle,
    /// The clip's video description.
    Description,
}

/// What to generate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Task {
    /// The micro-step action sequence.
    Actions,
    /// The confirmation sentence.
    Confirmation,
}

impl Task {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            Task::Actions => "actions",
            Task::Confirmation => "confirmation",
        }
    }
}

/// `config.json` of an AVBLIP model directory.
#[derive(Clone, Debug, Deserialize)]
pub struct AvblipConfig {
    /// `"avblip"`.
    pub model_type: String,
    /// `"actions"`, `"confirmation"` or `"multitask"`.
    pub task: String,
    /// Prompt text per task (after BOS).
    #[serde(default)]
    pub task_prompts: BTreeMap<String, String>,
    /// Learned queries per Q-former.
    #[serde(default = "d_queries")]
    pub num_query_tokens: usize,
    /// Width of the projected multimodal sequence.
    pub encoder_hidden_size: usize,
    /// Input feature widths.
    pub modalities: Modalities,
    /// LN_enc epsilon.
    #[serde(default = "d_enc_eps")]
    pub encoder_layer_norm_eps: f64,
    /// The current-clip Q-former.
    pub qformer_config: QFormerConfig,
    /// The long-context branch, if trained.
    #[serde(default)]
    pub context: Option<ContextConfig>,
    /// Text conditioning.
    #[serde(default)]
    pub text_conditioning: TextConditioningConfig,
    /// The frozen OPT.
    pub text_config: OptConfig,
}

fn d_queries() -> usize {
    32
}
fn d_enc_eps() -> f64 {
    1e-5
}

/// Per-modality projections into the encoder width, then LN_enc.
#[derive(Debug)]
struct InputProj {
    video: Linear,
    audio: Linear,
    subtitle: Linear,
    layernorm: LayerNorm,
}

impl InputProj {
    fn load(vb: &VarBuilder<'_>, m: &Modalities, d: usize, eps: f32) -> Result<Self, LoadError> {
        Ok(InputProj {
            video: Linear::load(&vb.pp("video"), m.video_dim + m.image_dim, d, true)?,
            audio: Linear::load(&vb.pp("audio"), m.audio_dim, d, true)?,
            subtitle: Linear::load(&vb.pp("subtitle"), m.subtitle_dim, d, true)?,
            layernorm: LayerNorm::load(&vb.pp("layernorm"), d, eps, true)?,
        })
    }

    /// `[video·image ; audio ; subtitle|unk]` projected, concatenated in time, normalized.
    fn encode(&self, clip: &ClipFeatures, unk: &[f32]) -> (Vec<f32>, usize) {
        let mut e = self.video.forward(&clip.visual, clip.tv);
        if clip.ta > 0 {
            e.extend(self.audio.forward(&clip.audio, clip.ta));
        }
        let (sub, tg) = if clip.tg > 0 { (&clip.subtitle[..], clip.tg) } else { (unk, 1) };
        e.extend(self.subtitle.forward(sub, tg));
        self.layernorm.forward(&mut e);
        (e, clip.tv + clip.ta + tg)
    }
}

/// One Q-former branch with its own queries and input projections.
#[derive(Debug)]
struct Branch {
    queries: Buffer,
    qformer: QFormer,
    input: InputProj,
}

/// Intermediate results of one clip, for goldens and debugging.
#[derive(Clone, Debug, Default)]
pub struct Stages {
    /// `[s, d_enc]` current-clip encoder sequence.
    pub e_cur: Vec<f32>,
    /// `[nq, hq]`.
    pub qformer_out: Vec<f32>,
    /// `[s_ctx, d_enc]` context sequence (with offset embeddings).
    pub e_ctx: Vec<f32>,
    /// `[nq, hq]`.
    pub context_qformer_out: Vec<f32>,
    /// `[2nq, hq]`.
    pub fusion_out: Vec<f32>,
    /// `[32|64, E]`.
    pub projected: Vec<f32>,
    /// Text-conditioning ids.
    pub text_ids: Vec<u32>,
    /// Context clips used (index, offset).
    pub context_clips: Vec<(usize, i64)>,
}

/// A loaded AVBLIP model directory.
pub struct AvblipModel {
    /// The configuration.
    pub config: AvblipConfig,
    cur: Branch,
    ctx: Option<(Branch, Buffer)>,
    fusion: Option<Fusion>,
    subtitle_unk: Buffer,
    ctx_subtitle_unk: Option<Buffer>,
    language_projection: Linear,
    /// The frozen decoder.
    pub opt: OptModel,
    /// The OPT tokenizer.
    pub tokenizer: Tokenizer,
    _ckpt: Checkpoint,
}

impl AvblipModel {
    /// Loads a model directory (config.json, safetensors, tokenizer files).
    pub fn from_dir(dir: &Path) -> Result<Self, ModelError> {
        if !dir.is_dir() {
            return Err(
                LoadError::NotFound { path: dir.to_path_buf(), what: "model directory does not exist".into() }.into()
            );
        }
        let cfg_path = dir.join("config.json");
        let config: AvblipConfig = read_json(&cfg_path)?;
        if config.model_type != "avblip" {
            return Err(LoadError::config(
                &cfg_path,
                format!("model_type is \"{}\", expected \"avblip\"", config.model_type),
            )
            .into());
        }
        config.qformer_config.validate(&cfg_path, "qformer_config")?;
        config.text_config.validate(&cfg_path)?;
        if config.qformer_config.encoder_hidden_size != config.encoder_hidden_size {
            return Err(LoadError::config(
                &cfg_path,
                format!(
                    "qformer_config.encoder_hidden_size {} differs from encoder_hidden_size {}",
                    config.qformer_config.encoder_hidden_size, config.encoder_hidden_size
                ),
            )
            .into());
        }
        if let Some(c) = &config.context {
            c.qformer_config.validate(&cfg_path, "context.qformer_config")?;
            Fusion::validate(&c.fusion, config.qformer_config.hidden_size, &cfg_path)?;
            ContextSpec::parse(&c.spec).map_err(|e| LoadError::config(&cfg_path, format!("context.spec: {e}")))?;
            if c.qformer_config.hidden_size != config.qformer_config.hidden_size {
                return Err(LoadError::config(
                    &cfg_path,
                    "the two Q-formers must have the same hidden_size (they are fused)",
                )
                .into());
            }
        }
        let tokenizer = Tokenizer::from_dir(dir).map_err(|e| ModelError::Input(format!("{}: {e}", dir.display())))?;
        let ckpt = Checkpoint::open(dir)?;
        let root = VarBuilder::new(&ckpt, "");
        let (nq, hq, d) = (config.num_query_tokens, config.qformer_config.hidden_size, config.encoder_hidden_size);
        let eps = config.encoder_layer_norm_eps as f32;
        let m = config.modalities;
        let cur = Branch {
            queries: root.get("query_tokens", &[1, nq, hq])?,
            qformer: QFormer::load(config.qformer_config.clone(), &root.pp("qformer"))?,
            input: InputProj::load(&root.pp("input_proj"), &m, d, eps)?,
        };
        let subtitle_unk = root.get("subtitle_unk", &[m.subtitle_dim])?;
        let (ctx, fusion, ctx_subtitle_unk) = match &config.context {
            Some(c) => {
                let branch = Branch {
                    queries: root.get("context_query_tokens", &[1, nq, hq])?,
                    qformer: QFormer::load(c.qformer_config.clone(), &root.pp("context_qformer"))?,
                    input: InputProj::load(&root.pp("context_input_proj"), &m, d, eps)?,
                };
                let offsets = root.pp("context_offset_embeddings").get("weight", &[2 * c.max_offset + 1, d])?;
                let unk = root.get_opt("context_subtitle_unk", &[m.subtitle_dim])?;
                (Some((branch, offsets)), Some(Fusion::load(c.fusion.clone(), &root.pp("fusion"), hq)?), unk)
            }
            None => (None, None, None),
        };
        let e_opt = config.text_config.embed_dim();
        let language_projection = Linear::load(&root.pp("language_projection"), hq, e_opt, true)?;
        let opt = OptModel::load(config.text_config.clone(), &ckpt, None)?;
        Ok(AvblipModel {
            config,
            cur,
            ctx,
            fusion,
            subtitle_unk,
            ctx_subtitle_unk,
            language_projection,
            opt,
            tokenizer,
            _ckpt: ckpt,
        })
    }

    /// The context spec the model was trained with (`0` without a context branch).
    pub fn default_spec(&self) -> ContextSpec {
        match &self.config.context {
            Some(c) => ContextSpec::parse(&c.spec).expect("validated at load"),
            None => ContextSpec::parse("0").expect("valid"),
        }
    }

    /// True when the model can generate `task`.
    pub fn supports(&self, task: Task) -> bool {
        self.config.task == "multitask" || self.config.task == task.name()
    }

    /// The decoder prefix for clip `c`: `[text ; projected queries ; BOS ; task prompt]`.
    pub fn prefix(
        &self,
        video: &VideoFeatures,
        sidecar: Option<&Sidecar>,
        c: usize,
        spec: &ContextSpec,
        sources: &[TextSource],
        task: Task,
    ) -> Result<(Prefix, Stages, Vec<String>), ModelError> {
        let mut warnings = Vec::new();
        let clip = video
            .clips
            .get(c)
            .ok_or_else(|| ModelError::Input(format!("clip {c} is not in {}", video.path.display())))?;
        let clip = clip.as_ref().map_err(|e| ModelError::Input(e.to_string()))?;
        if !self.supports(task) {
            return Err(ModelError::Input(format!(
                "this model was trained for `{}`, not `{}`",
                self.config.task,
                task.name()
            )));
        }
        let (nq, hq) = (self.config.num_query_tokens, self.config.qformer_config.hidden_size);
        let d = self.config.encoder_hidden_size;
        let mut st = Stages::default();
        // Current clip.
        let (e_cur, s) = self.cur.input.encode(clip, self.subtitle_unk.as_slice());
        st.qformer_out = self.cur.qformer.forward(self.cur.queries.as_slice(), nq, &e_cur, s);
        st.e_cur = e_cur;
        // Long context.
        let z = match (&self.ctx, &self.fusion, spec.is_baseline()) {
            (Some((branch, offsets)), Some(fusion), false) => {
                let max_off = self.config.context.as_ref().expect("has context").max_offset as i64;
                let unk = self.ctx_subtitle_unk.as_ref().unwrap_or(&self.subtitle_unk).as_slice();
                let mut e_ctx = Vec::new();
                let mut rows = 0;
                for (j, o) in spec.clips(c, video.len()) {
                    match &video.clips[j] {
                        Ok(cj) => {
                            let (mut e, n) = branch.input.encode(cj, unk);
                            let row = (o.clamp(-max_off, max_off) + max_off) as usize;
                            let emb = &offsets.as_slice()[row * d..(row + 1) * d];
                            for r in 0..n {
                                ops::add_inplace(&mut e[r * d..(r + 1) * d], emb);
                            }
                            e_ctx.extend(e);
                            rows += n;
                            st.context_clips.push((j, o));
                        }
                        Err(e) => warnings.push(format!("context clip {j} left out: {}", e.msg)),
                    }
                }
                st.context_qformer_out = branch.qformer.forward(branch.queries.as_slice(), nq, &e_ctx, rows);
                st.e_ctx = e_ctx;
                st.fusion_out = fusion.forward(&st.qformer_out, &st.context_qformer_out, nq);
                st.fusion_out.clone()
            }
            (None, _, false) => {
                return Err(ModelError::Input(format!(
                    "context spec \"{spec}\" needs a model with a long-context branch; this one has none (use --context 0)"
                )));
            }
            (Some(_), _, true) => {
                return Err(ModelError::Input(format!(
                    "this model was trained with context \"{}\"; context spec 0 would drop its context branch",
                    self.default_spec()
                )));
            }
            _ => st.qformer_out.clone(),
        };
        let nz = z.len() / hq;
        st.projected = self.language_projection.forward(&z, nz);
        // Text conditioning: subtitle then description, joined by "\n", no BOS, first max_tokens.
        let ann = sidecar.and_then(|s| s.annotations.get(c));
        let mut parts = Vec::new();
        let mut wanted: Vec<TextSource> = sources.to_vec();
        wanted.sort();
        wanted.dedup();
        for src in wanted {
            let t = ann.and_then(|a| match src {
                TextSource::Subtitle => a.subtitle.as_deref(),
                TextSource::Description => a.description.as_deref(),
            });
            if let Some(t) = t.filter(|t| !t.is_empty()) {
                parts.push(t);
            }
        }
        let mut text_ids = if parts.is_empty() { Vec::new() } else { self.tokenizer.encode_plain(&parts.join("\n")) };
        let cap = self.config.text_conditioning.max_tokens;
        if text_ids.len() > cap {
            warnings.push(format!("clip {c}: conditioning text cut from {} to {cap} tokens", text_ids.len()));
            text_ids.truncate(cap);
        }
        let prompt = self.config.task_prompts.get(task.name()).map(String::as_str).unwrap_or("");
        let mut tail = vec![self.config.text_config.bos_token_id];
        if !prompt.is_empty() {
            tail.extend(self.tokenizer.encode_plain(prompt));
        }
        let mut embeds = self.opt.embed(&text_ids)?;
        embeds.extend_from_slice(&st.projected);
        embeds.extend(self.opt.embed(&tail)?);
        st.text_ids = text_ids;
        let prefix = Prefix::from_embeds(embeds, self.opt.embed_dim());
        Ok((prefix, st, warnings))
    }
}
