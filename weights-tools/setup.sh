#!/usr/bin/env bash
# Creates the weights-tools Python environment from the exact pins in requirements.lock
# (requirements.txt holds the human-readable top-level pins the lock was resolved from).
#   bash weights-tools/setup.sh            # -> weights-tools/.venv
#   VENV=/some/dir bash weights-tools/setup.sh
#   LOCK=requirements.txt bash weights-tools/setup.sh   # resolve from the top-level pins instead
# torch's default PyPI build pulls the CUDA runtime wheels (several GB) even on CPU
# machines; this is a developer step, never run in CI.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${VENV:-$here/.venv}"
lock="${LOCK:-requirements.lock}"
python3 -m venv "$venv"
"$venv/bin/pip" install --upgrade pip >/dev/null
"$venv/bin/pip" install -r "$here/$lock"
echo "weights-tools environment ready: $venv (activate with: source $venv/bin/activate)"
