"""Command line: python -m avblip_tools <command> ...   (run with weights-tools/ on sys.path, or use ../golden)

  golden opt        [--out DIR] [--only NAME] [--seed NAME=N]   tiny OPT checkpoints + goldens (tests/fixtures/opt)
  golden tokenizer  [--out DIR]                                  tokenizer goldens (tests/fixtures/tokenizer)
  golden avblip     [--out DIR] [--only NAME]                    tiny AVBLIP models + videos + goldens (tests/fixtures/avblip)
  golden blip2      [--out DIR]                                  tiny BLIP-2 checkpoints + goldens (tests/fixtures/blip2)
  golden demo       [--out DIR]                                  reference tokens of the shipped demo (tests/fixtures/demo)
  golden specs      [--out DIR]                                  context-spec grammar + clip selection (tests/fixtures/specs)
  golden all        [--out-root DIR]                             every golden, into DIR/<name>
  scan-seeds opt    --model NAME --from A --to B                 margin check of candidate seeds, writes nothing
  kitchen           --out DIR [--seed 0] [--videos N] [--preset small|full] | --check | --out DIR --probe
                                                                 synthetic kitchen benchmark (avblip_tools/kitchen.py)
  train lm|stage2|sample|check-prefix ...                        training (avblip_tools/train.py; torchrun-ready)
  reproduce [--out DIR] ...                                      the ablation table end to end -> docs/results.md
  convert-lavis     --checkpoint X.pth --opt DIR --out DIR2 | --self-test
                                                                 LAVIS Blip2OPT -> HF Blip2 (avblip_tools/convert_lavis.py)

A golden subcommand is a (name, default sub-directory of tests/fixtures, "module:function") entry in GOLDENS; the
module is imported only when the subcommand runs, so a missing one does not break the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
from pathlib import Path

from .paths import FIXTURES_DIR

# name -> (default output dir under tests/fixtures, "module:function"); function(out_dir: Path, **kwargs) -> None
GOLDENS: dict[str, tuple[str, str]] = {
    "opt": ("opt", "avblip_tools.golden_opt:write_opt_goldens"),
    "tokenizer": ("tokenizer", "avblip_tools.golden_tokenizer:write_tokenizer_goldens"),
    "avblip": ("avblip", "avblip_tools.golden_avblip:write_avblip_goldens"),
    "blip2": ("blip2", "avblip_tools.golden_blip2:write_blip2_goldens"),
    "demo": ("demo", "avblip_tools.golden_demo:write_demo_goldens"),
    "specs": ("specs", "avblip_tools.golden_specs:write_spec_goldens"),
}


def _resolve(target: str):
    module_name, func_name = target.split(":")
    module = importlib.import_module(module_name)
    return getattr(module, func_name)


def _run_golden(name: str, out_dir: Path, **kwargs) -> None:
    func = _resolve(GOLDENS[name][1])
    out_dir = out_dir.resolve()
    print(f"[golden {name}] -> {out_dir}", flush=True)
    func(out_dir, **kwargs)


def _parse_seeds(items: list[str] | None) -> dict[str, int] | None:
    if not items:
        return None
    seeds = {}
    for item in items:
        name, _, value = item.partition("=")
        seeds[name] = int(value)
    return seeds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m avblip_tools", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)

    golden = commands.add_parser("golden", help="write golden fixtures")
    golden_sub = golden.add_subparsers(dest="what", required=True)
    p = golden_sub.add_parser("opt", help="tiny OPT checkpoints + generation goldens")
    p.add_argument("--out", type=Path, default=FIXTURES_DIR / GOLDENS["opt"][0])
    p.add_argument("--only", action="append", help="model name (tiny-preln / tiny-postln); repeatable")
    p.add_argument("--seed", action="append", metavar="NAME=N", help="override a model's seed (development only)")
    p = golden_sub.add_parser("tokenizer", help="tokenizer goldens")
    p.add_argument("--out", type=Path, default=FIXTURES_DIR / GOLDENS["tokenizer"][0])
    for _name, _help in (("avblip", "tiny AVBLIP models, feature videos + goldens"),
                         ("blip2", "tiny BLIP-2 checkpoints (v5 + v4 layout) + goldens")):
        p = golden_sub.add_parser(_name, help=_help)
        p.add_argument("--out", type=Path, default=FIXTURES_DIR / GOLDENS[_name][0])
        p.add_argument("--only", action="append", help="model name; repeatable (avblip only)")
    p = golden_sub.add_parser("demo", help="reference tokens of the shipped demo models on the demo video")
    p.add_argument("--out", type=Path, default=FIXTURES_DIR / GOLDENS["demo"][0])
    p = golden_sub.add_parser("specs", help="context-spec goldens: accepted specs and the clips they select")
    p.add_argument("--out", type=Path, default=FIXTURES_DIR / GOLDENS["specs"][0])
    p = golden_sub.add_parser("all", help="every golden, into OUT_ROOT/<name>")
    p.add_argument("--out-root", type=Path, default=FIXTURES_DIR)

    scan = commands.add_parser("scan-seeds", help="check margins for a range of seeds (writes nothing)")
    scan.add_argument("what", choices=["opt"])
    scan.add_argument("--model", required=True)
    scan.add_argument("--from", dest="start", type=int, default=0)
    scan.add_argument("--to", dest="stop", type=int, default=10, help="exclusive")

    kitchen = commands.add_parser("kitchen", help="synthetic kitchen benchmark (avblip_tools/kitchen.py)")
    kitchen.add_argument("--out", type=Path, help="output directory (e.g. /work/kitchen-data/small)")
    kitchen.add_argument("--seed", type=int, default=0)
    kitchen.add_argument("--videos", type=int, help="number of videos (overrides the preset)")
    kitchen.add_argument("--preset", choices=["small", "full"], default="small", help="small: 60 videos, full: 600")
    kitchen.add_argument("--check", action="store_true", help="determinism + grammar self-check and statistics")
    kitchen.add_argument("--probe", action="store_true", help="linear achievability probe of an existing --out dataset")

    from .train import add_parser as _add_train_parser

    _add_train_parser(commands)

    from .convert_lavis import add_parser as _add_convert_lavis_parser

    _add_convert_lavis_parser(commands)

    from .reproduce import add_parser as _add_reproduce_parser

    _add_reproduce_parser(commands)

    args = parser.parse_args(argv)

    if args.command == "golden":
        if args.what == "opt":
            _run_golden("opt", args.out, only=args.only, seeds=_parse_seeds(args.seed))
        elif args.what == "tokenizer":
            try:
                _run_golden("tokenizer", args.out)
            except ModuleNotFoundError as e:
                if e.name and e.name.startswith("avblip_tools."):
                    print(f"golden tokenizer: module {e.name} does not exist yet", file=sys.stderr)
                    return 2
                raise
        elif args.what in ("demo", "specs"):
            _run_golden(args.what, args.out)
        elif args.what in ("avblip", "blip2"):
            kw = {"only": args.only} if args.what == "avblip" and args.only else {}
            _run_golden(args.what, args.out, **kw)
        else:
            missing = []
            for name, (subdir, _) in GOLDENS.items():
                try:
                    _run_golden(name, args.out_root / subdir)
                except ModuleNotFoundError as e:
                    if e.name and e.name.startswith("avblip_tools."):
                        missing.append(f"{name} ({e.name} not found)")
                        print(f"[golden {name}] NOT RUN: module {e.name} does not exist yet", file=sys.stderr)
                    else:
                        raise
            if missing:
                print("golden all: incomplete, missing: " + ", ".join(missing), file=sys.stderr)
                return 2
        return 0

    if args.command == "convert-lavis":
        from .convert_lavis import cli_main as _convert_lavis_main

        return _convert_lavis_main(args)

    if args.command == "train":
        from .train import cli_main as _train_main

        return _train_main(args)

    if args.command == "kitchen":
        from .kitchen import cli_main

        return cli_main(args)

    if args.command == "reproduce":
        from .reproduce import cli_main as _reproduce_main

        return _reproduce_main(args)

    if args.command == "scan-seeds":
        from .golden_opt import scan_seeds

        with tempfile.TemporaryDirectory(prefix="avblip-scan-") as tmp:
            results = scan_seeds(args.model, range(args.start, args.stop), Path(tmp))
        good = [s for s, f, _ in results if not f]
        print(f"passing seeds for {args.model}: {good}")
        return 0 if good else 1
    return 1


if __name__ == "__main__":
    sys.exit(main())
