"""Reference tokens for the shipped demo (demo/): what `avblip plan --demo` must print, token for token.

The shipped models are int8 (`avblip quantize`); the reference loads them with `avblip_ref.dequantize`, i.e. the
same f32 weights the engine computes with, and runs the PyTorch reference model (transformers' Q-former and
OPTForCausalLM) with the demo's settings: each model's own context spec and text sources, 5 beams, 30 new tokens.
Writes tests/fixtures/demo/reference.json; tests/plan_cli.rs compares the engine's `actions_ids` and
`confirmation_ids` with it.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .avblip_ref import AvblipModel, load_features, load_sidecar, load_tokenizer
from .paths import REPO_DIR

DEMO = REPO_DIR / "demo"
VIDEO = "kitchen00-0540"
NUM_BEAMS = 5
MAX_NEW_TOKENS = 30


def write_demo_goldens(out_dir: Path) -> None:
    torch.set_num_threads(1)
    feats = load_features(DEMO / "video" / f"{VIDEO}.safetensors")
    sidecar = load_sidecar(DEMO / "video" / f"{VIDEO}.json")
    res: dict = {"video": f"demo/video/{VIDEO}", "num_beams": NUM_BEAMS, "max_new_tokens": MAX_NEW_TOKENS,
                 "torch": torch.__version__, "clips": [{"clip": c} for c in range(len(feats))]}
    for task, sub in (("actions", "actions-int8"), ("confirmation", "confirm-int8")):
        model = AvblipModel.from_pretrained(DEMO / sub)
        tok = load_tokenizer(DEMO / sub)
        res[f"{task}_model"] = f"demo/{sub}"
        for c, row in enumerate(res["clips"]):
            with torch.no_grad():
                ids = model.generate(feats, sidecar, c, tokenizer=tok, num_beams=NUM_BEAMS,
                                     max_new_tokens=MAX_NEW_TOKENS)
            row[f"{task}_ids"] = ids
            row[task] = tok.decode(ids, skip_special_tokens=True).strip()
            print(f"  clip {c} {task}: {row[task]}", flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "reference.json").write_text(json.dumps(res, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
