//! `avblip plan`: plan every clip of a video — the micro-step action sequence
//! and the confirmation sentence the robot says before acting.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use avblip_model::actions::{Step, parse_actions};
use avblip_model::avblip::{AvblipModel, Task, TextSource};
use avblip_model::context::ContextSpec;
use avblip_model::features::{Sidecar, VideoFeatures};
use avblip_model::generate::{GenerationConfig, generate};
use clap::{Args, ValueEnum};
use serde::Serialize;

#[derive(Args)]
pub struct PlanArgs {
    /// Model directory that generates action sequences (with --confirm-model, or alone with --task actions).
    #[arg(long, value_name = "DIR", conflicts_with = "model")]
    pub actions_model: Option<PathBuf>,
    /// Model directory that generates confirmation sentences.
    #[arg(long, value_name = "DIR", requires = "actions_model")]
    pub confirm_model: Option<PathBuf>,
    /// One multitask model directory (task chosen by its task prompts) instead of the two above.
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Feature file of the video (one safetensors file, tensors clip.{i}.video/image/audio/subtitle).
    #[arg(long, value_name = "V.safetensors", required_unless_present = "demo")]
    pub video: Option<PathBuf>,
    /// Sidecar JSON (YouCook2 annotation style) with per-clip subtitle/description text.
    #[arg(long, value_name = "V.json")]
    pub text: Option<PathBuf>,
    /// Context spec as in the paper, e.g. 0, -1,0, *,0, -2,-1,0,+1,+2, *,0,* (default: what the model was trained with).
    #[arg(long, value_name = "SPEC", allow_hyphen_values = true)]
    pub context: Option<String>,
    /// Text conditioning: none, subtitle, description or subtitle,description (default: the model's config).
    #[arg(long, value_name = "SOURCES")]
    pub text_sources: Option<String>,
    /// Beams.
    #[arg(long, default_value_t = 5, value_name = "K")]
    pub num_beams: usize,
    /// Tokens to generate at most, per output.
    #[arg(long, default_value_t = 30, value_name = "N")]
    pub max_new_tokens: usize,
    /// JSON Lines: one object per clip.
    #[arg(long)]
    pub json: bool,
    /// Also print the sidecar's reference actions/sentence per clip and the video's BLEU-2 and
    /// METEOR (METEOR when its resources are installed: see `avblip score --help`).
    #[arg(long)]
    pub score: bool,
    /// Plan the shipped demo video with the shipped int8 models (demo/), with references and scores.
    #[arg(long)]
    pub demo: bool,
    /// What to generate per clip: both outputs, or only the action sequence or the confirmation.
    #[arg(long, value_enum, default_value_t = Tasks::Both)]
    pub task: Tasks,
}

/// `--task`: which outputs `plan` generates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Tasks {
    /// The action sequence and the confirmation sentence.
    Both,
    /// Only the micro-step action sequence.
    Actions,
    /// Only the confirmation sentence.
    Confirmation,
}

/// The shipped demo: models and a held-out video (see demo/README.md).
fn demo_dir() -> PathBuf {
    let here = PathBuf::from("demo");
    if here.join("README.md").is_file() { here } else { PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("demo") }
}

/// Fills in the demo's paths (explicit flags win).
fn apply_demo(a: &PlanArgs) -> Result<PlanArgs> {
    let d = demo_dir();
    let video = std::fs::read_dir(d.join("video"))
        .with_context(|| format!("the demo video folder {} is missing", d.join("video").display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .with_context(|| format!("no .safetensors in {}", d.join("video").display()))?;
    Ok(PlanArgs {
        actions_model: a.actions_model.clone().or_else(|| Some(d.join("actions-int8"))),
        confirm_model: a.confirm_model.clone().or_else(|| Some(d.join("confirm-int8"))),
        model: None,
        text: a.text.clone().or_else(|| Some(video.with_extension("json"))),
        video: a.video.clone().or(Some(video)),
        context: a.context.clone(),
        text_sources: a.text_sources.clone(),
        num_beams: a.num_beams,
        max_new_tokens: a.max_new_tokens,
        json: a.json,
        score: true,
        demo: false,
        task: a.task,
    })
}

/// One clip's plan, as printed with --json.
#[derive(Serialize)]
struct ClipPlan {
    clip: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    segment: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    actions_text: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    actions: Option<Vec<Step>>,
    /// The generated token ids (after the prefix's BOS, the stop token
    /// included when reached), for exact comparison with a reference.
    #[serde(skip_serializing_if = "Option::is_none")]
    actions_ids: Option<Vec<u32>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    confirmation: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    confirmation_ids: Option<Vec<u32>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reference_actions: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reference_confirmation: Option<String>,
    /// Wall time of this clip's generation (prefix and decoding, both tasks).
    seconds: f64,
    /// The part of `seconds` spent building prefixes: Q-former(s), fusion,
    /// projection and text embedding (the rest is the decoder: prefill and search).
    prefix_seconds: f64,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    warnings: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

fn parse_sources(s: &str) -> Result<Vec<TextSource>> {
    if s == "none" || s.is_empty() {
        return Ok(Vec::new());
    }
    s.split(',')
        .map(|t| match t.trim() {
            "subtitle" => Ok(TextSource::Subtitle),
            "description" => Ok(TextSource::Description),
            other => bail!(
                "--text-sources: unknown source `{other}` (use none, subtitle, description or subtitle,description)"
            ),
        })
        .collect()
}

/// What one model needs to plan a clip.
struct Job<'a> {
    model: &'a AvblipModel,
    spec: &'a ContextSpec,
    sources: &'a [TextSource],
    task: Task,
}

/// Generates one task's text (and its token ids) for clip `c`.
fn run_task(
    job: &Job<'_>,
    video: &VideoFeatures,
    sidecar: Option<&Sidecar>,
    c: usize,
    a: &PlanArgs,
    warnings: &mut Vec<String>,
    prefix_seconds: &mut f64,
) -> Result<(String, Vec<u32>)> {
    let model = job.model;
    let t0 = std::time::Instant::now();
    let (prefix, _stages, w) = model.prefix(video, sidecar, c, job.spec, job.sources, job.task)?;
    *prefix_seconds += t0.elapsed().as_secs_f64();
    warnings.extend(w);
    let mut eos = model.opt.config.eos_ids();
    if eos.is_empty() {
        eos = model.tokenizer.token_to_id("Ċ").into_iter().collect();
    }
    let cfg = GenerationConfig {
        max_new_tokens: a.max_new_tokens,
        num_beams: a.num_beams,
        eos_token_ids: eos,
        ..Default::default()
    };
    let out = generate(&model.opt, &prefix, &cfg, false)?;
    Ok((model.tokenizer.decode(&out.ids, true).trim().to_string(), out.ids))
}

pub fn run(a: &PlanArgs) -> Result<()> {
    if a.demo {
        return run(&apply_demo(a)?);
    }
    let Some(video_path) = &a.video else { bail!("give --video V.safetensors (the video's feature file)") };
    let (actions_model, confirm_model) = match (&a.model, &a.actions_model, &a.confirm_model) {
        (Some(m), None, None) => {
            let m = AvblipModel::from_dir(m).with_context(|| format!("loading model {}", m.display()))?;
            (m, None)
        }
        (None, Some(am), Some(cm)) => (
            AvblipModel::from_dir(am).with_context(|| format!("loading actions model {}", am.display()))?,
            Some(AvblipModel::from_dir(cm).with_context(|| format!("loading confirmation model {}", cm.display()))?),
        ),
        (None, Some(am), None) if a.task == Tasks::Actions => {
            (AvblipModel::from_dir(am).with_context(|| format!("loading actions model {}", am.display()))?, None)
        }
        _ => bail!(
            "give --actions-model A --confirm-model C, --model M (a multitask model), or --actions-model A --task actions"
        ),
    };
    let confirm = confirm_model.as_ref().unwrap_or(&actions_model);
    let (want_actions, want_confirm) = (a.task != Tasks::Confirmation, a.task != Tasks::Actions);
    if want_actions && !actions_model.supports(Task::Actions) {
        bail!("the actions model was trained for `{}`", actions_model.config.task);
    }
    if want_confirm && !confirm.supports(Task::Confirmation) {
        bail!("the confirmation model was trained for `{}`", confirm.config.task);
    }
    let sidecar = match &a.text {
        Some(p) => Some(Sidecar::open(p)?),
        None => None,
    };
    let video = VideoFeatures::open(video_path, &actions_model.config.modalities)?;
    if let Some(cm) = &confirm_model
        && cm.config.modalities != actions_model.config.modalities
    {
        bail!(
            "the two models expect different feature widths ({:?} vs {:?})",
            actions_model.config.modalities,
            cm.config.modalities
        );
    }
    if let Some(s) = &sidecar
        && !s.annotations.is_empty()
        && s.annotations.len() != video.len()
    {
        eprintln!(
            "warning: {} has {} annotations for {} clips",
            a.text.as_ref().expect("set").display(),
            s.annotations.len(),
            video.len()
        );
    }
    let specs: Vec<ContextSpec> = [&actions_model, confirm]
        .iter()
        .map(|m| match &a.context {
            Some(s) => ContextSpec::parse(s).map_err(anyhow::Error::from),
            None => Ok(m.default_spec()),
        })
        .collect::<Result<_>>()?;
    let sources: Vec<Vec<TextSource>> = [&actions_model, confirm]
        .iter()
        .map(|m| match &a.text_sources {
            Some(s) => parse_sources(s),
            None => Ok(m.config.text_conditioning.sources.clone()),
        })
        .collect::<Result<_>>()?;
    let bar = if video.len() > 1 {
        indicatif::ProgressBar::new(video.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} planning clip {pos}/{len} {wide_bar} {elapsed}")
            .expect("valid template"),
    );
    let mut failed = 0;
    let mut plans = Vec::new();
    let stdout = std::io::stdout();
    for c in 0..video.len() {
        let ann = sidecar.as_ref().and_then(|s| s.annotations.get(c));
        let mut plan = ClipPlan {
            clip: c,
            segment: ann.and_then(|x| x.segment),
            actions_text: None,
            actions: None,
            actions_ids: None,
            confirmation: None,
            confirmation_ids: None,
            reference_actions: ann.filter(|_| a.score).and_then(|x| x.actions.clone()),
            reference_confirmation: ann.filter(|_| a.score).and_then(|x| x.sentence.clone()),
            seconds: 0.0,
            prefix_seconds: 0.0,
            warnings: Vec::new(),
            error: None,
        };
        let sc = sidecar.as_ref();
        let act_job = Job { model: &actions_model, spec: &specs[0], sources: &sources[0], task: Task::Actions };
        let conf_job = Job { model: confirm, spec: &specs[1], sources: &sources[1], task: Task::Confirmation };
        let t0 = std::time::Instant::now();
        let result = (|| {
            let acts = if want_actions {
                Some(run_task(&act_job, &video, sc, c, a, &mut plan.warnings, &mut plan.prefix_seconds)?)
            } else {
                None
            };
            let conf = if want_confirm {
                Some(run_task(&conf_job, &video, sc, c, a, &mut plan.warnings, &mut plan.prefix_seconds)?)
            } else {
                None
            };
            anyhow::Ok((acts, conf))
        })();
        plan.seconds = t0.elapsed().as_secs_f64();
        match result {
            Ok((acts, conf)) => {
                if let Some((acts, ids)) = acts {
                    plan.actions = Some(parse_actions(&acts));
                    plan.actions_text = Some(acts);
                    plan.actions_ids = Some(ids);
                }
                if let Some((conf, ids)) = conf {
                    plan.confirmation = Some(conf);
                    plan.confirmation_ids = Some(ids);
                }
            }
            Err(e) => {
                failed += 1;
                plan.error = Some(format!("{e:#}"));
            }
        }
        bar.suspend(|| print_plan(&mut stdout.lock(), &plan, a.json)).context("writing the plan")?;
        bar.inc(1);
        plans.push(plan);
    }
    bar.finish_and_clear();
    if a.score {
        print_scores(&plans, a.json)?;
    }
    if failed > 0 {
        bail!("{failed} of {} clips could not be planned (see their \"error\")", video.len());
    }
    Ok(())
}

/// BLEU-2 and METEOR of the video's clips against the sidecar references.
fn print_scores(plans: &[ClipPlan], json: bool) -> Result<()> {
    use avblip_eval::meteor::resources::MeteorResources;
    let meteor = MeteorResources::load(&MeteorResources::locate(None)).ok().map(avblip_eval::meteor::Meteor::new);
    let mut out = serde_json::Map::new();
    for (task, hyp, reference) in [
        (
            "actions",
            (|p: &ClipPlan| p.actions_text.clone()) as fn(&ClipPlan) -> Option<String>,
            (|p: &ClipPlan| p.reference_actions.clone()) as fn(&ClipPlan) -> Option<String>,
        ),
        ("confirmation", |p: &ClipPlan| p.confirmation.clone(), |p: &ClipPlan| p.reference_confirmation.clone()),
    ] {
        let pairs: Vec<(String, String, String)> =
            plans.iter().filter_map(|p| Some((p.clip.to_string(), hyp(p)?, reference(p)?))).collect();
        if pairs.is_empty() {
            continue;
        }
        let refs: Vec<(String, Vec<String>)> = pairs.iter().map(|(k, _, r)| (k.clone(), vec![r.clone()])).collect();
        let hyps: Vec<(String, String)> = pairs.iter().map(|(k, h, _)| (k.clone(), h.clone())).collect();
        let rep = avblip_eval::score_corpus(&refs, &hyps, meteor.as_ref())?;
        out.insert(format!("{task}_bleu2"), serde_json::json!(rep.bleu[1]));
        out.insert(format!("{task}_meteor"), serde_json::json!(rep.meteor));
        if !json {
            let m = rep
                .meteor
                .map_or("n/a (METEOR resources not installed: bash weights-tools/meteor_data.sh)".to_string(), |m| {
                    format!("{m:.3}")
                });
            println!("video {task}: BLEU-2 {:.3}, METEOR {m}  ({} clips)", rep.bleu[1], pairs.len());
        }
    }
    if json {
        println!("{}", serde_json::json!({ "video_scores": out }));
    }
    Ok(())
}

fn print_plan(out: &mut impl Write, p: &ClipPlan, json: bool) -> std::io::Result<()> {
    if json {
        writeln!(out, "{}", serde_json::to_string(p).expect("serializable"))?;
    } else {
        match p.segment {
            Some([s, e]) => writeln!(out, "clip {} [{s:.1}–{e:.1} s]", p.clip)?,
            None => writeln!(out, "clip {}", p.clip)?,
        }
        if let Some(err) = &p.error {
            writeln!(out, "  error: {err}")?;
        }
        if let Some(steps) = &p.actions {
            writeln!(out, "  actions: {}", p.actions_text.as_deref().unwrap_or(""))?;
            for (i, s) in steps.iter().enumerate() {
                let place = match (&s.preposition, &s.place) {
                    (Some(pr), Some(pl)) => format!(" {pr} {pl}"),
                    _ => String::new(),
                };
                let mark = if s.known { "" } else { "  (not one of the 12 primitives)" };
                writeln!(out, "    {}. {} {}{place}{mark}", i + 1, s.action, s.object)?;
            }
        }
        if let Some(r) = &p.reference_actions {
            writeln!(out, "  reference actions: {r}")?;
        }
        if let Some(c) = &p.confirmation {
            writeln!(out, "  says: \"{c}\"")?;
        }
        if let Some(r) = &p.reference_confirmation {
            writeln!(out, "  reference: \"{r}\"")?;
        }
        for w in &p.warnings {
            writeln!(out, "  warning: {w}")?;
        }
    }
    out.flush()
}
