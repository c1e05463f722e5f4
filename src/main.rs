//! `avblip`: the command-line front end. `avblip --help` lists the commands.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use avblip_model::OptModel;
use avblip_model::generate::{GenerationConfig, Prefix, generate};
use avblip_tensor::ThreadPool;
use avblip_tokenizer::Tokenizer;
use clap::{Args, Parser, Subcommand};
use serde_json::json;

mod bench;
mod eval;
mod plan;
mod quantize;
mod score;

/// avblip: BLIP-2 / OPT inference on the CPU, token-exact with Hugging Face
/// transformers.
///
/// Models are directories written by transformers' `save_pretrained`
/// (config.json + safetensors + tokenizer files).
#[derive(Parser)]
#[command(name = "avblip", version, propagate_version = true)]
struct Cli {
    /// Worker threads (default: AVBLIP_NUM_THREADS, else the number of physical cores).
    #[arg(long, global = true, value_name = "T")]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Tokenize text with a model's tokenizer (GPT-2 byte-level BPE).
    ///
    /// DIR holds tokenizer.json, or vocab.json + merges.txt (+ tokenizer_config.json).
    /// BOS is prepended when the tokenizer config says so (OPT does); a directory
    /// with only vocab.json + merges.txt adds none (plain GPT-2).
    ///
    /// Example: avblip tokenize --tokenizer tests/fixtures/opt/tiny-preln --text "pick fish" --json
    Tokenize(TokenizeArgs),
    /// Generate text with an OPT model, greedy or beam search, as HF `generate`.
    ///
    /// Example:
    ///   avblip generate --model tests/fixtures/opt/tiny-preln --prompt "Hello" --num-beams 4 --json
    ///
    /// --json prints {"ids": [generated ids, prompt excluded, EOS included if produced],
    /// "text": decoded ids without special tokens}.
    Generate(GenerateArgs),
    /// Plan every clip of a video: micro-step actions and the confirmation sentence (AVBLIP models).
    ///
    /// Example:
    ///   avblip plan --actions-model A --confirm-model C --video V.safetensors --text V.json --context=-2,-1,0,+1,+2 --json
    ///
    /// --json prints JSON Lines, one object per clip: {"clip", "segment", "actions_text",
    /// "actions": [{"action", "object", "preposition", "place", "known"}], "confirmation",
    /// "warnings", "error"}. A clip that cannot be planned (bad features) gets an "error";
    /// the others are still planned, and the exit code is then non-zero.
    Plan(plan::PlanArgs),
    /// Score hypotheses against references as coco-caption does (PTB tokenization, BLEU-1..4 with
    /// 'closest' brevity penalty, corpus METEOR 1.5 `-l en -norm`).
    ///
    /// R.json maps each id to a list of reference strings; H.json maps the same ids to one
    /// hypothesis string. Ids missing from either side are an error that lists them.
    ///
    /// METEOR needs the resource file built from the pycocoevalcap 1.2 wheel (see --meteor-data);
    /// build it with `bash weights-tools/meteor_data.sh`, or pass --no-meteor for BLEU only.
    ///
    /// Example: avblip score --refs refs.json --hyps hyps.json --json
    Score(score::ScoreArgs),
    /// Convert a model directory's weight matrices to int8, int4, f16 or bf16 (packed, mmap-ready).
    ///
    /// Example: avblip quantize --model tests/fixtures/opt/tiny-preln --to int8 --out /tmp/tiny-int8
    ///
    /// int8 = one scale per output channel; int8-gG / int4-gG = one f16 scale per G weights
    /// (int4 needs in-features divisible by 32). Matrices whose width the group does not divide
    /// are kept as per-channel int8; lookup tables (positions) and vectors stay f32.
    Quantize(quantize::QuantizeArgs),
    /// Measure load time, prefill/decode tok/s, weight GB/s and peak RSS of an OPT decoder.
    ///
    /// Example: avblip bench --shape opt-2.7b --quant int8 --threads 2 --json
    ///
    /// Named shapes use random weights written once to the temp dir (--cache-dir) in the chosen
    /// format; a directory is benchmarked as stored. --json keys: kernel, load_s, prefill_tok_s,
    /// decode_tok_s, decode_gb_s, peak_rss_bytes, and more.
    Bench(bench::BenchArgs),
    /// The paper's evaluation: plan every clip of a dataset split, score both tasks (BLEU-2,
    /// METEOR), two-half protocol for choosing the epoch; prints a table like the paper's.
    ///
    /// Example: avblip eval --data /work/kitchen-data/full --split test --rows rows.json
    ///
    /// The evaluation videos are split into two halves (alternating in split order); for each
    /// task the checkpoint with the best BLEU-2 + METEOR on one half is scored on the other, and
    /// the two scores are averaged. Scores are printed ×100.
    Eval(eval::EvalArgs),
}

#[derive(Args)]
struct TokenizeArgs {
    /// Directory with the tokenizer files.
    #[arg(long, value_name = "DIR")]
    tokenizer: PathBuf,
    /// The text to encode.
    #[arg(long)]
    text: String,
    /// Print {"ids": [...]} instead of one id per space.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct GenerateArgs {
    /// Model directory (save_pretrained layout): an OPT model, or a BLIP-2 model with --features.
    #[arg(long, value_name = "DIR")]
    model: PathBuf,
    /// BLIP-2 only: safetensors file with `image_embeds` [S, vision width] (the vision tower's output).
    #[arg(long, value_name = "F.safetensors")]
    features: Option<PathBuf>,
    /// Prompt text, tokenized with the model directory's tokenizer (BOS added as its config says).
    #[arg(long, conflicts_with = "prompt_ids")]
    prompt: Option<String>,
    /// Prompt as comma-separated token ids, used as given (e.g. 2,31414,232).
    #[arg(long, value_name = "IDS", value_delimiter = ',')]
    prompt_ids: Option<Vec<u32>>,
    /// Tokens to generate at most.
    #[arg(long, default_value_t = 20, value_name = "N")]
    max_new_tokens: usize,
    /// EOS is blocked until this many tokens were generated.
    #[arg(long, default_value_t = 0, value_name = "N")]
    min_new_tokens: usize,
    /// Beams (1 = greedy).
    #[arg(long, default_value_t = 1, value_name = "K")]
    num_beams: usize,
    /// Beam score = sum of log-probs / length^A.
    #[arg(long, default_value_t = 1.0, value_name = "A")]
    length_penalty: f32,
    /// HF repetition penalty (1.0 = off).
    #[arg(long, default_value_t = 1.0, value_name = "P")]
    repetition_penalty: f32,
    /// End-of-sequence id; repeat for several (default: generation_config.json, then config.json).
    #[arg(long, value_name = "ID")]
    eos_token_id: Vec<u32>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let pool = ThreadPool::new(cli.threads.unwrap_or(0)).map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Tokenize(a) => tokenize(&a),
        Command::Generate(a) => pool.install(|| generate_cmd(&a)),
        Command::Plan(a) => pool.install(|| plan::run(&a)),
        Command::Score(a) => score::run(&a),
        Command::Quantize(a) => pool.install(|| quantize::run(&a)),
        Command::Bench(a) => pool.install(|| bench::run(&a)),
        Command::Eval(a) => pool.install(|| eval::run(&a)),
    }
}

fn tokenize(a: &TokenizeArgs) -> Result<()> {
    let tok = Tokenizer::from_dir(&a.tokenizer)?;
    let ids = tok.encode(&a.text);
    if a.json {
        println!("{}", json!({ "ids": ids }));
    } else {
        println!("{}", ids.iter().map(u32::to_string).collect::<Vec<_>>().join(" "));
    }
    Ok(())
}

/// EOS ids: the flag, else generation_config.json, else config.json.
fn eos_ids(dir: &Path, flag: &[u32], from_config: &[u32]) -> Result<Vec<u32>> {
    if !flag.is_empty() {
        return Ok(flag.to_vec());
    }
    let gen_path = dir.join("generation_config.json");
    if gen_path.is_file() {
        let v: serde_json::Value = avblip_loader::read_json(&gen_path)?;
        let ids = avblip_model::generate::ids_from_json(v.get("eos_token_id"));
        if !ids.is_empty() {
            return Ok(ids);
        }
    }
    Ok(from_config.to_vec())
}

/// The `model_type` of a model directory's config.json.
fn model_type(dir: &Path) -> Result<String> {
    if !dir.is_dir() {
        bail!("model directory {} does not exist", dir.display());
    }
    let path = dir.join("config.json");
    if !path.is_file() {
        bail!("{} has no config.json: not a save_pretrained model directory", dir.display());
    }
    let v: serde_json::Value = avblip_loader::read_json(&path)?;
    Ok(v.get("model_type").and_then(|t| t.as_str()).unwrap_or("opt").to_string())
}

fn generate_cmd(a: &GenerateArgs) -> Result<()> {
    match model_type(&a.model)?.as_str() {
        "opt" => {}
        "blip-2" => return blip2_generate(a),
        "avblip" => {
            bail!("{} is an AVBLIP model: use `avblip plan --model {0} --video V.safetensors`", a.model.display())
        }
        other => bail!(
            "{}: unsupported model_type \"{other}\" (supported: opt, blip-2; AVBLIP models run with `avblip plan`)",
            a.model.join("config.json").display()
        ),
    }
    if a.features.is_some() {
        bail!("--features is for BLIP-2 models; {} is an OPT model", a.model.display());
    }
    let (model, _ckpt) =
        OptModel::from_dir(&a.model).with_context(|| format!("loading model {}", a.model.display()))?;
    let tokenizer = match Tokenizer::from_dir(&a.model) {
        Ok(t) => Some(t),
        Err(e) if a.prompt.is_some() => return Err(e).context("--prompt needs the model directory's tokenizer"),
        Err(_) => None,
    };
    let ids = match (&a.prompt, &a.prompt_ids) {
        (Some(text), _) => tokenizer.as_ref().expect("checked").encode(text),
        (None, Some(ids)) => ids.clone(),
        (None, None) => bail!("give --prompt or --prompt-ids"),
    };
    let cfg = gen_config(a, eos_ids(&a.model, &a.eos_token_id, &model.config.eos_ids())?);
    if ids.len() + cfg.max_new_tokens > model.max_positions() {
        bail!(
            "prompt of {} tokens + --max-new-tokens {} exceeds the model's {} positions (max_position_embeddings in {})",
            ids.len(),
            cfg.max_new_tokens,
            model.max_positions(),
            a.model.join("config.json").display()
        );
    }
    let prefix = Prefix::from_ids(&model, &ids)?;
    let out = generate(&model, &prefix, &cfg, false)?;
    print_generated(&out.ids, tokenizer.as_ref(), a.json);
    Ok(())
}

fn gen_config(a: &GenerateArgs, eos_token_ids: Vec<u32>) -> GenerationConfig {
    GenerationConfig {
        max_new_tokens: a.max_new_tokens,
        min_new_tokens: a.min_new_tokens,
        num_beams: a.num_beams,
        length_penalty: a.length_penalty,
        repetition_penalty: a.repetition_penalty,
        eos_token_ids,
    }
}

fn print_generated(ids: &[u32], tokenizer: Option<&Tokenizer>, json: bool) {
    let text = tokenizer.map(|t| t.decode(ids, true));
    if json {
        println!("{}", json!({ "ids": ids, "text": text }));
    } else {
        match text {
            Some(t) => println!("{t}"),
            None => println!("{}", ids.iter().map(u32::to_string).collect::<Vec<_>>().join(" ")),
        }
    }
}

/// BLIP-2: Q-former over `image_embeds`, projection, then OPT with the prefix
/// `[queries][BOS][prompt]`.
fn blip2_generate(a: &GenerateArgs) -> Result<()> {
    use avblip_model::blip2::Blip2Model;
    let Some(fpath) = &a.features else {
        bail!("{} is a BLIP-2 model: give --features F.safetensors with `image_embeds` [S, width]", a.model.display())
    };
    let model =
        Blip2Model::from_dir(&a.model).with_context(|| format!("loading BLIP-2 model {}", a.model.display()))?;
    let tokenizer = Tokenizer::from_dir(&a.model).context("BLIP-2 needs the model directory's tokenizer")?;
    let file = avblip_loader::SafetensorsFile::open(fpath)?;
    let info = file.info("image_embeds").with_context(|| format!("{}: no tensor `image_embeds`", fpath.display()))?;
    let w = model.encoder_width();
    let s = match info.shape[..] {
        [s, d] | [1, s, d] if d == w => s,
        _ => bail!("{}: tensor `image_embeds` has shape {:?}, expected [S, {w}]", fpath.display(), info.shape),
    };
    let feats = file.f32("image_embeds").expect("present")?;
    let mut prompt_ids = match (&a.prompt, &a.prompt_ids) {
        (Some(p), _) => tokenizer.encode(p),
        (None, Some(ids)) => ids.clone(),
        (None, None) => Vec::new(),
    };
    let bos = model.opt.config.bos_token_id;
    if prompt_ids.first() != Some(&bos) {
        prompt_ids.insert(0, bos);
    }
    let (prefix, _) = model.prefix(feats.as_slice(), s, &prompt_ids)?;
    let cfg = gen_config(a, eos_ids(&a.model, &a.eos_token_id, &model.opt.config.eos_ids())?);
    if prefix.len + cfg.max_new_tokens > model.opt.max_positions() {
        bail!(
            "{} prefix positions + --max-new-tokens {} exceed the model's {} positions",
            prefix.len,
            cfg.max_new_tokens,
            model.opt.max_positions()
        );
    }
    let out = generate(&model.opt, &prefix, &cfg, false)?;
    print_generated(&out.ids, Some(&tokenizer), a.json);
    Ok(())
}
