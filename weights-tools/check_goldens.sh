#!/usr/bin/env bash
# Regenerates every golden fixture into a temporary directory and compares each file byte for byte
# (cmp) with the committed ones under tests/fixtures/. Exits non-zero on any difference, missing or
# extra file. Needs the pinned environment (./setup.sh); not run by cargo test.
#   bash weights-tools/check_goldens.sh
#   KEEP=1 bash weights-tools/check_goldens.sh     # keep the temporary directory for inspection
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
fixtures="$(cd "$here/.." && pwd)/tests/fixtures"
tmp="$(mktemp -d "${TMPDIR:-/tmp}/avblip-goldens.XXXXXX")"
if [ "${KEEP:-0}" = 1 ]; then echo "keeping $tmp"; else trap 'rm -rf "$tmp"' EXIT; fi

failed=0
compare() {  # compare <name> <strict|lenient>: tests/fixtures/<name> vs $tmp/<name>
    # Every regenerated file must exist in the committed tree and be identical. Committed files the generator
    # does not write are a failure in strict mode (stale outputs), a note in lenient mode (hand-written
    # READMEs / copied inputs that live next to another helper's goldens).
    local name="$1" mode="$2" committed="$fixtures/$1" fresh="$tmp/$1" n=0 f
    if [ ! -d "$committed" ]; then
        echo "FAIL [$name]: no committed directory $committed"; failed=1; return
    fi
    while IFS= read -r f; do
        n=$((n + 1))
        if [ ! -f "$committed/$f" ]; then
            echo "FAIL [$name]: $f is generated but not committed"; failed=1
        elif ! cmp "$committed/$f" "$fresh/$f"; then
            echo "FAIL [$name]: $f differs"; failed=1
        fi
    done < <(cd "$fresh" && find . -type f | LC_ALL=C sort)
    while IFS= read -r f; do
        if [ ! -f "$fresh/$f" ]; then
            if [ "$mode" = strict ]; then
                echo "FAIL [$name]: committed $f is not produced by the generator"; failed=1
            else
                echo "note [$name]: committed $f is not produced by the generator (not compared)"
            fi
        fi
    done < <(cd "$committed" && find . -type f | LC_ALL=C sort)
    echo "[$name] compared $n generated files"
}

"$here/golden" opt --out "$tmp/opt"
compare opt strict

if [ -f "$here/avblip_tools/golden_tokenizer.py" ]; then
    "$here/golden" tokenizer --out "$tmp/tokenizer"
    compare tokenizer lenient
else
    echo "SKIP [tokenizer]: avblip_tools/golden_tokenizer.py does not exist yet"
fi

for name in avblip blip2 demo; do
    if [ -f "$here/avblip_tools/golden_$name.py" ]; then
        "$here/golden" "$name" --out "$tmp/$name"
        compare "$name" strict
    else
        echo "SKIP [$name]: avblip_tools/golden_$name.py does not exist yet"
    fi
done

if [ "$failed" != 0 ]; then
    echo "check_goldens: FAILED: regenerated goldens differ from the committed ones" >&2
    exit 1
fi
echo "check_goldens: OK (all regenerated files identical to tests/fixtures)"
