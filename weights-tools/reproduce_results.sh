#!/usr/bin/env bash
# The paper's ablation table (Tables 2-4) on the synthetic kitchen benchmark, end to end, into docs/results.md:
#   benchmark -> LM pretraining -> stage 2 for every row and task -> `avblip eval` (Rust) -> docs/results.md
#
#   bash weights-tools/reproduce_results.sh [OUT_DIR] [extra `python -m avblip_tools reproduce` flags]
#
# OUT_DIR (default $TMPDIR/avblip-repro, i.e. /tmp/avblip-repro) holds the benchmark, the LM, every run, logs and rows.json; finished runs
# are skipped, so an interrupted run resumes. Needs weights-tools/.venv (bash weights-tools/setup.sh) and cargo
# (the engine is built with `cargo build --release`; CARGO_TARGET_DIR is honoured, or pass --avblip PATH).
# Defaults = the configuration of the committed docs/results.md (one torch thread, ~75 min on one core).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-${TMPDIR:-/tmp}/avblip-repro}"
[ $# -gt 0 ] && shift
cd "$here"
PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" exec "$here/.venv/bin/python" -m avblip_tools reproduce --out "$out" "$@"
