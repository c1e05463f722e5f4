"""Golden outputs for BLIP-2 mode: a tiny seeded random transformers `Blip2ForConditionalGeneration` (OPT language
model), saved in the transformers 5 layout (save_pretrained) and in a transformers-4.x-style layout, plus
Q-former / projection / generation goldens computed from given `image_embeds` (the vision tower is skipped).

Writes into OUT (normally tests/fixtures/blip2):
  tiny-blip2-v5/   config.json generation_config.json model.safetensors (save_pretrained; OPT part f16, rest f32)
                   vocab.json merges.txt tokenizer_config.json special_tokens_map.json
  tiny-blip2-v4/   config.json (4.x style, no image_token_index) model.safetensors (the same tensors)
                   vocab.json merges.txt tokenizer_config.json special_tokens_map.json
  features/s{S}.safetensors                   image_embeds [S, vision_hidden]
  tiny-blip2.golden.safetensors               see weights-tools/README.md ("golden blip2")
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

GENERATOR = "avblip_tools.golden_blip2"
GENERATOR_VERSION = "1"

SEED = 26  # chosen by scanning seeds 21..28: every margin passes, 10 of 12 greedy runs end with EOS
NEWLINE = 50118
IMAGE_TOKEN_INDEX = 50265
NUM_QUERY = 8
SIZES = [1, 2, 5, 17, 33, 40]
PROMPTS = {"none": None, "photo": "a photo of"}
VARIANTS = {
    "greedy": dict(num_beams=1, do_sample=False, max_new_tokens=10),
    "beam4": dict(num_beams=4, do_sample=False, max_new_tokens=8, length_penalty=1.0, early_stopping=False,
                  num_return_sequences=1),
}
VISION = dict(hidden_size=24, intermediate_size=48, num_hidden_layers=1, num_attention_heads=4, image_size=28,
              patch_size=14, layer_norm_eps=1e-6)
QFORMER = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64,
               cross_attention_frequency=2, encoder_hidden_size=24)
OPT = dict(vocab_size=50272, hidden_size=32, num_hidden_layers=2, ffn_dim=64, num_attention_heads=4,
           max_position_embeddings=256, word_embed_proj_dim=32, do_layer_norm_before=True, pad_token_id=1,
           bos_token_id=2, eos_token_id=NEWLINE, tie_word_embeddings=True)
MIN_GREEDY_GAP = 1e-2
MIN_BEAM_GAP = 1e-3
V4_TRANSFORMERS_VERSION = "4.46.3"

KEY_LAYOUT_DOC = (
    "transformers 5.27.1 has no checkpoint conversion / key mapping for blip-2 (conversion_mapping.py has no "
    "blip_2 entry; Blip2ForConditionalGeneration keeps `self.language_model = AutoModelForCausalLM` and has no "
    "_checkpoint_conversion_mapping), so the tensor names of the 4.x and 5.x layouts are identical: "
    "query_tokens, qformer.layernorm.*, qformer.encoder.layer.{i}.*, language_projection.*, "
    "language_model.model.decoder.*, [language_model.lm_head.weight], vision_model.*. "
    "tiny-blip2-v5 = Blip2ForConditionalGeneration.save_pretrained (5.27.1) after language_model.half() (every "
    "language_model.* tensor F16, query_tokens / qformer.* / language_projection.* / vision_model.* F32): the tied "
    "language_model.lm_head.weight is NOT stored; config has image_token_index 50265 (HF 5 puts num_query_tokens "
    "<image> ids before BOS in input_ids and masked_scatters the projected queries there). tiny-blip2-v4 = exactly "
    "the same tensors (names, dtypes, values; no lm_head either: 4.x safetensors drop the tied copy, only the old "
    ".bin shards carried it), written by safetensors_io in sorted order, metadata {format: pt}; config.json in "
    "the 4.x style: no "
    "image_token_index (legacy path: [queries][BOS][prompt] concatenated by the model), "
    "transformers_version " + V4_TRANSFORMERS_VERSION + ", `torch_dtype` instead of `dtype`, text_config without "
    "vocab_size (OPTConfig default 50272, like the pre-4.47 hub config), no generation_config.json; tokenizer in "
    "the facebook/opt-* slow layout (vocab.json + merges.txt). The v4 directory loads in transformers 5.27.1 "
    "(checked: identical state dict), but HF 5's Blip2ForConditionalGeneration.generate cannot run it "
    "(it requires image_token_index)."
)


def _torch_setup():
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    return torch


def _config():
    from transformers import Blip2Config, Blip2QFormerConfig, Blip2VisionConfig, OPTConfig

    return Blip2Config(vision_config=Blip2VisionConfig(**VISION).to_dict(),
                       qformer_config=Blip2QFormerConfig(**QFORMER).to_dict(),
                       text_config=OPTConfig(**OPT).to_dict(), num_query_tokens=NUM_QUERY,
                       image_token_index=IMAGE_TOKEN_INDEX)


def init_weights(model, seed: int) -> None:
    import torch

    from .golden_avblip import INIT, scale_opt_logits
    from .golden_opt import init_weights as init_opt

    init_opt(model.language_model, seed)
    scale_opt_logits(model.language_model)
    g = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("language_model."):
                continue
            leaf = name.rsplit(".", 1)[-1]
            is_ln = "LayerNorm" in name or "layernorm" in name or "layer_norm" in name
            if name == "query_tokens":
                v = torch.randn(p.shape, generator=g) * INIT["query_tokens_std"]
            elif name.startswith("vision_model.embeddings.") and leaf != "bias":
                v = torch.randn(p.shape, generator=g) * 0.5
            elif is_ln and leaf == "weight":
                v = 1.0 + torch.randn(p.shape, generator=g) * 0.2
            elif is_ln and leaf == "bias":
                v = torch.randn(p.shape, generator=g) * INIT["layer_norm_bias_std"]
            elif name == "language_projection.weight":
                v = torch.randn(p.shape, generator=g) * (INIT["projection_gain"] / math.sqrt(p.shape[1]))
            elif name.endswith(("attention.query.weight", "attention.key.weight")):
                v = torch.randn(p.shape, generator=g) * (INIT["qk_weight_gain"] / math.sqrt(p.shape[1]))
            elif leaf == "weight" and p.dim() >= 2:
                fan_in = p[0].numel()
                v = torch.randn(p.shape, generator=g) * (INIT["linear_weight_gain"] / math.sqrt(fan_in))
            elif leaf == "bias":
                v = torch.randn(p.shape, generator=g) * INIT["linear_bias_std"]
            else:
                raise RuntimeError(f"init_weights: unhandled parameter {name} {tuple(p.shape)}")
            p.copy_(v.to(p.dtype))


def _v4_config(model_dir_v5: Path) -> dict:
    c = json.loads((model_dir_v5 / "config.json").read_text())
    c.pop("image_token_index", None)
    c.pop("image_token_id", None)
    c["transformers_version"] = V4_TRANSFORMERS_VERSION
    if "dtype" in c:
        c["torch_dtype"] = c.pop("dtype")
    for sub in ("vision_config", "qformer_config", "text_config"):
        s = c.get(sub, {})
        if "dtype" in s:
            s["torch_dtype"] = s.pop("dtype")
        s.pop("transformers_version", None)
    c["text_config"].pop("vocab_size", None)
    return dict(sorted(c.items()))


def build_and_save(out_dir: Path, tokenizer, seed: int = SEED) -> None:
    torch = _torch_setup()
    from safetensors import safe_open
    from transformers import Blip2ForConditionalGeneration, GenerationConfig

    from .opt_tokenizer import write_slow_layout
    from .safetensors_io import save_file_deterministic

    v5, v4 = out_dir / "tiny-blip2-v5", out_dir / "tiny-blip2-v4"
    for d in (v5, v4):
        if d.exists():
            shutil.rmtree(d)
    torch.manual_seed(seed)
    model = Blip2ForConditionalGeneration._from_config(_config(), attn_implementation="eager")
    init_weights(model, seed)
    model.eval()
    model.generation_config = GenerationConfig(bos_token_id=2, eos_token_id=NEWLINE, pad_token_id=1)
    model.language_model.half()  # OPT stored f16 (size); Q-former / projection / vision stay f32
    model.save_pretrained(str(v5))
    write_slow_layout(v5)

    v4.mkdir(parents=True)
    with safe_open(str(v5 / "model.safetensors"), "pt") as f:
        sd = {k: f.get_tensor(k) for k in f.keys()}
    assert "language_model.lm_head.weight" not in sd
    save_file_deterministic(sd, v4 / "model.safetensors", metadata={"format": "pt"})
    (v4 / "config.json").write_text(json.dumps(_v4_config(v5), indent=2, sort_keys=True) + "\n")
    write_slow_layout(v4)
    for d in (v5, v4):
        for p in d.iterdir():
            p.chmod(0o644)


def write_features(out_dir: Path):
    torch = _torch_setup()
    from .safetensors_io import check_roundtrip, save_file_deterministic

    fdir = out_dir / "features"
    fdir.mkdir(parents=True, exist_ok=True)
    feats = {}
    for s in SIZES:
        g = torch.Generator().manual_seed(9000 + s)
        t = {"image_embeds": torch.randn((s, VISION["hidden_size"]), generator=g)}
        save_file_deterministic(t, fdir / f"s{s}.safetensors", metadata={"format": "pt"})
        check_roundtrip(t, fdir / f"s{s}.safetensors", metadata={"format": "pt"})
        feats[s] = t["image_embeds"]
    return feats


def _load(model_dir: Path):
    torch = _torch_setup()
    from transformers import Blip2ForConditionalGeneration

    m = Blip2ForConditionalGeneration.from_pretrained(str(model_dir), dtype=torch.float32,
                                                      attn_implementation="eager")
    m.eval()
    return m


def compute_goldens(model, tokenizer, feats):
    torch = _torch_setup()
    from .golden_avblip import MARGIN_ATTRS, _run_gap
    from .golden_opt import Margins, generate

    tensors = {}
    margins = Margins()
    low = []
    checks = {"hf_generate_identical": 0, "runs_ending_with_eos": {"greedy": 0, "beam4": 0}}
    emb_layer = model.language_model.get_input_embeddings()
    for s in SIZES:
        x = feats[s][None]
        with torch.no_grad():
            q = model.qformer(query_embeds=model.query_tokens, encoder_hidden_states=x,
                              encoder_attention_mask=torch.ones(x.shape[:2], dtype=torch.long)).last_hidden_state
            p = model.language_projection(q)
        for pk, prompt in PROMPTS.items():
            base = f"s{s}.{pk}"
            pids = tokenizer(prompt, add_special_tokens=False).input_ids if prompt else []
            with torch.no_grad():
                tail = emb_layer(torch.tensor([2] + pids, dtype=torch.long))
            prefix = torch.cat([p[0], tail], dim=0)
            tensors[f"{base}.qformer_out"] = q[0].contiguous()
            tensors[f"{base}.projected"] = p[0].contiguous()
            tensors[f"{base}.prompt_ids"] = torch.tensor(pids, dtype=torch.int64)
            for v, kw in VARIANTS.items():
                r = generate(model.language_model, f"{base}.{v}", inputs_embeds=prefix, eos_token_id=NEWLINE,
                             pad_token_id=1, **kw)
                margins.merge(r.margins)
                gap = _run_gap(r.margins, v)
                tensors[f"{base}.{v}.ids"] = torch.tensor(r.ids, dtype=torch.int64)
                tensors[f"{base}.{v}.min_gap"] = torch.tensor([gap], dtype=torch.float32)
                checks["runs_ending_with_eos"][v] += int(r.ended_with_eos)
                need = MIN_GREEDY_GAP if v == "greedy" else MIN_BEAM_GAP
                if gap < need:
                    low.append(dict(run=f"{base}.{v}", min_gap=float(f"{gap:.4g}"),
                                    where=[f"{a}={getattr(r.margins, a):.3g}" for a in MARGIN_ATTRS[v]
                                           if getattr(r.margins, a) < need]))
                # HF 5 Blip2ForConditionalGeneration.generate on the same image_embeds (vision tower bypassed)
                hf = _hf_generate(model, x, pids, kw)
                if hf != r.ids:
                    raise RuntimeError(f"{base}.{v}: HF Blip2ForConditionalGeneration.generate gives {hf}, "
                                       f"reference {r.ids}")
                checks["hf_generate_identical"] += 1
    checks["low_margin_runs"] = low
    checks["low_margin_count"] = len(low)
    return tensors, checks, margins


def _hf_generate(model, image_embeds, pids, kw) -> list[int]:
    torch = _torch_setup()
    from transformers.modeling_outputs import BaseModelOutputWithPooling

    vm = model.vision_model
    orig = vm.forward
    vm.forward = lambda *a, **k: BaseModelOutputWithPooling(last_hidden_state=image_embeds)
    try:
        ids = [IMAGE_TOKEN_INDEX] * NUM_QUERY + [2] + pids
        inp = torch.tensor([ids], dtype=torch.long)
        out = model.generate(pixel_values=torch.zeros(1, 3, VISION["image_size"], VISION["image_size"]),
                             input_ids=inp, attention_mask=torch.ones_like(inp), eos_token_id=NEWLINE,
                             pad_token_id=1, **kw)
    finally:
        vm.forward = orig
    seq = out[0, len(ids):].tolist()
    while seq and seq[-1] == 1:
        seq.pop()
    return seq


def write_blip2_goldens(out_dir: Path, seed: int | None = None) -> None:
    torch = _torch_setup()
    import transformers

    from . import __version__
    from .golden_avblip import INIT
    from .opt_tokenizer import load_opt_tokenizer
    from .safetensors_io import check_roundtrip, save_file_deterministic

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tok = load_opt_tokenizer()
    seed = SEED if seed is None else seed
    build_and_save(out_dir, tok, seed)
    feats = write_features(out_dir)
    model = _load(out_dir / "tiny-blip2-v5")
    m4 = _load(out_dir / "tiny-blip2-v4")
    sd5, sd4 = model.state_dict(), m4.state_dict()
    assert sorted(sd5) == sorted(sd4) and all(torch.equal(sd5[k], sd4[k]) for k in sd5), "v4 != v5 weights"
    assert m4.config.image_token_index is None
    del m4
    tensors, checks, margins = compute_goldens(model, tok, feats)
    checks["v4_state_dict_identical_to_v5"] = True

    def j(x):
        return json.dumps(x, sort_keys=True, ensure_ascii=False)

    meta = {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "avblip_tools_version": __version__,
        "torch_version": torch.__version__,
        "transformers_version": transformers.__version__,
        "seed": str(seed),
        "config": j(json.loads((out_dir / "tiny-blip2-v5" / "config.json").read_text())),
        "init": j(dict(INIT, vision="embeddings N(0, 0.5^2), linear gain 2")),
        "sizes": j(SIZES),
        "prompts": j(PROMPTS),
        "variants": j(VARIANTS),
        "features": "features/s{S}.safetensors: image_embeds f32 [S, 24], torch.Generator seed 9000 + S, N(0, 1) "
                    "(stand-ins for vision_model outputs; the vision tower is never run)",
        "names": "s{S}.{prompt_key}.qformer_out f32 [Q, H]; .projected f32 [Q, E]; .prompt_ids i64 (no BOS); "
                 ".greedy.ids / .beam4.ids i64 (new tokens only, EOS included if produced, trailing pad stripped); "
                 ".greedy.min_gap / .beam4.min_gap f32 [1]",
        "computation": "qformer(query_embeds=query_tokens, encoder_hidden_states=image_embeds[None], "
                       "encoder_attention_mask=ones) -> language_projection -> "
                       "language_model.generate(inputs_embeds=[projected ; embed(BOS=2) ; embed(prompt_ids)], "
                       "attention_mask=ones, eos_token_id=50118, pad_token_id=1, do_sample=False, ...variants)",
        "hf_generate_check": "every run equals Blip2ForConditionalGeneration.generate (transformers "
                             f"{transformers.__version__}) with vision_model.forward replaced to return "
                             "image_embeds, input_ids = [image_token_index]*num_query_tokens + [BOS] + prompt_ids, "
                             "attention_mask ones, same generation kwargs; HF 5 returns the input ids too, they are "
                             "cut off. Ordering [queries][BOS][prompt] is identical to HF 5 (placeholders before "
                             "BOS) and to the HF 4.x legacy path; differences of HF 4.x legacy generate: it returns "
                             "a BOS before the new tokens and shifts max_length/min_length by num_query_tokens - 1 "
                             "/ num_query_tokens (irrelevant with max_new_tokens)",
        "layouts": KEY_LAYOUT_DOC,
        "tokenizer": "both: facebook/opt-* slow layout copied from data/opt-bpe (50265 entries, no <image> token "
                     "added; the hub processor adds <image> = 50265)",
        "compute": "float32 eval, 1 thread, deterministic algorithms, eager attention, from tiny-blip2-v5 as "
                   "re-loaded with from_pretrained(dtype=float32) (OPT values f16-rounded)",
        "min_margins": j(margins.as_json()),
        "margin_definitions": "as golden_avblip (greedy >= %g, beam >= %g; low runs in checks.low_margin_runs)"
                              % (MIN_GREEDY_GAP, MIN_BEAM_GAP),
        "checks": j(checks),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in sorted(tensors.items())}
    path = out_dir / "tiny-blip2.golden.safetensors"
    save_file_deterministic(tensors, path, metadata=meta)
    check_roundtrip(tensors, path, metadata=meta)
    path.chmod(0o644)
    print(f"blip2: margins {json.dumps(margins.as_json())}")
    print(f"  checks {json.dumps(checks)}")
