#!/usr/bin/env bash
# Creates the weights-tools Python environment from pinned versions.
#   bash weights-tools/setup.sh            # -> weights-tools/.venv
#   VENV=/some/dir bash weights-tools/setup.sh
# torch's default PyPI build pulls the CUDA runtime wheels (several GB) even on CPU
# machines; this is a developer step, never run in CI.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${VENV:-$here/.venv}"
python3 -m venv "$venv"
"$venv/bin/pip" install --upgrade pip >/dev/null
"$venv/bin/pip" install -r "$here/requirements.txt"
echo "weights-tools environment ready: $venv (activate with: source $venv/bin/activate)"
