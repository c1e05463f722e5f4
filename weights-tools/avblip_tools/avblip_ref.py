"""PyTorch reference implementation of AVBLIP (docs/avblip-format.md is the binding contract).

Built from Hugging Face / PyTorch modules so that state-dict names are the contract's tensor names:
  * `qformer`, `context_qformer`: transformers `Blip2QFormerModel` (query-only path, no positions on the queries)
  * `fusion.layers.{i}`: `torch.nn.TransformerEncoderLayer(batch_first=True)` (+ `fusion.segment_embeddings`)
  * `language_model`: transformers `OPTForCausalLM` (frozen)

Inference is one clip at a time, every mask all ones (docs/avblip-format.md). `prefix_embeds` returns every
intermediate so the engine can be compared stage by stage.

Choices beyond the contract (kept in sync with the report / golden metadata, see CHOICES below).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

FORMAT_VERSION = 1
FEATURES_FORMAT = "avblip-features-1"
TEXT_SOURCES = ("subtitle", "description")
TASKS = ("actions", "confirmation")

CHOICES = {
    "context_spec_grammar": "comma-separated items, no whitespace; item = '0' | '-N' | '+N' (N decimal >= 1, no "
                            "leading zero, sign mandatory) | '*'; '*' sorts as -inf/+inf, so a left '*' must be the "
                            "first item and a right '*' the last; items strictly increasing; '0' required; "
                            "'*,0' and '*,-1,0' select the same clips (explicit offsets on a '*' side are redundant)",
    "context_clip_order": "selected offsets in increasing order (earliest clip first), the current clip (offset 0) "
                          "included at its place; offsets that land outside [0, num_clips) are dropped",
    "context_offset_embedding": "added to every frame of ctx_E_{c+o} after the context branch's LN_enc: row "
                                "clamp(o, -max_offset, +max_offset) + max_offset",
    "context_subtitle_unk": "the context branch shares the top-level `subtitle_unk` (there is no context_subtitle_unk)",
    "modality_order": "E_c = LN_enc(concat_time[video_proj(cat_feat(video, image)), audio_proj(audio), "
                      "subtitle_proj(subtitle or subtitle_unk[None])]); video features first on the feature axis; "
                      "absent audio or Ta = 0 contributes no frames; absent subtitle or Tg = 0 -> one "
                      "subtitle_unk frame",
    "fusion": "Z = layers(cat([Q_cur + segment[0], Q_ctx + segment[1]], time)); no final LayerNorm after the last "
              "layer; dropout 0.1 (training only, not in config.json)",
    "text_conditioning": "sources in config order filtered to subtitle-then-description order; a source is used "
                         "when its sidecar key is present, a string, and != '' (whitespace-only counts as "
                         "present); joined with '\\n'; OPT tokenizer add_special_tokens=False; first max_tokens ids",
    "text_override": "prefix_embeds(text_sources=None) uses config.text_conditioning.sources; a list overrides it "
                     "(goldens: none=[], sub=['subtitle'], subdesc=['subtitle','description']); max_tokens always "
                     "from config",
    "task_prompt": "ids = tokenizer(task_prompts[task], add_special_tokens=False); task defaults to config.task "
                   "(required for multitask); BOS = text_config.bos_token_id embedded with embed_tokens",
    "generate": "language_model.generate(inputs_embeds=prefix[None], attention_mask=ones, do_sample=False, "
                "eos_token_id=text_config.eos_token_id, pad_token_id=text_config.pad_token_id, length_penalty=1.0, "
                "early_stopping=False, max_new_tokens, num_beams); returned ids = new tokens only",
}


# ----------------------------------------------------------------------------------------------------------------
# context specs


class ContextSpecError(ValueError):
    pass


_ITEM = re.compile(r"0|[+-][1-9][0-9]*|\*")


@dataclass(frozen=True)
class ContextSpec:
    text: str
    offsets: tuple[int, ...]  # explicit offsets, increasing, includes 0
    star_left: bool
    star_right: bool

    @property
    def is_baseline(self) -> bool:
        return self.offsets == (0,) and not self.star_left and not self.star_right

    def resolve(self, clip_idx: int, num_clips: int) -> list[int]:
        """Offsets o (increasing) of the clips c+o that exist in the video."""
        if not 0 <= clip_idx < num_clips:
            raise IndexError(f"clip {clip_idx} out of range for a video of {num_clips} clips")
        sel = {o for o in self.offsets if 0 <= clip_idx + o < num_clips}
        if self.star_left:
            sel |= set(range(-clip_idx, 0))
        if self.star_right:
            sel |= set(range(1, num_clips - clip_idx))
        return sorted(sel)

    @property
    def key(self) -> str:
        return spec_key(self.text)


def parse_context_spec(text: str) -> ContextSpec:
    if not isinstance(text, str) or text == "":
        raise ContextSpecError("empty context spec")
    items = text.split(",")
    vals: list[float] = []
    for it in items:
        if not _ITEM.fullmatch(it):
            raise ContextSpecError(f"context spec {text!r}: bad item {it!r} (want 0, -N, +N with N >= 1, or *)")
        vals.append(math.nan if it == "*" else int(it))
    if 0 not in vals:
        raise ContextSpecError(f"context spec {text!r}: offset 0 must appear")
    zero = vals.index(0)
    order = []
    for i, v in enumerate(vals):
        if math.isnan(v):
            order.append(-math.inf if i < zero else math.inf)
        else:
            order.append(v)
    for a, b in zip(order, order[1:]):
        if not a < b:
            raise ContextSpecError(f"context spec {text!r}: offsets must be strictly increasing "
                                   "(a '*' must be first before 0 / last after 0, at most one per side)")
    star_left = math.isinf(order[0]) and order[0] < 0
    star_right = math.isinf(order[-1]) and order[-1] > 0
    offsets = tuple(int(v) for v in order if not math.isinf(v))
    return ContextSpec(text=text, offsets=offsets, star_left=star_left, star_right=star_right)


def spec_key(text: str) -> str:
    """Filename-safe form: '-2' -> 'm2', '+1' -> 'p1', '*' -> 's', '0' -> '0', joined with '_'."""
    out = []
    for it in text.split(","):
        if it == "*":
            out.append("s")
        elif it.startswith("-"):
            out.append("m" + it[1:])
        elif it.startswith("+"):
            out.append("p" + it[1:])
        else:
            out.append(it)
    return "_".join(out)


# ----------------------------------------------------------------------------------------------------------------
# features / sidecars


def dequantize(path: Path, name: str, scheme: str, q: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """The f32 matrix of an `avblip quantize` int8 tensor (docs/avblip-format.md), computed as the engine does:
    `q as f32 * scale` with one f32 rounding, per output row (`int8`, scales [n, 1] f32) or per group of g
    inputs (`int8-gG`, scales [n, k/g] f16). int4 packing is not read here."""
    if not scheme.startswith("int8") or q.dtype != torch.int8:
        raise ValueError(f"{path}: tensor {name}: scheme {scheme!r} ({q.dtype}) is not supported by the reference "
                         f"loader (int8 and int8-gG are)")
    n, k = q.shape
    groups = scales.shape[1]
    if scales.shape[0] != n or k % groups:
        raise ValueError(f"{path}: {name}_scales has shape {list(scales.shape)} for a [{n}, {k}] matrix")
    s = scales.to(torch.float32).repeat_interleave(k // groups, dim=1)
    return q.to(torch.float32) * s


def load_features(path: Path) -> list[dict]:
    """Feature file -> list (per clip) of {"video", "image", "audio"?, "subtitle"?} f32 tensors."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        n = int(meta["num_clips"])
        if meta.get("format") != FEATURES_FORMAT:
            raise ValueError(f"{path}: format {meta.get('format')!r}")
        keys = set(f.keys())
        clips = []
        for i in range(n):
            c = {}
            for m in ("video", "image", "audio", "subtitle"):
                k = f"clip.{i}.{m}"
                if k in keys:
                    c[m] = f.get_tensor(k).to(torch.float32)
            if "video" not in c or "image" not in c:
                raise ValueError(f"{path}: clip {i} lacks video/image")
            clips.append(c)
    return clips


def load_sidecar(path: Path) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def clip_text(annotation: dict, sources: list[str]) -> str:
    parts = []
    for src in TEXT_SOURCES:
        if src in sources:
            v = annotation.get(src)
            if isinstance(v, str) and v != "":
                parts.append(v)
    return "\n".join(parts)


# ----------------------------------------------------------------------------------------------------------------
# modules


def _qformer_config(d: dict):
    from transformers import Blip2QFormerConfig

    return Blip2QFormerConfig(
        hidden_size=d["hidden_size"], num_hidden_layers=d["num_hidden_layers"],
        num_attention_heads=d["num_attention_heads"], intermediate_size=d["intermediate_size"],
        hidden_act=d["hidden_act"], layer_norm_eps=d["layer_norm_eps"],
        cross_attention_frequency=d["cross_attention_frequency"], encoder_hidden_size=d["encoder_hidden_size"],
    )


def _new_qformer(d: dict):
    from transformers.models.blip_2.modeling_blip_2 import Blip2QFormerModel

    return Blip2QFormerModel._from_config(_qformer_config(d), attn_implementation="eager")


class InputProj(nn.Module):
    """input_proj.{video,audio,subtitle,layernorm}: per-modality Linear to d_enc, time concat, LN_enc."""

    def __init__(self, mod: dict, d_enc: int, eps: float):
        super().__init__()
        self.video = nn.Linear(mod["video_dim"] + mod["image_dim"], d_enc)
        self.audio = nn.Linear(mod["audio_dim"], d_enc)
        self.subtitle = nn.Linear(mod["subtitle_dim"], d_enc)
        self.layernorm = nn.LayerNorm(d_enc, eps=eps)

    def forward(self, clip: dict, subtitle_unk: torch.Tensor) -> torch.Tensor:
        dt = self.video.weight.dtype
        parts = [self.video(torch.cat([clip["video"], clip["image"]], dim=-1).to(dt))]
        a = clip.get("audio")
        if a is not None and a.shape[0] > 0:
            parts.append(self.audio(a.to(dt)))
        s = clip.get("subtitle")
        if s is None or s.shape[0] == 0:
            s = subtitle_unk[None]
        parts.append(self.subtitle(s.to(dt)))
        return self.layernorm(torch.cat(parts, dim=0))


class Fusion(nn.Module):
    def __init__(self, d: dict, hidden: int, dropout: float = 0.1):
        super().__init__()
        self.segment_embeddings = nn.Embedding(2, hidden)
        self.layers = nn.ModuleList([
            nn.TransformerEncoderLayer(d_model=hidden, nhead=d["num_heads"], dim_feedforward=d["ffn_dim"],
                                       dropout=dropout, activation=d["activation"],
                                       layer_norm_eps=d["layer_norm_eps"], batch_first=True,
                                       norm_first=d["norm_first"])
            for _ in range(d["num_layers"])
        ])

    def forward(self, q_cur: torch.Tensor, q_ctx: torch.Tensor) -> torch.Tensor:
        """[B, Q, H] x2 -> [B, 2Q, H]."""
        seg = self.segment_embeddings.weight
        x = torch.cat([q_cur + seg[0], q_ctx + seg[1]], dim=1)
        for layer in self.layers:
            x = layer(x)
        return x


def opt_text_config_dict(cfg) -> dict:
    """The OPT config as written into config.json["text_config"] (every key explicit)."""
    keys = ["vocab_size", "hidden_size", "num_hidden_layers", "ffn_dim", "num_attention_heads",
            "max_position_embeddings", "do_layer_norm_before", "_remove_final_layer_norm", "word_embed_proj_dim",
            "dropout", "attention_dropout", "activation_function", "layerdrop", "init_std", "use_cache",
            "pad_token_id", "bos_token_id", "eos_token_id", "enable_bias", "layer_norm_elementwise_affine",
            "tie_word_embeddings"]
    d = {"model_type": "opt", "architectures": ["OPTForCausalLM"]}
    for k in keys:
        d[k] = getattr(cfg, k)
    return d


class AvblipModel(nn.Module):
    def __init__(self, config: dict):
        super().__init__()
        from transformers import OPTConfig, OPTForCausalLM

        self.config = json.loads(json.dumps(config))
        c = self.config
        if c.get("model_type") != "avblip" or c.get("avblip_format_version") != FORMAT_VERSION:
            raise ValueError("not an avblip v1 config")
        nq = c["num_query_tokens"]
        d_enc = c["encoder_hidden_size"]
        qc = c["qformer_config"]
        if qc["encoder_hidden_size"] != d_enc:
            raise ValueError("qformer_config.encoder_hidden_size != encoder_hidden_size")
        mod = c["modalities"]
        eps = c["encoder_layer_norm_eps"]
        self.query_tokens = nn.Parameter(torch.zeros(1, nq, qc["hidden_size"]))
        self.qformer = _new_qformer(qc)
        self.input_proj = InputProj(mod, d_enc, eps)
        self.subtitle_unk = nn.Parameter(torch.zeros(mod["subtitle_dim"]))
        ctx = c.get("context")
        if ctx is not None:
            cq = ctx["qformer_config"]
            if cq["hidden_size"] != qc["hidden_size"] or cq["encoder_hidden_size"] != d_enc:
                raise ValueError("context qformer width mismatch")
            self.context_spec = parse_context_spec(ctx["spec"])
            if self.context_spec.is_baseline:
                raise ValueError("context.spec must not be '0'")
            self.context_query_tokens = nn.Parameter(torch.zeros(1, nq, cq["hidden_size"]))
            self.context_qformer = _new_qformer(cq)
            self.context_input_proj = InputProj(mod, d_enc, eps)
            R = ctx["max_offset"]
            self.context_offset_embeddings = nn.Embedding(2 * R + 1, d_enc)
            self.fusion = Fusion(ctx["fusion"], qc["hidden_size"])
        else:
            self.context_spec = parse_context_spec("0")
        tc = dict(c["text_config"])
        tc.pop("model_type", None)
        tc.pop("architectures", None)
        self.opt_config = OPTConfig(**tc)
        self.language_model = OPTForCausalLM._from_config(self.opt_config, attn_implementation="eager")
        for p in self.language_model.parameters():
            p.requires_grad_(False)
        e_opt = self.opt_config.word_embed_proj_dim
        self.language_projection = nn.Linear(qc["hidden_size"], e_opt)
        if c["task"] not in ("actions", "confirmation", "multitask"):
            raise ValueError(f"task {c['task']!r}")
        tcond = c["text_conditioning"]
        if list(tcond["sources"]) not in ([], ["subtitle"], ["description"], ["subtitle", "description"]):
            raise ValueError(f"text_conditioning.sources {tcond['sources']!r}")

    # ------------------------------------------------------------------------------------------------------------
    @property
    def has_context(self) -> bool:
        return self.config.get("context") is not None

    def state_dict_for_save(self) -> dict:
        sd = self.state_dict()
        sd.pop("language_model.lm_head.weight", None)  # tied to embed_tokens
        return sd

    def encode_clip(self, clip: dict, context: bool = False) -> torch.Tensor:
        proj = self.context_input_proj if context else self.input_proj
        return proj(clip, self.subtitle_unk)

    def _qformer(self, qf, tokens, enc):
        enc = enc[None]
        mask = torch.ones(enc.shape[:2], dtype=torch.long)
        return qf(query_embeds=tokens, encoder_hidden_states=enc, encoder_attention_mask=mask).last_hidden_state

    def text_ids(self, annotation: dict | None, tokenizer, text_sources: list[str] | None = None) -> list[int]:
        sources = self.config["text_conditioning"]["sources"] if text_sources is None else list(text_sources)
        for s in sources:
            if s not in TEXT_SOURCES:
                raise ValueError(f"text source {s!r}")
        text = clip_text(annotation or {}, sources)
        if text == "":
            return []
        ids = tokenizer(text, add_special_tokens=False).input_ids
        return ids[: self.config["text_conditioning"]["max_tokens"]]

    def task_prompt_ids(self, tokenizer, task: str | None = None) -> list[int]:
        c = self.config
        if task is None:
            if c["task"] == "multitask":
                raise ValueError("multitask model: task required")
            task = c["task"]
        if task not in c["task_prompts"]:
            raise ValueError(f"task {task!r} not in task_prompts")
        p = c["task_prompts"][task]
        return tokenizer(p, add_special_tokens=False).input_ids if p else []

    def prefix_embeds(self, video_features: list[dict], sidecar: dict | None, clip_idx: int,
                      context_spec: str | None, tokenizer, text_sources: list[str] | None = None,
                      task: str | None = None):
        """-> (inputs_embeds [1, L, E], stages dict of unbatched tensors)."""
        spec = self.context_spec if context_spec is None else parse_context_spec(context_spec)
        if spec.is_baseline == self.has_context:
            raise ValueError(f"context spec {spec.text!r} does not fit a model "
                             f"{'with' if self.has_context else 'without'} a context branch")
        n = len(video_features)
        if not 0 <= clip_idx < n:
            raise IndexError(f"clip {clip_idx} of {n}")
        st: dict = {}
        e_cur = self.encode_clip(video_features[clip_idx])
        st["E_cur"] = e_cur
        q_cur = self._qformer(self.qformer, self.query_tokens, e_cur)
        st["qformer_out"] = q_cur[0]
        if not spec.is_baseline:
            R = self.config["context"]["max_offset"]
            offs = spec.resolve(clip_idx, n)
            parts = []
            for o in offs:
                e = self.encode_clip(video_features[clip_idx + o], context=True)
                parts.append(e + self.context_offset_embeddings.weight[max(-R, min(R, o)) + R])
            e_ctx = torch.cat(parts, dim=0)
            st["context_offsets"] = torch.tensor(offs, dtype=torch.int64)
            st["E_ctx"] = e_ctx
            q_ctx = self._qformer(self.context_qformer, self.context_query_tokens, e_ctx)
            st["context_qformer_out"] = q_ctx[0]
            z = self.fusion(q_cur, q_ctx)
            st["fusion_out"] = z[0]
        else:
            z = q_cur
        p = self.language_projection(z)
        st["projected"] = p[0]
        ann = None
        if sidecar is not None:
            anns = sidecar.get("annotations", [])
            ann = anns[clip_idx] if clip_idx < len(anns) else None
        tids = self.text_ids(ann, tokenizer, text_sources)
        st["text_ids"] = torch.tensor(tids, dtype=torch.int64)
        pids = self.task_prompt_ids(tokenizer, task)
        st["task_prompt_ids"] = torch.tensor(pids, dtype=torch.int64)
        emb = self.language_model.get_input_embeddings()
        bos = self.opt_config.bos_token_id
        dt = p.dtype
        t = emb(torch.tensor(tids, dtype=torch.long)).to(dt)
        tail = emb(torch.tensor([bos] + pids, dtype=torch.long)).to(dt)
        prefix = torch.cat([t, p[0], tail], dim=0)
        st["prefix"] = prefix
        return prefix[None], st

    @torch.no_grad()
    def generate(self, video_features, sidecar, clip_idx, context_spec=None, tokenizer=None, *,
                 text_sources=None, task=None, max_new_tokens=30, num_beams=1, **kw) -> list[int]:
        emb, _ = self.prefix_embeds(video_features, sidecar, clip_idx, context_spec, tokenizer, text_sources, task)
        out = self.language_model.generate(
            inputs_embeds=emb, attention_mask=torch.ones(emb.shape[:2], dtype=torch.long),
            max_new_tokens=max_new_tokens, num_beams=num_beams, do_sample=False,
            eos_token_id=self.opt_config.eos_token_id, pad_token_id=self.opt_config.pad_token_id,
            length_penalty=1.0, early_stopping=False, **kw)
        ids = out[0].tolist()
        while ids and ids[-1] == self.opt_config.pad_token_id:
            ids.pop()
        return ids

    # ------------------------------------------------------------------------------------------------------------
    def save_pretrained(self, out_dir: Path, tokenizer=None, dtypes: dict[str, torch.dtype] | None = None,
                        tokenizer_layout: str = "fast") -> None:
        """config.json + model.safetensors (+ tokenizer files). dtypes: tensor name -> storage dtype (default f32)."""
        from .safetensors_io import save_file_deterministic

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(self.config, indent=2, ensure_ascii=False) + "\n",
                                             encoding="utf-8")
        sd = {k: v.detach().clone().contiguous() for k, v in self.state_dict_for_save().items()}
        for k in list(sd):
            sd[k] = sd[k].to((dtypes or {}).get(k, torch.float32))
        save_file_deterministic(sd, out_dir / "model.safetensors", metadata={"format": "pt"})
        if tokenizer is not None:
            if tokenizer_layout == "fast":
                tokenizer.save_pretrained(str(out_dir))
            else:
                from .opt_tokenizer import write_slow_layout

                write_slow_layout(out_dir)

    @classmethod
    def from_pretrained(cls, model_dir: Path) -> "AvblipModel":
        from safetensors import safe_open

        model_dir = Path(model_dir)
        config = json.loads((model_dir / "config.json").read_text(encoding="utf-8"))
        model = cls(config)
        files = [model_dir / "model.safetensors"]
        idx = model_dir / "model.safetensors.index.json"
        if idx.exists():
            files = sorted({model_dir / f for f in json.loads(idx.read_text())["weight_map"].values()})
        sd = {}
        for fp in files:
            with safe_open(str(fp), "pt") as f:
                quant = {k[len("quant:"):]: v for k, v in (f.metadata() or {}).items() if k.startswith("quant:")}
                for k in f.keys():
                    if k.endswith("_scales") and k[: -len("_scales")] in quant:
                        continue
                    t = f.get_tensor(k)
                    sd[k] = dequantize(fp, k, quant[k], t, f.get_tensor(k + "_scales")) if k in quant \
                        else t.to(torch.float32)
        want = set(model.state_dict())
        got = set(sd)
        lm = "language_model.lm_head.weight"
        if lm not in got:
            got.add(lm)
        missing, extra = want - got, got - want
        if missing or extra:
            raise ValueError(f"{model_dir}: missing {sorted(missing)}, unexpected {sorted(extra)}")
        model.load_state_dict(sd, strict=False)
        model.language_model.tie_weights()
        assert model.language_model.lm_head.weight.data_ptr() == \
            model.language_model.get_input_embeddings().weight.data_ptr()
        model.eval()
        return model


def load_tokenizer(model_dir: Path):
    """The OPT tokenizer files of an AVBLIP directory (AutoTokenizer also reads config.json, whose model_type
    `avblip` it does not know: that warning is silenced)."""
    from transformers.utils import logging

    from .opt_tokenizer import load_opt_tokenizer

    level = logging.get_verbosity()
    logging.set_verbosity_error()
    try:
        return load_opt_tokenizer(Path(model_dir))
    finally:
        logging.set_verbosity(level)
