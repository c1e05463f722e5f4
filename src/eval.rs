//! `avblip eval`: the paper's evaluation protocol. Plan every clip of a
//! dataset split, score both tasks with coco-caption BLEU-2 and METEOR, and
//! apply the two-half protocol: the evaluation videos are split into two
//! halves; the checkpoint (epoch) with the best BLEU-2 + METEOR on one half is
//! scored on the other, and the two scores are averaged.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use avblip_eval::meteor::Meteor;
use avblip_eval::meteor::resources::MeteorResources;
use avblip_model::avblip::{AvblipModel, Task, TextSource};
use avblip_model::context::ContextSpec;
use avblip_model::features::{Sidecar, VideoFeatures};
use avblip_model::generate::{GenerationConfig, generate};
use clap::Args;
use serde::Deserialize;
use serde_json::json;

#[derive(Args)]
pub struct EvalArgs {
    /// Dataset directory: splits.json plus {video_id}.safetensors and {video_id}.json per video.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Split to evaluate.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Rows to evaluate: a JSON list of {"label", "actions_models": [epoch dirs], "confirm_models": [epoch dirs],
    /// "context": SPEC (optional), "text_sources": "none|subtitle|description|subtitle,description" (optional)}.
    #[arg(long, value_name = "ROWS.json")]
    pub rows: PathBuf,
    /// Beams.
    #[arg(long, default_value_t = 5, value_name = "K")]
    pub num_beams: usize,
    /// Tokens to generate at most.
    #[arg(long, default_value_t = 30, value_name = "N")]
    pub max_new_tokens: usize,
    /// METEOR resources (see `avblip score --help`).
    #[arg(long, value_name = "PATH")]
    pub meteor_data: Option<PathBuf>,
    /// BLEU only.
    #[arg(long)]
    pub no_meteor: bool,
    /// Print JSON instead of the Markdown table.
    #[arg(long)]
    pub json: bool,
}

/// (BLEU-2, METEOR) on half A and on half B.
type HalfScores = ((f64, f64), (f64, f64));

#[derive(Deserialize)]
struct Row {
    label: String,
    actions_models: Vec<PathBuf>,
    confirm_models: Vec<PathBuf>,
    #[serde(default)]
    context: Option<String>,
    #[serde(default)]
    text_sources: Option<String>,
}

#[derive(Deserialize)]
struct Splits {
    #[serde(flatten)]
    splits: std::collections::BTreeMap<String, Vec<String>>,
}

struct Clip {
    id: String,
    video: usize,
    clip: usize,
}

fn sources(s: &Option<String>, model: &AvblipModel) -> Result<Vec<TextSource>> {
    let Some(s) = s else { return Ok(model.config.text_conditioning.sources.clone()) };
    if s == "none" {
        return Ok(vec![]);
    }
    s.split(',')
        .map(|t| match t.trim() {
            "subtitle" => Ok(TextSource::Subtitle),
            "description" => Ok(TextSource::Description),
            o => bail!("unknown text source `{o}`"),
        })
        .collect()
}

/// Generates `task` for every clip with one checkpoint: id → text.
fn predict(
    dir: &Path,
    task: Task,
    row: &Row,
    videos: &[(VideoFeatures, Sidecar)],
    clips: &[Clip],
    a: &EvalArgs,
) -> Result<Vec<(String, String)>> {
    let model = AvblipModel::from_dir(dir).with_context(|| format!("loading {}", dir.display()))?;
    let spec = match &row.context {
        Some(s) => ContextSpec::parse(s)?,
        None => model.default_spec(),
    };
    let src = sources(&row.text_sources, &model)?;
    let eos = model.opt.config.eos_ids();
    let cfg = GenerationConfig {
        max_new_tokens: a.max_new_tokens,
        num_beams: a.num_beams,
        eos_token_ids: eos,
        ..Default::default()
    };
    clips
        .iter()
        .map(|c| {
            let (v, s) = &videos[c.video];
            let (prefix, _, _) = model
                .prefix(v, Some(s), c.clip, &spec, &src, task)
                .with_context(|| format!("{} clip {}", c.id, c.clip))?;
            let out = generate(&model.opt, &prefix, &cfg, false)?;
            Ok((c.id.clone(), model.tokenizer.decode(&out.ids, true).trim().to_string()))
        })
        .collect()
}

/// BLEU-2 and METEOR of `hyps` on the clips selected by `keep`.
fn score(
    refs: &[(String, Vec<String>)],
    hyps: &[(String, String)],
    keep: &dyn Fn(usize) -> bool,
    meteor: Option<&Meteor>,
) -> Result<(f64, f64)> {
    let r: Vec<_> = refs.iter().enumerate().filter(|(i, _)| keep(*i)).map(|(_, x)| x.clone()).collect();
    let h: Vec<_> = hyps.iter().enumerate().filter(|(i, _)| keep(*i)).map(|(_, x)| x.clone()).collect();
    let rep = avblip_eval::score_corpus(&r, &h, meteor)?;
    Ok((rep.bleu[1], rep.meteor.unwrap_or(f64::NAN)))
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let splits: Splits = avblip_loader::read_json(&a.data.join("splits.json"))?;
    let Some(ids) = splits.splits.get(&a.split) else {
        bail!(
            "{}: no split `{}` (have: {:?})",
            a.data.join("splits.json").display(),
            a.split,
            splits.splits.keys().collect::<Vec<_>>()
        )
    };
    let rows: Vec<Row> = avblip_loader::read_json(&a.rows)?;
    if rows.is_empty() {
        bail!("{}: no rows", a.rows.display());
    }
    let meteor = if a.no_meteor {
        None
    } else {
        let p = MeteorResources::locate(a.meteor_data.as_deref());
        Some(Meteor::new(
            MeteorResources::load(&p)
                .with_context(|| format!("METEOR resources {} (see avblip score --help)", p.display()))?,
        ))
    };
    // Videos and clips; references from the sidecars.
    let first = AvblipModel::from_dir(&rows[0].actions_models[0])?;
    let mut videos = Vec::new();
    let mut clips = Vec::new();
    let (mut act_refs, mut conf_refs) = (Vec::new(), Vec::new());
    for (vi, id) in ids.iter().enumerate() {
        let v = VideoFeatures::open(&a.data.join(format!("{id}.safetensors")), &first.config.modalities)?;
        let s = Sidecar::open(&a.data.join(format!("{id}.json")))?;
        for c in 0..v.len() {
            let ann = s.annotations.get(c);
            let key = format!("{id}#{c}");
            act_refs.push((key.clone(), vec![ann.and_then(|x| x.actions.clone()).unwrap_or_default()]));
            conf_refs.push((key.clone(), vec![ann.and_then(|x| x.sentence.clone()).unwrap_or_default()]));
            clips.push(Clip { id: key, video: vi, clip: c });
        }
        videos.push((v, s));
    }
    drop(first);
    // Halves by video: even-indexed videos form half A, odd ones half B.
    let half_a = |i: usize| clips[i].video % 2 == 0;
    let half_b = |i: usize| clips[i].video % 2 == 1;
    let mut table = Vec::new();
    for row in &rows {
        let mut cells = Vec::new();
        for (task, dirs, refs) in
            [(Task::Actions, &row.actions_models, &act_refs), (Task::Confirmation, &row.confirm_models, &conf_refs)]
        {
            let mut per_epoch = Vec::new();
            for d in dirs {
                eprintln!("[{}] {} {}", row.label, task.name(), d.display());
                let hyps = predict(d, task, row, &videos, &clips, a)?;
                per_epoch.push((
                    score(refs, &hyps, &half_a, meteor.as_ref())?,
                    score(refs, &hyps, &half_b, meteor.as_ref())?,
                ));
            }
            let pick = |f: &dyn Fn(&HalfScores) -> (f64, f64)| {
                per_epoch
                    .iter()
                    .map(f)
                    .enumerate()
                    .fold((0, f64::NEG_INFINITY), |best, (i, (b, m))| {
                        let s = b + if m.is_nan() { 0.0 } else { m };
                        if s > best.1 { (i, s) } else { best }
                    })
                    .0
            };
            let on_a = pick(&|e| e.0); // chosen on A, scored on B
            let on_b = pick(&|e| e.1); // chosen on B, scored on A
            let (b1, m1) = per_epoch[on_a].1;
            let (b2, m2) = per_epoch[on_b].0;
            cells.push(json!({"bleu2": (b1 + b2) / 2.0, "meteor": (m1 + m2) / 2.0, "epochs_chosen": [on_a, on_b]}));
        }
        table.push(json!({"label": row.label, "context": row.context, "text_sources": row.text_sources, "actions": cells[0], "confirmation": cells[1]}));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&table)?);
    } else {
        println!(
            "| model | context | text | action BLEU-2 | action METEOR | confirmation BLEU-2 | confirmation METEOR |"
        );
        println!("|---|---|---|---|---|---|---|");
        for r in &table {
            let f = |v: &serde_json::Value| v.as_f64().map_or("–".to_string(), |x| format!("{:.1}", 100.0 * x));
            println!(
                "| {} | {} | {} | {} | {} | {} | {} |",
                r["label"].as_str().unwrap_or(""),
                r["context"].as_str().unwrap_or("(trained)"),
                r["text_sources"].as_str().unwrap_or("(trained)"),
                f(&r["actions"]["bleu2"]),
                f(&r["actions"]["meteor"]),
                f(&r["confirmation"]["bleu2"]),
                f(&r["confirmation"]["meteor"])
            );
        }
    }
    Ok(())
}
