"""Command line: python -m avblip_tools <command> ...   (run with weights-tools/ on sys.path, or use ../golden)

  golden opt        [--out DIR] [--only NAME] [--seed NAME=N]   tiny OPT checkpoints + goldens (tests/fixtures/opt)
  golden tokenizer  [--out DIR]                                  tokenizer goldens (tests/fixtures/tokenizer)
  golden all        [--out-root DIR]                             both, into DIR/opt and DIR/tokenizer
  scan-seeds opt    --model NAME --from A --to B                 margin check of candidate seeds, writes nothing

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
    p = golden_sub.add_parser("all", help="every golden, into OUT_ROOT/<name>")
    p.add_argument("--out-root", type=Path, default=FIXTURES_DIR)

    scan = commands.add_parser("scan-seeds", help="check margins for a range of seeds (writes nothing)")
    scan.add_argument("what", choices=["opt"])
    scan.add_argument("--model", required=True)
    scan.add_argument("--from", dest="start", type=int, default=0)
    scan.add_argument("--to", dest="stop", type=int, default=10, help="exclusive")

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
