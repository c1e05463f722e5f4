#!/usr/bin/env python3
"""End-to-end per-clip planning time at the paper's sizes (issue 4's last speed target).

One random AVBLIP model of the paper's shape -- Q-former 768-d x 12 layers, 32 queries over a 1024-d encoder,
a long-context Q-former of the same size with spec -2,-1,0,+1,+2 and a 2-block fusion encoder (64 prefix
tokens), subtitle + description text conditioning cut at 300 tokens, and an OPT-2.7B-shaped decoder -- plans
the action sequence of every clip of a 5-clip synthetic video (100 frames per clip) with 5 beams and 30 new
tokens:

  * avblip (`avblip plan --task actions --json`, per-clip `seconds`), for each weight format asked for
    (the decoder and Q-formers quantized by `avblip quantize`);
  * optionally the PyTorch reference (weights-tools `avblip_ref.AvblipModel.generate`, f32) on the same
    model and clip, same threads, as the anchor.

    weights-tools/.venv/bin/python benches/compare/pipeline.py --threads 2 --formats int8 int4-g32 [--reference]

The model is built once into --workdir (f16 storage, ~5.5 GB; about 2 minutes) and reused.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]
sys.path.insert(0, str(REPO / "weights-tools"))

SPEC = "-2,-1,0,+1,+2"
CLIPS, FRAMES = 5, 100
MODALITIES = {"video_dim": 1024, "image_dim": 768, "audio_dim": 768, "subtitle_dim": 300}
TEXT_MAX_TOKENS = 300
OPT_2_7B = dict(hidden_size=2560, num_hidden_layers=32, ffn_dim=10240, num_attention_heads=32)


def log(msg: str) -> None:
    print(f"[pipeline {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def paper_config(opt_shape: dict) -> dict:
    from transformers import OPTConfig

    from avblip_tools.avblip_ref import opt_text_config_dict

    qc = dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
              hidden_act="gelu", layer_norm_eps=1e-12, cross_attention_frequency=2, encoder_hidden_size=1024)
    fusion = dict(num_layers=2, num_heads=12, ffn_dim=3072, activation="relu", layer_norm_eps=1e-5,
                  norm_first=False)
    tc = opt_text_config_dict(OPTConfig(vocab_size=50272, max_position_embeddings=2048, word_embed_proj_dim=
                                        opt_shape["hidden_size"], do_layer_norm_before=True, eos_token_id=50118,
                                        **opt_shape))
    return {
        "model_type": "avblip", "avblip_format_version": 1, "task": "actions", "task_prompts": {"actions": "", "confirmation": ""},
        "num_query_tokens": 32, "encoder_hidden_size": 1024, "modalities": dict(MODALITIES),
        "encoder_layer_norm_eps": 1e-5, "qformer_config": qc,
        "context": {"spec": SPEC, "max_offset": 2, "qformer_config": dict(qc), "fusion": fusion},
        "text_conditioning": {"sources": ["subtitle", "description"], "max_tokens": TEXT_MAX_TOKENS},
        "text_config": tc,
    }


def build(work: Path, opt_shape: dict) -> Path:
    """The f16 model directory and the video (features + sidecar), written once."""
    import torch
    from safetensors.torch import save_file

    from avblip_tools.avblip_ref import AvblipModel

    mdir = work / "model-f16"
    if (mdir / "model.safetensors").is_file():
        return mdir
    log(f"building the random paper-size model in {mdir}")
    torch.manual_seed(0)
    model = AvblipModel(paper_config(opt_shape))
    mdir.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to(torch.float16).contiguous() for k, v in model.state_dict_for_save().items()}
    del model
    save_file(sd, str(mdir / "model.safetensors"), metadata={"format": "pt"})
    del sd
    (mdir / "config.json").write_text(json.dumps(paper_config(opt_shape), indent=2) + "\n")
    for f in ("tokenizer.json", "tokenizer_config.json"):
        shutil.copy(REPO / "demo" / "actions-int8" / f, mdir / f)
    # The video: CLIPS clips of FRAMES frames, and text long enough to fill the 300-token budget.
    g = torch.Generator().manual_seed(1)
    tensors, anns = {}, []
    words = ("now take the fish out of the pan and put it on the paper towel then wipe the board with a cloth "
             "and stir the soup slowly while the oil heats in the pot").split()
    for c in range(CLIPS):
        tensors[f"clip.{c}.video"] = torch.randn((FRAMES, MODALITIES["video_dim"]), generator=g)
        tensors[f"clip.{c}.image"] = torch.randn((FRAMES, MODALITIES["image_dim"]), generator=g)
        tensors[f"clip.{c}.audio"] = torch.randn((FRAMES, MODALITIES["audio_dim"]), generator=g)
        tensors[f"clip.{c}.subtitle"] = torch.randn((40, MODALITIES["subtitle_dim"]), generator=g)
        sub = " ".join(words[(c * 7 + i) % len(words)] for i in range(160))
        desc = " ".join(words[(c * 11 + i) % len(words)] for i in range(200))
        anns.append({"id": c, "segment": [20.0 * c, 20.0 * c + 18.0], "subtitle": sub, "description": desc})
    save_file(tensors, str(work / "video.safetensors"), metadata={"num_clips": str(CLIPS),
                                                                  "format": "avblip-features-1"})
    (work / "video.json").write_text(json.dumps({"video_id": "pipeline", "annotations": anns}) + "\n")
    return mdir


def quantized(args, mdir: Path, fmt: str) -> Path:
    if fmt == "f16":
        return mdir
    out = args.workdir / f"model-{fmt}"
    if not (out / "model.safetensors").is_file():
        log(f"avblip quantize --to {fmt} -> {out}")
        subprocess.run([args.avblip, "quantize", "--model", str(mdir), "--to", fmt, "--out", str(out)], check=True)
    return out


def run_avblip(args, model: Path) -> dict:
    cmd = [args.avblip, "--threads", str(args.threads), "plan", "--model", str(model), "--task", "actions",
           "--video", str(args.workdir / "video.safetensors"), "--text", str(args.workdir / "video.json"),
           "--num-beams", "5", "--max-new-tokens", "30", "--json"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"avblip plan failed: {r.stderr[-2000:]}")
    clips = [json.loads(line) for line in r.stdout.splitlines() if line.startswith('{"clip"')]
    return {"wall_s": wall, "clip_s": [c["seconds"] for c in clips], "prefix_s": [c["prefix_seconds"] for c in clips],
            "new_tokens": [len(c.get("actions_ids", [])) for c in clips], "command": " ".join(cmd)}


def run_reference(args, model: Path, clip: int) -> dict:
    import torch

    from avblip_tools.avblip_ref import AvblipModel, load_features, load_sidecar, load_tokenizer

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    m = AvblipModel.from_pretrained(model)
    load = time.perf_counter() - t0
    feats = load_features(args.workdir / "video.safetensors")
    side = load_sidecar(args.workdir / "video.json")
    tok = load_tokenizer(model)
    with torch.no_grad():
        m.prefix_embeds(feats, side, clip, None, tok)  # warm-up (first-call allocations)
        t0 = time.perf_counter()
        m.prefix_embeds(feats, side, clip, None, tok)
        prefix = time.perf_counter() - t0
        t0 = time.perf_counter()
        ids = m.generate(feats, side, clip, tokenizer=tok, num_beams=5, max_new_tokens=30)
        secs = time.perf_counter() - t0
        # The Q-former alone (12 layers, 32 queries, the clip's 100 frames x 1024), f32 and bf16, best of 5.
        enc = m.encode_clip(feats[clip])[:FRAMES]  # 100 encoder rows, as the engine's criterion bench
        qf = {}
        for name, dt in (("f32", torch.float32), ("bf16", torch.bfloat16)):
            q, e = m.query_tokens.to(dt), enc.to(dt)
            mod = m.qformer.to(dt)
            best = float("inf")
            for _ in range(6):
                t0 = time.perf_counter()
                mod(query_embeds=q, encoder_hidden_states=e[None])
                best = min(best, time.perf_counter() - t0)
            qf[name] = best
        m.qformer.to(torch.float32)
    return {"load_s": load, "clip": clip, "clip_s": secs, "prefix_s": prefix, "qformer_s": qf,
            "new_tokens": len(ids)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--formats", nargs="+", default=["int8", "int4-g32"], help="f16 (as built), int8, int4-g32, ...")
    ap.add_argument("--reference", action="store_true", help="also time the PyTorch f32 reference on clip 2")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/avblip-pipeline"))
    ap.add_argument("--avblip", default=os.environ.get("AVBLIP_BIN", "/work/target-compare/release/avblip"))
    ap.add_argument("--json", type=Path, metavar="OUT", help="also write the raw numbers here")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    mdir = build(args.workdir, OPT_2_7B)
    res: dict = {"threads": args.threads, "spec": SPEC, "text_max_tokens": TEXT_MAX_TOKENS, "beams": 5,
                 "max_new_tokens": 30, "clips": CLIPS, "frames": FRAMES, "engines": {}}
    for fmt in args.formats:
        model = quantized(args, mdir, fmt)
        log(f"avblip {fmt}: planning {CLIPS} clips")
        res["engines"][f"avblip-{fmt}"] = run_avblip(args, model)
    if args.reference:
        log("PyTorch f32 reference: clip 2")
        res["engines"]["torch-f32"] = run_reference(args, mdir, 2)
    print(f"\nper-clip action planning, {SPEC}, {TEXT_MAX_TOKENS} text tokens, 5 beams, 30 new tokens, "
          f"OPT-2.7B shape, {args.threads} threads")
    print("| engine | clip seconds (0..4) | clip 2 s | of which prefix s | new tokens |")
    print("|---|---|---|---|---|")
    for name, r in res["engines"].items():
        if name == "torch-f32":
            print(f"| {name} | - | {r['clip_s']:.2f} | {r['prefix_s']:.3f} | {r['new_tokens']} |")
        else:
            cs = " ".join(f"{t:.2f}" for t in r["clip_s"])
            print(f"| {name} | {cs} | {r['clip_s'][2]:.2f} | {r['prefix_s'][2]:.3f} | {r['new_tokens']} |")
    if "torch-f32" in res["engines"]:
        q = res["engines"]["torch-f32"]["qformer_s"]
        print(f"\nPyTorch Q-former alone (12 x 768, 32 queries, 100 x 1024 frames): f32 {1e3 * q['f32']:.1f} ms, "
              f"bf16 {1e3 * q['bf16']:.1f} ms (the engine's: cargo bench --bench kernels -- qformer)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
