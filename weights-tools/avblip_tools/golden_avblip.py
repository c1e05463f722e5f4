"""Golden outputs for AVBLIP (docs/avblip-format.md): three tiny seeded random models, three feature videos with
sidecars, and reference generations / per-stage activations from avblip_tools.avblip_ref.

Writes into OUT (normally tests/fixtures/avblip):
  avblip-ctx-text/ avblip-base/ avblip-multitask/    config.json, model.safetensors, tokenizer files
  videos/{v1,v2,v7}.safetensors + .json               feature files + sidecars
  <model>.golden.safetensors                           see weights-tools/README.md ("golden avblip")

Everything is computed in float32, eval mode, 1 thread, deterministic algorithms, eager attention, from the
checkpoints as re-loaded from disk (avblip-base stores the OPT embedding table in f16, avblip-ctx-text every
language_model.* tensor: the goldens use the f16-rounded values upcast to f32). Tokenizer files: the
facebook/opt-* slow layout (vocab.json + merges.txt) in every directory (tokenizer.json is 3.5 MB).
"""

from __future__ import annotations

import copy
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

GENERATOR = "avblip_tools.golden_avblip"
GENERATOR_VERSION = "1"

NEWLINE = 50118
VOCAB = 50272

VARIANTS = {
    "greedy": dict(num_beams=1, do_sample=False, max_new_tokens=12),
    "beam4": dict(num_beams=4, do_sample=False, max_new_tokens=10, length_penalty=1.0, early_stopping=False,
                  num_return_sequences=1),
}
CONTEXT_SPECS = ["-1,0", "-2,-1,0", "*,0", "-1,0,+1", "-2,-1,0,+1,+2", "*,0,*"]
TEXT_SETTINGS = {"none": [], "sub": ["subtitle"], "subdesc": ["subtitle", "description"]}
STAGE_NAMES = ["E_cur", "qformer_out", "E_ctx", "context_qformer_out", "fusion_out", "projected", "prefix"]

QFORMER = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64, hidden_act="gelu",
               layer_norm_eps=1e-12, cross_attention_frequency=2, encoder_hidden_size=24)
MODALITIES = dict(video_dim=20, image_dim=12, audio_dim=16, subtitle_dim=10)
FUSION = dict(num_layers=2, num_heads=4, ffn_dim=48, activation="relu", layer_norm_eps=1e-5, norm_first=False)
OPT_COMMON = dict(vocab_size=VOCAB, hidden_size=32, num_hidden_layers=2, ffn_dim=64, num_attention_heads=4,
                  max_position_embeddings=256, pad_token_id=1, bos_token_id=2, eos_token_id=NEWLINE,
                  tie_word_embeddings=True, activation_function="relu", dropout=0.1, attention_dropout=0.0)

MIN_GREEDY_GAP = 1e-2
MIN_BEAM_GAP = 1e-3

# random init of the non-OPT parts (the OPT part uses golden_opt.init_weights)
INIT = dict(
    query_tokens_std=1.0,
    linear_weight_gain=2.0,  # N(0, gain^2 / fan_in) for every Linear / in_proj weight
    qk_weight_gain=1.5,  # Q-former / fusion query+key weights (fusion in_proj rows 0..2H)
    linear_bias_std=0.2,
    layer_norm_weight="1 + N(0, 0.2^2)",
    layer_norm_bias_std=0.2,
    embedding_std=0.5,  # context_offset_embeddings, fusion.segment_embeddings
    subtitle_unk_std=1.0,
    projection_gain=2.0,  # language_projection: N(0, gain^2/fan_in) -> prefix rows of norm ~ embed rows
    opt="golden_opt.INIT (embed_tokens std 1, positions std 1, linear gain 2.5, q/k gain 1.5, ...)",
    eos_embed_scale=3.0,
    logit_gain=2.0,  # decoder final_layer_norm weight+bias (pre-LN) or project_out weight (if present) x this
  # embed_tokens row 50118 ("\n", EOS) multiplied by this, so EOS is reached in some runs
)


def base_config(task: str, task_prompts: dict, context: dict | None, sources: list[str], max_tokens: int,
                opt: dict) -> dict:
    return {
        "model_type": "avblip",
        "avblip_format_version": 1,
        "task": task,
        "task_prompts": task_prompts,
        "num_query_tokens": 8,
        "encoder_hidden_size": 24,
        "modalities": dict(MODALITIES),
        "encoder_layer_norm_eps": 1e-5,
        "qformer_config": dict(QFORMER),
        "context": context,
        "text_conditioning": {"sources": sources, "max_tokens": max_tokens},
        "text_config": opt,
    }


def _opt_dict(**over) -> dict:
    from transformers import OPTConfig

    from .avblip_ref import opt_text_config_dict

    return opt_text_config_dict(OPTConfig(**dict(OPT_COMMON, **over)))


def _ctx(spec: str) -> dict:
    return {"spec": spec, "max_offset": 2, "qformer_config": dict(QFORMER), "fusion": dict(FUSION)}


@dataclass
class ModelSpec:
    name: str
    seed: int
    config_fn: object  # () -> config dict
    tokenizer_layout: str  # fast | slow
    f16: str  # which tensors are stored f16: "none" | "embed" (OPT embed_tokens) | "language_model" (all OPT)
    tasks: list[str]
    text_keys: list[str]


MODELS: dict[str, ModelSpec] = {
    "avblip-ctx-text": ModelSpec(
        "avblip-ctx-text", 1,  # seeds: scanned 1..4 + the first guess; see README (EOS mix, few low margins)
        lambda: base_config("actions", {"actions": "", "confirmation": ""}, _ctx("-2,-1,0,+1,+2"),
                            ["subtitle", "description"], 24, _opt_dict(do_layer_norm_before=True,
                                                                       word_embed_proj_dim=32)),
        "slow", "language_model", ["actions"], ["none", "sub", "subdesc"]),
    "avblip-base": ModelSpec(
        "avblip-base", 3,
        lambda: base_config("confirmation", {"actions": "", "confirmation": ""}, None, [], 24,
                            _opt_dict(do_layer_norm_before=True, word_embed_proj_dim=32)),
        "slow", "embed", ["confirmation"], ["none"]),
    "avblip-multitask": ModelSpec(
        "avblip-multitask", 3,
        lambda: base_config("multitask", {"actions": "actions:", "confirmation": "confirm:"}, _ctx("-2,-1,0,+1,+2"),
                            ["subtitle", "description"], 24, _opt_dict(do_layer_norm_before=False,
                                                                       word_embed_proj_dim=16)),
        "slow", "none", ["actions", "confirmation"], ["none", "sub", "subdesc"]),
}

# ----------------------------------------------------------------------------------------------------------------
# videos

LONG_SUB = ("okay so now we are going to take the big frying pan, pour in two spoons of olive oil, wait until "
            "it shimmers and then slowly add the chopped onions while stirring")
# per clip: (Tv, Ta or None = absent, Tg or None = absent, sidecar annotation text fields)
VIDEOS = {
    "v1": [
        (3, 4, 5, dict(subtitle="now take the fish out", description="A person lifts fish from a pan.",
                       actions="pick fish, place fish on paper towel",
                       sentence="I will remove the fish from the pan.")),
    ],
    "v2": [
        (1, None, None, dict(description="Someone holds a knife over a cutting board.")),
        (9, 0, 2, dict(subtitle="Ajoutez la crème fraîche et le jalapeño 🌶️ — très bien! " + LONG_SUB,
                       description="")),
    ],
    "v7": [
        (2, 3, 4, dict(subtitle="wash the potatoes", description="Potatoes are rinsed under water.",
                       actions="pick potato, wash potato")),
        (5, None, 0, dict(subtitle="", description="A hand picks up a peeler.")),
        (1, 0, None, dict()),
        (7, 6, 3, dict(subtitle=LONG_SUB, description="Oil is poured into a hot pan.",
                       sentence="I will pour the oil into the pan.")),
        (4, 2, None, dict(subtitle="café au lait, s'il vous plaît", description="")),
        (8, None, 6, dict(subtitle="put it on the stove\nand wait", description="The pan is placed on a burner.")),
        (6, 1, 1, dict(subtitle="done", description="The dish is served on a white plate.",
                       actions="place plate", sentence="The dish is ready.")),
    ],
}
VIDEO_SEED = 4242


def write_videos(out_dir: Path) -> dict:
    import torch

    from .safetensors_io import check_roundtrip, save_file_deterministic

    vdir = out_dir / "videos"
    vdir.mkdir(parents=True, exist_ok=True)
    for vi, (name, clips) in enumerate(sorted(VIDEOS.items())):
        g = torch.Generator().manual_seed(VIDEO_SEED + vi)
        tensors = {}
        anns = []
        t0 = 0.0
        for i, (tv, ta, tg, text) in enumerate(clips):
            tensors[f"clip.{i}.video"] = torch.randn((tv, MODALITIES["video_dim"]), generator=g)
            tensors[f"clip.{i}.image"] = torch.randn((tv, MODALITIES["image_dim"]), generator=g)
            if ta is not None:
                tensors[f"clip.{i}.audio"] = torch.randn((ta, MODALITIES["audio_dim"]), generator=g)
            if tg is not None:
                tensors[f"clip.{i}.subtitle"] = torch.randn((tg, MODALITIES["subtitle_dim"]), generator=g)
            dur = 2.0 + tv
            ann = {"id": i, "segment": [t0, t0 + dur]}
            ann.update(text)
            anns.append(ann)
            t0 += dur + 0.5
        meta = {"num_clips": str(len(clips)), "format": "avblip-features-1"}
        save_file_deterministic(tensors, vdir / f"{name}.safetensors", metadata=meta)
        check_roundtrip(tensors, vdir / f"{name}.safetensors", metadata=meta)
        side = {"video_id": f"golden-{name}", "duration": t0, "annotations": anns}
        (vdir / f"{name}.json").write_text(json.dumps(side, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    return {name: [dict(Tv=c[0], Ta=c[1], Tg=c[2], text_keys=sorted(c[3])) for c in clips]
            for name, clips in VIDEOS.items()}


# ----------------------------------------------------------------------------------------------------------------
# model construction


def _torch_setup():
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    torch.backends.mha.set_fastpath_enabled(False)
    return torch


def scale_opt_logits(lm) -> None:
    """EOS row x eos_embed_scale; logits x logit_gain (wider decision margins)."""
    import torch

    with torch.no_grad():
        lm.get_input_embeddings().weight[NEWLINE] *= INIT["eos_embed_scale"]
        dec = lm.model.decoder
        if dec.project_out is not None:
            dec.project_out.weight *= INIT["logit_gain"]
        elif dec.final_layer_norm is not None:
            dec.final_layer_norm.weight *= INIT["logit_gain"]
            dec.final_layer_norm.bias *= INIT["logit_gain"]
        else:
            dec.layers[-1].final_layer_norm.weight *= INIT["logit_gain"]
            dec.layers[-1].final_layer_norm.bias *= INIT["logit_gain"]


def init_weights(model, seed: int) -> None:
    import torch

    from .golden_opt import init_weights as init_opt

    init_opt(model.language_model, seed)
    scale_opt_logits(model.language_model)
    g = torch.Generator().manual_seed(seed + 100)
    ln_std = 0.2
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("language_model."):
                continue
            leaf = name.rsplit(".", 1)[-1]
            is_ln = ("LayerNorm" in name or "layernorm" in name or ".norm1." in name or ".norm2." in name)
            if name in ("query_tokens", "context_query_tokens"):
                v = torch.randn(p.shape, generator=g) * INIT["query_tokens_std"]
            elif name == "subtitle_unk":
                v = torch.randn(p.shape, generator=g) * INIT["subtitle_unk_std"]
            elif name.endswith(("context_offset_embeddings.weight", "segment_embeddings.weight")):
                v = torch.randn(p.shape, generator=g) * INIT["embedding_std"]
            elif is_ln and leaf == "weight":
                v = 1.0 + torch.randn(p.shape, generator=g) * ln_std
            elif is_ln and leaf == "bias":
                v = torch.randn(p.shape, generator=g) * INIT["layer_norm_bias_std"]
            elif name == "language_projection.weight":
                v = torch.randn(p.shape, generator=g) * (INIT["projection_gain"] / math.sqrt(p.shape[1]))
            elif name.endswith(("attention.query.weight", "attention.key.weight")):
                v = torch.randn(p.shape, generator=g) * (INIT["qk_weight_gain"] / math.sqrt(p.shape[1]))
            elif name.endswith("in_proj_weight"):
                h = p.shape[1]
                v = torch.randn(p.shape, generator=g) * (INIT["linear_weight_gain"] / math.sqrt(h))
                v[: 2 * h] *= INIT["qk_weight_gain"] / INIT["linear_weight_gain"]
            elif leaf in ("weight",) and p.dim() == 2:
                v = torch.randn(p.shape, generator=g) * (INIT["linear_weight_gain"] / math.sqrt(p.shape[1]))
            elif leaf in ("bias", "in_proj_bias"):
                v = torch.randn(p.shape, generator=g) * INIT["linear_bias_std"]
            else:
                raise RuntimeError(f"init_weights: unhandled parameter {name} {tuple(p.shape)}")
            p.copy_(v.to(p.dtype))


def build_and_save(spec: ModelSpec, seed: int, model_dir: Path, tokenizer) -> None:
    torch = _torch_setup()
    from .avblip_ref import AvblipModel

    if model_dir.exists():
        shutil.rmtree(model_dir)
    torch.manual_seed(seed)
    model = AvblipModel(spec.config_fn()).eval()
    init_weights(model, seed)
    dtypes = {}
    for k in model.state_dict_for_save():
        if (spec.f16 == "embed" and k == "language_model.model.decoder.embed_tokens.weight") or \
                (spec.f16 == "language_model" and k.startswith("language_model.")):
            dtypes[k] = torch.float16
    model.save_pretrained(model_dir, tokenizer, dtypes=dtypes, tokenizer_layout=spec.tokenizer_layout)
    for p in model_dir.iterdir():
        p.chmod(0o644)


# ----------------------------------------------------------------------------------------------------------------
# goldens


def _combos(spec: ModelSpec, model, videos):
    specs = CONTEXT_SPECS if model.has_context else ["0"]
    for vname in sorted(videos):
        feats, _ = videos[vname]
        for c in range(len(feats)):
            for sp in specs:
                for tk in spec.text_keys:
                    for task in spec.tasks:
                        yield vname, c, sp, tk, task


def _want_stages(vname: str, c: int, sp: str, tk: str, has_context: bool) -> bool:
    if has_context:
        if vname == "v7":
            return sp in ("-2,-1,0,+1,+2", "*,0,*") and tk == "subdesc"
        return (vname, c) in (("v1", 0), ("v2", 1)) and tk == "subdesc"
    return True  # avblip-base: every clip (text none only)


def compute_goldens(spec: ModelSpec, model, tokenizer, videos, strict: bool = True):
    torch = _torch_setup()
    from .avblip_ref import spec_key
    from .golden_opt import Margins, generate

    margins = Margins()
    tensors = {}
    runs = []
    n_eos = {"greedy": 0, "beam4": 0}
    n_runs = 0
    checks = {"generate_via_model_identical": 0, "manual_stage_max_abs_diff": 0.0}
    low = []
    failures = []
    for vname, c, sp, tk, task in _combos(spec, model, videos):
        feats, side = videos[vname]
        base = f"{vname}.c{c}.{spec_key(sp)}.{tk}.{task}"
        with torch.no_grad():
            emb, st = model.prefix_embeds(feats, side, c, sp, tokenizer, text_sources=TEXT_SETTINGS[tk], task=task)
        for v, kw in VARIANTS.items():
            r = generate(model.language_model, f"{base}.{v}", inputs_embeds=emb[0], eos_token_id=NEWLINE,
                         pad_token_id=1, **kw)
            margins.merge(r.margins)
            tensors[f"{base}.{v}.ids"] = torch.tensor(r.ids, dtype=torch.int64)
            gap = _run_gap(r.margins, v)
            tensors[f"{base}.{v}.min_gap"] = torch.tensor([gap], dtype=torch.float32)
            need = MIN_GREEDY_GAP if v == "greedy" else MIN_BEAM_GAP
            if gap < need:
                low.append(dict(run=f"{base}.{v}", min_gap=float(f"{gap:.4g}"),
                                where=[f"{a}={getattr(r.margins, a):.3g} ({r.margins.where.get(a)})"
                                       for a in MARGIN_ATTRS[v] if getattr(r.margins, a) < need]))
            runs.append((vname, c, sp, tk, task, v, r.ids))
            n_runs += 1
            n_eos[v] += int(r.ended_with_eos)
        if _want_stages(vname, c, sp, tk, model.has_context):
            for s in STAGE_NAMES:
                if s in st:
                    tensors[f"{base}.stage.{s}"] = st[s].detach().contiguous()
            tensors[f"{base}.text_ids"] = st["text_ids"]
            man = manual_stages(model, feats, c, st.get("context_offsets", torch.zeros(0)).tolist(),
                                st["text_ids"].tolist(), st["task_prompt_ids"].tolist())
            for s_name, ref in man.items():
                d = float((ref - st[s_name].double()).abs().max())
                checks["manual_stage_max_abs_diff"] = max(checks["manual_stage_max_abs_diff"], d)
                if d > 1e-4:
                    failures.append(f"{base}: stage {s_name} differs from the manual re-implementation by {d}")
            if "context_offsets" in st:
                tensors[f"{base}.context_offsets"] = st["context_offsets"]
    # AvblipModel.generate must agree with the instrumented call (one clip per video)
    for vname, c, sp, tk, task, v, ids in runs:
        if c == 0 and tk == spec.text_keys[-1] and sp in (CONTEXT_SPECS[-1], "0"):
            feats, side = videos[vname]
            kw = dict(VARIANTS[v])
            got = model.generate(feats, side, c, sp, tokenizer, text_sources=TEXT_SETTINGS[tk], task=task,
                                 max_new_tokens=kw["max_new_tokens"], num_beams=kw["num_beams"])
            if got != ids:
                raise RuntimeError(f"AvblipModel.generate differs for {vname} c{c} {sp} {tk} {task} {v}")
            checks["generate_via_model_identical"] += 1
    # float64 re-run of the whole pipeline must give identical ids
    m64 = copy.deepcopy(model).double()
    n_same = 0
    for vname, c, sp, tk, task, v, ids in runs:
        feats, side = videos[vname]
        f64 = [{k: t.double() for k, t in clip.items()} for clip in feats]
        with torch.no_grad():
            emb, _ = m64.prefix_embeds(f64, side, c, sp, tokenizer, text_sources=TEXT_SETTINGS[tk], task=task)
        got = generate(m64.language_model, "f64", inputs_embeds=emb[0], eos_token_id=NEWLINE, pad_token_id=1,
                       **VARIANTS[v]).ids
        if got != ids:
            failures.append(f"{vname} c{c} {sp} {tk} {task} {v}: f64 {got} vs f32 {ids}")
        else:
            n_same += 1
    checks["float64_rerun_identical_ids"] = f"{n_same}/{len(runs)}"
    checks["runs_ending_with_eos"] = n_eos
    checks["runs"] = n_runs
    checks["low_margin_runs"] = low
    checks["low_margin_count"] = len(low)
    return tensors, checks, margins, failures


MARGIN_ATTRS = {"greedy": ("greedy_gap",), "beam4": ("beam_gap_k", "beam_gap_2k", "beam_gap_running", "beam_gap_final")}


def _run_gap(m, variant: str) -> float:
    return min(getattr(m, a) for a in MARGIN_ATTRS[variant])


def _metadata(spec: ModelSpec, seed: int, model, checks, margins, videos_info) -> dict[str, str]:
    import torch
    import transformers

    from . import __version__
    from .avblip_ref import CHOICES, spec_key

    def j(x):
        return json.dumps(x, sort_keys=True, ensure_ascii=False)

    specs = CONTEXT_SPECS if model.has_context else ["0"]
    return {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "avblip_tools_version": __version__,
        "torch_version": torch.__version__,
        "transformers_version": transformers.__version__,
        "model": spec.name,
        "seed": str(seed),
        "config": j(model.config),
        "compute": "float32 eval, torch.set_num_threads(1), torch.use_deterministic_algorithms(True), "
                   "torch.backends.mha fast path disabled, attn_implementation=eager, weights re-loaded from the "
                   "saved checkpoint" + {"none": " (stored f32)",
                                         "embed": " (OPT embed_tokens stored f16, upcast to f32; rest f32)",
                                         "language_model": " (every language_model.* tensor stored f16, upcast "
                                                           "to f32; the rest f32)"}[spec.f16],
        "init": j(INIT),
        "variants": j(VARIANTS),
        "names": "{video}.c{clip}.{spec_key}.{text_key}.{task}.{greedy|beam4}.ids (i64, new tokens only, EOS "
                 "included if produced, trailing pad stripped); stage tensors {same base}.stage.{name} (f32) and "
                 "{base}.text_ids (i64), {base}.context_offsets (i64, resolved offsets in E_ctx order)",
        "spec_keys": j({sp: spec_key(sp) for sp in specs}),
        "text_keys": j(TEXT_SETTINGS),
        "tasks": j(spec.tasks),
        "videos": j(videos_info),
        "stage_subset": ("context models: every clip of v7 with specs -2,-1,0,+1,+2 and *,0,* and text subdesc; "
                         "v1 c0 and v2 c1 with every spec and text subdesc; every task"
                         if model.has_context else "every clip of every video (spec 0, text none)"),
        "stages": j({
            "E_cur": "[S, d_enc] LN_enc(concat_time(video_proj, audio_proj, subtitle_proj)) of the current clip",
            "qformer_out": "[Q, H] qformer(query_tokens, E_cur).last_hidden_state",
            "E_ctx": "[S_ctx, d_enc] concat over resolved offsets of context LN_enc(...) + offset embedding",
            "context_qformer_out": "[Q, H] context_qformer(context_query_tokens, E_ctx)",
            "fusion_out": "[2Q, H] fusion([qformer_out + seg0 ; context_qformer_out + seg1])",
            "projected": "[Q or 2Q, E] language_projection(fusion_out or qformer_out)",
            "prefix": "[Lt + Q|2Q + 1 + Lp, E] = [embed(text_ids) ; projected ; embed(BOS) ; embed(task prompt)]",
        }),
        "generate_call": "language_model.generate(inputs_embeds=prefix[None], attention_mask=ones, "
                         "eos_token_id=50118, pad_token_id=1, do_sample=False, ...variants)",
        "choices": j(CHOICES),
        "min_margins": j(margins.as_json()),
        "margin_definitions": "as golden_opt; per run {base}.{variant}.min_gap (f32 [1], inf = no decision "
                              "measured) = greedy: min greedy_gap over steps; beam4: min of beam_gap_k, "
                              "beam_gap_2k, beam_gap_running, beam_gap_final. Wanted >= %g (greedy) / %g (beam); "
                              "runs below are listed in checks.low_margin_runs (kept: the float64 re-run gives the "
                              "same ids, but an f32 engine may legitimately differ there)"
                              % (MIN_GREEDY_GAP, MIN_BEAM_GAP),
        "checks": j(checks),
        "manual_check": "every stage tensor is re-computed in float64 from the state dict with raw tensor ops "
                        "following docs/avblip-format.md and ARCH_SPEC 1.3 (LN, erf-GELU, q scaled by "
                        "head_dim^-0.5, post-LN fusion) and must agree to 1e-4 (checks.manual_stage_max_abs_diff)",
    }


def load_videos(out_dir: Path) -> dict:
    from .avblip_ref import load_features, load_sidecar

    vids = {}
    for name in sorted(VIDEOS):
        vids[name] = (load_features(out_dir / "videos" / f"{name}.safetensors"),
                      load_sidecar(out_dir / "videos" / f"{name}.json"))
    return vids


def write_model(spec: ModelSpec, out_dir: Path, tokenizer, videos, videos_info, seed=None, strict=True):
    from .avblip_ref import AvblipModel, load_tokenizer
    from .safetensors_io import check_roundtrip, save_file_deterministic

    seed = spec.seed if seed is None else seed
    mdir = out_dir / spec.name
    build_and_save(spec, seed, mdir, tokenizer)
    model = AvblipModel.from_pretrained(mdir)
    tok = load_tokenizer(mdir)
    tensors, checks, margins, failures = compute_goldens(spec, model, tok, videos, strict)
    if failures and strict:
        raise RuntimeError(f"{spec.name} seed {seed}: failures:\n  " + "\n  ".join(failures[:40]))
    meta = _metadata(spec, seed, model, checks, margins, videos_info)
    tensors = {k: v.detach().cpu().contiguous() for k, v in sorted(tensors.items())}
    path = out_dir / f"{spec.name}.golden.safetensors"
    save_file_deterministic(tensors, path, metadata=meta)
    check_roundtrip(tensors, path, metadata=meta)
    path.chmod(0o644)
    return margins, checks, failures


def write_avblip_goldens(out_dir: Path, only: list[str] | None = None, seeds: dict | None = None,
                         strict: bool = True) -> None:
    from .opt_tokenizer import load_opt_tokenizer

    _torch_setup()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    videos_info = write_videos(out_dir)
    videos = load_videos(out_dir)
    tok = load_opt_tokenizer()
    for name, spec in MODELS.items():
        if only and name not in only:
            continue
        margins, checks, failures = write_model(spec, out_dir, tok, videos, videos_info,
                                                seed=(seeds or {}).get(name), strict=strict)
        print(f"{name}: margins {json.dumps(margins.as_json())}")
        print(f"  checks {json.dumps(checks)}")
        if failures:
            print(f"  FAILURES ({len(failures)}): {failures[:10]}")


# ----------------------------------------------------------------------------------------------------------------
# independent re-implementation (raw tensor ops on the state dict, float64) of docs/avblip-format.md / ARCH_SPEC §1.3,
# used to cross-check the HF-module reference on the stage goldens


def _ln(x, w, b, eps):
    import torch

    m = x.mean(-1, keepdim=True)
    v = ((x - m) ** 2).mean(-1, keepdim=True)
    return (x - m) / torch.sqrt(v + eps) * w + b


def _mha(q_in, kv_in, wq, bq, wk, bk, wv, bv, wo, bo, heads):
    import torch

    q = q_in @ wq.T + bq
    k = kv_in @ wk.T + bk
    v = kv_in @ wv.T + bv
    d = q.shape[-1] // heads
    q = q.view(-1, heads, d).transpose(0, 1) * d ** -0.5
    k = k.view(-1, heads, d).transpose(0, 1)
    v = v.view(-1, heads, d).transpose(0, 1)
    a = torch.softmax(q @ k.transpose(-1, -2), dim=-1)
    o = (a @ v).transpose(0, 1).reshape(q_in.shape[0], -1)
    return o @ wo.T + bo


def _manual_encode(sd, pre, clip, unk, eps):
    import torch

    parts = [torch.cat([clip["video"], clip["image"]], -1) @ sd[pre + "video.weight"].T + sd[pre + "video.bias"]]
    a = clip.get("audio")
    if a is not None and a.shape[0]:
        parts.append(a @ sd[pre + "audio.weight"].T + sd[pre + "audio.bias"])
    s = clip.get("subtitle")
    if s is None or s.shape[0] == 0:
        s = unk[None]
    parts.append(s @ sd[pre + "subtitle.weight"].T + sd[pre + "subtitle.bias"])
    return _ln(torch.cat(parts, 0), sd[pre + "layernorm.weight"], sd[pre + "layernorm.bias"], eps)


def _manual_qformer(sd, pre, tokens, enc, qc):
    import torch

    eps, H = qc["layer_norm_eps"], qc["num_attention_heads"]
    g = lambda n: sd[pre + n]  # noqa: E731
    x = _ln(tokens, g("layernorm.weight"), g("layernorm.bias"), eps)
    for i in range(qc["num_hidden_layers"]):
        p = f"encoder.layer.{i}."
        for blk, kv in (("attention", None), ("crossattention", enc)):
            if blk == "crossattention" and i % qc["cross_attention_frequency"] != 0:
                continue
            a = p + blk + ".attention."
            o = _mha(x, x if kv is None else kv, g(a + "query.weight"), g(a + "query.bias"), g(a + "key.weight"),
                     g(a + "key.bias"), g(a + "value.weight"), g(a + "value.bias"),
                     g(p + blk + ".output.dense.weight"), g(p + blk + ".output.dense.bias"), H)
            x = _ln(o + x, g(p + blk + ".output.LayerNorm.weight"), g(p + blk + ".output.LayerNorm.bias"), eps)
        h = x @ g(p + "intermediate_query.dense.weight").T + g(p + "intermediate_query.dense.bias")
        h = 0.5 * h * (1.0 + torch.erf(h / math.sqrt(2.0)))
        h = h @ g(p + "output_query.dense.weight").T + g(p + "output_query.dense.bias")
        x = _ln(h + x, g(p + "output_query.LayerNorm.weight"), g(p + "output_query.LayerNorm.bias"), eps)
    return x


def _manual_fusion(sd, q_cur, q_ctx, fc):
    import torch

    seg = sd["fusion.segment_embeddings.weight"]
    x = torch.cat([q_cur + seg[0], q_ctx + seg[1]], 0)
    E = x.shape[-1]
    eps = fc["layer_norm_eps"]
    for i in range(fc["num_layers"]):
        p = f"fusion.layers.{i}."
        w, b = sd[p + "self_attn.in_proj_weight"], sd[p + "self_attn.in_proj_bias"]
        sa = lambda y: _mha(y, y, w[:E], b[:E], w[E:2 * E], b[E:2 * E], w[2 * E:], b[2 * E:],  # noqa: E731
                            sd[p + "self_attn.out_proj.weight"], sd[p + "self_attn.out_proj.bias"], fc["num_heads"])
        ff = lambda y: torch.relu(y @ sd[p + "linear1.weight"].T + sd[p + "linear1.bias"]) @ \
            sd[p + "linear2.weight"].T + sd[p + "linear2.bias"]  # noqa: E731
        n1 = lambda y: _ln(y, sd[p + "norm1.weight"], sd[p + "norm1.bias"], eps)  # noqa: E731
        n2 = lambda y: _ln(y, sd[p + "norm2.weight"], sd[p + "norm2.bias"], eps)  # noqa: E731
        if fc["norm_first"]:
            x = x + sa(n1(x))
            x = x + ff(n2(x))
        else:
            x = n1(x + sa(x))
            x = n2(x + ff(x))
    return x


def manual_stages(model, feats, clip_idx, offsets, text_ids, prompt_ids) -> dict:
    import torch

    c = model.config
    sd = {k: v.detach().double() for k, v in model.state_dict().items()}
    f = [{k: t.double() for k, t in clip.items()} for clip in feats]
    eps = c["encoder_layer_norm_eps"]
    out = {"E_cur": _manual_encode(sd, "input_proj.", f[clip_idx], sd["subtitle_unk"], eps)}
    out["qformer_out"] = _manual_qformer(sd, "qformer.", sd["query_tokens"][0], out["E_cur"], c["qformer_config"])
    z = out["qformer_out"]
    if c.get("context") is not None:
        R = c["context"]["max_offset"]
        parts = [_manual_encode(sd, "context_input_proj.", f[clip_idx + o], sd["subtitle_unk"], eps)
                 + sd["context_offset_embeddings.weight"][max(-R, min(R, o)) + R] for o in offsets]
        out["E_ctx"] = torch.cat(parts, 0)
        out["context_qformer_out"] = _manual_qformer(sd, "context_qformer.", sd["context_query_tokens"][0],
                                                     out["E_ctx"], c["context"]["qformer_config"])
        z = out["fusion_out"] = _manual_fusion(sd, out["qformer_out"], out["context_qformer_out"],
                                               c["context"]["fusion"])
    out["projected"] = z @ sd["language_projection.weight"].T + sd["language_projection.bias"]
    emb = sd["language_model.model.decoder.embed_tokens.weight"]
    bos = c["text_config"]["bos_token_id"]
    out["prefix"] = torch.cat([emb[list(text_ids)], out["projected"], emb[[bos] + list(prompt_ids)]], 0)
    return out
