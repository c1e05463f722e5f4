"""Context-spec goldens: which specs the reference parser accepts, and the clips it selects.

The engine's `ContextSpec::parse` / `clips` must agree with `avblip_ref.parse_context_spec` / `resolve` on every
spec here (tests/context_specs.rs): the paper's specs, the edge cases of the grammar (stars, signs, leading zeros,
whitespace, order, redundant offsets on a star side) and, for each accepted spec, the offsets resolved for a few
(clip, number of clips) pairs, including clips at both edges of the video.
Writes tests/fixtures/specs/specs.json.
"""

from __future__ import annotations

import json
from pathlib import Path

from .avblip_ref import ContextSpecError, parse_context_spec, spec_key

SPECS = [
    # the paper's tables
    "0", "-1,0", "-2,-1,0", "*,0", "-1,0,+1", "-2,-1,0,+1,+2", "*,0,*",
    # more valid ones
    "0,+1", "0,*", "-3,0,+2", "*,-1,0", "*,-2,0,+1", "0,+1,*", "-1,0,+1,*", "*,-1,0,+1,*", "-10,0,+10",
    # invalid
    "", "-1", "+1", "*", "0,-1", "-1,-1,0", "1,0", "0,1", "+0", "-0", "+01", "-01,0", "0,x", "*,*,0", "0,*,*",
    "0,*,+1", "-1,*,0", "*,0,+1,*,+2", " -1,0", "-1, 0", "-1,0 ", "-1,,0", ",0", "0,", "0,+1.5", "0,++1", "*0",
    "0,+1e1",
]
CLIPS = [(0, 1), (0, 5), (2, 5), (4, 5), (3, 12)]


def write_spec_goldens(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = []
    for text in SPECS:
        try:
            spec = parse_context_spec(text)
        except ContextSpecError as e:
            cases.append({"spec": text, "valid": False, "error": str(e)})
            continue
        cases.append({
            "spec": text, "valid": True, "key": spec_key(text), "baseline": spec.is_baseline,
            "clips": [{"clip": c, "num_clips": n, "offsets": spec.resolve(c, n)} for c, n in CLIPS],
        })
    path = out_dir / "specs.json"
    path.write_text(json.dumps({"source": "avblip_tools.avblip_ref.parse_context_spec / ContextSpec.resolve",
                                "cases": cases}, indent=1) + "\n")
    print(f"  {len(cases)} specs ({sum(c['valid'] for c in cases)} valid) -> {path}")
