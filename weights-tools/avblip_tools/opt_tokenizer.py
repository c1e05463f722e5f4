"""The OPT tokenizer (GPT-2 byte-level BPE with OPT's ids and special tokens), built from weights-tools/data/opt-bpe.

data/opt-bpe holds the slow layout the facebook/opt-* checkpoints carry (vocab.json + merges.txt +
tokenizer_config.json + special_tokens_map.json) with OPT's settings (ARCH_SPEC §3.1): bos = eos = unk = `</s>` (id 2),
pad = `<pad>` (id 1), add_bos_token = true, add_prefix_space = false.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .paths import OPT_BPE_DIR

SLOW_LAYOUT_FILES = ("vocab.json", "merges.txt", "tokenizer_config.json", "special_tokens_map.json")
BOS_ID = 2
EOS_ID = 2
PAD_ID = 1
NEWLINE_ID = 50118


def load_opt_tokenizer(src: Path = OPT_BPE_DIR):
    """Load the OPT tokenizer from a directory in the slow layout (or any layout transformers reads)."""
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(src))
    check_opt_tokenizer(tok)
    return tok


def check_opt_tokenizer(tok) -> None:
    """Assert the settings ARCH_SPEC §3.1 requires; raise on any mismatch."""
    problems = []
    if (tok.bos_token, tok.bos_token_id) != ("</s>", BOS_ID):
        problems.append(f"bos {tok.bos_token!r}/{tok.bos_token_id}")
    if (tok.eos_token, tok.eos_token_id) != ("</s>", EOS_ID):
        problems.append(f"eos {tok.eos_token!r}/{tok.eos_token_id}")
    if (tok.unk_token, tok.unk_token_id) != ("</s>", 2):
        problems.append(f"unk {tok.unk_token!r}/{tok.unk_token_id}")
    if (tok.pad_token, tok.pad_token_id) != ("<pad>", PAD_ID):
        problems.append(f"pad {tok.pad_token!r}/{tok.pad_token_id}")
    if len(tok) != 50265:
        problems.append(f"len {len(tok)} != 50265")
    ids = tok("pick fish, place fish on towel\n").input_ids
    if ids[0] != BOS_ID or ids[-1] != NEWLINE_ID:
        problems.append(f"'pick fish, place fish on towel\\n' -> {ids} (want [2, ..., 50118])")
    if tok(" x").input_ids[1] == tok("x").input_ids[1]:
        problems.append("add_prefix_space seems on")
    if problems:
        raise RuntimeError("OPT tokenizer check failed: " + "; ".join(problems))


def write_slow_layout(dst: Path, src: Path = OPT_BPE_DIR) -> None:
    """Copy the facebook/opt-* style tokenizer files (no tokenizer.json) into dst."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in SLOW_LAYOUT_FILES:
        shutil.copyfile(src / name, dst / name)
