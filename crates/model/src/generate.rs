//! Greedy and beam search with Hugging Face `generate` semantics
//! (transformers 5 `GenerationMixin._sample` / `_beam_search`; ARCH_SPEC
//! §4.2–4.4), ported literally so the same tokens come out.
//!
//! Beam search, per step (K beams):
//! 1. `log_softmax` of each running beam's logits, then the processors
//!    (repetition penalty, min length), plus the beam's running score;
//! 2. the top `2K` of all `K·V` candidates (`max(2, 1 + n_eos)·K`);
//! 3. the next running beams: the best K candidates that did not stop
//!    (EOS, or max length reached);
//! 4. finished hypotheses: candidates among the top K ranks that stopped are
//!    merged with the finished ones, scored `sum_logprobs / T^α` with `T` the
//!    generated length including the EOS token;
//! 5. stop when every candidate stopped, or when K hypotheses are finished and
//!    the best running beam, normalized by the current length, cannot beat
//!    the worst of them (`early_stopping = False`).
//!
//! All K beams go through the model in one batched forward per step, with the
//! KV cache reordered by beam origin.

use avblip_tensor::ops;

use crate::{ModelError, OptModel};

/// Decoding settings (HF `GenerationConfig` names).
#[derive(Clone, Debug)]
pub struct GenerationConfig {
    /// Tokens to generate at most.
    pub max_new_tokens: usize,
    /// EOS cannot be chosen before this many tokens.
    pub min_new_tokens: usize,
    /// 1 = greedy.
    pub num_beams: usize,
    /// `α` in `score / T^α` (beam search only).
    pub length_penalty: f32,
    /// 1.0 = off; HF's `RepetitionPenaltyLogitsProcessor` otherwise.
    pub repetition_penalty: f32,
    /// Tokens that end a sequence.
    pub eos_token_ids: Vec<u32>,
}

impl Default for GenerationConfig {
    fn default() -> Self {
        GenerationConfig {
            max_new_tokens: 20,
            min_new_tokens: 0,
            num_beams: 1,
            length_penalty: 1.0,
            repetition_penalty: 1.0,
            eos_token_ids: vec![2],
        }
    }
}

/// What the decoder is conditioned on.
#[derive(Clone, Debug)]
pub struct Prefix {
    /// `[len, embed_dim]`: everything before the first generated token.
    pub embeds: Vec<f32>,
    /// Positions in `embeds`.
    pub len: usize,
    /// The part of the prefix HF would see as `input_ids` (the prompt): the
    /// repetition penalty looks at it, and lengths are counted after it. Empty
    /// when the prefix is given only as embeddings (`inputs_embeds`).
    pub prompt_ids: Vec<u32>,
}

impl Prefix {
    /// A prefix of token ids (`generate(input_ids=…)`).
    pub fn from_ids(model: &OptModel, ids: &[u32]) -> Result<Self, ModelError> {
        Ok(Prefix { embeds: model.embed(ids)?, len: ids.len(), prompt_ids: ids.to_vec() })
    }

    /// A prefix of embeddings only (`generate(inputs_embeds=…)`).
    pub fn from_embeds(embeds: Vec<f32>, embed_dim: usize) -> Self {
        let len = embeds.len().checked_div(embed_dim).unwrap_or(0);
        Prefix { embeds, len, prompt_ids: Vec::new() }
    }
}

/// The result of [`generate`].
#[derive(Clone, Debug, Default)]
pub struct GenerateOutput {
    /// Generated ids (prompt excluded, EOS included when produced).
    pub ids: Vec<u32>,
    /// Greedy only, when asked for: the raw logits behind each token.
    pub step_logits: Vec<Vec<f32>>,
    /// Beam search: the returned hypothesis' normalized score.
    pub score: Option<f32>,
}

/// Reads EOS ids from a JSON number or list.
pub fn ids_from_json(v: Option<&serde_json::Value>) -> Vec<u32> {
    match v {
        Some(serde_json::Value::Number(n)) => n.as_u64().map(|x| vec![x as u32]).unwrap_or_default(),
        Some(serde_json::Value::Array(a)) => a.iter().filter_map(|x| x.as_u64()).map(|x| x as u32).collect(),
        _ => Vec::new(),
    }
}

/// Generates from `prefix`: greedy when `cfg.num_beams == 1`, else beam
/// search. Runs in the current rayon pool.
pub fn generate(
    model: &OptModel,
    prefix: &Prefix,
    cfg: &GenerationConfig,
    record_logits: bool,
) -> Result<GenerateOutput, ModelError> {
    // Other workers keep polling between the steps, not only within them (see `busy_workers`).
    avblip_tensor::busy_workers(|| generate_inner(model, prefix, cfg, record_logits))
}

fn generate_inner(
    model: &OptModel,
    prefix: &Prefix,
    cfg: &GenerationConfig,
    record_logits: bool,
) -> Result<GenerateOutput, ModelError> {
    let e = model.embed_dim();
    if prefix.len == 0 {
        return Err(ModelError::Input("empty prompt: give at least one token or embedding".into()));
    }
    if prefix.embeds.len() != prefix.len * e {
        return Err(ModelError::Input(format!(
            "prefix embeddings have {} values, expected {}×{e}",
            prefix.embeds.len(),
            prefix.len
        )));
    }
    if cfg.num_beams == 0 {
        return Err(ModelError::Input("num_beams must be at least 1".into()));
    }
    let need = prefix.len + cfg.max_new_tokens;
    if need > model.max_positions() {
        return Err(ModelError::TooLong { positions: need, max: model.max_positions() });
    }
    if cfg.max_new_tokens == 0 {
        return Ok(GenerateOutput::default());
    }
    if cfg.num_beams == 1 { greedy(model, prefix, cfg, record_logits) } else { beam_search(model, prefix, cfg) }
}

/// HF `RepetitionPenaltyLogitsProcessor` then `MinLength`/`MinNewTokens`.
fn process(scores: &mut [f32], seq: &[u32], generated: usize, cfg: &GenerationConfig) {
    if cfg.repetition_penalty != 1.0 {
        let mut seen = std::collections::HashSet::new();
        for &id in seq {
            if seen.insert(id)
                && let Some(s) = scores.get_mut(id as usize)
            {
                *s = if *s < 0.0 { *s * cfg.repetition_penalty } else { *s / cfg.repetition_penalty };
            }
        }
    }
    if generated < cfg.min_new_tokens {
        for &eos in &cfg.eos_token_ids {
            if let Some(s) = scores.get_mut(eos as usize) {
                *s = f32::NEG_INFINITY;
            }
        }
    }
}

/// Index of the largest value, the first one on ties (`torch.argmax`).
fn argmax(x: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in x.iter().enumerate() {
        if v > x[best] {
            best = i;
        }
    }
    best
}

fn check_finite(logits: &[f32], step: usize) -> Result<(), ModelError> {
    if logits.iter().all(|v| v.is_finite()) { Ok(()) } else { Err(ModelError::NonFinite { step }) }
}

fn greedy(
    model: &OptModel,
    prefix: &Prefix,
    cfg: &GenerationConfig,
    record: bool,
) -> Result<GenerateOutput, ModelError> {
    let mut cache = model.new_cache(1, prefix.len + cfg.max_new_tokens);
    let mut logits = model.forward(&prefix.embeds, 1, prefix.len, &mut cache, false, None)?;
    let mut seq = prefix.prompt_ids.clone();
    let mut out = GenerateOutput::default();
    for step in 0..cfg.max_new_tokens {
        check_finite(&logits, step)?;
        if record {
            out.step_logits.push(logits.clone());
        }
        process(&mut logits, &seq, out.ids.len(), cfg);
        let tok = argmax(&logits) as u32;
        out.ids.push(tok);
        seq.push(tok);
        if cfg.eos_token_ids.contains(&tok) || out.ids.len() == cfg.max_new_tokens {
            break;
        }
        logits = model.forward(&model.embed(&[tok])?, 1, 1, &mut cache, false, None)?;
    }
    Ok(out)
}

/// A candidate continuation.
#[derive(Clone, Debug)]
struct Cand {
    score: f32,
    beam: usize,
    token: u32,
}

/// The `k` largest entries of `scores` (value, index), descending; ties by
/// lower index first.
fn top_k(scores: &[f32], k: usize) -> Vec<(f32, usize)> {
    // A bounded selection: keep the k best seen so far, sorted.
    let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
    for (i, &s) in scores.iter().enumerate() {
        // Negated on purpose: a NaN score is never kept.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if best.len() == k && !(s > best[k - 1].0) {
            continue;
        }
        let pos = best.partition_point(|&(b, _)| b >= s);
        best.insert(pos, (s, i));
        best.truncate(k);
    }
    best
}

#[derive(Clone, Debug)]
struct Hyp {
    tokens: Vec<u32>,
    score: f32,
    finished: bool,
}

fn beam_search(model: &OptModel, prefix: &Prefix, cfg: &GenerationConfig) -> Result<GenerateOutput, ModelError> {
    let k = cfg.num_beams;
    let v = model.vocab_size();
    let keep = 2.max(1 + cfg.eos_token_ids.len()) * k;
    let lp = cfg.length_penalty as f64;
    let norm = |len: usize| (len as f64).powf(lp) as f32;
    let prompt_len = prefix.prompt_ids.len();
    let max_new = cfg.max_new_tokens;

    // Running beams: beam 0 live, the others at −1e9 so step 1 expands beam 0 only.
    let mut running: Vec<Hyp> =
        (0..k).map(|i| Hyp { tokens: Vec::new(), score: if i == 0 { 0.0 } else { -1e9 }, finished: false }).collect();
    let mut finished: Vec<Hyp> = (0..k).map(|_| Hyp { tokens: Vec::new(), score: -1e9, finished: false }).collect();
    let mut improvable = true; // HF `is_early_stop_heuristic_unsatisfied`

    let mut cache = model.new_cache(1, prefix.len + max_new);
    // One prefill; every beam starts from the same logits row.
    let mut logits = model.forward(&prefix.embeds, 1, prefix.len, &mut cache, false, None)?;
    let mut rows = 1;
    for step in 0..max_new {
        check_finite(&logits, step)?;
        let generated = step; // tokens already in each running beam
        // (1) processed log-probs + running scores, all K·V candidates.
        let mut cand = vec![0.0f32; k * v];
        for (b, beam) in running.iter().enumerate() {
            let row = b.min(rows - 1);
            let dst = &mut cand[b * v..(b + 1) * v];
            dst.copy_from_slice(&logits[row * v..(row + 1) * v]);
            ops::log_softmax(dst, v);
            let mut seq = prefix.prompt_ids.clone();
            seq.extend_from_slice(&beam.tokens);
            process(dst, &seq, generated, cfg);
            for x in dst.iter_mut() {
                *x += beam.score;
            }
        }
        // (2) the top 2K.
        let top: Vec<Cand> = top_k(&cand, keep)
            .into_iter()
            .map(|(score, i)| Cand { score, beam: i / v, token: (i % v) as u32 })
            .collect();
        let at_max = generated + 1 >= max_new;
        let hits: Vec<bool> = top.iter().map(|c| at_max || cfg.eos_token_ids.contains(&c.token)).collect();
        // (3) next running beams: best K that did not stop (stopped ones pushed down by 1e9).
        let run_scores: Vec<f32> = top.iter().zip(&hits).map(|(c, &h)| c.score + if h { -1e9 } else { 0.0 }).collect();
        let next: Vec<(f32, usize)> = top_k(&run_scores, k);
        let extend = |c: &Cand| {
            let mut t = running[c.beam].tokens.clone();
            t.push(c.token);
            t
        };
        let new_running: Vec<Hyp> =
            next.iter().map(|&(s, i)| Hyp { tokens: extend(&top[i]), score: s, finished: false }).collect();
        let origins: Vec<usize> = next.iter().map(|&(_, i)| top[i].beam).collect();
        // (4) finished hypotheses: merge the stopped top-K candidates.
        let denom = norm(prompt_len + generated + 1 - prompt_len);
        let mut merged: Vec<Hyp> = finished.clone();
        let mut merged_scores: Vec<f32> = finished.iter().map(|h| h.score).collect();
        for (rank, (c, &h)) in top.iter().zip(&hits).enumerate() {
            let just_finished = h && rank < k;
            let mut s = c.score / denom;
            if !improvable {
                s += -1e9;
            }
            if !just_finished {
                s += -1e9;
            }
            merged_scores.push(s);
            merged.push(Hyp { tokens: extend(c), score: s, finished: just_finished });
        }
        finished = top_k(&merged_scores, k).into_iter().map(|(_, i)| merged[i].clone()).collect();
        running = new_running;
        // (5) the early-stop heuristic, with the length after this step.
        let best_running = running[0].score / norm(generated + 1);
        let worst = finished.iter().map(|h| h.score).fold(f32::INFINITY, f32::min);
        let any_better = finished.iter().any(|h| best_running > if h.finished { worst } else { -1e9 });
        improvable = improvable && any_better;
        if !improvable || hits.iter().all(|&h| h) {
            break;
        }
        // Next step: reorder the cache by origin, one batched forward of K tokens.
        let origins: Vec<usize> = if cache.batch() == 1 { vec![0; k] } else { origins };
        cache.reorder(&origins);
        let toks: Vec<u32> = running.iter().map(|h| *h.tokens.last().expect("one token per step")).collect();
        logits = model.forward(&model.embed(&toks)?, k, 1, &mut cache, false, None)?;
        rows = k;
    }
    let best = &finished[0];
    Ok(GenerateOutput { ids: best.tokens.clone(), step_logits: Vec::new(), score: Some(best.score) })
}
