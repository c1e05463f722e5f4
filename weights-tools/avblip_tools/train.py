"""Training for AVBLIP (docs/avblip-format.md; ARCH_SPEC §6): LM pretraining, stage 1, stage 2, DDP-ready.

  python -m avblip_tools train lm     --data DIR --out DIR [--preset tiny|small] [--epochs N] [--docs clip --pos-offset --doc-prompts --vocab-sample N] ...
  python -m avblip_tools train stage2 --data DIR --lm LMDIR --out DIR --task actions|confirmation|multitask
                                      [--context SPEC] [--text none|sub|desc|subdesc] [--preset tiny|small|paper]
                                      [--bert BERTDIR] [--init-from S1/stage1.pt] [--epochs N] [--lr LR] ...
  python -m avblip_tools train stage1 --data DIR --out S1 [--preset tiny] [--bert BERTDIR] [--pair-text actions]
  python -m avblip_tools train sample --model DIR --data DIR [--split validation] [--n 5] [--num-beams 1]
  python -m avblip_tools train check-prefix --model DIR --data DIR   (batched prefix == AvblipModel.prefix_embeds)

Multi-process: `torchrun --nproc_per_node N -m avblip_tools train stage2 ...` (gloo/nccl DistributedDataParallel +
DistributedSampler; rank 0 writes checkpoints). Without torchrun it is a plain single process.

Stage 2 follows LAVIS `Blip2OPT.forward` (ARCH_SPEC §1.11.1, §6.2, §7.4): the OPT is frozen, the sequence is
  [T (text conditioning) ; P (projected queries, 32|64) ; BOS ; task prompt ; target ; "\n"]
with labels -100 over T, P (and over BOS + prompt when the prompt is non-empty, as LAVIS masks prompt_length), i.e.
the label sequence is BOS + target + "\n" for an empty prompt: BOS is predicted from the last query position.
The prefix [T ; P ; BOS ; prompt] is exactly what `AvblipModel.prefix_embeds` builds at inference, computed here for
a batch (padded encoder sequences + `encoder_attention_mask`; right-padded OPT sequences with explicit position ids
0..L-1 per sample, so positions equal the all-ones inference mask); `check-prefix` verifies the equality.
Mean cross-entropy over all target tokens of the batch; the LM head is applied to target positions only (same loss).
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import time
from pathlib import Path

import torch
from torch import nn
import torch.nn.functional as F

NEWLINE = 50118
BOS = 2
PAD = 1
VOCAB_ROWS = 50272

# ----------------------------------------------------------------------------------------------------------------
# presets

LM_PRESETS = {
    "tiny": dict(hidden_size=128, num_hidden_layers=2, ffn_dim=512, num_attention_heads=4, max_position_embeddings=256),
    "small": dict(hidden_size=256, num_hidden_layers=4, ffn_dim=1024, num_attention_heads=4,
                  max_position_embeddings=512),
}

# Q-former / fusion / encoder sizes per preset; "paper" = the paper's numbers (32 queries, 768-d, 2-block fusion,
# batch 16, 30 epochs); the others are CPU presets.
STAGE2_PRESETS = {
    "paper": dict(num_query_tokens=32, encoder_hidden_size=256,
                  qformer=dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072),
                  fusion=dict(num_layers=2, num_heads=12, ffn_dim=2048), max_offset=8, text_max_tokens=300,
                  batch_size=16, epochs=30, lr=1e-4, warmup_steps=1000),
    "small": dict(num_query_tokens=16, encoder_hidden_size=256,
                  qformer=dict(hidden_size=256, num_hidden_layers=4, num_attention_heads=4, intermediate_size=1024),
                  fusion=dict(num_layers=2, num_heads=4, ffn_dim=512), max_offset=8, text_max_tokens=128,
                  batch_size=16, epochs=10, lr=3e-4, warmup_steps=200),
    "tiny": dict(num_query_tokens=8, encoder_hidden_size=128,
                 qformer=dict(hidden_size=128, num_hidden_layers=2, num_attention_heads=4, intermediate_size=256),
                 fusion=dict(num_layers=2, num_heads=4, ffn_dim=256), max_offset=8, text_max_tokens=96,
                 batch_size=16, epochs=6, lr=5e-4, warmup_steps=100),
}

TEXT_CHOICES = {"none": [], "sub": ["subtitle"], "desc": ["description"], "subdesc": ["subtitle", "description"]}
TARGET_KEY = {"actions": "actions", "confirmation": "sentence"}
MULTITASK_PROMPTS = {"actions": "actions:", "confirmation": "confirm:"}
SINGLE_TASK_PROMPTS = {"actions": "", "confirmation": ""}


# ----------------------------------------------------------------------------------------------------------------
# distributed helpers


def dist_setup():
    """-> (rank, world, local_rank); initialises torch.distributed when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        import torch.distributed as dist

        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        return dist.get_rank(), world, int(os.environ.get("LOCAL_RANK", "0"))
    return 0, 1, 0


def dist_cleanup(world):
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()


def all_reduce_mean(x: float, world: int) -> float:
    if world == 1:
        return x
    import torch.distributed as dist

    t = torch.tensor([x], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t[0]) / world


def make_sampler(n, world, rank, seed, shuffle=True):
    if world > 1:
        from torch.utils.data.distributed import DistributedSampler

        return DistributedSampler(range(n), num_replicas=world, rank=rank, shuffle=shuffle, seed=seed, drop_last=True)
    return None


def epoch_order(n, sampler, epoch, seed, shuffle=True):
    if sampler is not None:
        sampler.set_epoch(epoch)
        return list(iter(sampler))
    idx = list(range(n))
    if shuffle:
        random.Random(seed * 1000 + epoch).shuffle(idx)
    return idx


def lr_at(step, total, base, warmup, min_ratio=0.1):
    """Linear warmup then cosine to min_ratio * base (LAVIS linear_warmup_cosine_lr shape)."""
    if step < warmup:
        return base * (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def log(rank, *a):
    if rank == 0:
        print(*a, flush=True)


# ----------------------------------------------------------------------------------------------------------------
# LM pretraining


def read_corpus(path: Path, tok, max_len: int) -> list[list[int]]:
    seqs = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        ids = [BOS] + tok(line, add_special_tokens=False).input_ids + [NEWLINE]
        seqs.append(ids[:max_len])
    return seqs


def lm_config(preset: str, **over):
    from transformers import OPTConfig

    p = dict(LM_PRESETS[preset])
    p.update({k: v for k, v in over.items() if v is not None})
    return OPTConfig(vocab_size=VOCAB_ROWS, word_embed_proj_dim=p["hidden_size"], do_layer_norm_before=True,
                     activation_function="relu", dropout=0.1, attention_dropout=0.0, pad_token_id=PAD,
                     bos_token_id=BOS, eos_token_id=NEWLINE, tie_word_embeddings=True, enable_bias=True, **p)


def train_lm(args) -> int:
    from transformers import OPTForCausalLM

    from .opt_tokenizer import load_opt_tokenizer

    rank, world, _ = dist_setup()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    tok = load_opt_tokenizer()
    cfg = lm_config(args.preset, hidden_size=args.hidden, num_hidden_layers=args.layers)
    corpus = Path(args.corpus) if args.corpus else Path(args.data) / "corpus.txt"
    rnd = random.Random(args.seed)
    if args.docs == "clip":
        return _train_lm_docs(args, cfg, tok, rnd, rank, world)
    seqs = read_corpus(corpus, tok, cfg.max_position_embeddings)
    if not (args.pack and args.pack_in_order):
        rnd.shuffle(seqs)
    if args.pack:
        # concatenate shuffled lines (each BOS ... "\n") into sequences of up to --pack tokens, so that every OPT
        # position up to --pack is trained (stage 2 puts text conditioning + queries before the target)
        packed, cur = [], []
        for s_ in seqs:
            if cur and len(cur) + len(s_) > args.pack:
                packed.append(cur)
                cur = []
            cur = cur + s_
        if cur:
            packed.append(cur)
        seqs = packed
        rnd.shuffle(seqs)
    n_val = max(1, len(seqs) // 50)
    val, tr = seqs[:n_val], seqs[n_val:]
    lm = OPTForCausalLM(cfg)
    lm.train()
    nparam = sum(p.numel() for p in lm.parameters())
    log(rank, f"[train lm] corpus {corpus}: {len(tr)} train / {len(val)} held-out sequences, "
              f"{sum(map(len, tr))} tokens; OPT {cfg.hidden_size}x{cfg.num_hidden_layers}, {nparam / 1e6:.2f}M params")
    model = lm
    if world > 1:
        model = nn.parallel.DistributedDataParallel(lm)
    opt = torch.optim.AdamW(lm.parameters(), lr=args.lr, weight_decay=0.01)
    sampler = make_sampler(len(tr), world, rank, args.seed)
    steps_per_epoch = (len(sampler) if sampler else len(tr)) // args.batch_size
    total = steps_per_epoch * args.epochs
    out = Path(args.out)
    step, t0, hist = 0, time.time(), []

    def batch_tensors(b):
        L = max(map(len, b))
        ids = torch.full((len(b), L), PAD, dtype=torch.long)
        att = torch.zeros((len(b), L), dtype=torch.long)
        for i, s in enumerate(b):
            ids[i, :len(s)] = torch.tensor(s)
            att[i, :len(s)] = 1
        labels = ids.masked_fill(att == 0, -100)
        return ids, att, labels

    for ep in range(args.epochs):
        order = epoch_order(len(tr), sampler, ep, args.seed)
        # length-bucketed batches (sort chunks of 50 batches by length) to cut padding
        chunk = args.batch_size * 50
        batches = []
        for c in range(0, len(order) - args.batch_size + 1, chunk):
            part = sorted(order[c:c + chunk], key=lambda i: len(tr[i]))
            batches += [part[j:j + args.batch_size] for j in range(0, len(part) - args.batch_size + 1, args.batch_size)]
        random.Random(ep).shuffle(batches)
        run = []
        for bi, b in enumerate(batches):
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, args.lr, args.warmup)
            ids, att, labels = batch_tensors([tr[i] for i in b])
            loss = model(input_ids=ids, attention_mask=att, labels=labels).loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(lm.parameters(), 1.0)
            opt.step()
            step += 1
            run.append(loss.item())
            if rank == 0 and (bi + 1) % args.log_every == 0:
                print(f"  ep {ep + 1} step {bi + 1}/{len(batches)} loss {sum(run[-args.log_every:]) / args.log_every:.4f}"
                      f" ({time.time() - t0:.0f}s)", flush=True)
        lm.eval()
        with torch.no_grad():
            vl, vn = 0.0, 0
            for j in range(0, len(val), 64):
                ids, att, labels = batch_tensors(val[j:j + 64])
                n = int((labels[:, 1:] != -100).sum())
                vl += lm(input_ids=ids, attention_mask=att, labels=labels).loss.item() * n
                vn += n
        lm.train()
        rec = {"epoch": ep + 1, "train_loss": sum(run) / max(1, len(run)), "heldout_loss": vl / max(1, vn),
               "seconds": time.time() - t0}
        hist.append(rec)
        log(rank, f"[train lm] epoch {ep + 1}: train {rec['train_loss']:.4f} held-out {rec['heldout_loss']:.4f} "
                  f"({rec['seconds']:.0f}s)")
    if rank == 0:
        lm.eval()
        for p in lm.parameters():
            p.requires_grad_(False)
        out.mkdir(parents=True, exist_ok=True)
        lm.save_pretrained(str(out))
        tok.save_pretrained(str(out))
        (out / "train_log.json").write_text(json.dumps({"args": vars(args), "history": hist}, indent=1, default=str))
        with torch.no_grad():
            for line in ["pick", "I will"]:
                ids = tok(line, return_tensors="pt").input_ids
                g = lm.generate(ids, max_new_tokens=30, do_sample=False, eos_token_id=NEWLINE, pad_token_id=PAD)
                print(f"  sample {line!r} -> {tok.decode(g[0], skip_special_tokens=True)!r}")
        print(f"[train lm] saved {out}")
    dist_cleanup(world)
    return 0


# ----------------------------------------------------------------------------------------------------------------
# LM pretraining on clip documents (the stage-2 layout without the queries), random position offsets


def clip_documents(data_dir, tok, rnd, text_max_tokens=96, gaps=(8, 16), targets=("actions", "sentence"),
                   split="train", prompts=False):
    """Training-split clips -> documents [T ; (gap) ; BOS ; target ; "\n"] with T = avblip_ref.clip_text over a
    random subset of {subtitle, description} (none / sub / desc / sub+desc, uniformly), truncated as the engine's
    text conditioning. The gap (a jump of the position ids, no tokens) stands for the 8/16 query positions stage 2
    puts between T and BOS. prompts=True puts the task prompt after BOS ("actions:" / "confirm:", as stage 2
    --task-prompts does), so the output format is set by the prompt. Returns [(ids, n_text, gap, n_given)]; labels
    later cover the target and its "\n" (BOS + prompt, n_given tokens, are given) and T after its
    first token (not the T->BOS transition)."""
    from .avblip_ref import clip_text

    d = Path(data_dir)
    choices = [[], ["subtitle"], ["description"], ["subtitle", "description"]]
    docs = []
    for vid in json.loads((d / "splits.json").read_text(encoding="utf-8"))[split]:
        side = json.loads((d / f"{vid}.json").read_text(encoding="utf-8"))
        for ann in side["annotations"]:
            for key in targets:
                tgt = ann.get(key)
                if not isinstance(tgt, str) or not tgt:
                    continue
                src = choices[rnd.randrange(len(choices))]
                text = clip_text(ann, src)
                t = tok(text, add_special_tokens=False).input_ids[:text_max_tokens] if text else []
                pr = tok(MULTITASK_PROMPTS["actions" if key == "actions" else "confirmation"],
                         add_special_tokens=False).input_ids if prompts else []
                y = [BOS] + pr + tok(tgt, add_special_tokens=False).input_ids + [NEWLINE]
                docs.append((t + y, len(t), rnd.choice(gaps), 1 + len(pr)))
    return docs


def _train_lm_docs(args, cfg, tok, rnd, rank, world) -> int:
    """`train lm --docs clip`: documents from clip_documents, every position id shifted by a random p0 in
    [0, max_pos - span - reserve] (span = tokens + gap), so all position embeddings are trained on normal text and
    the model becomes ~position-invariant (stage 2 puts the target after T and the queries, at inference positions
    0..L-1). Optional sampled softmax (--vocab-sample N): logits over the ids the corpus uses + N random other ids per
    batch (the LM head over 50272 rows is ~95 % of a tiny OPT's cost); the other rows only ever get pushed down."""
    from transformers import OPTForCausalLM

    maxp = cfg.max_position_embeddings
    docs = clip_documents(args.data, tok, rnd, text_max_tokens=args.text_max_tokens, prompts=args.doc_prompts)
    rnd.shuffle(docs)
    n_val = max(1, len(docs) // 50)
    val, tr = docs[:n_val], docs[n_val:]
    used = sorted({i for d in docs for i in d[0]} | {PAD, BOS, NEWLINE})
    lm = OPTForCausalLM(cfg)
    lm.train()
    nparam = sum(p.numel() for p in lm.parameters())
    log(rank, f"[train lm] clip documents from {args.data} (train split): {len(tr)} train / {len(val)} held-out, "
              f"{sum(len(d[0]) for d in tr)} tokens, {len(used)} distinct ids; position offsets "
              f"{'random' if args.pos_offset else 'none'}; sampled softmax {args.vocab_sample or 'off'}; "
              f"OPT {cfg.hidden_size}x{cfg.num_hidden_layers}, {nparam / 1e6:.2f}M params")
    used_t = torch.tensor(used, dtype=torch.long)
    used_mask = torch.zeros(VOCAB_ROWS, dtype=torch.bool)
    used_mask[used_t] = True
    others = torch.nonzero(~used_mask).flatten()
    opt = torch.optim.AdamW(lm.parameters(), lr=args.lr, weight_decay=0.01)
    steps_per_epoch = len(tr) // args.batch_size
    total = steps_per_epoch * args.epochs
    reserve = args.reserve_positions
    g = torch.Generator().manual_seed(args.seed)

    def batch_tensors(b, offsets=True):
        L = max(len(d[0]) for d in b)
        ids = torch.full((len(b), L), PAD, dtype=torch.long)
        att = torch.zeros((len(b), L), dtype=torch.long)
        pos = torch.zeros((len(b), L), dtype=torch.long)
        lab = torch.full((len(b), L), -100, dtype=torch.long)
        for i, (s_, nt, gap, ng) in enumerate(b):
            n = len(s_)
            ids[i, :n] = torch.tensor(s_)
            att[i, :n] = 1
            span = n + gap
            p0 = rnd.randint(0, max(0, maxp - span - reserve)) if offsets and args.pos_offset else 0
            pp = torch.arange(n) + p0
            pp[nt:] += gap
            pos[i, :n] = pp
            pos[i, n:] = pp[-1]
            lab[i, :n] = ids[i, :n]
            if nt:
                lab[i, 0] = -100  # first text token: nothing before it
            lab[i, nt:nt + ng] = -100  # BOS (+ prompt) given (stage 2: the queries/prefix come before it)
        return ids, att, pos, lab

    def loss_of(ids, att, pos, lab, sampled):
        h = lm.model.decoder(input_ids=ids, attention_mask=att, position_ids=pos).last_hidden_state
        h, y = h[:, :-1], lab[:, 1:]
        sel = y != -100
        hs, ys = h[sel], y[sel]
        W = lm.get_output_embeddings().weight
        if not sampled:
            return F.cross_entropy(lm.lm_head(hs).float(), ys), int(sel.sum())
        neg = others[torch.randperm(len(others), generator=g)[:args.vocab_sample]]
        cols = torch.cat([used_t, neg])
        remap = torch.full((VOCAB_ROWS,), -1, dtype=torch.long)
        remap[cols] = torch.arange(len(cols))
        return F.cross_entropy(hs @ W[cols].T, remap[ys]), int(sel.sum())

    step, t0, hist = 0, time.time(), []
    for ep in range(args.epochs):
        order = list(range(len(tr)))
        random.Random(args.seed * 1000 + ep).shuffle(order)
        chunk = args.batch_size * 50
        batches = []
        for c in range(0, len(order) - args.batch_size + 1, chunk):
            part = sorted(order[c:c + chunk], key=lambda i: len(tr[i][0]))
            batches += [part[j:j + args.batch_size] for j in range(0, len(part) - args.batch_size + 1, args.batch_size)]
        random.Random(ep).shuffle(batches)
        run = []
        for bi, b in enumerate(batches):
            for gr in opt.param_groups:
                gr["lr"] = lr_at(step, total, args.lr, args.warmup)
            loss, _ = loss_of(*batch_tensors([tr[i] for i in b]), sampled=bool(args.vocab_sample))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(lm.parameters(), 1.0)
            opt.step()
            step += 1
            run.append(loss.item())
            if rank == 0 and (bi + 1) % args.log_every == 0:
                print(f"  ep {ep + 1} step {bi + 1}/{len(batches)} loss {sum(run[-args.log_every:]) / args.log_every:.4f}"
                      f" ({time.time() - t0:.0f}s)", flush=True)
        lm.eval()
        with torch.no_grad():
            res = {}
            for name, offs in (("p0=0", False), ("random p0", True)):
                vl, vn = 0.0, 0
                for j in range(0, len(val), 64):
                    l_, n = loss_of(*batch_tensors(val[j:j + 64], offsets=offs), sampled=False)
                    vl += l_.item() * n
                    vn += n
                res[name] = vl / max(1, vn)
        lm.train()
        rec = {"epoch": ep + 1, "train_loss": sum(run) / max(1, len(run)), "heldout_loss_full_softmax": res,
               "seconds": round(time.time() - t0, 1)}
        hist.append(rec)
        log(rank, f"[train lm] epoch {ep + 1}: train {rec['train_loss']:.4f} held-out (full softmax) "
                  + ", ".join(f"{k} {v:.4f}" for k, v in res.items()) + f" ({rec['seconds']:.0f}s)")
    out = Path(args.out)
    lm.eval()
    for p in lm.parameters():
        p.requires_grad_(False)
    out.mkdir(parents=True, exist_ok=True)
    lm.save_pretrained(str(out))
    tok.save_pretrained(str(out))
    (out / "train_log.json").write_text(json.dumps({"args": vars(args), "history": hist}, indent=1, default=str))
    with torch.no_grad():
        pr = {k: tok(v, add_special_tokens=False).input_ids if args.doc_prompts else []
              for k, v in MULTITASK_PROMPTS.items()}
        for line, task in [("", "actions"), ("", "confirmation"),
                           ("okay now put the fish on the towel\nA person places the fish on the paper towel.",
                            "actions"),
                           ("okay now put the fish on the towel\nA person places the fish on the paper towel.",
                            "confirmation")]:
            ids = tok(line, add_special_tokens=False).input_ids if line else []
            ids = torch.tensor([ids + [BOS] + pr[task]])
            gg = lm.generate(ids, max_new_tokens=30, do_sample=False, eos_token_id=NEWLINE, pad_token_id=PAD)
            print(f"  sample {line!r} [{task}] -> {tok.decode(gg[0, ids.shape[1]:], skip_special_tokens=True)!r}")
    print(f"[train lm] saved {out} ({time.time() - t0:.0f}s)")
    return 0


# ----------------------------------------------------------------------------------------------------------------
# data for stage 2


def load_videos(data_dir, split):
    """kitchen.load_split -> [{"video_id", "clips": [torch feature dicts as avblip_ref.load_features], "sidecar"}]."""
    from .kitchen import load_split

    vids = []
    for v in load_split(data_dir, split):
        clips = []
        for c in v["clips"]:
            d = {k: torch.from_numpy(a) for k, a in c.items() if a is not None}
            clips.append(d)
        vids.append({"video_id": v["video_id"], "clips": clips,
                     "sidecar": {"video_id": v["video_id"], "duration": v["duration"], "annotations": v["annotations"]}})
    return vids


def make_samples(model, videos, tok, tasks, max_target_tokens):
    """One sample per (clip, task): dict(v, c, task, text_ids, prompt_ids, target_ids, target)."""
    out = []
    for vi, v in enumerate(videos):
        anns = v["sidecar"]["annotations"]
        for ci in range(len(v["clips"])):
            ann = anns[ci] if ci < len(anns) else {}
            tids = model.text_ids(ann, tok)
            for task in tasks:
                target = ann.get(TARGET_KEY[task])
                if not isinstance(target, str) or not target:
                    continue
                y = tok(target, add_special_tokens=False).input_ids[:max_target_tokens - 1] + [NEWLINE]
                out.append(dict(v=vi, c=ci, task=task, text_ids=tids, prompt_ids=model.task_prompt_ids(tok, task),
                                target_ids=y, target=target))
    return out


# ----------------------------------------------------------------------------------------------------------------
# batched prefix (the batched equivalent of AvblipModel.prefix_embeds)


def batched_encode(proj, clips: list[dict], subtitle_unk: torch.Tensor) -> list[torch.Tensor]:
    """InputProj over many clips at once: one Linear call per modality; -> list of [S_i, d_enc] (LN'd)."""
    dt = proj.video.weight.dtype
    tv = [c["video"].shape[0] for c in clips]
    v = proj.video(torch.cat([torch.cat([c["video"], c["image"]], dim=-1) for c in clips], dim=0).to(dt)).split(tv)
    has_a = [c.get("audio") is not None and c["audio"].shape[0] > 0 for c in clips]
    aa = [c["audio"] for c, h in zip(clips, has_a) if h]
    a = iter(proj.audio(torch.cat(aa, dim=0).to(dt)).split([x.shape[0] for x in aa])) if aa else iter(())
    subs = []
    for c in clips:
        s = c.get("subtitle")
        subs.append(subtitle_unk[None] if s is None or s.shape[0] == 0 else s)
    s = proj.subtitle(torch.cat(subs, dim=0).to(dt)).split([x.shape[0] for x in subs])
    seqs = []
    for i in range(len(clips)):
        parts = [v[i]] + ([next(a)] if has_a[i] else []) + [s[i]]
        seqs.append(torch.cat(parts, dim=0))
    lens = [x.shape[0] for x in seqs]
    return list(proj.layernorm(torch.cat(seqs, dim=0)).split(lens))


def pad_seqs(seqs: list[torch.Tensor]):
    """-> padded [B, S, d], mask [B, S] (long, 1 = valid)."""
    L = max(x.shape[0] for x in seqs)
    out = seqs[0].new_zeros((len(seqs), L, seqs[0].shape[-1]))
    mask = torch.zeros((len(seqs), L), dtype=torch.long)
    for i, x in enumerate(seqs):
        out[i, :x.shape[0]] = x
        mask[i, :x.shape[0]] = 1
    return out, mask


def batched_queries(model, videos, items, context_spec=None) -> torch.Tensor:
    """items: [(video index, clip index)] -> Z [B, Q|2Q, H] (before language_projection)."""
    spec = model.context_spec if context_spec is None else context_spec
    cur = batched_encode(model.input_proj, [videos[v]["clips"][c] for v, c in items], model.subtitle_unk)
    enc, mask = pad_seqs(cur)
    B = len(items)
    q_cur = model.qformer(query_embeds=model.query_tokens.expand(B, -1, -1), encoder_hidden_states=enc,
                          encoder_attention_mask=mask).last_hidden_state
    if spec.is_baseline:
        return q_cur
    R = model.config["context"]["max_offset"]
    flat, offs_all, counts = [], [], []
    for v, c in items:
        clips = videos[v]["clips"]
        offs = spec.resolve(c, len(clips))
        flat += [clips[c + o] for o in offs]
        offs_all += [max(-R, min(R, o)) + R for o in offs]
        counts.append(len(offs))
    e = batched_encode(model.context_input_proj, flat, model.subtitle_unk)
    emb = model.context_offset_embeddings.weight
    e = [x + emb[r] for x, r in zip(e, offs_all)]
    ctx, k = [], 0
    for n in counts:
        ctx.append(torch.cat(e[k:k + n], dim=0))
        k += n
    enc_c, mask_c = pad_seqs(ctx)
    q_ctx = model.context_qformer(query_embeds=model.context_query_tokens.expand(B, -1, -1),
                                  encoder_hidden_states=enc_c, encoder_attention_mask=mask_c).last_hidden_state
    return model.fusion(q_cur, q_ctx)


def batched_prefix(model, videos, samples, context_spec=None) -> list[torch.Tensor]:
    """-> per sample [L_i, E] = [T ; P ; BOS ; prompt], equal to AvblipModel.prefix_embeds(...)[0][0]."""
    z = batched_queries(model, videos, [(s["v"], s["c"]) for s in samples], context_spec)
    p = model.language_projection(z)
    emb = model.language_model.get_input_embeddings()
    bos = model.opt_config.bos_token_id
    out = []
    for i, s in enumerate(samples):
        t = emb(torch.tensor(s["text_ids"], dtype=torch.long)).to(p.dtype)
        tail = emb(torch.tensor([bos] + s["prompt_ids"], dtype=torch.long)).to(p.dtype)
        out.append(torch.cat([t, p[i], tail], dim=0))
    return out


class Stage2Loss(nn.Module):
    """forward(samples) -> (mean CE over target tokens, number of target tokens). Wrapped by DDP when distributed."""

    def __init__(self, model, videos, vocab_used=None, vocab_sample=0, seed=0):
        super().__init__()
        self.model = model
        self.videos = videos
        # sampled softmax for training (None = full vocabulary): the ids the targets use + vocab_sample others per
        # batch; evaluation losses always use the full softmax (self.full = True)
        self.full = True
        self.vocab_sample = vocab_sample
        if vocab_used is not None:
            self.used = torch.tensor(sorted(set(vocab_used)), dtype=torch.long)
            m = torch.ones(VOCAB_ROWS, dtype=torch.bool)
            m[self.used] = False
            self.others = torch.nonzero(m).flatten()
            self.gen = torch.Generator().manual_seed(seed)

    def forward(self, samples):
        m = self.model
        prefixes = batched_prefix(m, self.videos, samples)
        emb = m.language_model.get_input_embeddings()
        seqs, labels = [], []
        for pre, s in zip(prefixes, samples):
            y = torch.tensor(s["target_ids"], dtype=torch.long)
            seqs.append(torch.cat([pre, emb(y).to(pre.dtype)], dim=0))
            lab = torch.full((pre.shape[0] + y.shape[0],), -100, dtype=torch.long)
            lab[pre.shape[0]:] = y
            if not s["prompt_ids"]:  # LAVIS: BOS label kept unless a prompt is used (prompt_length counts BOS)
                lab[pre.shape[0] - 1] = m.opt_config.bos_token_id
            labels.append(lab)
        x, att = pad_seqs(seqs)
        lab = torch.full(att.shape, -100, dtype=torch.long)
        for i, l in enumerate(labels):
            lab[i, :l.shape[0]] = l
        pos = (att.cumsum(1) - 1).clamp(min=0)
        h = m.language_model.model.decoder(inputs_embeds=x, attention_mask=att, position_ids=pos).last_hidden_state
        h, y = h[:, :-1], lab[:, 1:]
        sel = y != -100
        if self.full or not hasattr(self, "used"):
            logits = m.language_model.lm_head(h[sel])
            return F.cross_entropy(logits.float(), y[sel]), int(sel.sum())
        neg = self.others[torch.randperm(len(self.others), generator=self.gen)[:self.vocab_sample]]
        cols = torch.cat([self.used, neg])
        remap = torch.full((VOCAB_ROWS,), -1, dtype=torch.long)
        remap[cols] = torch.arange(len(cols))
        W = m.language_model.get_output_embeddings().weight
        return F.cross_entropy((h[sel] @ W[cols].T).float(), remap[y[sel]]), int(sel.sum())


# ----------------------------------------------------------------------------------------------------------------
# model construction


def load_lm(lm_dir):
    from transformers import OPTForCausalLM

    lm = OPTForCausalLM.from_pretrained(str(lm_dir), attn_implementation="eager")
    lm.config.eos_token_id = NEWLINE
    return lm


def stage2_config(args, lm) -> dict:
    from .avblip_ref import opt_text_config_dict, parse_context_spec

    p = STAGE2_PRESETS[args.preset]
    qc = dict(hidden_act="gelu", layer_norm_eps=1e-12, cross_attention_frequency=2,
              encoder_hidden_size=p["encoder_hidden_size"], **p["qformer"])
    if args.bert:
        bc = json.loads((Path(args.bert) / "config.json").read_text())
        qc.update(hidden_size=bc["hidden_size"], num_hidden_layers=bc["num_hidden_layers"],
                  num_attention_heads=bc["num_attention_heads"], intermediate_size=bc["intermediate_size"],
                  hidden_act=bc.get("hidden_act", "gelu"), layer_norm_eps=bc.get("layer_norm_eps", 1e-12))
    spec = parse_context_spec(args.context)
    ctx = None
    if not spec.is_baseline:
        fu = dict(activation="relu", layer_norm_eps=1e-5, norm_first=False, **p["fusion"])
        if args.bert:
            fu["num_heads"] = qc["num_attention_heads"]
        ctx = {"spec": args.context, "max_offset": p["max_offset"], "qformer_config": dict(qc), "fusion": fu}
    tc = opt_text_config_dict(lm.config)
    tc["eos_token_id"] = NEWLINE
    return {
        "model_type": "avblip", "avblip_format_version": 1, "task": args.task,
        "task_prompts": dict(MULTITASK_PROMPTS if args.task == "multitask" or getattr(args, "task_prompts", False)
                             else SINGLE_TASK_PROMPTS),
        "num_query_tokens": p["num_query_tokens"], "encoder_hidden_size": p["encoder_hidden_size"],
        "modalities": {"video_dim": 1024, "image_dim": 768, "audio_dim": 768, "subtitle_dim": 300},
        "encoder_layer_norm_eps": 1e-5, "qformer_config": qc, "context": ctx,
        "text_conditioning": {"sources": TEXT_CHOICES[args.text], "max_tokens": args.text_max_tokens or
                              p["text_max_tokens"]},
        "text_config": tc,
    }


BERT_LAYER_MAP = [  # BertModel layer suffix -> Blip2QFormerModel layer suffix
    ("attention.self.query", "attention.attention.query"), ("attention.self.key", "attention.attention.key"),
    ("attention.self.value", "attention.attention.value"), ("attention.output.dense", "attention.output.dense"),
    ("attention.output.LayerNorm", "attention.output.LayerNorm"),
    ("intermediate.dense", "intermediate_query.dense"),  # LAVIS copies the text FFN into the query FFN
    ("output.dense", "output_query.dense"), ("output.LayerNorm", "output_query.LayerNorm"),
]


def bert_to_qformer(bert_sd: dict, num_layers: int) -> dict:
    """BertModel state dict -> Blip2QFormerModel names (self-attention, FFN -> *_query, embeddings LN -> layernorm).
    crossattention.* is not produced (stays randomly initialised, ARCH_SPEC §1.8)."""
    sd = {}
    pre = "bert." if any(k.startswith("bert.") for k in bert_sd) else ""

    def get(k):
        for cand in (pre + k, pre + k.replace(".weight", ".gamma").replace(".bias", ".beta")):
            if cand in bert_sd:
                return bert_sd[cand]
        if "LayerNorm" in k:
            alt = pre + k.replace("LayerNorm.weight", "LayerNorm.gamma").replace("LayerNorm.bias", "LayerNorm.beta")
            if alt in bert_sd:
                return bert_sd[alt]
        raise KeyError(k)

    for wb in ("weight", "bias"):
        sd[f"layernorm.{wb}"] = get(f"embeddings.LayerNorm.{wb}")
        for i in range(num_layers):
            for b, q in BERT_LAYER_MAP:
                sd[f"encoder.layer.{i}.{q}.{wb}"] = get(f"encoder.layer.{i}.{b}.{wb}")
    return sd


def load_bert_state(bert_dir) -> dict:
    d = Path(bert_dir)
    if (d / "model.safetensors").exists():
        from safetensors.torch import load_file

        return load_file(str(d / "model.safetensors"))
    return torch.load(str(d / "pytorch_model.bin"), map_location="cpu", weights_only=True)


def init_stage2(model, lm, seed, bert_dir=None):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name in ("query_tokens", "context_query_tokens"):
            if hasattr(model, name):
                getattr(model, name).copy_(torch.randn(getattr(model, name).shape, generator=g) * 0.02)
        model.subtitle_unk.copy_(torch.randn(model.subtitle_unk.shape, generator=g) * 0.1)
        if model.has_context:
            w = model.context_offset_embeddings.weight
            w.copy_(torch.randn(w.shape, generator=g) * 0.1)
            s = model.fusion.segment_embeddings.weight
            s.copy_(torch.randn(s.shape, generator=g) * 0.1)
        for qf in [model.qformer] + ([model.context_qformer] if model.has_context else []):
            for n, p in qf.named_parameters():  # BERT init N(0, 0.02) / zeros / ones (ARCH_SPEC §1.8)
                if "LayerNorm" in n or n.startswith("layernorm"):
                    p.fill_(1.0 if n.endswith("weight") else 0.0)
                elif n.endswith("weight"):
                    p.copy_(torch.randn(p.shape, generator=g) * 0.02)
                else:
                    p.zero_()
        model.language_model.load_state_dict(lm.state_dict(), strict=True)
        model.language_model.tie_weights()
    loaded = 0
    if bert_dir:
        bsd = load_bert_state(bert_dir)
        n = model.config["qformer_config"]["num_hidden_layers"]
        mapped = bert_to_qformer(bsd, n)
        for qf in [model.qformer] + ([model.context_qformer] if model.has_context else []):
            missing, unexpected = qf.load_state_dict(mapped, strict=False)
            assert not unexpected, unexpected
            assert all("crossattention" in k for k in missing), [k for k in missing if "crossattention" not in k]
            loaded += len(mapped)
    for p in model.language_model.parameters():
        p.requires_grad_(False)
    return loaded


def trainable_params(model):
    return [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("language_model.")]


# ----------------------------------------------------------------------------------------------------------------
# stage 2 training


def make_batches(samples, order, bs, seed):
    """Batches of bs from order, bucketed by (text length) inside chunks of 20 batches to cut padding."""
    chunk = bs * 20
    batches = []
    for c in range(0, len(order), chunk):
        part = sorted(order[c:c + chunk], key=lambda i: len(samples[i]["text_ids"]) + len(samples[i]["target_ids"]))
        batches += [part[j:j + bs] for j in range(0, len(part), bs)]
    random.Random(seed).shuffle(batches)
    return batches


@torch.no_grad()
def eval_loss(lossmod, samples, bs=32):
    lossmod.model.eval()
    tot, n = 0.0, 0
    for j in range(0, len(samples), bs):
        loss, k = lossmod(samples[j:j + bs])
        tot += loss.item() * k
        n += k
    return tot / max(1, n)


def train_stage2(args) -> int:
    from .avblip_ref import AvblipModel
    from .opt_tokenizer import load_opt_tokenizer

    rank, world, _ = dist_setup()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    p = STAGE2_PRESETS[args.preset]
    bs = args.batch_size or p["batch_size"]
    epochs = args.epochs or p["epochs"]
    lr = args.lr or p["lr"]
    warmup = args.warmup if args.warmup is not None else p["warmup_steps"]
    tok = load_opt_tokenizer()
    lm = load_lm(args.lm)
    cfg = stage2_config(args, lm)
    model = AvblipModel(cfg)
    nb = init_stage2(model, lm, args.seed, args.bert)
    del lm
    if args.init_from:
        log(rank, f"[train stage2] {load_stage1_into(model, args.init_from)} tensors from stage 1 {args.init_from}")
    if not args.lm_dropout:
        model.language_model.eval()
    t_load = time.time()
    train_v = load_videos(args.data, "train")
    val_v = load_videos(args.data, "validation")
    if args.max_train_videos:
        train_v = train_v[:args.max_train_videos]
    tasks = ["actions", "confirmation"] if args.task == "multitask" else [args.task]
    tr = make_samples(model, train_v, tok, tasks, args.max_target_tokens)
    va = make_samples(model, val_v, tok, tasks, args.max_target_tokens)
    ntrain = sum(p_.numel() for p_ in trainable_params(model))
    log(rank, f"[train stage2] task {args.task} context {args.context} text {args.text} preset {args.preset}: "
              f"{len(train_v)} train videos / {len(tr)} samples, {len(va)} validation samples "
              f"(loaded in {time.time() - t_load:.1f}s); {ntrain / 1e6:.2f}M trainable params"
              + (f"; {nb} Q-former tensors from BERT {args.bert}" if args.bert else ""))
    used = None
    if args.vocab_sample:
        used = {i for s_ in tr for i in s_["target_ids"]} | {BOS, NEWLINE, PAD}
        log(rank, f"[train stage2] sampled softmax: {len(used)} target ids + {args.vocab_sample} others per batch "
                  f"(validation loss: full softmax)")
    lossmod = Stage2Loss(model, train_v, used, args.vocab_sample, args.seed)
    lossmod.full = used is None
    vallossmod = Stage2Loss(model, val_v)
    fwd = lossmod
    if world > 1:
        fwd = nn.parallel.DistributedDataParallel(lossmod, find_unused_parameters=True)
    opt = torch.optim.AdamW(trainable_params(model), lr=lr, weight_decay=args.weight_decay)
    sampler = make_sampler(len(tr), world, rank, args.seed)
    n_local = len(sampler) if sampler else len(tr)
    steps_per_epoch = math.ceil(n_local / bs)
    total = steps_per_epoch * epochs
    out = Path(args.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    hist, step, t0 = [], 0, time.time()
    vl0 = eval_loss(vallossmod, va)
    log(rank, f"[train stage2] initial validation loss {vl0:.4f}")
    for ep in range(epochs):
        model.train()
        if not args.lm_dropout:
            model.language_model.eval()
        order = epoch_order(len(tr), sampler, ep, args.seed)
        batches = make_batches(tr, order, bs, args.seed * 7919 + ep)
        run = []
        for bi, b in enumerate(batches):
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, lr, warmup)
            loss, _ = fwd([tr[i] for i in b])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable_params(model), 1.0)
            opt.step()
            step += 1
            run.append(loss.item())
            if rank == 0 and (bi + 1) % args.log_every == 0:
                print(f"  ep {ep + 1} step {bi + 1}/{len(batches)} loss "
                      f"{sum(run[-args.log_every:]) / args.log_every:.4f} ({time.time() - t0:.0f}s)", flush=True)
        vl = eval_loss(vallossmod, va)
        rec = {"epoch": ep + 1, "train_loss": all_reduce_mean(sum(run) / max(1, len(run)), world),
               "validation_loss": vl, "seconds": round(time.time() - t0, 1), "steps": step}
        hist.append(rec)
        log(rank, f"[train stage2] epoch {ep + 1}/{epochs}: train {rec['train_loss']:.4f} validation {vl:.4f} "
                  f"({rec['seconds']:.0f}s)")
        if rank == 0 and (args.save_every and ((ep + 1) % args.save_every == 0 or ep + 1 == epochs)):
            model.eval()
            model.save_pretrained(out / f"epoch-{ep + 1:03d}", tok)
            (out / "train_log.json").write_text(json.dumps({"args": vars(args), "config": cfg, "history": hist,
                                                            "initial_validation_loss": vl0}, indent=1, default=str))
    if rank == 0:
        best = min(hist, key=lambda r: r["validation_loss"])
        (out / "train_log.json").write_text(json.dumps({"args": vars(args), "config": cfg, "history": hist,
                                                        "initial_validation_loss": vl0,
                                                        "best_validation_epoch": best["epoch"]}, indent=1, default=str))
        log(rank, f"[train stage2] done in {time.time() - t0:.0f}s; best validation loss {best['validation_loss']:.4f}"
                  f" at epoch {best['epoch']} -> {out}/epoch-{best['epoch']:03d}")
        if args.samples:
            model.eval()
            show_samples(model, tok, val_v, n=args.samples, tasks=tasks)
    dist_cleanup(world)
    return 0


# ----------------------------------------------------------------------------------------------------------------
# stage 1 (ITC / ITM / ITG, ARCH_SPEC §6.1) for the current-clip Q-former


class Stage1Model(nn.Module):
    """Current-clip branch of AvblipModel (query_tokens, input_proj, subtitle_unk, Q-former) + the stage-1 text side:
    a Q-former with text FFN (`use_qformer_text_input`; same parameter names as AvblipModel.qformer plus
    `intermediate`/`output`), word + position embeddings, vision_proj/text_proj (-> 256), itm_head, the BERT-style LM
    head for ITG, temp. LN on [queries ; text] is the Q-former's `layernorm` (as LAVIS BertEmbeddings)."""

    def __init__(self, avcfg: dict, vocab_size: int, max_text: int = 64, embed_dim: int = 256):
        super().__init__()
        from transformers.models.blip_2.modeling_blip_2 import Blip2QFormerModel

        from .avblip_ref import InputProj, _qformer_config

        qc = avcfg["qformer_config"]
        cfg = _qformer_config(qc)
        cfg.use_qformer_text_input = True
        self.qformer = Blip2QFormerModel._from_config(cfg, attn_implementation="eager")
        H = qc["hidden_size"]
        self.query_tokens = nn.Parameter(torch.randn(1, avcfg["num_query_tokens"], H) * 0.02)
        self.input_proj = InputProj(avcfg["modalities"], avcfg["encoder_hidden_size"], avcfg["encoder_layer_norm_eps"])
        self.subtitle_unk = nn.Parameter(torch.randn(avcfg["modalities"]["subtitle_dim"]) * 0.1)
        self.word_embeddings = nn.Embedding(vocab_size, H)
        self.position_embeddings = nn.Embedding(max_text, H)
        self.vision_proj = nn.Linear(H, embed_dim)
        self.text_proj = nn.Linear(H, embed_dim)
        self.itm_head = nn.Linear(H, 2)
        self.lm_transform = nn.Sequential(nn.Linear(H, H), nn.GELU(), nn.LayerNorm(H, eps=qc["layer_norm_eps"]))
        self.lm_bias = nn.Parameter(torch.zeros(vocab_size))
        self.temp = nn.Parameter(torch.tensor(0.07))
        for m in (self.word_embeddings, self.position_embeddings):
            nn.init.normal_(m.weight, std=0.02)
        self.max_text = max_text

    def text_embeds(self, ids):
        pos = torch.arange(ids.shape[1])[None]
        return self.word_embeddings(ids) + self.position_embeddings(pos)

    def lm_logits(self, h):  # BERT MLM head, decoder tied to word embeddings
        return self.lm_transform(h) @ self.word_embeddings.weight.t() + self.lm_bias


def _additive(mask_bool):
    return torch.zeros(mask_bool.shape).masked_fill(~mask_bool, torch.finfo(torch.float32).min)


def _enc_mask4(emask, Q):
    """[B, S] -> additive [B, 1, Q, S]: HF's Blip2QFormerModel sizes a 2-D encoder mask by the full (query + text)
    length, but only the Q query rows cross-attend; a prepared 4-D mask is used as is."""
    B, S = emask.shape
    return _additive(emask.bool()[:, None, None, :].expand(B, 1, Q, S))


def stage1_losses(m: Stage1Model, videos, items, ids, tmask, dec_id):
    """items [(v, c)], ids/tmask [B, L] (ids[:, 0] = CLS) -> dict(itc, itm, itg)."""
    B, Q = len(items), m.query_tokens.shape[1]
    enc_list = batched_encode(m.input_proj, [videos[v]["clips"][c] for v, c in items], m.subtitle_unk)
    enc, emask = pad_seqs(enc_list)
    qt = m.query_tokens.expand(B, -1, -1)
    # 1. query pass (uni-modal) and text pass (uni-modal, text FFN, no cross-attention)
    q_out = m.qformer(query_embeds=qt, encoder_hidden_states=enc, encoder_attention_mask=emask).last_hidden_state
    img = F.normalize(m.vision_proj(q_out), dim=-1)  # [B, Q, 256]
    t_out = m.qformer(query_embeds=m.text_embeds(ids), query_length=0, attention_mask=tmask).last_hidden_state
    txt = F.normalize(m.text_proj(t_out[:, 0]), dim=-1)  # [B, 256]
    temp = m.temp.clamp(0.001, 0.5)
    sim_i2t = torch.einsum("bqd,td->btq", img, txt).max(-1).values / temp
    sim_t2i = torch.einsum("td,bqd->tbq", txt, img).max(-1).values / temp
    tgt = torch.arange(B)
    itc = (F.cross_entropy(sim_i2t, tgt, label_smoothing=0.1) + F.cross_entropy(sim_t2i, tgt, label_smoothing=0.1)) / 2
    # 2. ITM with hard negatives
    with torch.no_grad():
        w_t2i = F.softmax(sim_t2i.float(), dim=1) + 1e-5
        w_i2t = F.softmax(sim_i2t.float(), dim=1) + 1e-5
        w_t2i.fill_diagonal_(0)
        w_i2t.fill_diagonal_(0)
        neg_img = torch.multinomial(w_t2i, 1)[:, 0]  # for each text, a negative clip
        neg_txt = torch.multinomial(w_i2t, 1)[:, 0]  # for each clip, a negative text
    ids_all = torch.cat([ids, ids, ids[neg_txt]], 0)
    tm_all = torch.cat([tmask, tmask, tmask[neg_txt]], 0)
    enc_all = torch.cat([enc, enc[neg_img], enc], 0)
    em_all = torch.cat([emask, emask[neg_img], emask], 0)
    qt3 = m.query_tokens.expand(3 * B, -1, -1)
    joint = m.qformer(query_embeds=torch.cat([qt3, m.text_embeds(ids_all)], 1), query_length=Q,
                      attention_mask=torch.cat([torch.ones(3 * B, Q, dtype=torch.long), tm_all], 1),
                      encoder_hidden_states=enc_all,
                      encoder_attention_mask=_enc_mask4(em_all, Q)).last_hidden_state
    itm_logits = m.itm_head(joint[:, :Q]).mean(1)
    itm_labels = torch.cat([torch.ones(B, dtype=torch.long), torch.zeros(2 * B, dtype=torch.long)])
    itm = F.cross_entropy(itm_logits, itm_labels)
    # 3. ITG: multimodal causal mask (queries see queries; text sees all queries + earlier text), one joint pass
    dec = ids.clone()
    dec[:, 0] = dec_id
    L = ids.shape[1]
    allowed = torch.zeros(B, Q + L, Q + L, dtype=torch.bool)
    allowed[:, :Q, :Q] = True
    allowed[:, Q:, :Q] = True
    causal = torch.tril(torch.ones(L, L, dtype=torch.bool))
    allowed[:, Q:, Q:] = causal[None] & tmask.bool()[:, None, :]
    g = m.qformer(query_embeds=torch.cat([qt, m.text_embeds(dec)], 1), query_length=Q,
                  attention_mask=_additive(allowed[:, None]), encoder_hidden_states=enc,
                  encoder_attention_mask=_enc_mask4(emask, Q)).last_hidden_state
    logits = m.lm_logits(g[:, Q:-1])
    labels = ids[:, 1:].masked_fill(tmask[:, 1:] == 0, -100)
    itg = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=-100,
                          label_smoothing=0.1)
    return {"itc": itc, "itm": itm, "itg": itg}


class Stage1Loss(nn.Module):
    def __init__(self, m, videos, dec_id):
        super().__init__()
        self.m, self.videos, self.dec_id = m, videos, dec_id

    def forward(self, items, ids, tmask):
        return stage1_losses(self.m, self.videos, items, ids, tmask, self.dec_id)


def stage1_tokenizer(bert_dir):
    """BERT WordPiece tokenizer from --bert (LAVIS: bert-base-uncased + [DEC]); else the OPT tokenizer with
    BOS (2) as [CLS] and '<s>' (0) as [DEC] (documented deviation: no BERT vocabulary offline)."""
    if bert_dir and (Path(bert_dir) / "vocab.txt").exists():
        from transformers import BertTokenizer

        tok = BertTokenizer.from_pretrained(str(bert_dir))
        tok.add_special_tokens({"bos_token": "[DEC]"})

        def enc(texts, max_len):
            t = tok(texts, padding="longest", truncation=True, max_length=max_len, return_tensors="pt")
            return t.input_ids, t.attention_mask

        return enc, len(tok), tok.bos_token_id
    from .opt_tokenizer import load_opt_tokenizer

    tok = load_opt_tokenizer()

    def enc(texts, max_len):
        rows = [([BOS] + tok(t, add_special_tokens=False).input_ids)[:max_len] for t in texts]
        L = max(map(len, rows))
        ids = torch.full((len(rows), L), PAD, dtype=torch.long)
        att = torch.zeros((len(rows), L), dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, :len(r)] = torch.tensor(r)
            att[i, :len(r)] = 1
        return ids, att

    return enc, VOCAB_ROWS, 0


def train_stage1(args) -> int:
    rank, world, _ = dist_setup()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    p = STAGE2_PRESETS[args.preset]
    bs = args.batch_size or p["batch_size"]
    epochs = args.epochs or 1
    lr = args.lr or p["lr"]
    # config fields the Q-former needs (same construction as stage 2, without the OPT)
    qc = dict(hidden_act="gelu", layer_norm_eps=1e-12, cross_attention_frequency=2,
              encoder_hidden_size=p["encoder_hidden_size"], **p["qformer"])
    if args.bert:
        bc = json.loads((Path(args.bert) / "config.json").read_text())
        qc.update(hidden_size=bc["hidden_size"], num_hidden_layers=bc["num_hidden_layers"],
                  num_attention_heads=bc["num_attention_heads"], intermediate_size=bc["intermediate_size"])
    avcfg = {"num_query_tokens": p["num_query_tokens"], "encoder_hidden_size": p["encoder_hidden_size"],
             "modalities": {"video_dim": 1024, "image_dim": 768, "audio_dim": 768, "subtitle_dim": 300},
             "encoder_layer_norm_eps": 1e-5, "qformer_config": qc}
    enc_text, vocab, dec_id = stage1_tokenizer(args.bert)
    m = Stage1Model(avcfg, vocab, max_text=args.max_text_tokens)
    if args.bert:
        bsd = load_bert_state(args.bert)
        mapped = bert_to_qformer(bsd, qc["num_hidden_layers"])
        pre = "bert." if any(k.startswith("bert.") for k in bsd) else ""
        for i in range(qc["num_hidden_layers"]):  # the text FFN too
            for wb in ("weight", "bias"):
                mapped[f"encoder.layer.{i}.intermediate.dense.{wb}"] = bsd[f"{pre}encoder.layer.{i}.intermediate.dense.{wb}"]
                for sub in ("dense", "LayerNorm"):
                    mapped[f"encoder.layer.{i}.output.{sub}.{wb}"] = bsd[f"{pre}encoder.layer.{i}.output.{sub}.{wb}"]
        m.qformer.load_state_dict(mapped, strict=False)
        with torch.no_grad():
            w = bsd[f"{pre}embeddings.word_embeddings.weight"]
            m.word_embeddings.weight[:w.shape[0]].copy_(w)
            pe = bsd[f"{pre}embeddings.position_embeddings.weight"]
            m.position_embeddings.weight.copy_(pe[:args.max_text_tokens])
    videos = load_videos(args.data, "train")
    if args.max_train_videos:
        videos = videos[:args.max_train_videos]
    key = TARGET_KEY.get(args.pair_text, args.pair_text)
    pairs = [(vi, ci, v["sidecar"]["annotations"][ci][key]) for vi, v in enumerate(videos)
             for ci in range(len(v["clips"])) if v["sidecar"]["annotations"][ci].get(key)]
    log(rank, f"[train stage1] {len(pairs)} (clip, {key}) pairs; Q-former {qc['hidden_size']}x{qc['num_hidden_layers']}")
    lossmod = Stage1Loss(m, videos, dec_id)
    fwd = nn.parallel.DistributedDataParallel(lossmod, find_unused_parameters=True) if world > 1 else lossmod
    opt = torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=args.weight_decay)
    sampler = make_sampler(len(pairs), world, rank, args.seed)
    total = math.ceil((len(sampler) if sampler else len(pairs)) / bs) * epochs
    step, t0, hist = 0, time.time(), []
    for ep in range(epochs):
        m.train()
        order = epoch_order(len(pairs), sampler, ep, args.seed)
        run = {"itc": [], "itm": [], "itg": []}
        for bi in range(0, len(order) - 1, bs):
            b = [pairs[i] for i in order[bi:bi + bs]]
            if len(b) < 2:
                continue
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, lr, args.warmup if args.warmup is not None else p["warmup_steps"])
            ids, tm = enc_text([t for _, _, t in b], args.max_text_tokens)
            ls = fwd([(v, c) for v, c, _ in b], ids, tm)
            loss = ls["itc"] + ls["itm"] + ls["itg"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
            opt.step()
            step += 1
            for k in run:
                run[k].append(ls[k].item())
            if rank == 0 and step % args.log_every == 0:
                print(f"  ep {ep + 1} step {step} " + " ".join(f"{k} {sum(v[-args.log_every:]) / len(v[-args.log_every:]):.4f}"
                                                          for k, v in run.items()) + f" ({time.time() - t0:.0f}s)",
                      flush=True)
        rec = {"epoch": ep + 1, **{k: sum(v) / max(1, len(v)) for k, v in run.items()},
               "seconds": round(time.time() - t0, 1)}
        hist.append(rec)
        log(rank, f"[train stage1] epoch {ep + 1}: " + json.dumps(rec))
    if rank == 0:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        torch.save({"avblip_config": avcfg, "state_dict": m.state_dict()}, out / "stage1.pt")
        (out / "train_log.json").write_text(json.dumps({"args": vars(args), "history": hist}, indent=1, default=str))
        log(rank, f"[train stage1] saved {out / 'stage1.pt'} (use: train stage2 --init-from {out / 'stage1.pt'})")
    dist_cleanup(world)
    return 0


def load_stage1_into(model, path) -> int:
    """Copy query_tokens, input_proj, subtitle_unk and the query path of the Q-former from a stage-1 checkpoint into
    the current-clip branch (and, if present, the context branch's Q-former / input projections)."""
    ck = torch.load(str(path), map_location="cpu", weights_only=True)
    sd = ck["state_dict"]
    n = 0
    with torch.no_grad():
        targets = [("", "qformer", "input_proj", "query_tokens")]
        if model.has_context:
            targets.append(("context_", "context_qformer", "context_input_proj", "context_query_tokens"))
        own = model.state_dict()
        for _pre, qf, ip, qt in targets:
            for k, v in sd.items():
                if k.startswith("qformer.") and ".intermediate." not in k and ".output." not in k:
                    dst = qf + k[len("qformer"):]
                elif k.startswith("input_proj."):
                    dst = ip + k[len("input_proj"):]
                elif k == "query_tokens":
                    dst = qt
                elif k == "subtitle_unk":
                    dst = "subtitle_unk"
                else:
                    continue
                if dst in own and own[dst].shape == v.shape:
                    own[dst].copy_(v)
                    n += 1
    return n


# ----------------------------------------------------------------------------------------------------------------
# sampling / checks


def show_samples(model, tok, videos, n=5, tasks=None, num_beams=1, max_new_tokens=48):
    tasks = tasks or (["actions", "confirmation"] if model.config["task"] == "multitask" else [model.config["task"]])
    shown = 0
    res = []
    for v in videos:
        for ci in range(len(v["clips"])):
            if shown >= n:
                return res
            for task in tasks:
                ids = model.generate(v["clips"], v["sidecar"], ci, tokenizer=tok,
                                     task=task if model.config["task"] == "multitask" else None,
                                     num_beams=num_beams, max_new_tokens=max_new_tokens)
                hyp = tok.decode(ids, skip_special_tokens=True).strip()
                ref = v["sidecar"]["annotations"][ci][TARGET_KEY[task]]
                print(f"  {v['video_id']} clip {ci} [{task}]\n    hyp: {hyp}\n    ref: {ref}", flush=True)
                res.append({"video": v["video_id"], "clip": ci, "task": task, "hyp": hyp, "ref": ref, "ids": ids})
            shown += 1
    return res


def sample_cmd(args) -> int:
    from .avblip_ref import AvblipModel
    from .opt_tokenizer import load_opt_tokenizer

    torch.set_num_threads(args.threads)
    model = AvblipModel.from_pretrained(Path(args.model))
    tok = load_opt_tokenizer(Path(args.model))
    vids = load_videos(args.data, args.split)
    res = show_samples(model, tok, vids, n=args.n, num_beams=args.num_beams, max_new_tokens=args.max_new_tokens)
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(res, indent=1))
    return 0


@torch.no_grad()
def check_prefix(model, tok, videos, max_items=12) -> float:
    """max |batched_prefix - AvblipModel.prefix_embeds| over clips of videos, computed in one padded batch."""
    model.eval()
    tasks = ["actions", "confirmation"] if model.config["task"] == "multitask" else [model.config["task"]]
    samples = make_samples(model, videos, tok, tasks, 48)
    # mix clips of different lengths / videos / positions (edges) in one batch
    samples = samples[:: max(1, len(samples) // max_items)][:max_items]
    pre = batched_prefix(model, videos, samples)
    worst = 0.0
    for s, p in zip(samples, pre):
        ref, _ = model.prefix_embeds(videos[s["v"]]["clips"], videos[s["v"]]["sidecar"], s["c"], None, tok,
                                     task=s["task"] if model.config["task"] == "multitask" else None)
        assert ref.shape[1:] == p.shape, (ref.shape, p.shape)
        worst = max(worst, float((ref[0] - p).abs().max()))
    return worst


def check_prefix_cmd(args) -> int:
    from .avblip_ref import AvblipModel
    from .opt_tokenizer import load_opt_tokenizer

    torch.set_num_threads(args.threads)
    model = AvblipModel.from_pretrained(Path(args.model))
    tok = load_opt_tokenizer(Path(args.model))
    vids = load_videos(args.data, args.split)[:4]
    d = check_prefix(model, tok, vids)
    print(f"[check-prefix] {args.model}: max |batched - prefix_embeds| = {d:.3e}")
    return 0 if d < 1e-4 else 1


# ----------------------------------------------------------------------------------------------------------------
# CLI


def add_parser(commands) -> None:
    tr = commands.add_parser("train", help="training: LM pretraining, stage 2 (avblip_tools/train.py)")
    sub = tr.add_subparsers(dest="stage", required=True)

    def common(p):
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--log-every", type=int, default=20)

    p = sub.add_parser("lm", help="pretrain a small OPTForCausalLM on corpus.txt")
    p.add_argument("--data", help="benchmark dir (uses DATA/corpus.txt)")
    p.add_argument("--corpus", help="explicit corpus file")
    p.add_argument("--out", required=True)
    p.add_argument("--preset", choices=list(LM_PRESETS), default="tiny")
    p.add_argument("--hidden", type=int)
    p.add_argument("--layers", type=int)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--pack", type=int, default=0, help="pack lines into sequences of up to N tokens (0 = one line "
                                                          "per sequence); trains the positions stage 2 uses")
    p.add_argument("--pack-in-order", action="store_true", help="pack consecutive corpus lines (kitchen corpus.txt "
                                                                   "keeps a clip's actions/sentence/description/subtitle"
                                                                   " together) instead of shuffled ones")
    p.add_argument("--docs", choices=["lines", "clip"], default="lines",
                   help="lines: corpus.txt, one line per sequence (or --pack); clip: training-split clip documents "
                        "[subtitle/description (random subset) ; gap ; BOS ; actions|sentence ; \\n]")
    p.add_argument("--pos-offset", action="store_true", help="(--docs clip) random position offset per sequence")
    p.add_argument("--doc-prompts", action="store_true", help="(--docs clip) task prompt after BOS ('actions:' / "
                                                                "'confirm:'), for stage 2 --task-prompts")
    p.add_argument("--vocab-sample", type=int, default=0, help="(--docs clip) sampled softmax: corpus ids + N others")
    p.add_argument("--text-max-tokens", type=int, default=96, help="(--docs clip) text truncation (stage-2 preset)")
    p.add_argument("--reserve-positions", type=int, default=32, help="(--docs clip) keep p0 + span <= max_pos - N")
    common(p)

    p = sub.add_parser("stage2", help="stage-2 generative training of an AvblipModel (frozen OPT)")
    p.add_argument("--data", required=True)
    p.add_argument("--lm", required=True, help="OPT directory (train lm output)")
    p.add_argument("--out", required=True)
    p.add_argument("--task", choices=["actions", "confirmation", "multitask"], required=True)
    p.add_argument("--context", default="0", help="context spec, 0 = no context branch")
    p.add_argument("--text", choices=list(TEXT_CHOICES), default="none")
    p.add_argument("--preset", choices=list(STAGE2_PRESETS), default="tiny")
    p.add_argument("--bert", help="BertModel directory to initialise the Q-former(s) from")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--warmup", type=int)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--text-max-tokens", type=int)
    p.add_argument("--max-target-tokens", type=int, default=48)
    p.add_argument("--max-train-videos", type=int)
    p.add_argument("--save-every", type=int, default=1, help="save an engine directory every N epochs (and the last); 0 = none")
    p.add_argument("--lm-dropout", action="store_true", help="keep the frozen OPT in train mode (LAVIS)")
    p.add_argument("--samples", type=int, default=3, help="greedy samples on validation clips at the end")
    p.add_argument("--init-from", help="stage-1 checkpoint (train stage1 output stage1.pt)")
    p.add_argument("--task-prompts", action="store_true", help="single-task models get the task prompt too "
                                                                 "('actions:' / 'confirm:', labels masked as LAVIS)")
    p.add_argument("--vocab-sample", type=int, default=0, help="sampled softmax in training: target ids + N others "
                                                                 "per batch (0 = full 50272-way softmax)")
    common(p)

    p = sub.add_parser("stage1", help="stage-1 ITC/ITM/ITG training of the current-clip Q-former (ARCH_SPEC 6.1)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--preset", choices=list(STAGE2_PRESETS), default="tiny")
    p.add_argument("--bert", help="BertModel directory (vocab.txt -> BERT tokenizer; else OPT tokenizer)")
    p.add_argument("--pair-text", default="actions", help="annotation field paired with a clip (actions, confirmation"
                                                          "=sentence, description)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--warmup", type=int)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--max-text-tokens", type=int, default=32)
    p.add_argument("--max-train-videos", type=int)
    common(p)

    p = sub.add_parser("sample", help="greedy/beam outputs of a saved model on clips of a split")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="validation")
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--num-beams", type=int, default=1)
    p.add_argument("--max-new-tokens", type=int, default=48)
    p.add_argument("--json-out")
    common(p)

    p = sub.add_parser("check-prefix", help="batched training prefix == AvblipModel.prefix_embeds")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="validation")
    common(p)


def cli_main(args) -> int:
    return {"lm": train_lm, "stage1": train_stage1, "stage2": train_stage2, "sample": sample_cmd, "check-prefix": check_prefix_cmd}[args.stage](args)
