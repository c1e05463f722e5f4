"""Convert a salesforce/LAVIS `Blip2OPT` checkpoint (e.g. blip2_pretrained_opt2.7b.pth) to the transformers
`Blip2ForConditionalGeneration.save_pretrained` layout that avblip loads.

Renaming = transformers' `models/blip_2/convert_blip_2_original_to_pytorch.py` (`create_rename_keys` + the loop
after it; ARCH_SPEC §1.10):

  visual_encoder.cls_token                 -> vision_model.embeddings.class_embedding
  visual_encoder.pos_embed                 -> vision_model.embeddings.position_embedding
  visual_encoder.patch_embed.proj.*        -> vision_model.embeddings.patch_embedding.*
  ln_vision.*                              -> vision_model.post_layernorm.*
  visual_encoder.blocks.{i}.norm1/norm2.*  -> vision_model.encoder.layers.{i}.layer_norm1/layer_norm2.*
  visual_encoder.blocks.{i}.attn.qkv.weight-> vision_model.encoder.layers.{i}.self_attn.qkv.weight
  visual_encoder.blocks.{i}.attn.proj.*    -> vision_model.encoder.layers.{i}.self_attn.projection.*
  visual_encoder.blocks.{i}.mlp.fc1/fc2.*  -> vision_model.encoder.layers.{i}.mlp.fc1/fc2.*
  visual_encoder.blocks.{i}.attn.q_bias + v_bias
                                           -> vision_model.encoder.layers.{i}.self_attn.qkv.bias
                                              = cat(q_bias, zeros_like(v_bias), v_bias)   (read_in_q_v_bias)
  Qformer.bert.embeddings.LayerNorm.*      -> qformer.layernorm.*
  Qformer.bert.*                           -> qformer.*           then  attention.self -> attention.attention
                                              (crossattention.self -> crossattention.attention too)
  opt_proj.*                               -> language_projection.*
  opt_model.*                              -> language_model.*
  query_tokens                             -> query_tokens

Dropped (not in the OPT-flavoured HF model; every one is reported): Qformer.bert.embeddings.word_embeddings /
position_embeddings / position_ids, the text FFN `Qformer.bert.encoder.layer.{i}.intermediate.*` / `.output.*`
(not `intermediate_query` / `output_query` / `attention.output`), `Qformer.cls.*`, any `position_ids`, and the
tied `lm_head.weight` (when it equals embed_tokens). Anything else that does not land on a parameter of
`Blip2ForConditionalGeneration(config)` is "unexpected": reported, and an error unless allow_unexpected.

The OPT weights are normally not in a LAVIS checkpoint (LAVIS loads facebook/opt-* separately): pass an OPT
save_pretrained directory (`model.decoder.*` or the original `decoder.*` prefix; safetensors or pytorch_model.bin,
single or sharded) to take them from, or just an OPT config (config.json / directory without weights / dict /
OPTConfig) when the checkpoint carries `opt_model.*` itself.

Tensors are written as they are (per-tensor dtype kept, unless `dtype=` casts every floating tensor) straight
into safetensors in the save_pretrained layout (config.json, generation_config.json, model.safetensors or
model-0000i-of-0000N.safetensors + index), without materialising a second copy of the model; the key set and
every shape are checked against `Blip2ForConditionalGeneration(config)` built on the meta device, and
`verify_load=True` additionally loads the result with `from_pretrained` and requires no missing / unexpected /
mismatched keys.

Configuration: LAVIS checkpoints carry none. Every size visible in the tensors is inferred (query count, Q-former
width / depth / FFN / cross-attention frequency / encoder width, ViT width / depth / MLP / patch / image size);
the rest comes from the transformers defaults (= BLIP-2's EVA ViT-g and BERT-base: 16 ViT heads, 12 Q-former
heads, eps 1e-6 / 1e-12) unless given in vision_config / qformer_config (an explicit value that contradicts a
tensor shape is an error). Head counts cannot be inferred: pass them for non-standard models.

CLI: python -m avblip_tools convert-lavis --checkpoint X.pth --opt DIR --out DIR2 [--eva-vit eva_vit_g.pth]
     python -m avblip_tools convert-lavis --self-test
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

NEWLINE = 50118  # BLIP-2 stops at "\n" (LAVIS generate eos_token_id=50118; HF hub text_config.eos_token_id)
IMAGE_TOKEN_INDEX = 50265  # HF >= 4.47 / 5: <image> placeholder id (hub Salesforce/blip2-opt-*)
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json", "merges.txt", "special_tokens_map.json",
                   "added_tokens.json")
LM_HEAD = "language_model.lm_head.weight"
EMBED = "language_model.model.decoder.embed_tokens.weight"

# --- renaming -------------------------------------------------------------------------------------------------

_EXACT = {
    "visual_encoder.cls_token": "vision_model.embeddings.class_embedding",
    "visual_encoder.pos_embed": "vision_model.embeddings.position_embedding",
    "visual_encoder.patch_embed.proj.weight": "vision_model.embeddings.patch_embedding.weight",
    "visual_encoder.patch_embed.proj.bias": "vision_model.embeddings.patch_embedding.bias",
    "ln_vision.weight": "vision_model.post_layernorm.weight",
    "ln_vision.bias": "vision_model.post_layernorm.bias",
    "Qformer.bert.embeddings.LayerNorm.weight": "qformer.layernorm.weight",
    "Qformer.bert.embeddings.LayerNorm.bias": "qformer.layernorm.bias",
}
_BLOCK = {  # visual_encoder.blocks.{i}.<lavis> -> vision_model.encoder.layers.{i}.<hf>   (create_rename_keys)
    "norm1.weight": "layer_norm1.weight", "norm1.bias": "layer_norm1.bias",
    "norm2.weight": "layer_norm2.weight", "norm2.bias": "layer_norm2.bias",
    "attn.qkv.weight": "self_attn.qkv.weight",
    "attn.q_bias": "self_attn.q_bias", "attn.v_bias": "self_attn.v_bias",  # folded by _fold_qv_bias
    "attn.proj.weight": "self_attn.projection.weight", "attn.proj.bias": "self_attn.projection.bias",
    "mlp.fc1.weight": "mlp.fc1.weight", "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight", "mlp.fc2.bias": "mlp.fc2.bias",
}
_EVA_DEPTH = 39  # LAVIS create_eva_vit_g(depth=39): the last of EVA ViT-g's 40 blocks is not used
_BLOCK_RE = re.compile(r"^visual_encoder\.blocks\.(\d+)\.(.+)$")
_DROP = [
    (re.compile(r"^Qformer\.bert\.embeddings\.(word_embeddings|position_embeddings)\."),
     "Q-former word/position embeddings (no text input in Blip2ForConditionalGeneration)"),
    (re.compile(r"^Qformer\.bert\.encoder\.layer\.\d+\.(intermediate|output)\."),
     "Q-former text FFN (use_qformer_text_input=False)"),
    (re.compile(r"^Qformer\.cls\."), "Q-former MLM/LM head"),
    (re.compile(r"(^|\.)position_ids$"), "position_ids buffer"),
]


def rename_key(key: str) -> str:
    """One LAVIS key -> its HF name (the q_bias/v_bias names are intermediate; see _fold_qv_bias)."""
    if key in _EXACT:
        return _EXACT[key]
    m = _BLOCK_RE.match(key)
    if m and m.group(2) in _BLOCK:
        return f"vision_model.encoder.layers.{m.group(1)}.{_BLOCK[m.group(2)]}"
    # the generic loop of convert_blip2_checkpoint
    if key.startswith("Qformer.bert"):
        key = key.replace("Qformer.bert", "qformer", 1)
    if "attention.self" in key:
        key = key.replace("attention.self", "attention.attention")
    if "opt_proj" in key:
        key = key.replace("opt_proj", "language_projection")
    if key.startswith("opt"):
        key = "language" + key[len("opt"):]
    return key


def drop_reason(key: str) -> str | None:
    for pattern, why in _DROP:
        if pattern.search(key):
            return why
    return None


def _fold_qv_bias(sd: dict, report: dict) -> None:
    """read_in_q_v_bias: qkv.bias = cat(q_bias, zeros_like(v_bias), v_bias)."""
    import torch

    for qk in sorted(k for k in sd if k.endswith(".self_attn.q_bias")):
        prefix = qk[: -len("q_bias")]
        vk = prefix + "v_bias"
        if vk not in sd:
            raise ValueError(f"{qk} has no matching v_bias")
        q, v = sd.pop(qk), sd.pop(vk)
        if prefix + "qkv.bias" in sd:
            raise ValueError(f"both q_bias/v_bias and {prefix}qkv.bias present")
        sd[prefix + "qkv.bias"] = torch.cat((q, torch.zeros_like(v, requires_grad=False), v))
        report["folded"].append(prefix + "qkv.bias")
    stray = [k for k in sd if k.endswith(".self_attn.v_bias")]
    if stray:
        raise ValueError(f"v_bias without q_bias: {stray}")


# --- loading --------------------------------------------------------------------------------------------------


def _load_torch(path: Path) -> dict:
    import torch

    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]  # LAVIS: torch.save({"model": state_dict, "optimizer": ..., ...})
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a state dict")
    return obj


def _load_any(path: Path) -> dict:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    return _load_torch(path)


def _load_weights_dir(d: Path) -> dict:
    """A save_pretrained directory's tensors ({} if it has none)."""
    for index_name in ("model.safetensors.index.json", "pytorch_model.bin.index.json"):
        if (d / index_name).is_file():
            files = sorted(set(json.loads((d / index_name).read_text())["weight_map"].values()))
            sd = {}
            for f in files:
                sd.update(_load_any(d / f))
            return sd
    for name in ("model.safetensors", "pytorch_model.bin"):
        if (d / name).is_file():
            return _load_any(d / name)
    return {}


def _opt_source(opt_dir_or_config):
    """-> (OPTConfig, {language_model.* tensor}, directory or None)."""
    from transformers import OPTConfig

    if isinstance(opt_dir_or_config, OPTConfig):
        return opt_dir_or_config, {}, None
    if isinstance(opt_dir_or_config, dict):
        return OPTConfig(**opt_dir_or_config), {}, None
    p = Path(opt_dir_or_config)
    if p.is_file():  # a config.json
        return OPTConfig(**json.loads(p.read_text())), {}, None
    cfg = OPTConfig.from_pretrained(str(p))
    raw = _load_weights_dir(p)
    out = {}
    for k, v in raw.items():
        if k.startswith("model.decoder.") or k == "lm_head.weight":
            out["language_model." + k] = v
        elif k.startswith("decoder."):  # original facebook/opt-* files
            out["language_model.model." + k] = v
        else:
            out["language_model." + k] = v  # lands in "unexpected" if it is not an OPT parameter
    return cfg, out, p


# --- configuration --------------------------------------------------------------------------------------------


def _infer_vision(sd: dict) -> dict:
    out = {}
    if "vision_model.embeddings.class_embedding" in sd:
        out["hidden_size"] = sd["vision_model.embeddings.class_embedding"].shape[-1]
    w = sd.get("vision_model.embeddings.patch_embedding.weight")
    if w is not None:
        out["patch_size"] = w.shape[-1]
        pos = sd.get("vision_model.embeddings.position_embedding")
        if pos is not None:
            side = round((pos.shape[1] - 1) ** 0.5)
            if side * side == pos.shape[1] - 1:
                out["image_size"] = side * w.shape[-1]
    layers = {int(m.group(1)) for k in sd if (m := re.match(r"vision_model\.encoder\.layers\.(\d+)\.", k))}
    if layers:
        out["num_hidden_layers"] = max(layers) + 1
        fc1 = sd.get("vision_model.encoder.layers.0.mlp.fc1.weight")
        if fc1 is not None:
            out["intermediate_size"] = fc1.shape[0]
        out["qkv_bias"] = "vision_model.encoder.layers.0.self_attn.qkv.bias" in sd
    return out


def _infer_qformer(sd: dict) -> dict:
    out = {}
    if "query_tokens" in sd:
        out["hidden_size"] = sd["query_tokens"].shape[-1]
    layers = {int(m.group(1)) for k in sd if (m := re.match(r"qformer\.encoder\.layer\.(\d+)\.", k))}
    if layers:
        out["num_hidden_layers"] = max(layers) + 1
        w = sd.get("qformer.encoder.layer.0.intermediate_query.dense.weight")
        if w is not None:
            out["intermediate_size"] = w.shape[0]
        cross = sorted({int(m.group(1)) for k in sd
                        if (m := re.match(r"qformer\.encoder\.layer\.(\d+)\.crossattention\.", k))})
        if cross:
            freq = cross[1] - cross[0] if len(cross) > 1 else out["num_hidden_layers"]
            if cross[0] != 0 or cross != list(range(0, out["num_hidden_layers"], freq)):
                raise ValueError(f"cross-attention layers {cross} are not every k-th layer from 0")
            out["cross_attention_frequency"] = freq
            out["encoder_hidden_size"] = sd["qformer.encoder.layer.0.crossattention.attention.key.weight"].shape[1]
    return out


def _merge(name: str, inferred: dict, given) -> dict:
    given = dict(given.to_dict() if hasattr(given, "to_dict") else (given or {}))
    for k, v in given.items():
        if k in inferred and inferred[k] != v and k not in ("encoder_hidden_size",):
            raise ValueError(f"{name}.{k}={v} contradicts the checkpoint tensors ({inferred[k]})")
    return {**inferred, **{k: v for k, v in given.items() if k not in ("model_type", "transformers_version")}}


def build_config(sd: dict, text_config, vision_config=None, qformer_config=None,
                 image_token_index: int | None = IMAGE_TOKEN_INDEX, dtype_name: str = "float32"):
    from transformers import Blip2Config, Blip2QFormerConfig, Blip2VisionConfig

    vis = Blip2VisionConfig(**_merge("vision_config", _infer_vision(sd), vision_config))
    qf = Blip2QFormerConfig(**_merge("qformer_config", _infer_qformer(sd), qformer_config))
    text = text_config.to_dict()
    text["eos_token_id"] = NEWLINE
    for k in ("transformers_version", "_name_or_path", "architectures", "dtype", "torch_dtype"):
        text.pop(k, None)
    nq = sd["query_tokens"].shape[1] if "query_tokens" in sd else 32
    cfg = Blip2Config(vision_config=vis.to_dict(), qformer_config=qf.to_dict(), text_config=text,
                      num_query_tokens=nq, image_token_index=image_token_index)
    cfg.architectures = ["Blip2ForConditionalGeneration"]
    cfg.dtype = dtype_name
    return cfg


# --- conversion -----------------------------------------------------------------------------------------------


def _expected(config) -> dict:
    """name -> shape of every tensor of Blip2ForConditionalGeneration(config) (meta device, no memory)."""
    import torch
    from transformers import Blip2ForConditionalGeneration

    with torch.device("meta"):
        model = Blip2ForConditionalGeneration(config)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def rename_state_dict(lavis_sd: dict, report: dict) -> dict:
    out = {}
    for k in sorted(lavis_sd):
        why = drop_reason(k)
        if why:
            report["dropped"].append((k, why))
            continue
        new = rename_key(k)
        if new in out:
            raise ValueError(f"two keys map to {new}")
        if new != k:
            report["renamed"] += 1
        out[new] = lavis_sd[k]
    _fold_qv_bias(out, report)
    return out


def convert(lavis_state_dict_or_path, opt_dir_or_config, out_dir, vision_config=None, *, qformer_config=None,
            eva_vit=None, image_token_index: int | None = IMAGE_TOKEN_INDEX, dtype=None,
            allow_unexpected: bool = False, verify_load: bool = False, max_shard_size: int = 5 * 10**9,
            quiet: bool = False) -> dict:
    """Convert; returns the report {dropped: [(key, why)], unexpected: [...], folded: [...], renamed: n, ...}.

    lavis_state_dict_or_path: a LAVIS state dict, or a .pth (torch.save, `{"model": sd}` unwrapped) / .safetensors.
    opt_dir_or_config: OPT save_pretrained directory (weights taken from it when present) or an OPT config.
    eva_vit: optional EVA ViT-g state dict / path (LAVIS eva_vit_g.pth, keys without `visual_encoder.`), used for
        the visual_encoder.* keys the checkpoint lacks; its keys outside the HF vision tower are dropped.
    dtype: None keeps every tensor's dtype; a torch dtype casts every floating tensor.
    """
    import torch

    report = {"dropped": [], "unexpected": [], "folded": [], "renamed": 0, "from_opt_dir": 0, "from_eva_vit": 0}
    sd = lavis_state_dict_or_path
    if not isinstance(sd, dict):
        sd = _load_any(Path(sd))
    sd = dict(sd)
    if eva_vit is not None:
        # LAVIS create_eva_vit_g: VisionTransformer(depth=39) loads eva_vit_g.pth (40 blocks) with strict=False, so
        # only the blocks below the depth and the embedding tensors are used; everything else is dropped.
        vit = eva_vit if isinstance(eva_vit, dict) else _load_any(Path(eva_vit))
        depth = int(dict(vision_config or {}).get("num_hidden_layers", _EVA_DEPTH))
        for k in sorted(vit):
            lk = "visual_encoder." + k
            m = _BLOCK_RE.match(lk)
            if lk in _EXACT or (m and m.group(2) in _BLOCK and int(m.group(1)) < depth):
                if lk not in sd:
                    sd[lk] = vit[k]
                    report["from_eva_vit"] += 1
            else:
                report["dropped"].append((f"eva_vit:{k}", f"not used by the LAVIS visual encoder (depth {depth})"))
    hf = rename_state_dict(sd, report)

    text_cfg, opt_sd, opt_dir = _opt_source(opt_dir_or_config)
    for k, v in opt_sd.items():
        if k not in hf:  # the checkpoint's own opt_model.* wins
            hf[k] = v
            report["from_opt_dir"] += 1
    if dtype is not None:
        hf = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in hf.items()}

    qt = hf.get("query_tokens")
    dtype_name = str(qt.dtype).replace("torch.", "") if qt is not None else "float32"
    config = build_config(hf, text_cfg, vision_config, qformer_config, image_token_index, dtype_name)
    expected = _expected(config)

    tie = bool(config.text_config.tie_word_embeddings) and LM_HEAD in expected
    if tie and LM_HEAD in hf:
        head = hf.pop(LM_HEAD)
        if EMBED in hf and not torch.equal(head.to(hf[EMBED].dtype), hf[EMBED]):
            raise ValueError(f"{LM_HEAD} differs from {EMBED} but tie_word_embeddings=True")
        report["dropped"].append((LM_HEAD, "tied to embed_tokens (not stored by save_pretrained)"))
    need = {k: s for k, s in expected.items() if not (tie and k == LM_HEAD)}

    for k in sorted(set(hf) - set(need)):
        report["unexpected"].append(k)
        hf.pop(k)
    missing = sorted(set(need) - set(hf))
    bad_shapes = [(k, tuple(hf[k].shape), need[k]) for k in sorted(hf) if tuple(hf[k].shape) != need[k]]
    report["missing"], report["shape_mismatch"] = missing, bad_shapes

    if not quiet:
        print_report(report)
    problems = []
    if missing:
        hint = ""
        if any(k.startswith("vision_model.") for k in missing):
            hint += " (vision tower: pass eva_vit= / --eva-vit eva_vit_g.pth)"
        if any(k.startswith("language_model.") for k in missing):
            hint += " (OPT: pass an OPT save_pretrained directory with weights)"
        problems.append(f"{len(missing)} missing keys{hint}: {missing[:8]}{' ...' if len(missing) > 8 else ''}")
    if bad_shapes:
        problems.append(f"shape mismatches: {bad_shapes[:8]}")
    if report["unexpected"] and not allow_unexpected:
        problems.append(f"{len(report['unexpected'])} unexpected keys (allow_unexpected=True to drop them): "
                        f"{report['unexpected'][:8]}")
    if problems:
        raise ValueError("convert_lavis: " + "; ".join(problems))

    out_dir = Path(out_dir)
    _write(hf, config, text_cfg, out_dir, max_shard_size)
    if opt_dir is not None:
        for name in TOKENIZER_FILES:
            if (opt_dir / name).is_file():
                shutil.copyfile(opt_dir / name, out_dir / name)
    if verify_load:
        report["load_info"] = verify(out_dir)
    return report


def _write(tensors: dict, config, text_cfg, out_dir: Path, max_shard_size: int) -> None:
    from transformers import GenerationConfig

    from .safetensors_io import save_file_deterministic

    out_dir.mkdir(parents=True, exist_ok=True)
    for old in list(out_dir.glob("model*.safetensors")) + list(out_dir.glob("model.safetensors.index.json")):
        old.unlink()
    config.save_pretrained(str(out_dir))
    GenerationConfig(bos_token_id=text_cfg.bos_token_id, eos_token_id=NEWLINE,
                     pad_token_id=text_cfg.pad_token_id).save_pretrained(str(out_dir))
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    shards, cur, size = [], {}, 0
    for k in sorted(tensors):
        n = tensors[k].numel() * tensors[k].element_size()
        if cur and size + n > max_shard_size:
            shards.append(cur)
            cur, size = {}, 0
        cur[k] = tensors[k]
        size += n
    shards.append(cur)
    meta = {"format": "pt"}
    if len(shards) == 1:
        save_file_deterministic(shards[0], out_dir / "model.safetensors", metadata=meta)
        return
    weight_map, total = {}, 0
    for i, shard in enumerate(shards, 1):
        name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file_deterministic(shard, out_dir / name, metadata=meta)
        for k, v in shard.items():
            weight_map[k] = name
            total += v.numel() * v.element_size()
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    (out_dir / "model.safetensors.index.json").write_text(json.dumps(index, indent=2) + "\n")


def verify(out_dir: Path) -> dict:
    """from_pretrained must report no missing / unexpected / mismatched keys."""
    from transformers import Blip2ForConditionalGeneration

    _, info = Blip2ForConditionalGeneration.from_pretrained(str(out_dir), output_loading_info=True)
    info = {k: sorted(map(str, v)) for k, v in info.items()}
    bad = {k: v for k, v in info.items() if v}
    if bad:
        raise ValueError(f"from_pretrained({out_dir}) loading info not clean: {bad}")
    return info


def print_report(report: dict) -> None:
    print(f"[convert-lavis] renamed {report['renamed']} keys, folded {len(report['folded'])} q_bias/v_bias pairs, "
          f"{report['from_opt_dir']} tensors from the OPT directory, {report['from_eva_vit']} from eva_vit, "
          f"{len(report['dropped'])} dropped, {len(report['unexpected'])} unexpected")
    for k, why in report["dropped"]:
        print(f"  dropped     {k}  ({why})")
    for k in report["unexpected"]:
        print(f"  UNEXPECTED  {k}")
    for k in report.get("missing", []):
        print(f"  MISSING     {k}")
    for k, got, want in report.get("shape_mismatch", []):
        print(f"  SHAPE       {k}: {list(got)} != {list(want)}")


# --- self-test ------------------------------------------------------------------------------------------------

_INV_EXACT = {v: k for k, v in _EXACT.items()}
_INV_BLOCK = {v: k for k, v in _BLOCK.items()}


def hf_to_lavis_key(key: str) -> str:
    """Inverse of rename_key (for the self-test)."""
    if key in _INV_EXACT:
        return _INV_EXACT[key]
    m = re.match(r"^vision_model\.encoder\.layers\.(\d+)\.(.+)$", key)
    if m:
        return f"visual_encoder.blocks.{m.group(1)}.{_INV_BLOCK[m.group(2)]}"
    if key.startswith("qformer."):
        key = "Qformer.bert." + key[len("qformer."):]
        key = key.replace("attention.attention", "attention.self")
    elif key.startswith("language_projection."):
        key = "opt_proj." + key[len("language_projection."):]
    elif key.startswith("language_model."):
        key = "opt_model." + key[len("language_model."):]
    return key


def hf_to_lavis(hf_sd: dict, n_layers: int, hidden: int, inter: int, max_pos: int = 512, vocab: int = 30523):
    """HF Blip2ForConditionalGeneration tensors -> a LAVIS Blip2OPT-style state dict, plus the dummy tensors a LAVIS
    Blip2Qformer carries (word/position embeddings, position_ids, text FFN, cls head) that convert must drop."""
    import torch

    out = {}
    for k, v in hf_sd.items():
        if k.endswith(".self_attn.qkv.bias"):
            e = v.shape[0] // 3
            if torch.count_nonzero(v[e:2 * e]):
                raise ValueError(f"{k}: non-zero k bias cannot be expressed as LAVIS q_bias/v_bias")
            base = hf_to_lavis_key(k[: -len("qkv.bias")] + "q_bias")[: -len("q_bias")]
            out[base + "q_bias"], out[base + "v_bias"] = v[:e].clone(), v[2 * e:].clone()
            continue
        out[hf_to_lavis_key(k)] = v
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(s, generator=g)  # noqa: E731
    out["Qformer.bert.embeddings.word_embeddings.weight"] = r(vocab, hidden)
    out["Qformer.bert.embeddings.position_embeddings.weight"] = r(max_pos, hidden)
    out["Qformer.bert.embeddings.position_ids"] = torch.arange(max_pos).expand((1, -1))
    for i in range(n_layers):
        p = f"Qformer.bert.encoder.layer.{i}."
        out[p + "intermediate.dense.weight"], out[p + "intermediate.dense.bias"] = r(inter, hidden), r(inter)
        out[p + "output.dense.weight"], out[p + "output.dense.bias"] = r(hidden, inter), r(hidden)
        out[p + "output.LayerNorm.weight"], out[p + "output.LayerNorm.bias"] = r(hidden), r(hidden)
    out["Qformer.cls.predictions.bias"] = r(vocab)
    out["Qformer.cls.predictions.transform.dense.weight"] = r(hidden, hidden)
    return out


def _read_safetensors_dir(d: Path) -> dict:
    return _load_weights_dir(d)


def self_test(out_root: Path = Path("/tmp/avblip-convert-lavis-selftest"), run_engine: bool = True) -> int:
    import torch
    from safetensors.torch import save_file

    from .paths import FIXTURES_DIR

    repo = FIXTURES_DIR.parent.parent
    fixture = FIXTURES_DIR / "blip2" / "tiny-blip2-v5"
    cfg = json.loads((fixture / "config.json").read_text())
    orig = _read_safetensors_dir(fixture)
    if out_root.exists():
        shutil.rmtree(out_root)
    out_root.mkdir(parents=True)

    # LAVIS' EVA ViT has no k bias (it is always zero after read_in_q_v_bias); the fixture's random HF init has one.
    # The reference for the round trip is therefore the fixture with the k third of every qkv.bias zeroed.
    ref = dict(orig)
    zeroed = []
    for k in ref:
        if k.endswith(".self_attn.qkv.bias"):
            e = ref[k].shape[0] // 3
            b = ref[k].clone()
            b[e:2 * e] = 0
            ref[k] = b
            zeroed.append(k)
    print(f"[self-test] fixture {fixture}: {len(orig)} tensors; k-bias zeroed in the reference: {zeroed}")

    q = cfg["qformer_config"]
    lavis = hf_to_lavis(ref, q["num_hidden_layers"], q["hidden_size"], q["intermediate_size"])
    n_dummy = len(lavis) - len(ref) - len(zeroed)
    vision_cfg = {k: cfg["vision_config"][k] for k in ("num_attention_heads", "layer_norm_eps", "hidden_act")}
    qformer_cfg = {k: q[k] for k in ("num_attention_heads", "layer_norm_eps", "hidden_act")}

    # A: LAVIS-style .pth without opt_model.* (as released) + an OPT save_pretrained directory; through the CLI.
    opt_dir = out_root / "opt"
    opt_dir.mkdir()
    (opt_dir / "config.json").write_text(json.dumps(dict(cfg["text_config"], eos_token_id=2,
                                                         architectures=["OPTForCausalLM"]), indent=2))
    save_file({k[len("language_model."):]: v for k, v in ref.items() if k.startswith("language_model.")},
              str(opt_dir / "model.safetensors"), metadata={"format": "pt"})
    for name in TOKENIZER_FILES:
        if (fixture / name).is_file():
            shutil.copyfile(fixture / name, opt_dir / name)
    pth = out_root / "lavis_blip2_tiny.pth"
    torch.save({"model": {k: v for k, v in lavis.items() if not k.startswith("opt_model.")}, "epoch": 0}, str(pth))
    print(f"[self-test] LAVIS checkpoint {pth}: {len(lavis)} tensors "
          f"({n_dummy} dummy Q-former text tensors to drop, OPT taken from {opt_dir})")
    out_a = out_root / "converted-a"
    cmd = [sys.executable, "-m", "avblip_tools", "convert-lavis", "--checkpoint", str(pth), "--opt", str(opt_dir),
           "--out", str(out_a), "--vision-config", json.dumps(vision_cfg),
           "--qformer-config", json.dumps(qformer_cfg), "--verify"]
    env_path = str(Path(__file__).resolve().parent.parent)
    r = subprocess.run(cmd, cwd=env_path, capture_output=True, text=True)
    print(r.stdout, end="")
    if r.returncode:
        print(r.stderr, file=sys.stderr)
        raise SystemExit(f"[self-test] FAIL: CLI exit {r.returncode}")

    # B: in-memory state dict that carries opt_model.* (+ a tied lm_head), OPT given as a config.json only.
    lavis_b = dict(lavis)
    lavis_b["opt_model.lm_head.weight"] = lavis["opt_model.model.decoder.embed_tokens.weight"]
    out_b = out_root / "converted-b"
    rep_b = convert(lavis_b, opt_dir / "config.json", out_b, vision_config=vision_cfg, qformer_config=qformer_cfg,
                    verify_load=True, quiet=True)
    assert not rep_b["unexpected"]

    failures = []
    for name, out in (("A", out_a), ("B", out_b)):
        got = _read_safetensors_dir(out)
        if sorted(got) != sorted(ref):
            failures.append(f"{name}: key sets differ: extra {sorted(set(got) - set(ref))}, "
                            f"missing {sorted(set(ref) - set(got))}")
            continue
        for k in ref:
            a, b = got[k], ref[k]
            if a.dtype != b.dtype or a.shape != b.shape or not torch.equal(a.view(torch.uint8) if a.dim() else a,
                                                                             b.view(torch.uint8) if b.dim() else b):
                failures.append(f"{name}: {k} not bit-identical")
            o = orig[k]
            if k not in zeroed and not torch.equal(a.view(torch.uint8), o.view(torch.uint8)):
                failures.append(f"{name}: {k} differs from the original fixture")
        gc = json.loads((out / "config.json").read_text())
        for field in ("num_query_tokens", "image_token_index"):
            if gc[field] != cfg[field]:
                failures.append(f"{name}: config {field} {gc[field]} != {cfg[field]}")
        for sub in ("vision_config", "qformer_config", "text_config"):
            diff = {k: (gc[sub].get(k), v) for k, v in cfg[sub].items() if gc[sub].get(k) != v}
            if diff:
                failures.append(f"{name}: config {sub} differs from the fixture: {diff}")
        print(f"[self-test] {name}: {len(got)} tensors bit-identical to the reference "
              f"({len(got) - len(zeroed)} also to the original fixture; {len(zeroed)} qkv.bias differ only in the "
              f"zeroed k third); from_pretrained: no missing/unexpected/mismatched keys; config matches the fixture")
    dropped_a = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("dropped")]
    if len(dropped_a) != n_dummy:
        failures.append(f"A: {len(dropped_a)} dropped keys reported, expected {n_dummy}")
    if len(rep_b["dropped"]) != n_dummy + 1:
        failures.append(f"B: {len(rep_b['dropped'])} dropped keys reported, expected {n_dummy + 1} (incl. lm_head)")

    if run_engine and not failures:
        golden = FIXTURES_DIR / "blip2" / "tiny-blip2.golden.safetensors"
        from safetensors import safe_open

        with safe_open(str(golden), "pt") as f:
            want = f.get_tensor("s5.none.greedy.ids").tolist()
        cmd = ["cargo", "run", "--release", "--", "generate", "--model", str(out_a), "--features",
               "tests/fixtures/blip2/features/s5.safetensors", "--max-new-tokens", "10", "--json"]
        import os

        env = dict(os.environ, CARGO_TARGET_DIR=os.environ.get("CARGO_TARGET_DIR", "/work/target-lavis"))
        print(f"[self-test] engine: (cd {repo} && CARGO_TARGET_DIR={env['CARGO_TARGET_DIR']} {' '.join(cmd)})")
        e = subprocess.run(cmd, cwd=str(repo), env=env, capture_output=True, text=True)
        print(e.stdout.strip())
        if e.returncode:
            failures.append(f"engine exit {e.returncode}: {e.stderr.strip()[-2000:]}")
        else:
            ids = _ids_from_engine(e.stdout)
            print(f"[self-test] engine ids {ids}; golden s5.none.greedy.ids {want}")
            if ids != want:
                failures.append(f"engine ids {ids} != golden {want}")
    if failures:
        for f in failures:
            print(f"[self-test] FAIL {f}")
        return 1
    print("[self-test] OK")
    return 0


def _ids_from_engine(stdout: str):
    for line in reversed(stdout.strip().splitlines()):
        try:
            v = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(v, dict):
            for key in ("ids", "new_ids", "token_ids", "output_ids"):
                if key in v:
                    return list(v[key])
        if isinstance(v, list):
            return v
    return None


# --- CLI ------------------------------------------------------------------------------------------------------


def _json_arg(s: str | None):
    if s is None:
        return None
    p = Path(s)
    return json.loads(p.read_text()) if p.is_file() else json.loads(s)


def add_parser(commands) -> None:
    p = commands.add_parser("convert-lavis", help="LAVIS Blip2OPT checkpoint -> HF Blip2 save_pretrained directory",
                            description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, help="LAVIS .pth (e.g. blip2_pretrained_opt2.7b.pth)")
    p.add_argument("--opt", help="OPT save_pretrained directory (weights + config + tokenizer) or OPT config.json")
    p.add_argument("--out", type=Path, help="output directory")
    p.add_argument("--eva-vit", type=Path, help="EVA ViT-g state dict (LAVIS eva_vit_g.pth) for missing visual_encoder.*")
    p.add_argument("--vision-config", help="JSON (or file) overriding Blip2VisionConfig fields, e.g. num_attention_heads")
    p.add_argument("--qformer-config", help="JSON (or file) overriding Blip2QFormerConfig fields")
    p.add_argument("--image-token-index", type=int, default=IMAGE_TOKEN_INDEX, help="-1: none (4.x legacy config)")
    p.add_argument("--dtype", choices=["float32", "float16", "bfloat16"], help="cast every floating tensor")
    p.add_argument("--allow-unexpected", action="store_true", help="drop unexpected keys instead of failing")
    p.add_argument("--verify", action="store_true", help="also load the result with from_pretrained (needs RAM)")
    p.add_argument("--self-test", action="store_true", help="round trip of tests/fixtures/blip2/tiny-blip2-v5 + engine")
    p.add_argument("--no-engine", action="store_true", help="self-test without running the Rust engine")


def cli_main(args) -> int:
    if args.self_test:
        return self_test(run_engine=not args.no_engine)
    if not (args.checkpoint and args.opt and args.out):
        print("convert-lavis: --checkpoint, --opt and --out are required (or --self-test)", file=sys.stderr)
        return 2
    import torch

    try:
        convert(args.checkpoint, args.opt, args.out, vision_config=_json_arg(args.vision_config),
                qformer_config=_json_arg(args.qformer_config), eva_vit=args.eva_vit,
                image_token_index=None if args.image_token_index < 0 else args.image_token_index,
                dtype=getattr(torch, args.dtype) if args.dtype else None, allow_unexpected=args.allow_unexpected,
                verify_load=args.verify)
    except ValueError as e:
        print(str(e), file=sys.stderr)
        return 1
    print(f"[convert-lavis] wrote {args.out}" + (" (from_pretrained: clean)" if args.verify else ""))
    return 0
