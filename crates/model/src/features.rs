//! Per-video feature files and their YouCook2-style sidecar JSON
//! (docs/avblip-format.md).

use std::path::{Path, PathBuf};

use avblip_loader::{LoadError, SafetensorsFile};
use serde::Deserialize;

/// Feature widths a model expects.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
pub struct Modalities {
    /// Omnivore video features.
    pub video_dim: usize,
    /// CLIP image features (concatenated to video on the feature axis).
    pub image_dim: usize,
    /// AST audio features.
    pub audio_dim: usize,
    /// GloVe subtitle word vectors.
    pub subtitle_dim: usize,
}

/// One clip's features, checked against the model's widths.
#[derive(Clone, Debug)]
pub struct ClipFeatures {
    /// `[tv, video_dim + image_dim]`: video and image concatenated per frame.
    pub visual: Vec<f32>,
    /// Video frames.
    pub tv: usize,
    /// `[ta, audio_dim]`.
    pub audio: Vec<f32>,
    /// Audio frames (may be 0).
    pub ta: usize,
    /// `[tg, subtitle_dim]`.
    pub subtitle: Vec<f32>,
    /// Subtitle words (0 → the model's `subtitle_unk`).
    pub tg: usize,
}

/// A clip that cannot be used, and why (names the clip and tensor).
#[derive(Clone, Debug, thiserror::Error)]
#[error("clip {clip}: {msg}")]
pub struct ClipError {
    /// Clip index.
    pub clip: usize,
    /// What is wrong, naming the tensor.
    pub msg: String,
}

/// All clips of one video file; bad clips are kept as errors so the others can
/// still be planned.
pub struct VideoFeatures {
    /// The file.
    pub path: PathBuf,
    /// One entry per clip.
    pub clips: Vec<Result<ClipFeatures, ClipError>>,
}

impl VideoFeatures {
    /// Reads `path` and checks every clip against `m`.
    pub fn open(path: &Path, m: &Modalities) -> Result<Self, LoadError> {
        let file = SafetensorsFile::open(path)?;
        let n = clip_count(&file)?;
        let clips = (0..n).map(|c| read_clip(&file, c, m)).collect();
        Ok(VideoFeatures { path: path.to_path_buf(), clips })
    }

    /// Number of clips.
    pub fn len(&self) -> usize {
        self.clips.len()
    }

    /// True when the file has no clips.
    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }
}

/// `num_clips` from the metadata, else one more than the largest `clip.{i}.video`.
fn clip_count(file: &SafetensorsFile) -> Result<usize, LoadError> {
    if let Some(v) = file.metadata().get("num_clips") {
        return v.trim().parse().map_err(|_| LoadError::Corrupt {
            path: file.path().to_path_buf(),
            msg: format!("__metadata__ num_clips is \"{v}\", not a number"),
        });
    }
    let n = file
        .names()
        .filter_map(|name| name.strip_prefix("clip.")?.split('.').next()?.parse::<usize>().ok())
        .max()
        .map_or(0, |m| m + 1);
    if n == 0 {
        return Err(LoadError::Corrupt {
            path: file.path().to_path_buf(),
            msg: "no clip.{i}.video tensors (see docs/avblip-format.md for the feature file layout)".into(),
        });
    }
    Ok(n)
}

/// Reads `clip.{c}.{what}` as `[t, dim]`; `None` when absent.
fn read(file: &SafetensorsFile, c: usize, what: &str, dim: usize) -> Result<Option<(Vec<f32>, usize)>, ClipError> {
    let name = format!("clip.{c}.{what}");
    let err = |msg: String| ClipError { clip: c, msg };
    let Some(info) = file.info(&name) else { return Ok(None) };
    let shape = info.shape.clone();
    let t = match shape[..] {
        [t, d] if d == dim => t,
        [0] => 0,
        _ => return Err(err(format!("tensor `{name}` has shape {shape:?}, expected [frames, {dim}]"))),
    };
    let data = file.f32(&name).expect("present").map_err(|e| err(e.to_string()))?.as_slice().to_vec();
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(err(format!(
            "tensor `{name}` has a non-finite value ({}) at frame {}, feature {}",
            data[i],
            i / dim.max(1),
            i % dim.max(1)
        )));
    }
    Ok(Some((data, t)))
}

fn read_clip(file: &SafetensorsFile, c: usize, m: &Modalities) -> Result<ClipFeatures, ClipError> {
    let err = |msg: String| ClipError { clip: c, msg };
    let (video, tv) =
        read(file, c, "video", m.video_dim)?.ok_or_else(|| err(format!("tensor `clip.{c}.video` is missing")))?;
    if tv == 0 {
        return Err(err(format!("tensor `clip.{c}.video` has zero frames")));
    }
    let (image, ti) =
        read(file, c, "image", m.image_dim)?.ok_or_else(|| err(format!("tensor `clip.{c}.image` is missing")))?;
    if ti != tv {
        return Err(err(format!(
            "tensor `clip.{c}.image` has {ti} frames but `clip.{c}.video` has {tv}; they are concatenated per frame"
        )));
    }
    let w = m.video_dim + m.image_dim;
    let mut visual = Vec::with_capacity(tv * w);
    for f in 0..tv {
        visual.extend_from_slice(&video[f * m.video_dim..(f + 1) * m.video_dim]);
        visual.extend_from_slice(&image[f * m.image_dim..(f + 1) * m.image_dim]);
    }
    let (audio, ta) = read(file, c, "audio", m.audio_dim)?.unwrap_or_default();
    let (subtitle, tg) = read(file, c, "subtitle", m.subtitle_dim)?.unwrap_or_default();
    Ok(ClipFeatures { visual, tv, audio, ta, subtitle, tg })
}

/// The sidecar JSON: YouCook2 annotation style.
#[derive(Clone, Debug, Default, Deserialize)]
pub struct Sidecar {
    /// Video id.
    #[serde(default)]
    pub video_id: String,
    /// Duration in seconds.
    #[serde(default)]
    pub duration: Option<f64>,
    /// One per clip.
    #[serde(default)]
    pub annotations: Vec<Annotation>,
}

/// One clip's annotation.
#[derive(Clone, Debug, Default, Deserialize)]
pub struct Annotation {
    /// Clip id.
    #[serde(default)]
    pub id: Option<usize>,
    /// `[start, end]` in seconds.
    #[serde(default)]
    pub segment: Option<[f64; 2]>,
    /// Subtitle text (input).
    #[serde(default)]
    pub subtitle: Option<String>,
    /// Video description, e.g. from VideoLLaMA3 (input).
    #[serde(default)]
    pub description: Option<String>,
    /// Reference action sequence.
    #[serde(default)]
    pub actions: Option<String>,
    /// Reference confirmation sentence.
    #[serde(default)]
    pub sentence: Option<String>,
}

impl Sidecar {
    /// Reads a sidecar, naming the file in errors.
    pub fn open(path: &Path) -> Result<Self, LoadError> {
        avblip_loader::read_json(path)
    }
}
