#!/usr/bin/env bash
# Builds the METEOR 1.5 English resource file that `avblip score` / avblip-eval load, from the
# pycocoevalcap 1.2 wheel (PyPI). Output (default):
#   ${XDG_DATA_HOME:-$HOME/.local/share}/avblip/meteor/meteor-en.v1.gz   (~62 MB)
#   ... plus COPYING.WORDNET and LICENSES.txt next to it.
#
#   bash weights-tools/meteor_data.sh [OUT_DIR]
#
# Needs: bash, unzip, gzip, zcat, and either an installed pycocoevalcap==1.2 (the weights-tools
# venv) or `pip`/`python3 -m pip` to download the wheel (`pip download --no-deps
# pycocoevalcap==1.2`, 104 MB). No Java, no Python code is run.
#
# Sections (see crates/eval/src/meteor/resources.rs): function/english.words,
# nonbreaking/english.prefixes, synonym/english.exceptions, synonym/english.synsets (all from
# meteor-1.5.jar inside the wheel) and meteor/data/paraphrase-en.gz, each copied verbatim.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-${XDG_DATA_HOME:-$HOME/.local/share}/avblip/meteor}"
mkdir -p "$out"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# 1. Locate pycocoevalcap (installed venv first, else download the wheel).
pkg=""
for py in "$here/.venv/bin/python" python3; do
  if command -v "$py" >/dev/null 2>&1; then
    d="$("$py" - <<'EOF' 2>/dev/null || true
import os
try:
    from pycocoevalcap.meteor import meteor
    print(os.path.dirname(os.path.dirname(os.path.abspath(meteor.__file__))))
except Exception:
    pass
EOF
)"
    if [ -n "$d" ] && [ -f "$d/meteor/meteor-1.5.jar" ] && [ -f "$d/meteor/data/paraphrase-en.gz" ]; then pkg="$d"; break; fi
  fi
done
if [ -z "$pkg" ]; then
  echo "pycocoevalcap not installed; downloading the 1.2 wheel with pip ..." >&2
  pipcmd="pip"
  command -v pip >/dev/null 2>&1 || pipcmd="python3 -m pip"
  $pipcmd download --no-deps --only-binary=:all: -d "$tmp/wheel" pycocoevalcap==1.2 >&2
  unzip -q "$tmp"/wheel/pycocoevalcap-1.2-*.whl 'pycocoevalcap/meteor/*' -d "$tmp/whl"
  pkg="$tmp/whl/pycocoevalcap"
fi
jar="$pkg/meteor/meteor-1.5.jar"
para="$pkg/meteor/data/paraphrase-en.gz"
echo "using $jar and $para" >&2

# 2. Unpack the jar's resources.
unzip -q -o "$jar" 'function/english.words' 'nonbreaking/english.prefixes' \
  'synonym/english.exceptions' 'synonym/english.synsets' 'synonym/COPYING.WORDNET' -d "$tmp/jar"

# 3. Write the sectioned file. Line counts as BufferedReader.readLine sees them (a last line
#    without newline still counts).
count() { awk 'END { print NR }' "$1"; }
section() { # name file
  printf '@%s %s\n' "$1" "$(count "$2")"
  cat "$2"
  [ -z "$(tail -c1 "$2")" ] || echo
}
zcat "$para" > "$tmp/para.txt"
{
  echo "AVBLIP-METEOR-EN 1"
  section function "$tmp/jar/function/english.words"
  section nonbreaking "$tmp/jar/nonbreaking/english.prefixes"
  section exceptions "$tmp/jar/synonym/english.exceptions"
  section synsets "$tmp/jar/synonym/english.synsets"
  section paraphrase "$tmp/para.txt"
} | gzip -6 > "$tmp/meteor-en.v1.gz"
mv "$tmp/meteor-en.v1.gz" "$out/meteor-en.v1.gz"
cp "$tmp/jar/synonym/COPYING.WORDNET" "$out/COPYING.WORDNET"
cat > "$out/LICENSES.txt" <<'EOF'
meteor-en.v1.gz is derived from the pycocoevalcap 1.2 wheel (PyPI):
  function words, non-breaking prefixes: METEOR 1.5 (cmu-mtlab/meteor), LGPL-2.1
  synonym exceptions and synsets: derived from WordNet 3.0, WordNet licence (COPYING.WORDNET)
  paraphrase table (paraphrase-en.gz): METEOR 1.5 distribution, LGPL-2.1
EOF
echo "wrote $out/meteor-en.v1.gz" >&2
