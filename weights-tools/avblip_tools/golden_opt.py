"""Golden outputs for the OPT decoder: two tiny seeded random OPTForCausalLM checkpoints plus reference
generations/activations computed with Hugging Face transformers, for token-for-token tests in Rust.

Writes into OUT (normally tests/fixtures/opt):
  tiny-preln/            f32 model.safetensors, config.json, generation_config.json, tokenizer.json, tokenizer_config.json
  tiny-postln/           f16 sharded model-0000k-of-0000n.safetensors + model.safetensors.index.json, config.json,
                         generation_config.json, vocab.json, merges.txt, tokenizer_config.json, special_tokens_map.json
  tiny-preln.golden.safetensors, tiny-postln.golden.safetensors   (tensor names: compute_goldens; weights-tools/README.md)
  Extra tensors beyond the original brief: p{i}.beam4_eos_lp.ids, e1.prompt_ids, p1.last_layer_out.

Everything is computed in float32, eval mode, 1 thread, deterministic algorithms, from the checkpoint as re-loaded
from disk (for tiny-postln: from the f16-rounded values, upcast to f32).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

GENERATOR = "avblip_tools.golden_opt"
GENERATOR_VERSION = "1"

VOCAB_SIZE = 50272
BOS, EOS, PAD = 2, 2, 1

# Prompt texts; None = BOS only. Index 1 is "the short sentence" (hidden states + full prefill logits).
PROMPTS: list[str | None] = [
    None,
    "Cut the tomato.",
    "First wash the potatoes, peel them with a small knife, and cut them into cubes before frying.",
    "Add crème fraîche and jalapeño 🌶️ to the café.",
    "Put the pan on the stove.  Then wait\nfor the oil.",
    "pick fish, place fish on towel\n",
]
SHORT_PROMPT = 1
EMBED_PREFIX_LEN = 6

# Minimum margins the goldens must have (see check_* below).
MIN_GREEDY_GAP = 1e-2  # top1 - top2 of the processed scores, every greedy step
MIN_BEAM_GAP = 1e-3  # log-prob gaps at the beam-search decision boundaries, every beam step

LOGIT_COL_STRIDE = 61

# Decoding variants run for every prompt. ids-only convention: generated ids, prompt excluded, trailing pad stripped.
VARIANTS: dict[str, dict] = {
    "greedy": dict(num_beams=1, do_sample=False, max_new_tokens=16),
    "beam4": dict(num_beams=4, do_sample=False, max_new_tokens=12, length_penalty=1.0, early_stopping=False,
                  num_return_sequences=1),
    "beam4_lp": dict(num_beams=4, do_sample=False, max_new_tokens=12, length_penalty=0.5, min_new_tokens=3,
                     early_stopping=False, num_return_sequences=1),
    "greedy_rep": dict(num_beams=1, do_sample=False, max_new_tokens=16, repetition_penalty=1.3),
    # eos_token_id chosen per prompt (stored as p{i}.beam4_eos.eos)
    "beam4_eos": dict(num_beams=4, do_sample=False, max_new_tokens=12, length_penalty=1.0, early_stopping=False,
                      num_return_sequences=1),
    "greedy_eos": dict(num_beams=1, do_sample=False, max_new_tokens=16),
    # extra (beyond the brief): beam4_lp's settings with the per-prompt EOS, so that length_penalty 0.5 acts on
    # finished hypotheses of different lengths and min_new_tokens actually masks a reachable EOS
    "beam4_eos_lp": dict(num_beams=4, do_sample=False, max_new_tokens=12, length_penalty=0.5, min_new_tokens=3,
                         early_stopping=False, num_return_sequences=1),
}
EMBED_VARIANTS: dict[str, dict] = {
    "greedy": dict(num_beams=1, do_sample=False, max_new_tokens=8),
    "beam4": dict(num_beams=4, do_sample=False, max_new_tokens=8, length_penalty=1.0, early_stopping=False,
                  num_return_sequences=1),
}
# Where to look for the per-prompt EOS of the *_eos variants: generated steps 3..6 (1-based), then 2, 7, 8.
EOS_STEPS = (3, 4, 5, 6)
EOS_FALLBACK_STEPS = (2, 7, 8)

# Random init (replaces HF's std-0.02 init so logits have clear margins).
INIT = dict(
    embed_tokens_std=1.0,  # token embedding table (also the tied lm_head)
    embed_positions_std=1.0,
    linear_weight_gain=2.5,  # Linear weights ~ N(0, gain^2 / fan_in): v/out_proj, fc1/fc2, project_in/out
    qk_weight_gain=1.5,  # q_proj/k_proj: moderate attention logits keep the f32 rounding noise low
    linear_bias_std=0.2,
    layer_norm_weight="1 + N(0, 0.2^2)",
    layer_norm_bias_std=0.2,
)


@dataclass
class ModelSpec:
    name: str
    seed: int
    config: dict
    store_dtype: str  # "float32" | "float16"
    max_shard_size: str | None
    tokenizer_layout: str  # "fast" (tokenizer.save_pretrained) | "slow" (vocab.json + merges.txt)


COMMON_CONFIG = dict(
    vocab_size=VOCAB_SIZE,
    hidden_size=32,
    num_hidden_layers=2,
    ffn_dim=64,
    num_attention_heads=4,
    max_position_embeddings=64,
    pad_token_id=PAD,
    bos_token_id=BOS,
    eos_token_id=EOS,
    tie_word_embeddings=True,
)

MODELS: dict[str, ModelSpec] = {
    "tiny-preln": ModelSpec(
        name="tiny-preln",
        seed=7,  # chosen with `scan-seeds` (first seed in 0..29 passing every margin check)
        config=dict(COMMON_CONFIG, do_layer_norm_before=True, word_embed_proj_dim=32),
        store_dtype="float32",
        max_shard_size=None,
        tokenizer_layout="fast",
    ),
    "tiny-postln": ModelSpec(
        name="tiny-postln",
        seed=10,  # chosen with `scan-seeds`
        config=dict(COMMON_CONFIG, do_layer_norm_before=False, word_embed_proj_dim=16),
        store_dtype="float16",
        max_shard_size="1MB",
        tokenizer_layout="slow",
    ),
}

HIDDEN_STATES_DOC = (
    "p1.hidden.{j}, j = 0..=num_hidden_layers, are HF OPTForCausalLM(output_hidden_states=True).hidden_states[j] "
    "of the prefill of prompt 1 (transformers {tv}; recorded by transformers.utils.output_capturing.capture_outputs "
    "on OPTDecoderLayer with tie_last_hidden_states=True): "
    "index 0 = the input of decoder layer 0 = embed_tokens(ids) (then project_in if present) + embed_positions(pos + 2); "
    "index j for 1 <= j < num_hidden_layers = output of decoder layer j-1 (the residual stream after its FFN block; "
    "for post-LN after that layer's final_layer_norm); "
    "index num_hidden_layers = last_hidden_state = output of the last decoder layer, then the decoder-level "
    "final_layer_norm if present (pre-LN only), then project_out if present (so its width is word_embed_proj_dim, "
    "not hidden_size, when project_out exists). logits = hidden[num_hidden_layers] @ embed_tokens.T. "
    "p1.last_layer_out = the raw output of the last decoder layer (before final_layer_norm / project_out), "
    "[L, hidden_size]. Verified in the generator with forward hooks on every OPTDecoderLayer."
)


# --------------------------------------------------------------------------------------------------------------------
# environment / model construction


def _torch_setup():
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    return torch


def init_weights(model, seed: int) -> None:
    """Overwrite every parameter with seeded values of a larger scale than HF's std 0.02."""
    import torch

    g = torch.Generator().manual_seed(seed)
    lnw_std = 0.2
    with torch.no_grad():
        # named_parameters() yields the tied embed_tokens/lm_head weight once
        for name, p in model.named_parameters():
            if name.endswith("embed_tokens.weight"):
                v = torch.randn(p.shape, generator=g) * INIT["embed_tokens_std"]
            elif name.endswith("embed_positions.weight"):
                v = torch.randn(p.shape, generator=g) * INIT["embed_positions_std"]
            elif "layer_norm" in name and name.endswith(".weight"):
                v = 1.0 + torch.randn(p.shape, generator=g) * lnw_std
            elif "layer_norm" in name and name.endswith(".bias"):
                v = torch.randn(p.shape, generator=g) * INIT["layer_norm_bias_std"]
            elif name.endswith((".q_proj.weight", ".k_proj.weight")):
                v = torch.randn(p.shape, generator=g) * (INIT["qk_weight_gain"] / math.sqrt(p.shape[1]))
            elif name.endswith(".weight") and p.dim() == 2:
                v = torch.randn(p.shape, generator=g) * (INIT["linear_weight_gain"] / math.sqrt(p.shape[1]))
            elif name.endswith(".bias"):
                v = torch.randn(p.shape, generator=g) * INIT["linear_bias_std"]
            else:
                raise RuntimeError(f"init_weights: unhandled parameter {name} {tuple(p.shape)}")
            p.copy_(v.to(p.dtype))


def build_and_save_checkpoint(spec: ModelSpec, seed: int, model_dir: Path, tokenizer) -> None:
    torch = _torch_setup()
    from transformers import GenerationConfig, OPTConfig, OPTForCausalLM

    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.mkdir(parents=True)
    torch.manual_seed(seed)
    config = OPTConfig(**spec.config)
    model = OPTForCausalLM(config)
    init_weights(model, seed)
    assert model.lm_head.weight.data_ptr() == model.model.decoder.embed_tokens.weight.data_ptr(), "lm_head not tied"
    model.generation_config = GenerationConfig(bos_token_id=BOS, eos_token_id=EOS, pad_token_id=PAD)
    model.eval()
    if spec.store_dtype == "float16":
        model = model.half()
    kwargs = {}
    if spec.max_shard_size:
        kwargs["max_shard_size"] = spec.max_shard_size
    model.save_pretrained(str(model_dir), **kwargs)
    if spec.tokenizer_layout == "fast":
        tokenizer.save_pretrained(str(model_dir))
    else:
        from .opt_tokenizer import write_slow_layout

        write_slow_layout(model_dir)
    _check_checkpoint_files(spec, model_dir)


def _check_checkpoint_files(spec: ModelSpec, model_dir: Path) -> None:
    from safetensors import safe_open

    files = sorted(p.name for p in model_dir.iterdir())
    shards = [f for f in files if f.endswith(".safetensors")]
    if spec.max_shard_size:
        assert "model.safetensors.index.json" in files and len(shards) >= 2, f"{spec.name}: not sharded: {files}"
    else:
        assert shards == ["model.safetensors"], f"{spec.name}: {files}"
    if spec.tokenizer_layout == "fast":
        assert "tokenizer.json" in files, files
    else:
        assert "tokenizer.json" not in files and "vocab.json" in files and "merges.txt" in files, files
    for name in ("config.json", "generation_config.json", "tokenizer_config.json"):
        assert name in files, f"{spec.name}: missing {name}: {files}"
    want_dtype = {"float32": "F32", "float16": "F16"}[spec.store_dtype]
    keys = []
    for shard in shards:
        with safe_open(str(model_dir / shard), "np") as f:
            for k in f.keys():
                keys.append(k)
                dt = f.get_slice(k).get_dtype()
                assert dt == want_dtype, f"{spec.name}: {k} stored as {dt}"
    assert "lm_head.weight" not in keys, f"{spec.name}: tied lm_head.weight was saved"
    gen = json.loads((model_dir / "generation_config.json").read_text())
    assert (gen.get("bos_token_id"), gen.get("eos_token_id"), gen.get("pad_token_id")) == (BOS, EOS, PAD), gen


def load_reference_model(model_dir: Path):
    torch = _torch_setup()
    from transformers import OPTForCausalLM

    model = OPTForCausalLM.from_pretrained(str(model_dir), dtype=torch.float32, attn_implementation="eager")
    model.eval()
    assert model.lm_head.weight.data_ptr() == model.model.decoder.embed_tokens.weight.data_ptr()
    for p in model.parameters():
        assert p.dtype == torch.float32
    return model


# --------------------------------------------------------------------------------------------------------------------
# generation with margin instrumentation


@dataclass
class Margins:
    greedy_gap: float = math.inf  # min top1-top2 of processed scores over greedy steps
    beam_gap_k: float = math.inf  # min (rank K-1) - (rank K) of accumulated log-probs
    beam_gap_2k: float = math.inf  # min (rank 2K-1) - (rank 2K)
    beam_gap_running: float = math.inf  # min gap at the K-th/(K+1)-th non-EOS candidate inside the top 2K
    beam_gap_final: float = math.inf  # min gap between the best and second-best finished hypothesis at the end
    early_stop_gap: float = math.inf  # min |best running / len^lp - worst finished| when the heuristic is evaluated
    where: dict = field(default_factory=dict)

    def note(self, attr: str, value: float, tag: str) -> None:
        if value < getattr(self, attr):
            setattr(self, attr, value)
            self.where[attr] = tag

    def merge(self, other: "Margins") -> None:
        for attr in ("greedy_gap", "beam_gap_k", "beam_gap_2k", "beam_gap_running", "beam_gap_final",
                     "early_stop_gap"):
            self.note(attr, getattr(other, attr), other.where.get(attr, ""))

    def failures(self) -> list[str]:
        out = []
        if self.greedy_gap < MIN_GREEDY_GAP:
            out.append(f"greedy_gap {self.greedy_gap:.3g} at {self.where.get('greedy_gap')}")
        for attr in ("beam_gap_k", "beam_gap_2k", "beam_gap_running", "beam_gap_final"):
            if getattr(self, attr) < MIN_BEAM_GAP:
                out.append(f"{attr} {getattr(self, attr):.3g} at {self.where.get(attr)}")
        return out

    def as_json(self) -> dict:
        d = {}
        for attr in ("greedy_gap", "beam_gap_k", "beam_gap_2k", "beam_gap_running", "beam_gap_final",
                     "early_stop_gap"):
            v = getattr(self, attr)
            d[attr] = None if math.isinf(v) else float(f"{v:.6g}")
            d[attr + "_at"] = self.where.get(attr)
        return d


@dataclass
class GenResult:
    ids: list[int]
    raw_logits: object | None  # torch [n, V] for greedy
    margins: Margins
    ended_with_eos: bool
    eos_in_top_k: bool  # beam: an EOS candidate reached ranks < K at some step (a hypothesis was finished)
    eos_ignored_steps: int = 0  # beam: steps with an EOS candidate at ranks K..2K-1 (ignored by the top-K rule)


def _eos_list(kw: dict) -> list[int]:
    e = kw.get("eos_token_id", EOS)
    return list(e) if isinstance(e, (list, tuple)) else [e]


def generate(model, tag: str, input_ids=None, inputs_embeds=None, **kw) -> GenResult:
    """Run HF generate; return generated ids (prompt excluded, trailing pad stripped) and decision margins."""
    torch = _torch_setup()

    margins = Margins()
    num_beams = kw.get("num_beams", 1)
    eos_ids = _eos_list(kw)
    state = {"eos_top_k": False, "eos_ignored": 0, "step": 0, "last_beam_scores": None}
    cls = type(model)

    if num_beams > 1:
        K = num_beams

        def topk_wrapper(accumulated_log_probs, **a):
            step = state["step"]
            state["step"] += 1
            acc = accumulated_log_probs[0]
            vocab = acc.shape[0] // K
            s, idx = torch.topk(acc, 2 * K + 1)
            s = s.tolist()
            toks = (idx % vocab).tolist()
            margins.note("beam_gap_k", s[K - 1] - s[K], f"{tag} step {step}")
            margins.note("beam_gap_2k", s[2 * K - 1] - s[2 * K], f"{tag} step {step}")
            if any(t in eos_ids for t in toks[:K]):
                state["eos_top_k"] = True
            if any(t in eos_ids for t in toks[K:2 * K]):
                state["eos_ignored"] += 1  # EOS candidate at rank K..2K-1: not a finished hypothesis
            non_eos = [r for r in range(2 * K + 1) if toks[r] not in eos_ids]
            if len(non_eos) > K and non_eos[K] < 2 * K:  # the (K+1)-th non-EOS is inside the kept 2K
                margins.note("beam_gap_running", s[non_eos[K - 1]] - s[non_eos[K]], f"{tag} step {step}")
            return cls._get_top_k_continuations(model, accumulated_log_probs=accumulated_log_probs, **a)

        def finished_wrapper(**a):
            out = cls._update_finished_beams(model, **a)
            state["last_beam_scores"] = out[1][0].clone()
            return out

        def early_stop_wrapper(**a):
            fin = a["is_sent_finished"]
            if bool(fin.all()) and bool(a["is_early_stop_heuristic_unsatisfied"].all()):
                lp = a["length_penalty"]
                if a["early_stopping"] == "never" and lp > 0.0:
                    hyp_len = a["max_length"] - a["decoder_prompt_len"]
                else:
                    hyp_len = a["cur_len"] - a["decoder_prompt_len"]
                best = float(a["running_beam_scores"][0, 0]) / (hyp_len ** lp)
                worst = float(a["beam_scores"][0].min())
                margins.note("early_stop_gap", abs(best - worst), f"{tag} cur_len {a['cur_len']}")
            return cls._check_early_stop_heuristic(**a)

        model._get_top_k_continuations = topk_wrapper
        model._update_finished_beams = finished_wrapper
        model._check_early_stop_heuristic = early_stop_wrapper
    try:
        if input_ids is not None:
            ids_t = torch.tensor([input_ids], dtype=torch.long)
            out = model.generate(input_ids=ids_t, attention_mask=torch.ones_like(ids_t),
                                 return_dict_in_generate=True, output_scores=True, output_logits=True, **kw)
            seq = out.sequences[0, len(input_ids):].tolist()
        else:
            emb = inputs_embeds[None]
            out = model.generate(inputs_embeds=emb, attention_mask=torch.ones(emb.shape[:2], dtype=torch.long),
                                 return_dict_in_generate=True, output_scores=True, output_logits=True, **kw)
            seq = out.sequences[0].tolist()  # HF returns only new tokens when called with inputs_embeds
    finally:
        for n in ("_get_top_k_continuations", "_update_finished_beams", "_check_early_stop_heuristic"):
            model.__dict__.pop(n, None)

    raw = None
    if num_beams == 1:
        assert len(out.scores) == len(seq) == len(out.logits), (tag, len(out.scores), len(seq))
        for step, sc in enumerate(out.scores):
            top = torch.topk(sc[0], 2).values.tolist()
            margins.note("greedy_gap", top[0] - top[1], f"{tag} step {step}")
            assert int(sc[0].argmax()) == seq[step]
        raw = torch.stack([l[0] for l in out.logits])
    else:
        while seq and seq[-1] == PAD:
            seq.pop()
        bs = state["last_beam_scores"]
        if bs is not None:
            srt = torch.sort(bs, descending=True).values.tolist()
            if len(srt) > 1 and srt[1] > -1e8:
                margins.note("beam_gap_final", srt[0] - srt[1], f"{tag} final")
    if PAD in seq:
        raise RuntimeError(f"{tag}: pad id {PAD} inside generated ids {seq}")
    return GenResult(ids=seq, raw_logits=raw, margins=margins, ended_with_eos=bool(seq) and seq[-1] in eos_ids,
                     eos_in_top_k=state["eos_top_k"], eos_ignored_steps=state["eos_ignored"])


def manual_greedy_logits(model, prompt_ids: list[int], gen_ids: list[int]):
    """Raw logits for each greedy step by full (cache-free) forwards, to cross-check output_logits."""
    torch = _torch_setup()
    rows = []
    with torch.no_grad():
        for t in range(len(gen_ids)):
            x = torch.tensor([prompt_ids + gen_ids[:t]], dtype=torch.long)
            rows.append(model(input_ids=x, use_cache=False).logits[0, -1])
    return torch.stack(rows)


# --------------------------------------------------------------------------------------------------------------------
# goldens


def _eos_candidates(beam_ids: list[int], greedy_ids: list[int]) -> list[int]:
    return _eos_candidates_at(beam_ids, greedy_ids, EOS_STEPS) + [
        t for t in _eos_candidates_at(beam_ids, greedy_ids, EOS_FALLBACK_STEPS)
        if t not in _eos_candidates_at(beam_ids, greedy_ids, EOS_STEPS)]


def _eos_candidates_at(beam_ids: list[int], greedy_ids: list[int], steps) -> list[int]:
    def firsts(ids):
        out = []
        for s in steps:
            if s <= len(ids):
                t = ids[s - 1]
                if t not in ids[: s - 1] and t not in (BOS, EOS, PAD):
                    out.append(t)
        return out

    fb, fg = firsts(beam_ids), firsts(greedy_ids)
    both = [t for t in fb if t in fg]
    rest = [t for t in fb + fg if t not in both]
    seen, cands = set(), []
    for t in both + rest:
        if t not in seen:
            seen.add(t)
            cands.append(t)
    return cands


def compute_goldens(model, tokenizer, seed: int, strict: bool = True):
    """Run every variant; return (tensors, metadata parts, margins, failures)."""
    torch = _torch_setup()
    cfg = model.config
    margins = Margins()
    failures: list[str] = []
    tensors: dict = {}
    all_ids: set[int] = set()
    eos_choice = {}
    greedy_logits_full = {}
    checks = {"greedy_output_logits_vs_manual_max_abs_diff": 0.0}

    runs: list[tuple[str, dict, list[int]]] = []  # (tag, generate kwargs, ids), re-run in float64 at the end

    def run(tag, **kw):
        r = generate(model, tag, **kw)
        margins.merge(r.margins)
        all_ids.update(r.ids)
        runs.append((tag, kw, r.ids))
        return r

    prompts_ids = []
    for i, text in enumerate(PROMPTS):
        ids = [BOS] if text is None else tokenizer(text).input_ids
        assert ids[0] == BOS
        prompts_ids.append(ids)
        all_ids.update(ids)
        tensors[f"p{i}.input_ids"] = torch.tensor(ids, dtype=torch.int64)

        g = run(f"p{i}.greedy", input_ids=ids, **VARIANTS["greedy"])
        tensors[f"p{i}.greedy.ids"] = torch.tensor(g.ids, dtype=torch.int64)
        greedy_logits_full[i] = g.raw_logits
        man = manual_greedy_logits(model, ids, g.ids)
        diff = float((man - g.raw_logits).abs().max())
        checks["greedy_output_logits_vs_manual_max_abs_diff"] = max(
            checks["greedy_output_logits_vs_manual_max_abs_diff"], diff)
        scale = float(g.raw_logits.abs().max())
        checks["max_abs_greedy_logit"] = max(checks.get("max_abs_greedy_logit", 0.0), scale)
        if diff > 1e-5 * max(scale, 1.0):
            failures.append(f"p{i}.greedy: output_logits vs manual forward differ by {diff} (max |logit| {scale})")

        b = run(f"p{i}.beam4", input_ids=ids, **VARIANTS["beam4"])
        tensors[f"p{i}.beam4.ids"] = torch.tensor(b.ids, dtype=torch.int64)

        r = run(f"p{i}.beam4_lp", input_ids=ids, **VARIANTS["beam4_lp"])
        tensors[f"p{i}.beam4_lp.ids"] = torch.tensor(r.ids, dtype=torch.int64)

        r = run(f"p{i}.greedy_rep", input_ids=ids, **VARIANTS["greedy_rep"])
        tensors[f"p{i}.greedy_rep.ids"] = torch.tensor(r.ids, dtype=torch.int64)

        # per-prompt EOS: the first candidate whose beam search returns a sequence ending with it (margins ok);
        # failing that, the first one that at least finished a hypothesis (EOS reached a top-K rank)
        chosen = None
        fallback = None
        tried = []
        for t in _eos_candidates(b.ids, g.ids):
            rb = generate(model, f"p{i}.beam4_eos(eos={t})", input_ids=ids, eos_token_id=t, **VARIANTS["beam4_eos"])
            rg = generate(model, f"p{i}.greedy_eos(eos={t})", input_ids=ids, eos_token_id=t,
                          **VARIANTS["greedy_eos"])
            tried.append(t)
            if not rb.eos_in_top_k or rb.margins.failures() or rg.margins.failures():
                continue
            if rb.ended_with_eos:
                chosen = (t, rb, rg)
                break
            if fallback is None:
                fallback = (t, rb, rg)
        chosen = chosen or fallback
        if chosen is None:
            failures.append(f"p{i}: no usable EOS among candidates {tried}")
            if not strict:
                continue
            raise RuntimeError(failures[-1])
        t, rb, rg = chosen
        for r in (rb, rg):
            margins.merge(r.margins)
            all_ids.update(r.ids)
        runs.append((f"p{i}.beam4_eos", dict(input_ids=ids, eos_token_id=t, **VARIANTS["beam4_eos"]), rb.ids))
        runs.append((f"p{i}.greedy_eos", dict(input_ids=ids, eos_token_id=t, **VARIANTS["greedy_eos"]), rg.ids))
        all_ids.add(t)
        tensors[f"p{i}.beam4_eos.ids"] = torch.tensor(rb.ids, dtype=torch.int64)
        tensors[f"p{i}.beam4_eos.eos"] = torch.tensor([t], dtype=torch.int64)
        tensors[f"p{i}.greedy_eos.ids"] = torch.tensor(rg.ids, dtype=torch.int64)
        rl = run(f"p{i}.beam4_eos_lp", input_ids=ids, eos_token_id=t, **VARIANTS["beam4_eos_lp"])
        tensors[f"p{i}.beam4_eos_lp.ids"] = torch.tensor(rl.ids, dtype=torch.int64)
        eos_choice[f"p{i}"] = dict(eos=t, candidates_tried=tried, beam4_eos_ends_with_eos=rb.ended_with_eos,
                                   beam4_eos_differs_from_beam4=rb.ids != b.ids,
                                   beam4_eos_finished_hypothesis=rb.eos_in_top_k,
                                   beam4_eos_steps_with_eos_at_rank_K_to_2K=rb.eos_ignored_steps,
                                   greedy_eos_ends_with_eos=rg.ended_with_eos,
                                   beam4_eos_lp_ends_with_eos=rl.ended_with_eos,
                                   beam4_eos_lp_differs_from_beam4_eos=rl.ids != rb.ids)

    # inputs_embeds prefixes
    g = torch.Generator().manual_seed(seed + 1000)
    e0 = torch.randn((EMBED_PREFIX_LEN, cfg.word_embed_proj_dim), generator=g) * INIT["embed_tokens_std"]
    short_ids = prompts_ids[SHORT_PROMPT]
    with torch.no_grad():
        rows = model.get_input_embeddings()(torch.tensor(short_ids, dtype=torch.long))
    e1 = torch.cat([e0, rows], dim=0)
    for name, emb in (("e0", e0), ("e1", e1)):
        tensors[f"{name}.inputs_embeds"] = emb.contiguous()
        for v, kw in EMBED_VARIANTS.items():
            r = run(f"{name}.{v}", inputs_embeds=emb, **kw)
            tensors[f"{name}.{v}.ids"] = torch.tensor(r.ids, dtype=torch.int64)
    tensors["e1.prompt_ids"] = torch.tensor(short_ids, dtype=torch.int64)

    # per-stage activations of the short prompt
    ids_t = torch.tensor([short_ids], dtype=torch.long)
    captured = []
    hooks = [layer.register_forward_hook(lambda m, a, o: captured.append(o[0] if isinstance(o, tuple) else o))
             for layer in model.model.decoder.layers]
    pre_hook = model.model.decoder.layers[0].register_forward_pre_hook(lambda m, a: captured.insert(0, a[0]))
    with torch.no_grad():
        out = model(input_ids=ids_t, output_hidden_states=True, use_cache=False)
    for h in hooks + [pre_hook]:
        h.remove()
    hs = out.hidden_states
    n_layers = cfg.num_hidden_layers
    assert len(hs) == n_layers + 1 and len(captured) == n_layers + 1
    for j in range(n_layers):
        assert torch.equal(hs[j], captured[j]), f"hidden_states[{j}] is not the input of layer {j}"
    with torch.no_grad():
        last = captured[n_layers]
        dec = model.model.decoder
        if dec.final_layer_norm is not None:
            last = dec.final_layer_norm(last)
        if dec.project_out is not None:
            last = dec.project_out(last)
    assert torch.equal(hs[n_layers], last), "hidden_states[-1] is not final_layer_norm/project_out(last layer)"
    for j in range(n_layers + 1):
        tensors[f"p{SHORT_PROMPT}.hidden.{j}"] = hs[j][0].contiguous()
    tensors[f"p{SHORT_PROMPT}.last_layer_out"] = captured[n_layers][0].contiguous()
    tensors[f"p{SHORT_PROMPT}.prefill.logits"] = out.logits[0].contiguous()
    with torch.no_grad():
        lg = hs[n_layers][0] @ model.get_input_embeddings().weight.T
    checks["prefill_logits_vs_hidden_at_embed_max_abs_diff"] = float((lg - out.logits[0]).abs().max())

    # greedy prefill logits must agree with the full prefill's last row
    checks["greedy_step0_vs_prefill_last_row_max_abs_diff"] = float(
        (greedy_logits_full[SHORT_PROMPT][0] - out.logits[0, -1]).abs().max())

    # logit columns
    cols = sorted(set(range(0, cfg.vocab_size, LOGIT_COL_STRIDE)) | all_ids)
    cols_t = torch.tensor(cols, dtype=torch.int64)
    tensors["logit_cols"] = cols_t
    tensors["prompts.count"] = torch.tensor([len(PROMPTS)], dtype=torch.int64)
    for i, full in greedy_logits_full.items():
        tensors[f"p{i}.greedy.logits"] = full.index_select(1, cols_t).contiguous()

    # robustness: the same searches in float64 must give identical ids (margins >> f32 rounding noise)
    import copy

    m64 = copy.deepcopy(model).double()
    n_same = 0
    for tag, kw, ids64_want in runs:
        kw64 = dict(kw)
        if "inputs_embeds" in kw64:
            kw64["inputs_embeds"] = kw64["inputs_embeds"].double()
        got = generate(m64, tag + "[f64]", **kw64).ids
        if got != ids64_want:
            failures.append(f"{tag}: float64 re-run gives {got}, float32 gave {ids64_want}")
        else:
            n_same += 1
    checks["float64_rerun_identical_ids"] = f"{n_same}/{len(runs)}"
    del m64

    failures += margins.failures()
    n_end = sum(1 for v in eos_choice.values() if v["beam4_eos_ends_with_eos"])
    if eos_choice and n_end == 0:
        failures.append("beam4_eos: no prompt returns a sequence ending with its EOS")
    return tensors, dict(eos_choice=eos_choice, checks=checks), margins, failures


def _metadata(spec: ModelSpec, seed: int, model, extra: dict, margins: Margins) -> dict[str, str]:
    import torch
    import transformers

    from . import __version__

    def j(x):
        return json.dumps(x, sort_keys=True, ensure_ascii=False)

    variants = {k: dict(v) for k, v in VARIANTS.items()}
    variants["beam4_eos"]["eos_token_id"] = "per prompt: p{i}.beam4_eos.eos"
    variants["greedy_eos"]["eos_token_id"] = "per prompt: p{i}.beam4_eos.eos"
    variants["beam4_eos_lp"]["eos_token_id"] = "per prompt: p{i}.beam4_eos.eos"
    return {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "avblip_tools_version": __version__,
        "torch_version": torch.__version__,
        "transformers_version": transformers.__version__,
        "model": spec.name,
        "seed": str(seed),
        "config": j(model.config.to_diff_dict() | {"word_embed_proj_dim": model.config.word_embed_proj_dim}),
        "store_dtype": spec.store_dtype,
        "compute": "float32 eval, torch.set_num_threads(1), torch.use_deterministic_algorithms(True), "
                   "attn_implementation=eager, weights re-loaded from the saved checkpoint",
        "init": j(INIT),
        "prompts": j(PROMPTS),
        "variants": j(variants),
        "embed_variants": j(EMBED_VARIANTS),
        "embed_prefix": j({
            "e0.inputs_embeds": f"seeded N(0, {INIT['embed_tokens_std']}^2) [{EMBED_PREFIX_LEN}, word_embed_proj_dim] "
                                f"(torch.Generator seed {seed + 1000})",
            "e1.inputs_embeds": "e0.inputs_embeds followed by embed_tokens rows of e1.prompt_ids (= p1.input_ids)",
            "call": "generate(inputs_embeds=e[None], attention_mask=ones(1, len)); ids are the new tokens only",
        }),
        "ids_convention": "generated ids only (prompt excluded); EOS included if produced; beam outputs with "
                          "trailing pad (id 1) stripped; the generator asserts id 1 never occurs",
        "eos_choice": j(extra["eos_choice"]),
        "eos_rule": f"per prompt, candidates = tokens whose first occurrence is at generated step {list(EOS_STEPS)} "
                    f"(1-based; then {list(EOS_FALLBACK_STEPS)}) of beam4 or greedy (tokens in both first); the "
                    "first candidate for which beam4 with that eos_token_id returns a sequence ending with it (an "
                    "EOS candidate reached a top-K rank, margins hold); failing that the first one that at least "
                    "finished a hypothesis; see eos_choice",
        "logit_cols": f"sorted unique range(0, vocab_size, {LOGIT_COL_STRIDE}) | every id in any golden "
                      "input/output sequence (incl. e1.prompt_ids and the chosen EOS ids)",
        "greedy_logits": "p{i}.greedy.logits[t] = raw logits (before any processor; HF output_logits) that produced "
                         "greedy token t, columns logit_cols; cross-checked against cache-free full forwards",
        "hidden_states": HIDDEN_STATES_DOC.replace("{tv}", transformers.__version__),
        "min_margins": j(margins.as_json()),
        "margin_definitions": j({
            "greedy_gap": "top1 - top2 of the processed scores at every greedy step (all greedy variants)",
            "beam_gap_k": "rank K-1 minus rank K of the accumulated (cumulative) log-probs over K*V candidates",
            "beam_gap_2k": "rank 2K-1 minus rank 2K (last kept candidate vs first dropped)",
            "beam_gap_running": "gap between the K-th and (K+1)-th non-EOS candidate when both are in the top 2K",
            "beam_gap_final": "best minus second-best finished hypothesis score (length-normalised) at the end",
            "early_stop_gap": "|best running score / len^lp - worst finished score| whenever the early-stop "
                              "heuristic is evaluated with all K hypothesis slots filled (informational)",
            "required": {"greedy_gap": MIN_GREEDY_GAP, "beam_*": MIN_BEAM_GAP},
        }),
        "checks": j(extra["checks"]),
    }


def write_model_goldens(spec: ModelSpec, out_dir: Path, tokenizer, seed: int | None = None) -> dict:
    from .safetensors_io import check_roundtrip, save_file_deterministic

    seed = spec.seed if seed is None else seed
    model_dir = out_dir / spec.name
    build_and_save_checkpoint(spec, seed, model_dir, tokenizer)
    model = load_reference_model(model_dir)
    reloaded_tok = _load_tokenizer_from(model_dir)
    tensors, extra, margins, failures = compute_goldens(model, reloaded_tok, seed)
    if failures:
        raise RuntimeError(f"{spec.name} seed {seed}: margin/consistency failures:\n  " + "\n  ".join(failures))
    meta = _metadata(spec, seed, model, extra, margins)
    tensors = {k: v.detach().cpu().contiguous() for k, v in sorted(tensors.items())}
    golden_path = out_dir / f"{spec.name}.golden.safetensors"
    save_file_deterministic(tensors, golden_path, metadata=meta)
    check_roundtrip(tensors, golden_path, metadata=meta)
    for p in [golden_path, *model_dir.iterdir()]:
        p.chmod(0o644)  # safetensors/transformers create some files 0600
    return dict(margins=margins.as_json(), eos=extra["eos_choice"], checks=extra["checks"])


def _load_tokenizer_from(model_dir: Path):
    from .opt_tokenizer import load_opt_tokenizer

    return load_opt_tokenizer(model_dir)


def scan_seeds(model_name: str, seeds: range, work_dir: Path) -> list[tuple[int, list[str], dict]]:
    """Try seeds without writing goldens; return (seed, failures, margins) per seed."""
    from .opt_tokenizer import load_opt_tokenizer

    spec = MODELS[model_name]
    tok = load_opt_tokenizer()
    results = []
    for seed in seeds:
        d = work_dir / f"{model_name}-seed{seed}"
        build_and_save_checkpoint(spec, seed, d, tok)
        model = load_reference_model(d)
        try:
            _, extra, margins, failures = compute_goldens(model, tok, seed, strict=False)
        except Exception as e:  # noqa: BLE001 - report and continue scanning
            failures, margins, extra = [f"error: {e}"], Margins(), {}
        shutil.rmtree(d)
        results.append((seed, failures, margins.as_json()))
        print(f"seed {seed}: {'OK' if not failures else 'FAIL'} {failures[:3]} {margins.as_json()}", flush=True)
    return results


def write_opt_goldens(out_dir: Path, only: list[str] | None = None, seeds: dict[str, int] | None = None) -> None:
    """Write both tiny checkpoints and their golden files into out_dir (normally tests/fixtures/opt)."""
    from .opt_tokenizer import load_opt_tokenizer

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tok = load_opt_tokenizer()
    for name, spec in MODELS.items():
        if only and name not in only:
            continue
        info = write_model_goldens(spec, out_dir, tok, seed=(seeds or {}).get(name))
        print(f"{name}: wrote {out_dir / spec.name}/ and {out_dir / (spec.name + '.golden.safetensors')}")
        print(f"  min margins: {json.dumps(info['margins'])}")
        print(f"  checks: {json.dumps(info['checks'])}")
