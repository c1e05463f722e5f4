//! BLIP-2 (`Blip2ForConditionalGeneration`) without its vision tower: given
//! the vision features (`image_embeds`, after the ViT's post-LayerNorm), run
//! the Q-former, `language_projection` and OPT (ARCH_SPEC §1.10–1.11).
//!
//! The OPT prefix is `[projected queries][BOS][prompt]`, as LAVIS and the HF
//! legacy path build it (HF 5 scatters the same vectors into `<image>`
//! placeholders before BOS: the same embeddings in the same places).
//! `vision_model.*` tensors are never touched, so their pages are never read.

use std::path::Path;

use avblip_loader::{Checkpoint, LoadError, VarBuilder, read_json};
use avblip_tensor::Buffer;
use serde::Deserialize;

use crate::generate::Prefix;
use crate::nn::Linear;
use crate::qformer::{QFormer, QFormerConfig};
use crate::{ModelError, OptConfig, OptModel};

#[derive(Clone, Debug, Deserialize)]
struct VisionConfig {
    #[serde(default = "d_vis")]
    hidden_size: usize,
}

fn d_vis() -> usize {
    1408
}

#[derive(Clone, Debug, Deserialize)]
struct Blip2Config {
    #[serde(default = "d_nq")]
    num_query_tokens: usize,
    qformer_config: serde_json::Value,
    text_config: OptConfig,
    #[serde(default)]
    vision_config: Option<VisionConfig>,
}

fn d_nq() -> usize {
    32
}

/// A loaded BLIP-2 checkpoint (Q-former + projection + OPT).
pub struct Blip2Model {
    queries: Buffer,
    nq: usize,
    /// The Q-former.
    pub qformer: QFormer,
    language_projection: Linear,
    /// The language model.
    pub opt: OptModel,
    _ckpt: Checkpoint,
}

/// Per-stage outputs of [`Blip2Model::prefix`].
pub struct Blip2Stages {
    /// `[nq, hq]`.
    pub qformer_out: Vec<f32>,
    /// `[nq, E]`.
    pub projected: Vec<f32>,
}

impl Blip2Model {
    /// Loads a `save_pretrained` directory of `Blip2ForConditionalGeneration`
    /// (transformers 4.x or 5.x).
    pub fn from_dir(dir: &Path) -> Result<Self, ModelError> {
        let cfg_path = dir.join("config.json");
        let cfg: Blip2Config = read_json(&cfg_path)?;
        let mut qcfg: QFormerConfig = serde_json::from_value(cfg.qformer_config.clone())
            .map_err(|e| LoadError::config(&cfg_path, format!("qformer_config: {e}")))?;
        if cfg.qformer_config.get("encoder_hidden_size").is_none() {
            // Blip2Config sets it from the vision tower's width.
            qcfg.encoder_hidden_size = cfg.vision_config.as_ref().map_or(1408, |v| v.hidden_size);
        }
        qcfg.validate(&cfg_path, "qformer_config")?;
        cfg.text_config.validate(&cfg_path)?;
        let ckpt = Checkpoint::open(dir)?;
        let root = VarBuilder::new(&ckpt, "");
        let hq = qcfg.hidden_size;
        let queries = root.get("query_tokens", &[1, cfg.num_query_tokens, hq])?;
        let qformer = QFormer::load(qcfg, &root.pp("qformer"))?;
        let opt = OptModel::load(cfg.text_config.clone(), &ckpt, None)?;
        let language_projection = Linear::load(&root.pp("language_projection"), hq, opt.embed_dim(), true)?;
        Ok(Blip2Model { queries, nq: cfg.num_query_tokens, qformer, language_projection, opt, _ckpt: ckpt })
    }

    /// Width the `image_embeds` must have.
    pub fn encoder_width(&self) -> usize {
        self.qformer.config.encoder_hidden_size
    }

    /// `[projected queries ; embed(prompt_ids)]` for `image_embeds` `[s, width]`;
    /// `prompt_ids` should start with BOS.
    pub fn prefix(
        &self,
        image_embeds: &[f32],
        s: usize,
        prompt_ids: &[u32],
    ) -> Result<(Prefix, Blip2Stages), ModelError> {
        let w = self.encoder_width();
        if s == 0 || image_embeds.len() != s * w {
            return Err(ModelError::Input(format!(
                "image_embeds must be [S ≥ 1, {w}], got {} values for S = {s}",
                image_embeds.len()
            )));
        }
        if let Some(i) = image_embeds.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!(
                "image_embeds has a non-finite value at row {}, column {}",
                i / w,
                i % w
            )));
        }
        let qformer_out = self.qformer.forward(self.queries.as_slice(), self.nq, image_embeds, s);
        let projected = self.language_projection.forward(&qformer_out, self.nq);
        let mut embeds = projected.clone();
        embeds.extend(self.opt.embed(prompt_ids)?);
        Ok((Prefix::from_embeds(embeds, self.opt.embed_dim()), Blip2Stages { qformer_out, projected }))
    }
}
