#!/usr/bin/env python3
"""Side-by-side benchmark: PyTorch (f32, bf16), CTranslate2 int8 and avblip (f32, int8, int4-g32)
on the *same* random OPT-shaped weights, one engine after another in one run, same thread count.

    weights-tools/.venv/bin/python benches/compare/compare.py --shape opt-125m --threads 2

See benches/compare/README.md for what each column means and how it is measured.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]

# (hidden, layers, heads, ffn) of the released OPT configs; vocab 50272, 2048 positions.
SHAPES = {
    "opt-125m": (768, 12, 12, 3072),
    "opt-1.3b": (2048, 24, 32, 8192),
    "opt-2.7b": (2560, 32, 32, 10240),
}
VOCAB = 50272
MAX_POS = 2048
SEED = 0
ALL_ENGINES = ["torch-f32", "torch-bf16", "ct2-int8", "avblip-f32", "avblip-int8", "avblip-int4"]
AVBLIP_QUANT = {"avblip-f32": None, "avblip-int8": "int8", "avblip-int4": "int4-g32"}
# Special tokens of the synthetic vocabulary (OPT's ids); every other id i is the string "tok{i}".
SPECIALS = {0: "<s>", 1: "<pad>", 2: "</s>", 3: "<unk>"}


def prompt_ids(n: int) -> list[int]:
    """The prompt every engine gets (the same formula as `avblip bench`)."""
    return [100 + (i * 7919) % 40000 for i in range(max(n, 1))]


def tok_str(i: int) -> str:
    return SPECIALS.get(i, f"tok{i}")


def log(msg: str) -> None:
    print(f"[compare {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- weight bytes


def weight_bytes(shape: str, fmt: str) -> int:
    """Bytes of weights read per decoded token: the 6 matrices (+ biases) of every layer and
    the LM head (tied to the token embedding), as `avblip bench` counts them.

    fmt: f32, bf16, int8 (1 B/weight + one f32 scale per output row; avblip int8 and
    CTranslate2 int8 alike), int4-g32 (½ B/weight + one f16 scale per 32 weights)."""
    h, layers, _, ffn = SHAPES[shape]
    mats = [(h, h)] * 4 + [(ffn, h), (h, ffn)]  # (rows = out, cols = in)
    bias = 4 * h + ffn + h

    def mat(rows: int, cols: int) -> float:
        n = rows * cols
        if fmt == "f32":
            return 4 * n
        if fmt == "bf16":
            return 2 * n
        if fmt == "int8":
            return n + 4 * rows
        if fmt == "int4-g32":
            return n / 2 + 2 * (n // 32)
        raise ValueError(fmt)

    bias_bytes = 2 if fmt == "bf16" else 4
    per_layer = sum(mat(r, c) for r, c in mats) + bias_bytes * bias
    return int(layers * per_layer + mat(VOCAB, h))


# --------------------------------------------------------------------------- subprocesses


def run_child(cmd: list[str], env: dict | None = None, timeout: float | None = None) -> tuple[str, float, int]:
    """Runs cmd; returns (stdout, wall seconds, peak RSS bytes of that child from wait4)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=None, env=env, text=True)
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:6])} ... exited {p.returncode}")
    return out, wall, ru.ru_maxrss * 1024  # Linux: KiB


def last_json(out: str) -> dict:
    for line in reversed(out.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"no JSON in output: {out[-500:]!r}")


def worker_cmd(args, kind: str, **extra) -> list[str]:
    cmd = [sys.executable, str(HERE), "--worker", kind, "--shape", args.shape, "--threads", str(args.threads),
           "--workdir", str(args.workdir), "--new-tokens", str(args.new_tokens),
           "--prompt-tokens", *map(str, args.prompt_tokens), "--beams", *map(str, args.beams)]
    for k, v in extra.items():
        cmd += [f"--{k.replace('_', '-')}", str(v)]
    return cmd


def thread_env(threads: int, wait_policy: str = "default") -> dict:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), AVBLIP_NUM_THREADS=str(threads))
    if wait_policy != "default":
        # OpenMP threads of torch (libgomp) and CTranslate2 spin-wait at barriers by default; on a
        # machine whose cores other processes also want, that turns a 0.4 ms matvec into 8 ms.
        env["OMP_WAIT_POLICY"] = wait_policy.upper()
    return env


# --------------------------------------------------------------------------- checkpoints


def paths(args) -> dict[str, Path]:
    base = Path(args.workdir) / args.shape
    return {"hf": base / "hf", "ct2-int8": base / "ct2-int8", "avblip-int8": base / "avblip-int8",
            "avblip-int4": base / "avblip-int4-g32"}


def engine_dir(args, eng: str) -> Path:
    """The model directory engine `eng` loads."""
    p = paths(args)
    if eng in ("torch-f32", "torch-bf16") or (eng.startswith("avblip") and AVBLIP_QUANT[eng] is None):
        return p["hf"]
    return p[eng]


def read_into_cache(d: Path) -> tuple[float, int]:
    """Reads every file under d once, so that an engine's load is timed from the page cache
    (the earlier engines' models can have pushed it out; the disk's speed is not the engine's).
    Returns (seconds, bytes)."""
    t0, n = time.perf_counter(), 0
    for f in sorted(d.rglob("*")):
        if f.is_file():
            with open(f, "rb", buffering=0) as fh:
                while chunk := fh.read(16 << 20):
                    n += len(chunk)
    return time.perf_counter() - t0, n


def worker_build(args) -> dict:
    """Random OPTForCausalLM (fixed seed, std 0.02) saved with save_pretrained (safetensors)."""
    import torch
    from transformers import OPTConfig, OPTForCausalLM

    out = paths(args)["hf"]
    h, layers, heads, ffn = SHAPES[args.shape]
    torch.manual_seed(SEED)
    config = OPTConfig(vocab_size=VOCAB, hidden_size=h, num_hidden_layers=layers, ffn_dim=ffn,
                       num_attention_heads=heads, max_position_embeddings=MAX_POS, do_layer_norm_before=True,
                       word_embed_proj_dim=h, activation_function="relu", init_std=0.02, enable_bias=True,
                       bos_token_id=2, eos_token_id=2, pad_token_id=1, tie_word_embeddings=True)
    t0 = time.perf_counter()
    model = OPTForCausalLM(config).eval()
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp, safe_serialization=True)
    tmp.rename(out)
    return {"build_s": time.perf_counter() - t0, "params": sum(p.numel() for p in model.parameters())}


class _SyntheticTokenizer:
    """What CTranslate2's OPT converter reads from a tokenizer: the vocabulary and special tokens.
    The random checkpoint has no tokenizer files; this vocabulary has exactly VOCAB entries."""

    bos_token = "</s>"
    eos_token = "</s>"
    unk_token = "<unk>"

    def get_vocab(self) -> dict[str, int]:
        return {tok_str(i): i for i in range(VOCAB)}


def worker_ct2_convert(args) -> dict:
    import ctranslate2

    class Converter(ctranslate2.converters.TransformersConverter):
        def load_tokenizer(self, tokenizer_class, model_name_or_path, **kwargs):
            return _SyntheticTokenizer()

    p = paths(args)
    tmp = p["ct2-int8"].with_name(p["ct2-int8"].name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    Converter(str(p["hf"]), low_cpu_mem_usage=True).convert(str(tmp), quantization="int8", force=True)
    tmp.rename(p["ct2-int8"])
    return {"convert_s": time.perf_counter() - t0}


def ensure_checkpoints(args, engines: list[str]) -> None:
    p = paths(args)
    if not (p["hf"] / "config.json").is_file():
        log(f"building random {args.shape} (seed {SEED}) -> {p['hf']}")
        out, wall, _ = run_child(worker_cmd(args, "build"), env=thread_env(args.threads))
        log(f"built in {wall:.1f} s: {last_json(out)}")
    if "ct2-int8" in engines and not (p["ct2-int8"] / "model.bin").is_file():
        log(f"converting with CTranslate2 (int8) -> {p['ct2-int8']}")
        out, wall, _ = run_child(worker_cmd(args, "ct2-convert"), env=thread_env(args.threads))
        log(f"converted in {wall:.1f} s")
    for eng, q in AVBLIP_QUANT.items():
        if eng in engines and q is not None and not (p[eng] / "model.safetensors").is_file():
            tmp = p[eng].with_name(p[eng].name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            log(f"avblip quantize --to {q} -> {p[eng]}")
            _, wall, _ = run_child([args.avblip, "--threads", str(args.threads), "quantize", "--model", str(p["hf"]),
                                    "--to", q, "--out", str(tmp)], env=thread_env(args.threads))
            tmp.rename(p[eng])
            log(f"quantized in {wall:.1f} s")


# --------------------------------------------------------------------------- workers (one engine per process)


def worker_triad(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    n = 80 * 1000 * 1000 // 4  # 80 MB per array
    a, b, c = torch.empty(n), torch.rand(n), torch.rand(n)
    s = 3.0
    for _ in range(3):
        torch.add(b, c, alpha=s, out=a)
    best = float("inf")
    for _ in range(20):
        t0 = time.perf_counter()
        torch.add(b, c, alpha=s, out=a)
        best = min(best, time.perf_counter() - t0)
    # A decode GEMV only reads its weights: the read-only stream (a sum over
    # one array) is its own roofline, which the triad's write stream can exceed.
    c.sum()
    read = float("inf")
    for _ in range(20):
        t0 = time.perf_counter()
        c.sum()
        read = min(read, time.perf_counter() - t0)
    return {"triad_gb_s": 3 * 4 * n / best / 1e9, "read_gb_s": 4 * n / read / 1e9, "array_mb": 4 * n / 1e6,
            "threads": torch.get_num_threads()}


def worker_torch(args, dtype_name: str) -> dict:
    import torch
    from transformers import OPTForCausalLM

    torch.set_num_threads(args.threads)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    t0 = time.perf_counter()
    model = OPTForCausalLM.from_pretrained(str(paths(args)["hf"]), dtype=dtype).eval()
    load_s = time.perf_counter() - t0
    res: dict = {"load_s": load_s, "prefill_s": {}, "beams_s": {}, "threads": torch.get_num_threads()}
    n_new = args.new_tokens
    with torch.inference_mode():
        for n in args.prompt_tokens:
            ids = torch.tensor([prompt_ids(n)])
            t0 = time.perf_counter()
            # Last-position logits only, as generate()'s prefill and avblip's prefill do.
            model(input_ids=ids, attention_mask=torch.ones_like(ids), use_cache=True, logits_to_keep=1)
            res["prefill_s"][str(n)] = time.perf_counter() - t0

        def gen(ids: list[int], beams: int) -> tuple[float, list[int]]:
            x = torch.tensor([ids])
            t0 = time.perf_counter()
            out = model.generate(input_ids=x, attention_mask=torch.ones_like(x), max_new_tokens=n_new,
                                 min_new_tokens=n_new, num_beams=beams, do_sample=False, pad_token_id=1,
                                 eos_token_id=2, length_penalty=1.0, early_stopping=False)
            return time.perf_counter() - t0, out[0, len(ids):].tolist()

        dt, new = gen(prompt_ids(1), 1)
        res["decode_tok_s"], res["decode_tokens"] = len(new) / dt, len(new)
        e2e_prompt = prompt_ids(args.prompt_tokens[0])
        for k in args.beams:
            dt, new = gen(e2e_prompt, k)
            res["beams_s"][str(k)] = dt
            res.setdefault("beam_tokens", {})[str(k)] = len(new)
            res.setdefault("ids", {})[str(k)] = new
    res["weight_bytes_per_token"] = weight_bytes(args.shape, dtype_name)
    return res


def worker_ct2(args) -> dict:
    import ctranslate2

    t0 = time.perf_counter()
    gen = ctranslate2.Generator(str(paths(args)["ct2-int8"]), device="cpu", compute_type="int8",
                                intra_threads=args.threads, inter_threads=1)
    load_s = time.perf_counter() - t0
    res: dict = {"load_s": load_s, "prefill_s": {}, "beams_s": {}, "compute_type": gen.compute_type}
    n_new = args.new_tokens
    for n in args.prompt_tokens:
        ids = prompt_ids(n)
        t0 = time.perf_counter()
        gen.forward_batch([ids])  # logits of every position (the API has no last-only variant)
        res["prefill_s"][str(n)] = time.perf_counter() - t0

    def run(ids: list[int], beams: int) -> tuple[float, list[int]]:
        toks = [tok_str(i) for i in ids]
        t0 = time.perf_counter()
        out = gen.generate_batch([toks], beam_size=beams, max_length=n_new, min_length=n_new, end_token=[],
                                 include_prompt_in_result=False, length_penalty=1.0)
        return time.perf_counter() - t0, list(out[0].sequences_ids[0])

    dt, new = run(prompt_ids(1), 1)
    res["decode_tok_s"], res["decode_tokens"] = len(new) / dt, len(new)
    e2e_prompt = prompt_ids(args.prompt_tokens[0])
    for k in args.beams:
        dt, new = run(e2e_prompt, k)
        res["beams_s"][str(k)] = dt
        res.setdefault("beam_tokens", {})[str(k)] = len(new)
        res.setdefault("ids", {})[str(k)] = new
    res["weight_bytes_per_token"] = weight_bytes(args.shape, "int8")
    return res


# --------------------------------------------------------------------------- avblip (its own CLI)


def run_avblip(args, eng: str) -> dict:
    d = engine_dir(args, eng)
    env = thread_env(args.threads, args.omp_wait_policy)
    base = [args.avblip, "--threads", str(args.threads)]
    res: dict = {"prefill_s": {}, "beams_s": {}, "beam_tokens": {}}
    rss = 0
    for i, n in enumerate(args.prompt_tokens):
        out, _, r = run_child(base + ["bench", "--shape", str(d), "--prompt-tokens", str(n), "--new-tokens",
                                      str(args.new_tokens), "--json"], env=env)
        rss = max(rss, r)
        j = last_json(out)
        res["prefill_s"][str(n)] = j["prefill_s"]
        if i == 0:
            res.update(load_s=j["load_s"], decode_tok_s=j["decode_tok_s"], decode_tokens=j["decode_tokens"],
                       engine_decode_gb_s=j["decode_gb_s"], weight_bytes_per_token=j["weight_bytes_per_token"],
                       kernel=j["kernel"], threads=j["threads"], engine_peak_rss_bytes=j["peak_rss_bytes"])
    # End-to-end: `avblip generate` prints no timings, so time the process and subtract the
    # process + load overhead, measured as a 1-token-prompt, 1-new-token run, then add back one
    # decode step (that run's single forward).
    _, over, r = run_child(base + ["generate", "--model", str(d), "--prompt-ids", "100", "--max-new-tokens", "1",
                                   "--min-new-tokens", "1", "--json"], env=env)
    rss = max(rss, r)
    res["overhead_s"] = over
    step = 1.0 / res["decode_tok_s"]
    ids = ",".join(map(str, prompt_ids(args.prompt_tokens[0])))
    for k in args.beams:
        out, wall, r = run_child(base + ["generate", "--model", str(d), "--prompt-ids", ids, "--max-new-tokens",
                                         str(args.new_tokens), "--min-new-tokens", str(args.new_tokens),
                                         "--num-beams", str(k), "--json"], env=env)
        rss = max(rss, r)
        res["beams_s"][str(k)] = max(wall - over + step, 0.0)
        new = last_json(out)["ids"]
        res["beam_tokens"][str(k)] = len(new)
        res.setdefault("ids", {})[str(k)] = new
    res["peak_rss_bytes"] = rss
    res["format_weight_bytes"] = weight_bytes(args.shape, {"avblip-f32": "f32", "avblip-int8": "int8",
                                                           "avblip-int4": "int4-g32"}[eng])
    return res


# --------------------------------------------------------------------------- table


def fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_tables(args, results: dict, triad: dict) -> None:
    P = args.prompt_tokens
    K = args.beams
    greedy = 1 if 1 in K else K[0]
    tri, rd = triad.get("triad_gb_s"), triad.get("read_gb_s")
    print()
    print(f"OPT shape {args.shape} (random weights, seed {SEED}), batch 1, {args.threads} threads, "
          f"{args.new_tokens} new tokens; host {platform.node()}, {os.cpu_count()} CPUs, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print(f"STREAM-like triad (torch.add(b, c, alpha=s, out=a), 3 x {triad.get('array_mb', 0):.0f} MB, "
          f"{args.threads} threads, best of 20, before and after the engines: "
          f"{fmt(triad.get('start_gb_s'), '.1f')} and {fmt(triad.get('end_gb_s'), '.1f')} GB/s): "
          f"{fmt(tri, '.1f')} GB/s, the better one, is the roofline of % triad")
    print(f"Read-only stream (c.sum(), one {triad.get('array_mb', 0):.0f} MB array, best of 20, before and after: "
          f"{fmt(triad.get('read_start_gb_s'), '.1f')} and {fmt(triad.get('read_end_gb_s'), '.1f')} GB/s): "
          f"{fmt(rd, '.1f')} GB/s, the better one, is the roofline of % read (decode only reads its weights)")
    print(f"Shared, noisy machine (+-10-20 %, other jobs running; load average at start {args.loadavg}): "
          f"compare engines only within this one run. OMP_WAIT_POLICY={args.omp_wait_policy}.")
    print()
    cols = ["engine", "load s"] + [f"prefill-{n} s" for n in P] + ["decode tok/s", "decode GB/s", "% triad", "% read"]
    cols += [f"e2e {P[0]}+{args.new_tokens} greedy s" if k == 1 else f"{k}-beam s" for k in K]
    cols += [f"{k}-beam/greedy" for k in K if k != greedy] + ["peak RSS GiB"]
    rows = []
    for eng, r in results.items():
        if "error" in r:
            rows.append([eng, "error: " + r["error"][:60]] + [""] * (len(cols) - 2))
            continue
        gbs = r["weight_bytes_per_token"] * r["decode_tok_s"] / 1e9
        r["decode_gb_s"] = gbs
        row = [eng, fmt(r["load_s"], ".2f")] + [fmt(r["prefill_s"].get(str(n)), ".3f") for n in P]
        row += [fmt(r["decode_tok_s"], ".2f"), fmt(gbs, ".1f"), fmt(100 * gbs / tri if tri else None, ".0f"),
                fmt(100 * gbs / rd if rd else None, ".0f")]
        row += [fmt(r["beams_s"].get(str(k)), ".2f") for k in K]
        row += [fmt(r["beams_s"][str(k)] / r["beams_s"][str(greedy)], ".2f") for k in K if k != greedy]
        row += [fmt(r["peak_rss_bytes"] / 2**30, ".2f")]
        rows.append(row)
    table(cols, rows)

    refs = [e for e in ("ct2-int8", "torch-f32", "torch-bf16") if e in results and "error" not in results[e]]
    mine = [e for e in results if e.startswith("avblip") and "error" not in results[e]]
    if refs and mine:
        print()
        print("Ratios (>1 = avblip better: speedup for times and tok/s, reference RSS / avblip RSS):")
        rc = ["avblip vs", "decode x"] + [f"prefill-{n} x" for n in P]
        rc += [("e2e greedy x" if k == 1 else f"{k}-beam x") for k in K] + ["RSS x"]
        rr = []
        for m in mine:
            a = results[m]
            for ref in refs:
                b = results[ref]
                row = [f"{m} / {ref}", fmt(a["decode_tok_s"] / b["decode_tok_s"], ".2f")]
                row += [fmt(b["prefill_s"][str(n)] / a["prefill_s"][str(n)], ".2f") for n in P]
                row += [fmt(b["beams_s"][str(k)] / a["beams_s"][str(k)], ".2f") if a["beams_s"][str(k)] else "-" for k in K]
                row += [fmt(b["peak_rss_bytes"] / a["peak_rss_bytes"], ".2f")]
                rr.append(row)
        table(rc, rr)
    print()
    notes = []
    for eng, r in results.items():
        if eng.startswith("avblip") and "error" not in r:
            notes.append(f"{eng}: kernel {r['kernel']}, engine-reported {r['engine_decode_gb_s']:.1f} GB/s over "
                         f"{r['weight_bytes_per_token'] / 1e6:.1f} MB/token (format estimate "
                         f"{r['format_weight_bytes'] / 1e6:.1f} MB), generate process+load overhead {r['overhead_s']:.2f} s")
        bt = r.get("beam_tokens", {})
        bad = {k: v for k, v in bt.items() if v != args.new_tokens}
        if bad or ("decode_tokens" in r and r["decode_tokens"] != args.new_tokens):
            notes.append(f"WARNING {eng}: generated {r.get('decode_tokens')} decode tokens / beams {bt}, expected {args.new_tokens}")
    ref = results.get("torch-f32", {}).get("ids")
    if ref:
        agree = []
        for eng, r in results.items():
            if eng == "torch-f32" or not r.get("ids"):
                continue
            parts = []
            for k, a in r["ids"].items():
                b = ref.get(k, [])
                same = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
                parts.append(f"{'greedy' if k == '1' else k + '-beam'} {same}/{len(b)}")
            agree.append(f"{eng} " + ", ".join(parts))
        notes.append("tokens equal to torch-f32 before the first difference (random weights: near-ties diverge "
                     "early under int8/bf16 rounding): " + "; ".join(agree))
    for n in notes:
        print("  " + n)


def table(cols: list[str], rows: list[list[str]]) -> None:
    w = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w[0]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(cols)))
    print("  ".join("-" * x for x in w))
    for r in rows:
        print("  ".join(v.ljust(w[0]) if i == 0 else v.rjust(w[i]) for i, v in enumerate(r)))


# --------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", choices=sorted(SHAPES), default="opt-125m")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--prompt-tokens", type=int, nargs="+", default=[64, 300],
                    help="prefill lengths; the first is also the end-to-end prompt")
    ap.add_argument("--new-tokens", type=int, default=32)
    ap.add_argument("--beams", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--engines", default=",".join(ALL_ENGINES), help="comma-separated subset of " + ",".join(ALL_ENGINES))
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/avblip-compare"),
                    help="checkpoints are built here once and reused")
    ap.add_argument("--avblip", default=os.environ.get("AVBLIP_BIN", "/work/target-compare/release/avblip"),
                    help="the avblip binary (default $AVBLIP_BIN or /work/target-compare/release/avblip)")
    ap.add_argument("--omp-wait-policy", choices=["passive", "active", "default"], default="passive",
                    help="OMP_WAIT_POLICY for every engine process (default passive: this machine is shared; "
                         "spinning OpenMP threads collapse under contention). avblip uses rayon, not OpenMP")
    ap.add_argument("--json", type=Path, metavar="OUT", help="also write the raw numbers here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.worker:
        fn = {"build": worker_build, "ct2-convert": worker_ct2_convert, "triad": worker_triad,
              "torch-f32": lambda a: worker_torch(a, "f32"), "torch-bf16": lambda a: worker_torch(a, "bf16"),
              "ct2-int8": worker_ct2}[args.worker]
        print(json.dumps(fn(args)), flush=True)
        return 0

    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    unknown = set(engines) - set(ALL_ENGINES)
    if unknown:
        ap.error(f"unknown engines {sorted(unknown)}; known: {','.join(ALL_ENGINES)}")
    if any(e.startswith("avblip") for e in engines) and not os.access(args.avblip, os.X_OK):
        ap.error(f"avblip binary {args.avblip} not found: cargo build --release (or pass --avblip)")
    args.workdir.mkdir(parents=True, exist_ok=True)
    args.loadavg = " ".join(f"{x:.1f}" for x in os.getloadavg())
    ensure_checkpoints(args, engines)

    env = thread_env(args.threads, args.omp_wait_policy)
    log("triad")
    out, _, _ = run_child(worker_cmd(args, "triad"), env=env)
    triad = last_json(out)
    log(f"triad {triad['triad_gb_s']:.1f} GB/s")
    results: dict[str, dict] = {}
    for eng in engines:
        cache_s, cache_bytes = read_into_cache(engine_dir(args, eng))
        log(f"measuring {eng} (its model files read into the page cache first: {cache_bytes / 1e9:.2f} GB "
            f"in {cache_s:.1f} s)")
        t0 = time.perf_counter()
        try:
            if eng.startswith("avblip"):
                results[eng] = run_avblip(args, eng)
            else:
                out, _, rss = run_child(worker_cmd(args, eng), env=env)
                results[eng] = last_json(out)
                results[eng]["peak_rss_bytes"] = rss
            results[eng].update(cache_read_s=cache_s, cache_read_bytes=cache_bytes)
        except Exception as e:  # one engine failing still prints the others
            results[eng] = {"error": str(e)}
        log(f"{eng} done in {time.perf_counter() - t0:.1f} s: {json.dumps(results[eng])}")
    # The triad again at the end: on a shared machine the first one can fall in a
    # busy moment; % triad uses the better of the two (the machine's roofline).
    out, _, _ = run_child(worker_cmd(args, "triad"), env=env)
    end = last_json(out)
    log(f"triad at the end {end['triad_gb_s']:.1f} GB/s")
    triad = dict(triad, start_gb_s=triad["triad_gb_s"], end_gb_s=end["triad_gb_s"],
                 triad_gb_s=max(triad["triad_gb_s"], end["triad_gb_s"]),
                 read_start_gb_s=triad["read_gb_s"], read_end_gb_s=end["read_gb_s"],
                 read_gb_s=max(triad["read_gb_s"], end["read_gb_s"]))
    print_tables(args, results, triad)
    if args.json:
        meta = {"shape": args.shape, "threads": args.threads, "prompt_tokens": args.prompt_tokens,
                "new_tokens": args.new_tokens, "beams": args.beams, "seed": SEED,
                "omp_wait_policy": args.omp_wait_policy, "loadavg_start": args.loadavg, "host": platform.node(),
                "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        args.json.write_text(json.dumps({"meta": meta, "triad": triad, "engines": results}, indent=2) + "\n")
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
